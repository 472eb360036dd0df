"""The loop pipeline, driven by the Instrument without a network."""

import numpy as np
import pytest

from lowfc.control import IntegratorController
from lowfc.control.limits import LoopLimits
from lowfc.control.pipeline import LoopState, Pipeline
from lowfc.estimators import FrameCalibration, make_estimator
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset


@pytest.fixture(scope="module")
def instrument():
    cfg = apply_overrides(get_preset("keck-nirc2-k"), ["detector.photons_per_frame=1e8"])
    return Instrument(cfg, seed=1)


@pytest.fixture()
def pipeline(instrument):
    est = make_estimator("2f2f", instrument)
    ctl = IntegratorController(instrument.dm, gain=0.5)
    return Pipeline({"2f2f": est}, "2f2f", ctl, FrameCalibration.from_detector_config(instrument.config.detector))


def run(pipe, inst, frames, start_id=1):
    """Close the loop: each frame taken with the last command, tagged with its id."""
    cid, results = None, []
    for k in range(frames):
        res = pipe.step(inst.frame(pipe.command_rad), start_id + k, cid)
        if res.command_id is not None:
            cid = res.command_id
        results.append(res)
    return results


def test_a_closed_loop_converges_through_the_pipeline(pipeline, instrument):
    instrument.set_aberration(instrument.random_aberration(0.5, np.random.default_rng(0)))
    pipeline.set_state("closed")
    results = run(pipeline, instrument, 15)
    assert all(r.accepted and r.command_id is not None for r in results)
    instrument.apply_dm(pipeline.command_rad)
    assert instrument.residual_rms_rad < 0.05
    assert pipeline.status()["commands_out"] == 15 and pipeline.status()["rejected"] == {}


def test_open_loop_estimates_but_commands_nothing(pipeline, instrument):
    instrument.set_aberration(instrument.random_aberration(0.3, np.random.default_rng(1)))
    res = run(pipeline, instrument, 3)
    assert all(r.estimate is not None and r.command_id is None for r in res)
    pipeline.set_state(LoopState.PAUSED)
    assert pipeline.step(instrument.frame(), 10).estimate is None


@pytest.mark.parametrize("make_bad,reason", [
    (lambda f: f[:10], "shape"),
    (lambda f: f.astype(np.int8), "dtype"),
    (lambda f: np.where(np.eye(64, dtype=bool), np.nan, f.astype(np.float32)), "non-finite"),
    (lambda f: np.zeros_like(f), "empty"),
    (lambda f: np.full_like(f, 65535), "saturated"),
])
def test_bad_frames_are_rejected_and_lose_nothing(pipeline, instrument, make_bad, reason):
    instrument.set_aberration(instrument.random_aberration(0.3, np.random.default_rng(2)))
    pipeline.set_state("closed")
    run(pipeline, instrument, 3)
    before = (pipeline.command_rad, pipeline.state, pipeline.commands_out)
    res = pipeline.step(make_bad(instrument.frame(pipeline.command_rad)), 100)
    assert not res.accepted and res.reject_reason == reason and res.command_id is None
    assert res.events[0].kind == "reject" and reason in res.events[0].data["reason"]
    np.testing.assert_array_equal(pipeline.command_rad, before[0])
    assert (pipeline.state, pipeline.commands_out) == before[1:]
    assert pipeline.status()["rejected"] == {reason: 1}
    assert pipeline.step(instrument.frame(pipeline.command_rad), 101).accepted  # and the loop goes on


def test_out_of_order_and_duplicate_frames_are_rejected(pipeline, instrument):
    f = instrument.frame()
    assert pipeline.step(f, 5, t_acq_ns=500).accepted
    assert pipeline.step(f, 5, t_acq_ns=500).reject_reason == "duplicate"
    assert pipeline.step(f, 4, t_acq_ns=400).reject_reason == "out-of-order"
    assert pipeline.step(f, 4).reject_reason == "out-of-order"
    # a later acquisition time does not make an older id a restart: only a new camera epoch does
    assert pipeline.step(f, 3, t_acq_ns=10_000).reject_reason == "out-of-order"
    assert pipeline.step(f, 5, t_acq_ns=10_000).reject_reason == "duplicate"
    assert pipeline.step(f, 6, t_acq_ns=10_001).accepted


def test_a_new_camera_epoch_is_a_restart(pipeline, instrument):
    f = instrument.frame()
    assert pipeline.step(f, 900, t_acq_ns=1_000, camera_epoch=7).accepted
    res = pipeline.step(f, 1, t_acq_ns=2_000, camera_epoch=8)  # counts from 1 again, in a new epoch
    assert res.accepted and [e.kind for e in res.events] == ["camera-restart"]
    assert "epoch 7 -> 8" in res.events[0].message
    assert pipeline.step(f, 2, t_acq_ns=3_000, camera_epoch=8).accepted
    assert pipeline.step(f, 2, t_acq_ns=4_000, camera_epoch=8).reject_reason == "duplicate"


def test_a_camera_that_restarts_without_an_epoch_is_followed_after_max_refusals(pipeline, instrument):
    f = instrument.frame()
    n = pipeline.limits.max_refusals
    assert pipeline.step(f, 900, t_acq_ns=1_000).accepted
    results = [pipeline.step(f, k, t_acq_ns=1_000 + k) for k in range(1, n + 1)]
    assert [r.reject_reason for r in results[:-1]] == ["out-of-order"] * (n - 1)
    assert results[-1].accepted and [e.kind for e in results[-1].events] == ["camera-restart"]
    assert pipeline.step(f, n + 1, t_acq_ns=2_000).accepted


def test_an_outlier_frame_id_or_time_locks_nobody_out(pipeline, instrument):
    f = instrument.frame()
    now = 1_700_000_000 * 10**9
    assert pipeline.step(f, 1, t_acq_ns=now, wall_ns=now).accepted
    far = pipeline.step(f, 2**62, t_acq_ns=2**63 - 1, wall_ns=now + 10**6)
    assert far.reject_reason == "time-window" and "ahead of" in far.reject_message
    jump = pipeline.step(f, 10**15, t_acq_ns=now + 10**7, wall_ns=now + 10**7)  # 1e15 frames in 10 ms
    assert jump.reject_reason == "frame-id-jump" and jump.events[0].data["allowed"] <= 2000
    assert pipeline.step(f, 2, t_acq_ns=now + 2 * 10**7, wall_ns=now + 2 * 10**7).accepted  # the camera goes on
    old = pipeline.step(f, 3, t_acq_ns=now - 11 * 10**9, wall_ns=now + 3 * 10**7)
    assert old.reject_reason == "time-window" and "behind" in old.reject_message
    assert pipeline.status()["rejected"] == {"time-window": 2, "frame-id-jump": 1}


class Spy:
    """An estimator that records the DM change it is given with each frame, and says 0.1 rad."""

    def __init__(self, pipeline):
        self.frame_shape, self.num_modes = pipeline.frame_shape, pipeline.num_modes
        self.changes = []

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None):
        from lowfc.estimators import ModalEstimate

        self.changes.append(None if dm_change_rad is None else dm_change_rad.copy())
        return ModalEstimate(np.full(self.num_modes, 0.1), 1.0, True, "spy")


def _spied(pipeline, instrument):
    spy = Spy(pipeline)
    # a constant estimate does not follow the DM: no plausibility limits or watchdogs for this fake
    pipe = Pipeline({"spy": spy}, "spy", IntegratorController(instrument.dm, gain=0.5), pipeline.calibration,
                    limits=LoopLimits.off())
    pipe.set_state("closed")
    return spy, pipe


def test_a_restarted_camera_that_names_commands_is_not_paired_until_it_names_one(pipeline, instrument):
    """A simulator restarted with a fresh DM names no command until it has applied one: those
    frames are not paired with the last command published before the restart (their DM is not
    there), nor used to pair the next one."""
    spy, pipe = _spied(pipeline, instrument)
    f = instrument.frame()
    r1 = pipe.step(f, 1, None, t_acq_ns=1, camera_epoch=1)
    pipe.step(f, 2, r1.command_id, t_acq_ns=2, camera_epoch=1)
    restart = pipe.step(f, 1, None, t_acq_ns=3, camera_epoch=2)  # the camera counts from 1 again
    assert [e.kind for e in restart.events] == ["camera-restart"] and restart.command_id is not None
    pipe.step(f, 2, None, t_acq_ns=4, camera_epoch=2)  # still no command applied over there
    pipe.step(f, 3, restart.command_id, t_acq_ns=5, camera_epoch=2)  # now one: known, but nothing to pair with
    pipe.step(f, 4, restart.command_id, t_acq_ns=6, camera_epoch=2)  # the same DM state: no diversity to pair with
    assert [c is None for c in spy.changes] == [True, False, True, True, True, True]


def test_frames_of_an_unknown_dm_state_republish_the_last_command_instead_of_integrating(pipeline, instrument):
    """A restarted camera names no command until its DM has one: each of its frames then measures a DM
    state the loop does not know, and integrating each on the latest command would compound (a camera
    behind the loop sends several). The latest command is published again, unchanged, for it to name."""
    spy, pipe = _spied(pipeline, instrument)
    f = instrument.frame()
    r1 = pipe.step(f, 1, None, t_acq_ns=1, camera_epoch=1)
    r2 = pipe.step(f, 2, r1.command_id, t_acq_ns=2, camera_epoch=1)
    held = r2.command_rad.copy()
    again = [pipe.step(f, k, None, t_acq_ns=2 + k, camera_epoch=2) for k in (1, 2, 3)]  # restarted, naming none
    assert len({r.command_id for r in again}) == 3  # each published, each a new id the camera can name
    for r in again:
        np.testing.assert_array_equal(r.command_rad, held)
    moved = pipe.step(f, 4, again[-1].command_id, t_acq_ns=9, camera_epoch=2)  # named: integration resumes
    assert not np.allclose(moved.command_rad, held)


def test_a_restarted_camera_that_never_names_commands_sees_the_last_one(pipeline, instrument):
    spy, pipe = _spied(pipeline, instrument)
    f = instrument.frame()
    for k in range(1, 4):
        pipe.step(f, k, None, t_acq_ns=k, camera_epoch="a")
    pipe.step(f, 1, None, t_acq_ns=10, camera_epoch="b")  # a restart
    pipe.step(f, 2, None, t_acq_ns=11, camera_epoch="b")
    assert [c is None for c in spy.changes] == [True, False, False, True, False]
    np.testing.assert_allclose(spy.changes[-1], -0.05)  # the last command published, as before the restart


def test_a_frame_is_paired_with_the_command_in_effect_during_it(pipeline, instrument):
    spy, pipe = _spied(pipeline, instrument)
    f = instrument.frame()
    r1 = pipe.step(f, 1)  # command 1 = -0.05 in every mode
    r2 = pipe.step(f, 2, dm_command_id=r1.command_id)  # taken under command 1
    r3 = pipe.step(f, 3, dm_command_id=r1.command_id)  # late: still taken under command 1, not command 2
    r4 = pipe.step(f, 4, dm_command_id=r3.command_id)
    assert spy.changes[0] is None
    np.testing.assert_allclose(spy.changes[1], -0.05)  # command 1 - zero
    # under command 1 again: frame 2 shows the same DM state, so the pair is frame 1's (zero), with diversity
    np.testing.assert_allclose(spy.changes[2], -0.05)
    # command 3 is -0.1, as command 2: frame 3 measured command 1's state again, and asks for the same
    # correction of it (a further step would integrate one measurement twice)
    np.testing.assert_allclose(spy.changes[3], -0.05)  # command 3 against command 1 (-0.05)
    np.testing.assert_allclose(r3.command_rad, r2.command_rad)
    assert r3.command_id == 3 and r2.command_id == 2 and r4.command_id == 4


def test_a_camera_far_behind_the_loop_still_converges_and_a_forgotten_command_is_refused(instrument):
    """The camera renders the DM once every 200 frames (a fast camera, a slow DM), each frame naming the
    command its render applied: the loop converges in a few renders; a frame naming a command older
    than those kept is refused (its DM state is unknown), not taken as under the latest."""
    est = make_estimator("2f2f", instrument)
    pipe = Pipeline({"2f2f": est}, "2f2f", IntegratorController(instrument.dm, gain=0.5),
                    FrameCalibration.from_detector_config(instrument.config.detector))
    instrument.set_aberration(instrument.random_aberration(0.3, np.random.default_rng(0)))
    pipe.set_state("closed")
    frame, applied, latest = instrument.frame(), None, None
    for k in range(1, 1601):
        if k % 200 == 0 and latest is not None:
            instrument.apply_dm(latest[1])
            frame, applied = instrument.frame(), latest[0]
        if latest is not None and applied is None:
            continue  # a render before the first command's: held, as a camera naming commands does
        res = pipe.step(frame, k, applied)
        assert res.accepted, res.reject_message
        if res.command_id is not None:
            latest = (res.command_id, res.command_rad)
    assert pipe.state is LoopState.CLOSED and instrument.residual_rms_rad < 0.05
    res = pipe.step(frame, 1601, latest[0] - 1100)
    assert not res.accepted and res.reject_reason == "dm-command-forgotten" and res.command_id is None
    assert "far behind" in res.reject_message


def test_an_estimator_exception_opens_the_loop(pipeline, instrument):
    class Broken:
        frame_shape, num_modes = pipeline.frame_shape, pipeline.num_modes

        def estimate(self, *a, **k):
            raise RuntimeError("boom")

    pipe = Pipeline({"broken": Broken()}, "broken", IntegratorController(instrument.dm), pipeline.calibration)
    pipe.set_state("closed")
    res = pipe.step(instrument.frame(), 1)
    assert res.command_id is None and pipe.state is LoopState.OPEN
    assert not res.accepted and res.reject_reason == "estimator-fault" and "boom" in res.reject_message
    assert [e.kind for e in res.events] == ["reject", "loop", "estimator-error"] and "boom" in res.events[2].message
    assert pipe.status()["rejected"] == {"estimator-fault": 1} and pipe.status()["frames_accepted"] == 0


def test_divergence_opens_the_loop_and_holds_the_last_good_offset(instrument, pipeline):
    class Growing:
        frame_shape, num_modes = pipeline.frame_shape, pipeline.num_modes
        k = 0

        def estimate(self, *a, **kw):
            from lowfc.estimators import ModalEstimate

            Growing.k += 1
            return ModalEstimate(np.full(self.num_modes, -0.05 * Growing.k), 1.0, True, "growing")

    ctl = IntegratorController(instrument.dm, gain=0.5, divergence_frames=4, divergence_floor_rad=0.1)
    # the fake's estimate runs against the DM's moves, which the DM-response watchdog would catch first
    pipe = Pipeline({"g": Growing()}, "g", ctl, pipeline.calibration, limits=LoopLimits(max_windup_ratio=None))
    pipe.set_state("closed")
    results = [pipe.step(instrument.frame(), k + 1) for k in range(6)]
    tripped = next(i for i, r in enumerate(results) if any(e.kind == "interlock" for e in r.events))
    assert pipe.state is LoopState.OPEN and results[tripped].command_id is None
    np.testing.assert_array_equal(pipe.command_rad, results[tripped - 1].command_rad)


def test_switching_algorithm_and_reset(pipeline, instrument):
    with pytest.raises(ValueError, match="unknown algorithm 'td'"):
        pipeline.set_algorithm("td")
    pipeline.set_state("closed")
    run(pipeline, instrument, 2)
    res = pipeline.reset()
    assert res.command_id is not None and not np.any(res.command_rad)
