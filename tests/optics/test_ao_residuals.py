"""AO residual screens: their statistics against the AO model's expectation at the control radius."""

import numpy as np
import pytest

from lowfc.optics.ao_residuals import (IdealResiduals, kept_steps, make_residuals, oopao_available, residual_psd,
                                       von_karman_psd)
from lowfc.optics.grids import make_symmetric_pupil_grid
from lowfc.optics.pupils import make_pupil
from lowfc.optics.presets import AOResidualConfig, get_preset

D = 10.95


def _pupil(n):
    return make_pupil("circular", make_symmetric_pupil_grid(n))


def _psd_ratio(screens, pupil, ao):
    f, p = residual_psd(screens, pupil, D)
    fc = ao.subapertures / (2 * D)
    return f / fc, p / von_karman_psd(f, ao.r0_m, ao.L0_m)


def test_kept_steps_spread_over_the_exposure():
    ao = AOResidualConfig(exposure_steps=50, samples_per_exposure=8)
    k = kept_steps(ao)
    assert len(k) == 8 and k[0] >= 0 and k[-1] <= 49
    assert np.all(np.diff(k) >= 6) and np.all(np.diff(k) <= 7)
    assert kept_steps(AOResidualConfig(exposure_steps=3, samples_per_exposure=3)).tolist() == [0, 1, 2]


def test_ideal_residual_psd_is_von_karman_outside_the_control_radius_and_removed_inside():
    ao = AOResidualConfig(simulator="ideal", subapertures=16, exposure_steps=10, samples_per_exposure=2, warmup_steps=0)
    pupil = _pupil(96)
    gen = IdealResiduals(ao, D, pupil, seed=3)
    screens = np.concatenate(list(gen.exposures(6)))
    x, ratio = _psd_ratio(screens, pupil, ao)
    assert np.all(ratio[x < 0.5] < 1e-2)  # the DM's frequencies are gone
    outside = ratio[(x > 1.5) & (x < 4.0)]  # above sqrt(2) fc the square filter removes nothing
    assert 0.7 < np.median(outside) < 1.4, np.median(outside)
    # the fitting error: sigma^2 = 0.23 (d / r0)^(5/3) rad^2 at 500 nm for a square filter, d = D / subapertures
    fitting_nm = np.sqrt(0.23 * (D / ao.subapertures / ao.r0_m) ** (5 / 3)) * 500 / (2 * np.pi)
    rms = np.sqrt(np.mean(screens[:, pupil > 0] ** 2))
    assert 0.6 * fitting_nm < rms < 1.5 * fitting_nm, (rms, fitting_nm)


def test_screens_are_zero_outside_the_pupil_and_piston_free():
    ao = AOResidualConfig(simulator="ideal", subapertures=8, exposure_steps=4, samples_per_exposure=2, warmup_steps=0)
    pupil = _pupil(48)
    e = next(make_residuals(ao, D, pupil, seed=1).exposures(1))
    assert e.shape == (2, 48 * 48) and e.dtype == np.float32
    assert np.all(e[:, pupil == 0] == 0)
    assert np.all(np.abs(e @ pupil / pupil.sum()) < 1e-3 * np.abs(e).max())


def test_ideal_residuals_are_seeded_and_move_with_the_wind():
    ao = AOResidualConfig(simulator="ideal", subapertures=8, exposure_steps=20, samples_per_exposure=2,
                          warmup_steps=0)
    pupil = _pupil(48)
    a = next(IdealResiduals(ao, D, pupil, seed=5).exposures(1))
    b = next(IdealResiduals(ao, D, pupil, seed=5).exposures(1))
    c = next(IdealResiduals(ao, D, pupil, seed=6).exposures(1))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert not np.allclose(a[0], a[1])  # 10 ms apart at 10 m/s: the screen has moved


@pytest.mark.skipif(not oopao_available(), reason="OOPAO (lowfc[ao]) is not installed")
def test_oopao_closed_loop_residual_is_corrected_inside_the_control_radius():
    # a small Shack-Hartmann loop: 10 x 10 lenslets of 6 px, a Keck-like pupil on 64 px
    ao = AOResidualConfig(subapertures=10, px_per_subaperture=6, exposure_steps=20, samples_per_exposure=4,
                          warmup_steps=150)
    cfg = get_preset("keck-nirc2-k")
    pupil = make_pupil("keck", make_symmetric_pupil_grid(64))
    gen = make_residuals(ao, cfg.telescope_diameter_m, pupil, seed=2)
    screens = np.concatenate(list(gen.exposures(5)))
    x, ratio = _psd_ratio(screens, pupil, ao)
    assert np.median(ratio[x < 0.5]) < 0.1  # the loop corrects what the DM controls
    outside = ratio[(x > 1.5) & (x < 2.5)]
    assert 0.5 < np.median(outside) < 2.0, np.median(outside)  # and leaves the rest
    rms = np.sqrt(np.mean(screens[:, pupil > 0] ** 2))
    assert 50 < rms < 600, rms  # nm: the fitting error of 1.1 m lenslets at r0 = 16 cm, with servo lag


def test_the_oopao_generator_says_how_to_install_it(monkeypatch):
    import lowfc.optics.ao_residuals as ar

    monkeypatch.setattr(ar, "oopao_available", lambda: False)
    with pytest.raises(ImportError, match=r"lowfc\[ao\]"):
        ar.OopaoResiduals(AOResidualConfig(), D, _pupil(48))
