"""Frames averaged per estimate: the frame averager alone, and in the loop pipeline."""

import numpy as np
import pytest

from lowfc.control import IntegratorController
from lowfc.control.pairing import FrameAverager
from lowfc.control.pipeline import Pipeline
from lowfc.estimators import Estimator, FrameCalibration, ModalEstimate
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset


def test_the_averager_returns_the_mean_of_n_frames_under_one_command():
    a = FrameAverager(3)
    c = np.zeros(4)
    frames = [np.full((2, 2), v) for v in (1.0, 2.0, 6.0)]
    assert a.add(frames[0], c) is None and a.add(frames[1], c) is None and a.held == 2
    mean, mask = a.add(frames[2], c)
    np.testing.assert_allclose(mean, 3.0)
    assert mask is None and a.held == 0


def test_a_new_command_restarts_the_average_and_masks_are_joined():
    a = FrameAverager(2)
    m1 = np.array([[True, False], [False, False]])
    m2 = np.array([[False, False], [False, True]])
    assert a.add(np.ones((2, 2)), np.zeros(3), m1) is None
    assert a.add(np.ones((2, 2)), np.ones(3), m1) is None  # another command: this one starts again
    mean, mask = a.add(3 * np.ones((2, 2)), np.ones(3), m2)
    np.testing.assert_allclose(mean, 2.0)
    np.testing.assert_array_equal(mask, m1 | m2)


def test_frames_under_an_estimated_and_replaced_command_are_skipped():
    a = FrameAverager(2)
    c0 = np.zeros(3)
    a.add(np.ones((2, 2)), c0)
    assert a.add(np.ones((2, 2)), c0) is not None
    a.consumed(c0)  # the loop published a new command after that estimate
    assert a.add(np.ones((2, 2)), c0) is None and a.skipped == 1 and a.held == 0
    assert a.add(np.ones((2, 2)), np.ones(3)) is None and a.held == 1


def test_one_frame_an_estimate_passes_frames_through_and_bad_settings_are_refused():
    a = FrameAverager(1)
    f = np.ones((2, 2))
    assert a.add(f, None)[0] is f
    for bad in (0, 1001):
        with pytest.raises(ValueError, match="frames_per_estimate"):
            FrameAverager(bad)


class _Recorder(Estimator):
    """Records the frames it is given; estimates a fixed small tip."""

    name = "rec"

    def __init__(self, shape, modes):
        super().__init__(shape, modes)
        self.frames = []

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None):
        self.frames.append(np.array(frame))
        c = np.zeros(self.num_modes)
        c[0] = 0.01
        return ModalEstimate(c, quality=1.0, sign_resolved=True, algorithm="rec")


def test_the_pipeline_estimates_once_every_n_frames_from_their_mean():
    inst = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["detector.photon_noise=false",
                                                                    "detector.read_noise_e=0"]), seed=0)
    est = _Recorder(inst.frame_shape, inst.num_modes)
    calib = FrameCalibration.from_detector_config(inst.config.detector)
    p = Pipeline({"rec": est}, "rec", IntegratorController(inst.dm, gain=0.5), calib, frames_per_estimate=3)
    p.set_state("closed")
    rng = np.random.default_rng(0)
    cid, published, raw = None, [], []
    for k in range(9):
        adu = inst.detector.expose(inst.image() * rng.uniform(0.9, 1.1))
        raw.append(calib.to_power(adu))
        res = p.step(adu, k + 1, cid)
        assert res.accepted
        if res.command_id is not None:
            cid = res.command_id
            published.append(k + 1)
    assert published == [3, 6, 9] and len(est.frames) == 3
    np.testing.assert_allclose(est.frames[1], np.mean(raw[3:6], axis=0))
    assert p.status()["frames_per_estimate"] == 3


def test_a_frame_under_an_unknown_command_is_not_held_back():
    # a restarted camera that names no command yet: the loop must see the frame (it republishes the command)
    a = FrameAverager(3)
    a.add(np.ones((2, 2)), np.zeros(3))
    f = np.full((2, 2), 5.0)
    out, mask = a.add(f, None)
    assert out is f and a.held == 0


def test_changing_the_count_keeps_a_replaced_command_skipped():
    a = FrameAverager(2)
    c0 = np.zeros(3)
    a.add(np.ones((2, 2)), c0)
    a.add(np.ones((2, 2)), c0)
    a.consumed(c0)
    a.set_frames(3)
    assert a.add(np.ones((2, 2)), c0) is None and a.skipped == 1
