"""The DM's modal bases: Zernike and disk harmonics, orthonormal on the pupil, each mode odd or even; the wire's
names of them."""

import numpy as np
import pytest
from pydantic import ValidationError

from lowfc.files import instrument_from_spec
from lowfc.optics.modes import make_modes, mode_parity
from lowfc.optics.presets import DMConfig
from lowfc.optics.zernike import noll_parity


def _disk(grid):
    return np.hypot(np.asarray(grid.x), np.asarray(grid.y)) <= 0.5


@pytest.mark.parametrize("dm", [DMConfig(num_modes=35), DMConfig(basis="disk-harmonics", num_modes=35),
                                DMConfig(basis="disk-harmonics", num_modes=20, basis_diameter=11.3 / 10.9)])
def test_every_basis_is_orthonormal_on_the_pupil_and_of_one_parity_per_mode(dm):
    import hcipy

    grid = hcipy.make_pupil_grid(64, 1.0)
    modes = make_modes(dm, grid)
    inside = modes[:, _disk(grid)]
    np.testing.assert_allclose(inside @ inside.T / inside.shape[1], np.eye(dm.num_modes), atol=1e-10)
    parity = mode_parity(modes, (64, 64))
    if dm.basis == "zernike":
        assert list(parity) == [noll_parity(j) for j in range(2, 37)]
    else:  # a disk harmonic of azimuthal order n is odd where n is
        from hcipy.mode_basis.disk_harmonic import get_disk_harmonic_orders_sorted

        orders = get_disk_harmonic_orders_sorted(dm.num_modes, "dirichlet")
        assert list(parity) == ["odd" if abs(n) % 2 else "even" for _, n in orders]  # (radial, azimuthal)
    # the same modes on a coarser, wider grid (the Keck maps': 64 px over 11.3/10.9 D): still rms 1 rad each
    # over the pupil, and the same functions where the two grids share points
    wide = hcipy.make_pupil_grid(64, 11.3 / 10.9)
    on_wide = make_modes(dm, grid, evaluate_on=wide)[:, _disk(wide)]
    np.testing.assert_allclose(np.sqrt(np.mean(on_wide**2, axis=1)), 1.0, atol=0.03)
    np.testing.assert_allclose(make_modes(dm, grid, evaluate_on=grid)[:, _disk(grid)], inside, atol=1e-12)
    if dm.basis != "zernike":  # and hcipy's own disk harmonics span the same space
        from hcipy import make_disk_harmonic_basis

        theirs = np.asarray(make_disk_harmonic_basis(grid, dm.num_modes, dm.basis_diameter).transformation_matrix)
        fit = np.linalg.lstsq(np.column_stack([np.ones(len(theirs)), modes.T]), theirs, rcond=None)[0]
        resid = theirs - np.column_stack([np.ones(len(theirs)), modes.T]) @ fit
        assert np.abs(resid).max() < 1e-8 * np.abs(theirs).max()


def test_a_mixed_mode_is_refused_and_the_fields_that_do_not_apply_too():
    with pytest.raises(ValueError, match="neither odd nor even"):
        mode_parity(np.arange(16.0).reshape(1, 16), (4, 4))
    with pytest.raises(ValidationError, match="basis_diameter applies to disk harmonics"):
        DMConfig(basis_diameter=1.2)
    with pytest.raises(ValidationError, match="first_noll applies to Zernike modes"):
        DMConfig(basis="disk-harmonics", first_noll=4)
    with pytest.raises(ValidationError, match="literal_error|Input should be"):
        DMConfig(basis="fourier")


def test_ff_runs_in_disk_harmonics_and_so_does_the_daemon():
    from lowfc.daemon.build import build_daemon, build_pipeline
    from lowfc.daemon.zenoh_config import make_config
    from lowfc.estimators import make_estimator

    inst = instrument_from_spec("keck-osiris-k")
    assert inst.config.dm.basis == "disk-harmonics" and inst.num_modes == 35
    assert (inst.mode_parity == "odd").sum() == 17
    est = make_estimator("ff", inst)
    c = np.zeros(35)
    c[1], c[3] = 0.05, 0.03  # an odd and an even disk harmonic
    d = np.zeros(35)
    d[3], d[5] = 0.05, -0.05  # the DM change since the previous frame: its even diversity
    got = est.estimate(inst.images(c)[0], inst.images(c - d)[0], d).coefficients_rad
    # F&F's own linearisation, as in Zernike modes (0.042 and 0.033 there)
    assert got[1] == pytest.approx(0.05, rel=0.15) and got[3] == pytest.approx(0.03, rel=0.3)
    assert np.abs(np.delete(got, [1, 3])).max() < 0.01
    assert sorted(build_pipeline(inst).estimators) == ["2f2f", "ff"]  # the loop builds (tests/daemon runs it)
    daemon = build_daemon("dh", inst, make_config(listen=[], connect=[]))  # not started: no session
    assert daemon.basis == "disk-harmonics" and daemon.status()["modes"]["basis"] == "disk-harmonics"


def test_a_user_basis_from_a_file_is_the_basis_it_holds(tmp_path):
    """A cube of Zernike maps given as a user basis renders and estimates as the Zernike instrument does."""
    from lowfc.estimators import make_estimator
    from lowfc.files.instrument_files import InstrumentFileError

    zern = instrument_from_spec("subaru-vampires", ["pupil_px=64"])
    n = zern.system.pupil_grid.shape[0]
    np.save(tmp_path / "basis.npy", (3.0 * zern.modes).reshape(-1, n, n))  # any scale: orthonormalised on read
    user = instrument_from_spec("subaru-vampires", ["pupil_px=64", "dm.basis=user",
                                                    f"dm.basis_path={tmp_path / 'basis.npy'}"])
    inside = _disk(user.system.pupil_grid)
    piston_free = zern.modes[:, inside] - zern.modes[:, inside].mean(axis=1, keepdims=True)  # as the file's are made
    np.testing.assert_allclose(user.modes[:, inside], piston_free, atol=0.01)
    assert list(user.mode_parity) == list(zern.mode_parity)
    c = np.zeros(10)
    c[0], c[3] = 0.05, 0.04
    frame = zern.images(c)[0]
    np.testing.assert_allclose(make_estimator("ff", user).estimate(frame).coefficients_rad,
                               make_estimator("ff", zern).estimate(frame).coefficients_rad, atol=1e-3)  # piston apart
    with pytest.raises(ValueError, match="a user basis .* is sampled on the pupil grid only: use ff or 2f2f"):
        make_estimator("model", user)  # the fit carries its modes on a coarser grid of its own
    mixed = (zern.modes[0] + zern.modes[3]).reshape(1, n, n)  # tip + defocus: neither odd nor even
    np.save(tmp_path / "mixed.npy", np.concatenate([mixed, zern.modes[1:].reshape(-1, n, n)]))
    with pytest.raises(InstrumentFileError, match="mixed.npy: mode 0 is neither odd nor even"):
        instrument_from_spec("subaru-vampires", ["pupil_px=64", "dm.basis=user", f"dm.basis_path={tmp_path / 'mixed.npy'}"])
    np.save(tmp_path / "small.npy", zern.modes[:4].reshape(-1, n, n))
    with pytest.raises(InstrumentFileError, match="at least dm.num_modes = 10 maps"):
        instrument_from_spec("subaru-vampires", ["pupil_px=64", "dm.basis=user", f"dm.basis_path={tmp_path / 'small.npy'}"])
    with pytest.raises(ValidationError, match="give dm.basis user and dm.basis_path together"):
        DMConfig(basis="user")


def test_every_basis_has_its_name_on_the_wire():
    from lowfc.daemon.codec import COMMAND_BASES
    from lowfc.optics.modes import BASES, basis_name

    names = [basis_name(DMConfig(basis=b, basis_path="m.npy" if b == "user" else None)) for b in BASES]
    assert names == ["zernike-noll", "disk-harmonics", "user"] and tuple(names) == COMMAND_BASES
