import numpy as np
import pytest
from hcipy import evaluate_supersampled, make_circular_aperture

from lowfc.optics.grids import make_symmetric_pupil_grid
from lowfc.optics.zernike import make_zernike_modes, modal_rms_rad, noll_parity, noll_to_nm


@pytest.mark.parametrize("n", [64, 256])
def test_modes_are_orthonormal_on_a_circular_pupil(n):
    grid = make_symmetric_pupil_grid(n)
    inside = np.hypot(np.asarray(grid.x), np.asarray(grid.y)) <= 0.5
    modes = make_zernike_modes(35, grid)
    gram = modes[:, inside] @ modes[:, inside].T / inside.sum()
    np.testing.assert_allclose(gram, np.eye(35), atol=1e-10)
    # also on an anti-aliased (soft-edged) disk, to the discretisation level
    w = np.asarray(evaluate_supersampled(make_circular_aperture(1.0), grid, 4))
    soft = (modes * w) @ modes.T / w.sum()
    assert np.abs(soft - np.eye(35)).max() < (8e-2 if n == 64 else 1.5e-2)


def test_modes_are_the_analytic_zernikes():
    # the re-orthonormalisation only corrects discretisation: each mode stays its Zernike
    from hcipy import make_zernike_basis

    grid = make_symmetric_pupil_grid(128)
    ours = make_zernike_modes(35, grid)
    analytic = np.asarray(make_zernike_basis(35, 1.0, grid, starting_mode=2).transformation_matrix.T)
    corr = np.sum(ours * analytic, axis=1) / np.linalg.norm(ours, axis=1) / np.linalg.norm(analytic, axis=1)
    assert corr.min() > 0.999


def test_modal_rms_is_the_phase_rms_on_the_circle():
    grid = make_symmetric_pupil_grid(256)
    inside = np.asarray(make_circular_aperture(1.0)(grid)) > 0.5
    modes = make_zernike_modes(20, grid)
    c = np.random.default_rng(0).normal(size=20) * 0.2
    phase = c @ modes
    assert modal_rms_rad(c) == pytest.approx(np.sqrt(np.mean(phase[inside] ** 2)), rel=1e-2)


@pytest.mark.parametrize("noll,nm", [(1, (0, 0)), (2, (1, 1)), (3, (1, -1)), (4, (2, 0)), (5, (2, -2)), (6, (2, 2)),
                                     (7, (3, -1)), (8, (3, 1)), (9, (3, -3)), (10, (3, 3)), (11, (4, 0)),
                                     (12, (4, 2)), (13, (4, -2)), (22, (6, 0))])
def test_noll_indices(noll, nm):
    assert noll_to_nm(noll) == nm


def test_parity_follows_the_radial_order():
    assert [noll_parity(j) for j in (2, 3, 4, 5, 6, 7, 11)] == ["odd", "odd", "even", "even", "even", "odd", "even"]
    with pytest.raises(ValueError, match="start at 1"):
        noll_to_nm(0)


def test_tip_is_first_by_default():
    grid = make_symmetric_pupil_grid(64)
    tip = make_zernike_modes(10, grid)[0].reshape(64, 64)
    # Noll 2 is x-tilt: antisymmetric in x, constant along y inside the pupil
    np.testing.assert_allclose(tip, -tip[:, ::-1], atol=1e-12)
