import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from lowfc.optics.reference import HcipyReference


@pytest.fixture(scope="module")
def nirc2():
    return Instrument(get_preset("keck-nirc2-k"), seed=3)


def test_the_residual_is_aberration_plus_dm_and_correction_restores_the_psf(nirc2):
    rng = np.random.default_rng(0)
    ab = nirc2.random_aberration(0.4, rng)
    nirc2.set_aberration(ab)
    nirc2.apply_dm(np.zeros(20))
    assert nirc2.residual_rms_rad == pytest.approx(0.4)
    aberrated_contrast = nirc2.raw_contrast()
    assert nirc2.strehl() < 0.99
    nirc2.apply_dm(-ab)
    assert nirc2.residual_rms_rad == pytest.approx(0.0, abs=1e-12)
    assert nirc2.strehl() == pytest.approx(1.0, abs=1e-5)
    assert nirc2.raw_contrast() < aberrated_contrast


def test_the_frame_is_the_image_seen_by_the_detector(nirc2):
    nirc2.set_aberration(np.zeros(20))
    frames = np.array([nirc2.frame(np.zeros(20)) for _ in range(20)], dtype=np.float64)
    det = nirc2.detector
    expected_adu = det.expected_electrons(nirc2.image()) / det.gain_e_per_adu
    bright = expected_adu > 50
    np.testing.assert_allclose(frames.mean(axis=0)[bright], expected_adu[bright], rtol=0.1)


def test_the_instrument_image_matches_hcipy(nirc2):
    ab = nirc2.random_aberration(0.7, np.random.default_rng(5))
    nirc2.set_aberration(ab)
    ref = HcipyReference(nirc2.system)
    expected = ref.image(ab @ nirc2.modes)
    assert np.abs(nirc2.image(np.zeros(20)) - expected).max() < 1e-5 * nirc2.unocculted_peak


def test_bad_commands_are_refused_and_lose_nothing(nirc2):
    nirc2.set_aberration(np.full(20, 0.01))
    good = np.full(20, 0.02)
    nirc2.apply_dm(good)
    for bad, msg in [(np.zeros(19), "20 modal coefficients"), (np.full(20, np.inf), "NaN or infinite")]:
        with pytest.raises(ValueError, match=msg):
            nirc2.apply_dm(bad)
        with pytest.raises(ValueError, match=msg):
            nirc2.frame(bad)
    np.testing.assert_array_equal(nirc2.dm_command_rad, good)
    with pytest.raises(ValueError, match="20 coefficients, got shape"):
        nirc2.set_aberration(np.zeros(3))
    with pytest.raises(ValueError, match="must be finite, got 1 NaN"):
        nirc2.set_aberration(np.r_[np.nan, np.zeros(19)])
    np.testing.assert_array_equal(nirc2.aberration_rad, np.full(20, 0.01))


def test_strokes_are_clipped_and_reported(nirc2):
    report = nirc2.apply_dm(np.r_[10.0, np.zeros(19)])
    assert report.clipped_modes == (0,) and nirc2.dm_command_rad[0] == nirc2.config.dm.stroke_limit_rad


def test_aberration_outside_the_corrected_modes_changes_the_image(nirc2):
    nirc2.set_aberration(np.zeros(20))
    nirc2.apply_dm(np.zeros(20))
    clean = nirc2.image()
    from lowfc.optics.zernike import make_zernike_modes

    high = make_zernike_modes(40, nirc2.system.pupil_grid)[-1] * 0.2  # Noll 41
    nirc2.set_aberration(np.zeros(20), extra_phase_rad=high)
    assert np.abs(nirc2.image() - clean).max() > 1e-4 * nirc2.unocculted_peak
    assert nirc2.residual_rms_rad == 0.0  # the corrected-mode residual does not see it


_STREHL_INSTRUMENTS = {}


def _strehl_instrument(preset: str) -> Instrument:
    if preset not in _STREHL_INSTRUMENTS:
        cfg = get_preset(preset)
        if preset == "keck-nirc2-k":  # and in a band: the phase scales as lambda_0/lambda
            cfg = cfg.model_copy(update={"band": cfg.band.model_copy(update={"num_wavelengths": 3,
                                                                             "bandwidth_fraction": 0.2,
                                                                             "center_um": 2.2})})
        _STREHL_INSTRUMENTS[preset] = Instrument(cfg, seed=0)
    return _STREHL_INSTRUMENTS[preset]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(preset=st.sampled_from(["keck-nirc2-k", "keck-nirc2-lp-vortex"]),
       coefficients=st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=20, max_size=20),
       scale=st.sampled_from([1e-3, 0.05, 0.3, 1.0, 3.0]))
def test_the_strehl_ratio_never_exceeds_one_and_is_marechal_at_small_phase(preset, coefficients, scale):
    inst = _strehl_instrument(preset)
    c = np.asarray(coefficients) * scale
    inst.set_aberration(c)
    s = inst.strehl(np.zeros(inst.num_modes))
    assert 0.0 <= s <= 1.0
    # the phase variance over the light that reaches the camera (pupil through the Lyot stop), piston removed
    a = inst.system.pupil * (1.0 if inst.system.lyot_stop is None else inst.system.lyot_stop)
    phase = c @ inst.modes
    mean = np.sum(a * phase) / np.sum(a)
    var = np.sum(a * (phase - mean) ** 2) / np.sum(a)
    w, lam = inst.system.weights, inst.system.wavelengths
    if np.sum(w * var / lam**2) < 0.01:  # small phase: S = exp(-sigma^2) to second order
        assert s == pytest.approx(np.sum(w * np.exp(-var / lam**2)), abs=2e-4)


def test_pure_tip_lowers_the_strehl_ratio_as_its_phase_rms_says(nirc2):
    tip = np.zeros(20)
    tip[0] = 0.3
    nirc2.set_aberration(tip)
    s = nirc2.strehl(np.zeros(20))
    assert s < 1.0  # was 1.0175 as the peak pixel over a peak centred between pixels
    assert nirc2.strehl(-tip) == pytest.approx(1.0, abs=1e-6)


def test_a_cold_stop_cuts_the_imaged_pupil_and_keeps_the_telescopes_sampling():
    """Keck's segmented pupil behind a 0.9 D circular cold stop: the stop's circle, not a smaller telescope."""
    from lowfc.files import instrument_from_spec

    open_ = instrument_from_spec("keck-nirc2-k", ["coronagraph.kind=none"])
    stopped = instrument_from_spec("keck-nirc2-k", ["coronagraph.kind=none", "pupil.cold_stop_diameter_fraction=0.9"])
    g = stopped.system.pupil_grid
    r = np.hypot(np.asarray(g.x), np.asarray(g.y))
    pupil = np.asarray(stopped.system.pupil)
    assert pupil[r > 0.46].max() == 0 and np.array_equal(pupil[r < 0.44], np.asarray(open_.system.pupil)[r < 0.44])
    assert stopped.config.px_per_lod == open_.config.px_per_lod  # lambda/D of the telescope
    # a wider core: the unaberrated peak, a fraction of the light through the stopped pupil, falls as its area
    ratio = pupil.sum() / np.asarray(open_.system.pupil).sum()
    assert stopped.unocculted_peak / open_.unocculted_peak == pytest.approx(ratio, rel=0.01)


def test_point_samples_of_the_pupil_change_the_frames_and_are_far_from_converged():
    """Frames of the NIRC2 L' vortex with the point-sampled pupil (pupil.rendering sampled: its Keck pupil's gaps
    and edges averaged over s x s sub-pixels, the default before the exact renderer) against twice the
    supersampling: the difference falls as s grows. 4, the shipped Tokyo Drift model's renderer before, is 1.8 %
    rms of the frame from 8. Point samples do not resolve the 3 mm gaps: 16 differs from 32 by 0.4 %, more than 8
    from 16 (docs/results.md), not measured here."""
    from lowfc.files import instrument_from_spec

    frames = {}
    for s in (4, 8, 16):
        inst = instrument_from_spec("keck-nirc2-lp-vortex", ["pupil.rendering=sampled", f"pupil.supersampling={s}"],
                                    seed=0)
        frames[s] = inst.images(inst.random_aberration(0.3, np.random.default_rng(1)))[0].astype(np.float64)

    def rel(a, b):
        return float(np.sqrt(np.mean((frames[a] - frames[b]) ** 2)) / np.sqrt(np.mean(frames[b] ** 2)))

    assert 0.01 < rel(4, 8) < 0.03 and rel(8, 16) < 0.005 and rel(4, 8) > 4 * rel(8, 16)
