"""The loop's plausibility limits and watchdogs, one piece at a time (the process tests are in
tests/test_loop_safety.py)."""

import numpy as np
import pytest

from lowfc.control.limits import DmResponse, EstimateGate, FrameReference, FrameSequence, LoopLimits
from lowfc.estimators import ModalEstimate


def est(c, quality=1.0, resolved=True, probe=None):
    return ModalEstimate(np.asarray(c, float), quality, resolved, "test", probe_rad=probe)


def test_limits_validate_and_zero_switches_a_check_off():
    assert LoopLimits(max_step_rad=0).max_step_rad is None and LoopLimits().max_step_rad == 1.0
    with pytest.raises(ValueError, match="finite number >= 0"):
        LoopLimits(flux_ratio=-1)
    with pytest.raises(ValueError, match="above 1"):
        LoopLimits(flux_ratio=0.5)
    off = LoopLimits.off()
    assert off.max_refusals is None and off.frame_time_window_s is None and off.reference_frames == 16


def test_frame_ids_increase_within_an_epoch_and_jumps_are_bounded_by_the_camera_rate():
    seq = FrameSequence(max_rate_hz=1000.0, resync_after=3)
    seq.accept(10, 0, "a")
    assert seq.check(11, 10**6, "a") == (None, None)
    assert seq.check(10, 10**6, "a")[0].reason == "duplicate"
    assert seq.check(5, 10**9, "b") == (None, "epoch")
    r, _ = seq.check(10 + 1000 + 1001, 10**9, "a")  # 2001 ahead after 1 s at 1000 frames/s: 1000 + 1000 allowed
    assert r.reason == "frame-id-jump" and r.data["allowed"] == 2000
    assert seq.check(10 + 2000, 10**9, "a") == (None, None)


def test_a_run_of_frames_counting_up_from_below_is_followed_after_resync_after():
    seq = FrameSequence(max_rate_hz=None, resync_after=3)
    seq.accept(10**12, 0, None)  # an outlier got in
    assert seq.check(1, 1, None)[0].reason == "out-of-order"
    assert seq.check(2, 2, None)[0].reason == "out-of-order"
    assert seq.check(3, 3, None) == (None, "resync")
    seq = FrameSequence(max_rate_hz=None, resync_after=3)
    seq.accept(100, 0, None)
    assert [seq.check(100, k, None)[0].reason for k in range(5)] == ["duplicate"] * 5  # duplicates never resync


def test_flux_and_background_against_the_range_of_the_good_frames():
    ref = FrameReference(ratio=10.0, frames=4, pixel_noise=1e-6, num_pixels=100)
    good = np.full((10, 10), 1e-3)
    assert ref.check(ref.statistics(good), "f") is None  # no reference yet: nothing to compare with
    for scale in (1.0, 0.5, 2.0):
        ref.add(ref.statistics(good * scale))
    assert ref.check(ref.statistics(good * 15), "f") is None  # within 10x of the brightest good frame
    r = ref.check(ref.statistics(good * 25), "f")
    assert r.reason == "flux" and "factor 10" in r.message and r.data["times_reference"] > 10
    r = ref.check(ref.statistics(-good), "f")
    assert r.reason == "flux"
    bright_background = good.copy()
    bright_background[:] = 0.0
    bright_background[0, :] = 3e-2  # the same flux in one row: the median (background) collapses
    assert ref.check(ref.statistics(bright_background), "f").reason == "background"
    ref.forget()
    assert ref.check(ref.statistics(good * 1e6), "f") is None


def test_the_estimate_gate():
    gate = EstimateGate(3, max_rms_rad=1.0, min_fit_quality=0.1, max_jump_rad=0.2)
    cmd = np.zeros(3)
    assert gate.check(est([np.nan, 0, 0]), cmd, True, "f").reason == "estimate-invalid"
    assert gate.check(est([0, 0, 0], probe=[np.inf, 0, 0]), cmd, True, "f").reason == "estimate-invalid"
    assert gate.check(est([1.0, 1.0, 0]), cmd, True, "f").reason == "estimate-rms"
    assert gate.check(est([0.1, 0, 0], quality=0.05), cmd, True, "f").reason == "fit-quality"
    assert gate.check(est([0.1, 0, 0], quality=0.05), cmd, False, "f") is None  # TD's quality is a confidence
    gate.accept(est([0.1, 0, 0]), cmd)
    moved = np.array([-0.1, 0, 0])  # the DM corrected it: the prediction is zero
    assert gate.check(est([0.0, 0.15, 0]), moved, True, "f") is None
    r = gate.check(est([0.0, 0.3, 0]), moved, True, "f")
    assert r.reason == "estimate-jump" and np.isclose(r.data["limit_rad"], 0.2)
    assert gate.check(est([0.0, 0.3, 0], resolved=False), moved, True, "f") is None  # even signs unknown


def test_the_windup_check_catches_a_frozen_dm_and_not_a_converging_loop():
    frozen = DmResponse(ratio=2.5, motion_rad=0.5, frames=200)
    a, c, trip = np.full(4, 0.1), np.zeros(4), None
    for k in range(40):  # the residual stays at a while the integrator moves the command on
        trip = frozen.update(est(a), c)
        if trip:
            break
        c = c - 0.5 * a
    assert trip is not None and trip.reason == "dm-not-following" and trip.data["moved_rad"] >= 0.5
    working = DmResponse(ratio=2.5, motion_rad=0.5, frames=200)
    a, c = np.full(4, 0.5), np.zeros(4)  # 1 rad of residual, corrected at gain 0.5
    for k in range(40):
        assert working.update(est(a + c), c) is None
        c = c - 0.5 * (a + c)
    assert np.allclose(c, -a)
