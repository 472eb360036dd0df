"""The batched torch propagator against hcipy, and the physics it must respect."""

import numpy as np
import pytest

from lowfc.optics.grids import make_camera_grid
from lowfc.optics.propagator import BatchedPropagator
from lowfc.optics.reference import HcipyReference
from lowfc.optics.zernike import make_zernike_modes, noll_parity

from .helpers import random_phases, small_system

CASES = [
    ("none", {}),
    ("lyot", {"fpm_radius_lod": 1.2}),
    ("lyot", {"fpm_radius_lod": 3.0}),
    ("vortex", {"charge": 2}),
    ("vortex", {"charge": 4}),
    ("vector-vortex", {"charge": 2, "vvc_leakage": 0.01}),
    ("vector-vortex", {"charge": 4}),
]


@pytest.mark.parametrize("wavelengths", [1, 3])
@pytest.mark.parametrize("coronagraph,kw", CASES, ids=[f"{c}-{i}" for i, (c, _) in enumerate(CASES)])
def test_matches_hcipy_to_1e5_of_peak(coronagraph, kw, wavelengths):
    system = small_system(coronagraph, wavelengths=wavelengths, inner=0.3, **kw)
    phases = random_phases(system, 3, rms_rad=0.8)
    ref = HcipyReference(system)
    expected = np.array([ref.image(p) for p in phases])
    got = BatchedPropagator(system).images(phases).numpy()
    peak = ref.image(np.zeros(system.pupil_grid.size), coronagraph=False).max()
    assert got.shape == expected.shape == (3,) + system.camera_shape
    assert np.abs(got - expected).max() <= 1e-5 * peak
    # the comparison is not trivially small: the coronagraph leaves real light in the frame
    assert expected.max() > 1e-4 * peak


def test_matches_hcipy_at_pupil_128_polychromatic_lyot():
    system = small_system("lyot", n=128, camera_px=64, px_per_lod=4.16, wavelengths=5, fpm_radius_lod=1.21,
                          lyot_stop="pupil")
    phases = random_phases(system, 2, rms_rad=0.5, seed=3)
    ref = HcipyReference(system)
    expected = np.array([ref.image(p) for p in phases])
    peak = ref.image(np.zeros(system.pupil_grid.size), coronagraph=False).max()
    got = BatchedPropagator(system, chunk_fields=4).images(phases).numpy()
    assert np.abs(got - expected).max() <= 1e-5 * peak


@pytest.mark.parametrize("rms_rad", [0.0, 0.5, 2.0])
def test_energy_is_conserved_without_coronagraph(rms_rad):
    # An N-pixel camera at 1 px per lambda/D is the unitary DFT of the N-pixel pupil: the
    # power in the frame must equal the power entering the pupil, whatever the phase.
    system = small_system("none", n=64, camera_px=64, px_per_lod=1.0, lyot_stop="none")
    phases = random_phases(system, 4, rms_rad=max(rms_rad, 1e-12), seed=1) * (rms_rad > 0)
    total = BatchedPropagator(system).images(phases).numpy().sum(axis=(1, 2))
    np.testing.assert_allclose(total, 1.0, rtol=2e-5)


def test_energy_through_a_lyot_coronagraph_never_exceeds_the_input():
    for radius in (0.5, 1.0, 2.0, 4.0):
        system = small_system("lyot", n=64, camera_px=64, px_per_lod=1.0, lyot_stop="none", fpm_radius_lod=radius)
        total = BatchedPropagator(system).images(np.zeros((1, 64 * 64))).numpy().sum()
        assert 0.0 < total < 1.0


def _parity_phase(system, parity, amplitude, seed=2):
    modes = make_zernike_modes(20, system.pupil_grid)
    keep = np.array([noll_parity(2 + k) == parity for k in range(20)])
    c = np.random.default_rng(seed).normal(size=20) * keep
    return amplitude * (c / np.linalg.norm(c)) @ modes


@pytest.mark.parametrize("coronagraph,kw", [("none", {}), ("lyot", {"fpm_radius_lod": 1.5})])
def test_even_modes_give_a_centro_symmetric_psf(coronagraph, kw):
    # Real-even pupil (and mask): an even phase gives I(-k) = I(k) at any amplitude.
    system = small_system(coronagraph, lyot_stop="pupil", **kw)
    prop = BatchedPropagator(system)
    img = prop.images(_parity_phase(system, "even", 1.0)[None]).numpy()[0]
    peak = prop.images(np.zeros((1, system.pupil_grid.size)), coronagraph=False).numpy().max()
    np.testing.assert_allclose(img, img[::-1, ::-1], atol=1e-6 * peak)  # float32 round-off, contrast units
    assert np.abs(img - img.T).max() > 1e-4 * peak  # ... while the image itself is not trivially symmetric


@pytest.mark.parametrize("coronagraph,kw", [("none", {}), ("lyot", {"fpm_radius_lod": 1.5})])
def test_odd_modes_give_an_odd_image_part_that_flips_with_their_sign(coronagraph, kw):
    system = small_system(coronagraph, lyot_stop="pupil", **kw)
    phase = _parity_phase(system, "odd", 0.3)
    prop = BatchedPropagator(system)
    plus, minus = prop.images(np.stack([phase, -phase])).numpy()
    peak = prop.images(np.zeros((1, system.pupil_grid.size)), coronagraph=False).numpy().max()
    # I_phi(-k) = I_{-phi}(k) for an odd phase on a real-even system
    np.testing.assert_allclose(plus[::-1, ::-1], minus, atol=1e-6 * peak)  # float32 round-off, contrast units
    odd_part = 0.5 * (plus - plus[::-1, ::-1])
    assert np.abs(odd_part).max() > 1e-2 * plus.max()


def test_camera_grid_is_flip_symmetric():
    for n in (32, 33, 64):
        g = make_camera_grid(n, 2.0)
        x = np.asarray(g.x).reshape(n, n)
        np.testing.assert_allclose(x, -x[::-1, ::-1], atol=1e-12)


def test_batches_are_independent_of_chunking():
    system = small_system("lyot", fpm_radius_lod=1.2, wavelengths=3)
    phases = random_phases(system, 7, rms_rad=0.5)
    a = BatchedPropagator(system, chunk_fields=3).images(phases).numpy()
    b = BatchedPropagator(system, chunk_fields=64).images(phases).numpy()
    np.testing.assert_allclose(a, b, atol=1e-7 * a.max())
