"""A raw camera frame (dark, bad pixel, PSF off the grid, a larger field) made into the estimators' frame."""

import numpy as np
import pytest

from lowfc.estimators.base import FrameError
from lowfc.estimators.calibration import CameraCalibration, _fourier_shift, psf_centre
from lowfc.evaluation.campaigns import ff_config
from lowfc.optics.instrument import Instrument


@pytest.fixture(scope="module")
def inst():
    return Instrument(ff_config(), seed=0)


def raw_frame(power, shift=(3.3, -5.6), size=96, dark=120.0, adu_per_power=2e6):
    """``power`` (the estimators' frame) placed off-centre in a larger camera frame, in ADU over a dark."""
    n = power.shape[0]
    big = np.zeros((size, size))
    y0 = (size - n) // 2
    big[y0:y0 + n, y0:y0 + n] = power
    return _fourier_shift(big, *shift) * adu_per_power + dark


def test_a_raw_frame_is_cleaned_registered_cropped_and_normalised(inst):
    truth = inst.images(inst.random_aberration(0.3, np.random.default_rng(1)))[0]
    flat = inst.images(np.zeros(inst.num_modes))[0]
    bad = np.zeros((96, 96), bool)
    bad[50, 40] = bad[58, 47] = True  # in the core and in the first rings
    raw = raw_frame(truth)
    raw[bad] = 6e4  # hot pixels
    cal = CameraCalibration(truth.shape[0], inst.unocculted_peak, float(truth.sum()), dark=120.0, bad_pixels=bad,
                            reference=raw_frame(flat))  # the registration from a reference PSF
    out = cal.apply(raw)
    assert out.power.shape == truth.shape and out.normalisation == "total"
    assert np.isclose(out.power.sum(), truth.sum())
    # the crop's origin is near raw pixel (19.3, 10.4): they land near (30.7, 29.6) and (38.7, 36.6),
    # masked there in the crop, with the pixels the subpixel shift mixed them into
    assert out.mask is not None and out.mask[30:32, 29:31].any() and out.mask[38:40, 36:38].any() and 2 <= out.mask.sum() <= 30
    assert np.abs(out.power - truth)[~out.mask].max() < 0.01 * truth.max()
    # the offset reported is this frame's PSF centre (its tip/tilt moves it off the grid centre as well)
    ty, tx = psf_centre(truth)
    n = truth.shape[0]
    assert out.offset_px == pytest.approx((3.3 + ty - (n / 2 - 0.5), -5.6 + tx - (n / 2 - 0.5)), abs=0.05)  # the core pixel interpolated
    # 'each' registers the frame itself: its centroid lands on the grid centre
    each = CameraCalibration(n, inst.unocculted_peak, float(truth.sum()), dark=120.0, bad_pixels=bad, centre="each")
    assert psf_centre(each.apply(raw).power) == pytest.approx((n / 2 - 0.5, n / 2 - 0.5), abs=0.01)


def test_reference_centring_keeps_the_loops_tip_and_tilt(inst):
    """One offset for all frames (the first's): a frame with tilt keeps it, and F&F reads it."""
    from lowfc.estimators import make_estimator

    est = make_estimator("ff", inst)
    flat = inst.images(np.zeros(inst.num_modes))[0]
    tilt = np.zeros(inst.num_modes)
    tilt[0] = 0.2
    tilted = inst.images(tilt)[0]
    cal = CameraCalibration(flat.shape[0], inst.unocculted_peak, float(flat.sum()), dark=120.0, centre="reference")
    cal.apply(raw_frame(flat))  # the first frame sets the registration
    got = cal.apply(raw_frame(tilted))
    direct = est.estimate(tilted).coefficients_rad[0]  # F&F on the model's own frame (0.16: its linearity)
    assert direct > 0.1
    assert est.estimate(got.power).coefficients_rad[0] == pytest.approx(direct, abs=0.01)
    each = CameraCalibration(flat.shape[0], inst.unocculted_peak, float(flat.sum()), dark=120.0, centre="each")
    assert abs(est.estimate(each.apply(raw_frame(tilted)).power).coefficients_rad[0]) < 0.05  # registered away


def test_frames_that_cannot_be_calibrated_are_refused_with_the_reason(inst):
    flat = inst.images(np.zeros(inst.num_modes))[0]
    cal = CameraCalibration(flat.shape[0], inst.unocculted_peak, float(flat.sum()), centre="each")
    noise = np.random.default_rng(0).normal(0, 1, (96, 96))
    with pytest.raises(FrameError, match="no PSF") as err:
        cal.apply(noise)
    assert err.value.reason == "no-psf"
    with pytest.raises(FrameError, match="too close to the edge") as err:
        cal.apply(raw_frame(flat, shift=(40.0, 0.0), size=128))
    assert err.value.reason == "psf-at-edge"
    with pytest.raises(FrameError, match="the crop needs at least"):
        cal.apply(np.ones((16, 16)))
    with pytest.raises(ValueError, match="normalisation must be one of"):
        CameraCalibration(64, 1.0, 1.0, normalisation="maximum")
    with pytest.raises(ValueError, match="needs a reference PSF"):
        CameraCalibration(64, 1.0, 1.0, normalisation="reference-peak")


def test_reference_peak_and_photon_normalisations(inst):
    flat = inst.images(np.zeros(inst.num_modes))[0]
    n = flat.shape[0]
    raw = raw_frame(flat, shift=(0.0, 0.0), size=n, dark=0.0)
    ref = CameraCalibration(n, inst.unocculted_peak, 1.0, centre="none", normalisation="reference-peak", reference=raw)
    assert ref.apply(raw).power.max() == pytest.approx(inst.unocculted_peak)
    ph = CameraCalibration(n, inst.unocculted_peak, 1.0, centre="none", normalisation="photons", photons_per_frame=2e6)
    np.testing.assert_allclose(ph.apply(raw).power, flat, atol=1e-12)


def test_the_strehl_of_a_frame_is_the_instruments(inst):
    """Peak (between the pixels) over the light near it, against the unaberrated PSF: the on-axis Strehl
    of an aberration without tip and tilt, whatever the frame's scale."""
    from lowfc.estimators.calibration import strehl_ratio

    c = inst.random_aberration(0.3, np.random.default_rng(2))
    c[:2] = 0.0  # no tip/tilt: the peak stays on the axis
    inst.set_aberration(c)
    flat = inst.images(np.zeros(inst.num_modes))[0]
    frame = inst.image()
    assert strehl_ratio(frame, flat) == pytest.approx(inst.strehl(), rel=0.02)
    assert strehl_ratio(123.0 * frame, flat) == pytest.approx(strehl_ratio(frame, flat), rel=1e-6)
    assert strehl_ratio(flat, flat) == pytest.approx(1.0)


def test_a_frame_a_little_larger_than_the_crop_is_cut_and_a_failed_first_frame_sets_nothing(inst):
    flat = inst.images(np.zeros(inst.num_modes))[0]
    n = flat.shape[0]
    raw = raw_frame(flat, shift=(0.4, -0.3), size=n + 2, dark=0.0)  # one pixel of room on each side
    for centre in ("none", "each", "reference"):
        cal = CameraCalibration(n, inst.unocculted_peak, float(flat.sum()), centre=centre)
        out = cal.apply(raw)
        assert out.power.shape == (n, n) and np.isfinite(out.power).all()
    cal = CameraCalibration(n, inst.unocculted_peak, float(flat.sum()), centre="reference")
    with pytest.raises(FrameError, match="too close to the edge"):
        cal.apply(raw_frame(flat, shift=(30.0, 0.0), size=n + 32, dark=0.0))
    out = cal.apply(raw_frame(flat, shift=(0.0, 0.0), size=n + 32, dark=0.0))  # registered on this one
    assert np.abs(out.power - flat).max() < 1e-3 * flat.max() and out.offset_px == pytest.approx((0, 0), abs=0.01)
