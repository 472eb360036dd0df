"""Daemon and simulator over real Zenoh sessions on loopback."""

import json
import time

import numpy as np
import pytest
import zenoh

from lowfc.simulator import Simulator
from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_daemon
from lowfc.daemon.codec import encode_frame
from lowfc.daemon.zenoh_config import make_config
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from tests.net import free_endpoint, wait_for






@pytest.fixture()
def setup():
    cfg = apply_overrides(get_preset("keck-nirc2-k"), ["detector.photons_per_frame=1e8"])
    ep = free_endpoint()
    daemon = build_daemon("t", Instrument(cfg), make_config(listen=[ep], connect=[]))
    sim_inst = Instrument(cfg, seed=3)
    sim_inst.set_aberration(sim_inst.random_aberration(0.4, np.random.default_rng(4)))
    sim = Simulator(sim_inst, "t", make_config(listen=[], connect=[ep]), rate_hz=40)
    return daemon, sim, ep


def test_the_loop_closes_over_zenoh(setup):
    daemon, sim, _ = setup
    with daemon, sim:
        assert wait_for(lambda: daemon.pipeline.frames_in >= 3)
        assert daemon.pipeline.commands_out == 0  # starts open: no command
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        assert wait_for(lambda: sim.residual_rms_rad < 0.05, timeout=40), sim.residual_rms_rad
        assert wait_for(lambda: sim.commands_received >= 5)  # the last command may still be in flight
        st = daemon.status()
        assert st["commands_out"] >= 5 and st["state"] == "closed" and st["rejected"] == {}
        assert st["frame_shape"] == [64, 64] and st["modes"]["count"] == 20


def test_status_queryable_liveliness_and_bad_frames(setup):
    daemon, _, ep = setup
    with daemon:
        s = zenoh.open(make_config(listen=[], connect=[ep]))
        try:
            replies = []
            assert wait_for(lambda: replies.extend(s.get("lowfc/t/status")) or replies, timeout=10)
            doc = json.loads(replies[0].ok.payload.to_bytes())
            assert doc["state"] == "open" and doc["instrument"] == "t"
            tokens = list(s.liveliness().get("lowfc/t/alive/daemon"))
            assert tokens and tokens[0].ok is not None
            events, commands = [], []
            s.declare_subscriber("lowfc/t/events", lambda smp: events.append(json.loads(smp.payload.to_bytes())))
            s.declare_subscriber("lowfc/t/dm/command", lambda smp: commands.append(smp))
            time.sleep(0.5)
            pub = s.declare_publisher("lowfc/t/camera/frame")
            bad = [(b"\x00" * 10, None),  # no attachment
                   (b"\x00" * 10, b"{oops"),  # malformed attachment
                   encode_frame(np.zeros((64, 64), np.uint16), 1, time.time_ns(), 0.1),  # all zero: no light
                   encode_frame(np.ones((32, 32), np.uint16), 2, time.time_ns(), 0.1)]  # wrong shape
            for n, (payload, att) in enumerate(bad, start=1):  # one at a time: latest wins would drop them
                pub.put(payload, attachment=att) if att is not None else pub.put(payload)
                assert wait_for(lambda: daemon.status()["frames_in"] >= n, timeout=10), daemon.status()
            rej = daemon.status()["rejected"]
            assert rej == {"attachment-missing": 1, "attachment-malformed": 1, "empty": 1, "shape": 1}
            assert wait_for(lambda: sum(e["kind"] == "reject" for e in events) >= 4)
            assert commands == [] and daemon.pipeline.state is LoopState.OPEN
        finally:
            s.close()


def test_latest_frame_wins_and_stale_frames_are_counted(setup):
    daemon, _, ep = setup
    with daemon:
        s = zenoh.open(make_config(listen=[], connect=[ep]))
        try:
            time.sleep(0.5)
            pub = s.declare_publisher("lowfc/t/camera/frame", congestion_control=zenoh.CongestionControl.BLOCK)
            inst = Instrument(get_preset("keck-nirc2-k"))
            frame = inst.frame()
            with daemon.lock:  # hold the loop thread so that frames pile up behind it
                for k in range(1, 30):
                    payload, att = encode_frame(frame, k, time.time_ns(), 0.1)
                    pub.put(payload, attachment=att)
                time.sleep(0.5)
            assert wait_for(lambda: daemon.status()["last_frame_id"] == 29, timeout=10)
            st = daemon.status()
            assert st["dropped"] > 0 and st["frames_in"] + st["dropped"] == 29
        finally:
            s.close()


def test_commands_on_the_wire_follow_the_contract(setup):
    daemon, sim, ep = setup
    with daemon, sim:
        s = zenoh.open(make_config(listen=[], connect=[ep]))
        try:
            got = []
            s.declare_subscriber("lowfc/t/dm/command", lambda smp: got.append(
                (smp.payload.to_bytes(), json.loads(smp.attachment.to_bytes()))))
            with daemon.lock:
                daemon.pipeline.set_state(LoopState.CLOSED)
            assert wait_for(lambda: len(got) >= 3)
            payload, meta = got[-1]
            assert {"command_id", "frame_id", "basis", "first_noll", "units", "kind", "algorithm", "gain",
                    "t_pub_ns"} <= set(meta)
            assert meta["kind"] == "absolute" and meta["basis"] == "zernike-noll" and meta["first_noll"] == 2
            assert len(payload) == 20 * 8
            ids = [m["command_id"] for _, m in got]
            assert ids == sorted(ids)
        finally:
            s.close()


def test_frames_stop_the_daemon_waits_and_commands_nothing(setup):
    daemon, sim, _ = setup
    with daemon:
        with sim:
            with daemon.lock:
                daemon.pipeline.set_state(LoopState.CLOSED)
            assert wait_for(lambda: daemon.pipeline.commands_out >= 3)
        time.sleep(0.5)  # the simulator is gone: no frames
        before = daemon.pipeline.commands_out
        time.sleep(1.5)
        assert daemon.pipeline.commands_out == before and daemon.pipeline.state is LoopState.CLOSED
        assert daemon._thread.is_alive()


def test_a_restarted_simulator_is_followed(setup):
    daemon, sim, ep = setup
    with daemon:
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        with sim:
            assert wait_for(lambda: daemon.pipeline.commands_out >= 5)
        cfg = sim.instrument.config
        inst2 = Instrument(cfg, seed=9)
        inst2.set_aberration(inst2.random_aberration(0.3, np.random.default_rng(9)))
        sim2 = Simulator(inst2, "t", make_config(listen=[], connect=[ep]), rate_hz=40)  # counts frames from 1 again
        events = []
        daemon.add_listener(lambda kind, doc: events.append(doc) if kind == "event" else None)
        with sim2:
            assert wait_for(lambda: sim2.residual_rms_rad < 0.05, timeout=60), (
                sim2.residual_rms_rad, {k: daemon.status()[k] for k in ("state", "rejected", "commands_out",
                                                                        "last_opened", "last_estimate")},
                [e["message"] for e in events])
        assert any(e["kind"] == "camera-restart" for e in events), [e["kind"] for e in events]
        assert daemon.status()["rejected"].get("out-of-order", 0) == 0


def test_an_estimator_crash_opens_the_loop_and_the_daemon_goes_on(setup):
    daemon, sim, _ = setup

    class Broken:
        frame_shape, num_modes = (64, 64), 20

        def estimate(self, *a, **k):
            raise RuntimeError("estimator bug")

    events = []
    daemon.add_listener(lambda kind, doc: events.append(doc) if kind == "event" else None)
    with daemon, sim:
        with daemon.lock:
            daemon.pipeline.estimators["broken"] = Broken()
            daemon.pipeline.set_algorithm("broken")
            daemon.pipeline.set_state(LoopState.CLOSED)
        assert wait_for(lambda: any(e["kind"] == "estimator-error" for e in events))
        assert daemon.pipeline.state is LoopState.OPEN and daemon.pipeline.commands_out == 0
        n = daemon.pipeline.frames_in
        assert wait_for(lambda: daemon.pipeline.frames_in > n + 3)  # still taking frames


def test_simulator_bursts_move_the_aberration():
    inst = Instrument(get_preset("keck-nirc2-k"))
    with pytest.raises(ValueError, match=">= 0"):
        Simulator(inst, "t", make_config(listen=[], connect=[]), burst_rate_hz=-1)
    before = inst.aberration_rad.copy()
    with Simulator(inst, "t", make_config(listen=[], connect=[]), rate_hz=50, burst_rate_hz=20, burst_rms_rad=0.2,
                   seed=1) as sim:
        assert wait_for(lambda: sim.bursts >= 2, timeout=10)
    assert np.linalg.norm(inst.aberration_rad - before) > 0.1


def test_the_watchdog_is_fed_only_while_the_loop_thread_beats(setup, tmp_path, monkeypatch):
    import socket

    daemon, _, _ = setup
    daemon.heartbeat_timeout_s = 0.5
    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(0.1)
        monkeypatch.setenv("NOTIFY_SOCKET", str(path))

        def received(seconds):
            got, t0 = [], time.monotonic()
            while time.monotonic() - t0 < seconds:
                try:
                    got.append(sock.recv(64).decode())
                except TimeoutError:
                    pass
            return got

        with daemon:
            assert "READY=1" in received(1.0)
            with daemon.lock:  # a stuck loop thread
                assert wait_for(lambda: not daemon.health()["ok"], timeout=5)
                received(0.3)  # what was sent before the heartbeat went stale
                stuck = received(1.5)
            resumed = received(1.5)
    assert "WATCHDOG=1" not in stuck and resumed.count("WATCHDOG=1") >= 2, (stuck, resumed)


def test_a_bug_deep_in_the_pipeline_refuses_the_frame_once_and_the_loop_lives_on(setup):
    daemon, _, _ = setup
    inst = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["detector.photons_per_frame=1e8"]), seed=5)

    def broken(*a, **k):
        raise ZeroDivisionError("a controller bug")

    with daemon:
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
            daemon.pipeline.controller.update = broken
        for k in (1, 2):
            daemon._slot.put((*encode_frame(inst.frame(), k, time.time_ns(), 0.1), time.perf_counter_ns()))
            assert wait_for(lambda: daemon.status()["frames_in"] >= k, timeout=10)
        st = daemon.status()
        assert st["rejected"] == {"internal-error": 2} and st["frames_accepted"] == 0 and st["commands_out"] == 0
        assert st["loop"]["faults"] == 2 and "a controller bug" in st["loop"]["last_fault"]
        assert daemon.health()["ok"] and daemon._thread.is_alive()
