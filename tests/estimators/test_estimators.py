"""F&F and 2F2F: signs, rejection of bad frames, closed-loop convergence."""

import numpy as np
import pytest

from lowfc.estimators import FrameCalibration, FrameError, TwoFastTwoFurious, build_linear_model, make_estimator
from lowfc.evaluation.campaigns import ff_config
from lowfc.evaluation.closed_loop import LoopSettings, run_trials
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset


@pytest.fixture(scope="module")
def ff_instrument():
    return Instrument(ff_config(), seed=0)


@pytest.fixture(scope="module")
def lyot_instrument():
    return Instrument(get_preset("keck-nirc2-k"), seed=0)


@pytest.fixture(scope="module")
def ff(ff_instrument):
    return make_estimator("ff", ff_instrument)


@pytest.fixture(scope="module")
def two_f(lyot_instrument):
    return make_estimator("2f2f", lyot_instrument)


def _single_mode_estimates(inst, est, amplitude=0.05, seed=0):
    """Estimate a known single-mode aberration of each mode and sign, from a frame pair.

    The previous frame differs by a small DM change in every mode (as a previous correction
    step would): the diversity the even sign needs.
    """
    rng = np.random.default_rng(seed)
    out = []
    for k in range(inst.num_modes):
        for sign in (1, -1):
            ab = np.zeros(inst.num_modes)
            ab[k] = sign * amplitude
            inst.set_aberration(ab)
            previous_command = rng.normal(size=inst.num_modes) * amplitude / 4
            e = est.estimate(inst.image(np.zeros(inst.num_modes)), inst.image(previous_command), -previous_command)
            out.append((k, sign, e))
    inst.set_aberration(np.zeros(inst.num_modes))
    return out


@pytest.mark.parametrize("which", ["ff", "2f2f"])
def test_every_single_mode_is_recovered_with_the_right_sign(which, request):
    inst = request.getfixturevalue("ff_instrument" if which == "ff" else "lyot_instrument")
    est = request.getfixturevalue("ff" if which == "ff" else "two_f")
    lo = 0.1 if which == "ff" else 0.5  # classic F&F's regularised pointwise solve underestimates
    for k, sign, e in _single_mode_estimates(inst, est):
        assert e.sign_resolved
        got = e.coefficients_rad[k] / 0.05
        assert np.sign(got) == sign, f"mode Noll {k + 2}: wrong sign ({got:+.2f} of the aberration)"
        assert lo <= abs(got) <= 1.5, f"mode Noll {k + 2}: {got:+.2f} of the aberration"


def test_2f2f_literal_and_exact_models_differ_and_exact_is_the_linearisation(lyot_instrument):
    inst = lyot_instrument
    exact, literal = build_linear_model(inst, "exact"), build_linear_model(inst, "literal")
    c = np.random.default_rng(1).normal(size=inst.num_modes) * 0.003
    a = inst.system.pupil_field
    true = inst.propagator.fields((a * np.exp(1j * (c @ inst.modes)))[None]).numpy()[0].ravel() - exact.x
    err_exact = np.linalg.norm(exact.R @ c - true) / np.linalg.norm(true)
    err_literal = np.linalg.norm(literal.R @ c - true) / np.linalg.norm(true)
    assert err_exact < 0.02 < 0.3 < err_literal  # science.md: the literal field is 58-66 % wrong


def test_first_frame_has_unresolved_signs(two_f, ff, lyot_instrument, ff_instrument):
    for est, inst in ((two_f, lyot_instrument), (ff, ff_instrument)):
        inst.set_aberration(inst.random_aberration(0.2, np.random.default_rng(2)))
        e = est.estimate(inst.image(np.zeros(inst.num_modes)))
        assert not e.sign_resolved and e.coefficients_rad.shape == (inst.num_modes,)
        assert 0.0 <= e.quality <= 1.0


@pytest.mark.parametrize("which", ["ff", "two_f"])
def test_bad_frames_are_refused_with_a_clear_error(which, request):
    est = request.getfixturevalue(which)
    good = np.full(est.frame_shape, 1e-4)  # pixel power: the frame sums to 0.41 of the pupil's
    cases = [
        (np.ones((32, 32)), "shape", "has shape (32, 32), the estimator expects (64, 64)"),
        (np.where(np.eye(64, dtype=bool), np.nan, 1.0), "non-finite", "64 NaN or infinite"),
        (np.zeros(est.frame_shape), "empty", "no positive pixel"),
        ("not a frame", "not-numeric", "not a numeric array"),
    ]
    for frame, reason, msg in cases:
        with pytest.raises(FrameError, match=msg.replace("(", r"\(").replace(")", r"\)")) as err:
            est.estimate(frame)
        assert err.value.reason == reason
    with pytest.raises(FrameError, match="previous frame"):
        est.estimate(good, np.ones((3, 3)), np.zeros(est.num_modes))
    with pytest.raises(FrameError, match="come together"):
        est.estimate(good, good, None)
    with pytest.raises(FrameError, match="DM change has shape"):
        est.estimate(good, good, np.zeros(3))


def test_vortex_is_refused_by_2f2f_naming_what_works_without_training():
    inst = Instrument(get_preset("keck-nirc2-lp-vortex"))
    with pytest.raises(ValueError, match=r"phase mask: use model \(no training\), td \(a trained model\)") as e:
        TwoFastTwoFurious.from_instrument(inst)
    assert "2f2f" not in str(e.value).split("use ")[1]
    with pytest.raises(ValueError, match=r"defined without a coronagraph.*use model \(no training\), td"):
        make_estimator("ff", inst)


@pytest.mark.parametrize("which,rms", [("ff", 0.8), ("2f2f", 0.8)])
def test_the_closed_loop_converges_in_a_short_seeded_run(which, rms, request):
    inst = request.getfixturevalue("ff_instrument" if which == "ff" else "lyot_instrument")
    est = request.getfixturevalue("ff" if which == "ff" else "two_f")
    rng = np.random.default_rng(7)
    initial = np.array([inst.random_aberration(rms, rng) for _ in range(4)])
    res = run_trials(inst, est, initial, LoopSettings(iterations=12))
    assert np.all(res.final_rms_rad < 0.1), res.final_rms_rad  # the campaigns' "converged"
    assert np.median(res.final_rms_rad) < 0.03
    assert res.history_rms_rad.shape == (4, 13)


def test_the_closed_loop_converges_with_photon_noise(lyot_instrument, two_f):
    rng = np.random.default_rng(8)
    initial = np.array([lyot_instrument.random_aberration(0.5, rng) for _ in range(3)])
    res = run_trials(lyot_instrument, two_f, initial, LoopSettings(iterations=12, noise=True))
    assert np.all(res.final_rms_rad < 0.1), res.final_rms_rad


def test_masked_pixels_are_ignored(lyot_instrument, two_f):
    inst = lyot_instrument
    ab = inst.random_aberration(0.1, np.random.default_rng(3))
    inst.set_aberration(ab)
    change = np.full(inst.num_modes, 0.01)
    p, prev = inst.image(np.zeros(inst.num_modes)), inst.image(-change)
    mask = np.zeros(inst.frame_shape, dtype=bool)
    mask[30:34, 30:34] = True
    spoiled = p.copy()
    spoiled[mask] = 0.1  # a hot patch, flagged (five times the unocculted peak)
    clean = two_f.estimate(p, prev, change).coefficients_rad
    masked = two_f.estimate(spoiled, prev, change, mask=mask).coefficients_rad
    assert np.linalg.norm(masked - clean) < 0.2 * np.linalg.norm(clean)
    assert two_f.estimate(spoiled, prev, change).quality < 0.5  # without the mask the fit is ruined


def test_frame_calibration_round_trips_the_detector(lyot_instrument):
    inst = lyot_instrument
    calib = FrameCalibration.from_detector_config(inst.config.detector)
    image = inst.image(np.zeros(inst.num_modes))
    det = inst.detector
    adu = det.expected_electrons(image) / det.gain_e_per_adu
    np.testing.assert_allclose(calib.to_power(adu), image, rtol=1e-9, atol=1e-15)
    assert calib.saturated(np.array([65535, 10])).tolist() == [True, False]


@pytest.mark.parametrize("which", ["two_f", "ff"])
def test_raw_camera_adu_is_refused_as_a_unit_error_and_its_calibration_is_taken(which, request):
    est = request.getfixturevalue(which)
    inst = request.getfixturevalue("lyot_instrument" if which == "two_f" else "ff_instrument")
    inst.set_aberration(inst.random_aberration(0.2, np.random.default_rng(5)))
    adu = inst.frame(np.zeros(inst.num_modes))  # uint16 ADU, as the camera gives them
    with pytest.raises(FrameError, match="looks like camera ADU.*FrameCalibration.to_power") as e:
        est.estimate(adu)
    assert e.value.reason == "units"
    power = FrameCalibration.from_detector_config(inst.config.detector).to_power(adu)
    assert est.estimate(power).residual_rms_rad < 1.0  # the same frame, calibrated
