"""The loop you can leave running: a real ``lowfc serve`` against a hostile camera and a failing DM.

Raw Zenoh in, raw HTTP out; every item of the safety review reproduced and refused.
"""

import time

import numpy as np
import pytest

from lowfc.bench.soak import IMPLAUSIBLE, MALFORMED
from tests.net import wait_for
from tests.safety import Camera, Serve, closed_loop, instrument, serve_env, step

TIMEOUT_S = 1.0  # the camera and DM watchdogs, short for the test


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = Serve(serve_env(tmp_path_factory.mktemp("safety"), "safe", camera_timeout_s=TIMEOUT_S,
                        dm_timeout_s=TIMEOUT_S))
    yield s
    s.stop()


@pytest.fixture()
def camera(serve):
    serve.http.put("/loop", json={"state": "open"})
    serve.http.post("/loop/reset")  # zero offset, history and frame ids forgotten: each test starts clean
    cam = Camera("safe", serve.endpoint)
    yield cam
    cam.close()


def _healthy(serve) -> None:
    assert serve.http.get("/health").status_code == 200
    loop = serve.status()["loop"]
    assert loop["ok"] and loop["faults"] == 0, loop


def test_malformed_messages_are_refused_and_the_loop_answers_the_next_frame(serve, camera):
    """The three attachments that ended the loop thread, and the rest of the catalogue, one at a time."""
    before = serve.status()["rejected"]
    for name, make in MALFORMED.items():
        st = step(serve, lambda: camera.put(*make(camera.inst.frame(), 10**6)))
        assert st["rejected"] != before, name
        before = st["rejected"]
    reasons = set(serve.status()["rejected"])
    assert {"attachment-too-large", "attachment-malformed", "dtype", "size", "attachment-missing"} <= reasons
    events = [e for e in camera.events if e["kind"] == "reject"]
    assert any("[" not in e["message"][:200] and "nesting" not in e["message"] for e in events)
    assert any("Exceeds the limit" in e["message"] for e in events)  # the 5000 digits, said briefly
    assert all(len(e["message"]) < 400 for e in events)
    _healthy(serve)
    st = closed_loop(serve, camera, 3)  # the next good frames are taken and answered
    assert st["frames_accepted"] >= 3 and camera.commands and camera.commands[-1].frame_id == camera.frame_id
    _healthy(serve)


def test_a_far_future_frame_is_refused_and_later_frames_are_taken(serve, camera):
    closed_loop(serve, camera, 2)
    st = step(serve, lambda: camera.send(frame_id=10**15, t_acq_ns=2**63 - 1))
    assert st["rejected"].get("time-window") == 1 and st["last_frame_id"] == 2
    camera.frame_id = 2
    n = len(camera.commands)
    st = closed_loop(serve, camera, 2)
    assert st["last_frame_id"] == 4 and st["rejected"].get("time-window") == 1
    assert len(camera.commands) >= n + 2 and camera.commands[-1].frame_id == 4
    # a frame_id far ahead with a good time is refused too: the camera could not have counted that fast
    st = step(serve, lambda: camera.send(frame_id=10**15))
    assert st["rejected"].get("frame-id-jump") == 1 and st["last_frame_id"] == 4


@pytest.mark.parametrize("kind", ["byte-swapped", "uniform-noise", "noise-at-the-frame-mean", "minus-1e30"])
def test_garbage_frames_move_the_dm_no_more_than_the_step_limit_and_open_the_loop(serve, camera, kind):
    closed_loop(serve, camera, 8)
    limits = serve.status()["limits"]
    n_refusals, step_limit = limits["max_refusals"], limits["max_step_rad"]
    held = camera.commands[-1].coefficients_rad
    n_cmd = len(camera.commands)
    rng = np.random.default_rng(0)
    for _ in range(n_refusals):
        image, _t = IMPLAUSIBLE[kind](camera.inst.frame(), rng)
        st = step(serve, lambda: camera.send(image=image))
    assert st["state"] == "open", st["rejected"]
    assert wait_for(lambda: "refusals" in camera.kinds(), timeout=5)
    moves = [np.linalg.norm(b.coefficients_rad - a.coefficients_rad)
             for a, b in zip(camera.commands[n_cmd - 1:], camera.commands[n_cmd:])]
    assert all(m <= step_limit + 1e-9 for m in moves), moves
    assert len(camera.commands) == n_cmd  # in fact nothing was commanded from them
    np.testing.assert_array_equal(serve.status()["last_command_id"], camera.commands[-1].command_id)
    assert np.allclose(camera.commands[-1].coefficients_rad, held)
    _healthy(serve)


def test_duplicate_and_older_frame_ids_are_refused(serve, camera):
    closed_loop(serve, camera, 3)
    n = len(camera.commands)
    st = step(serve, lambda: camera.send(frame_id=3))  # a duplicate, with a later time
    assert st["rejected"].get("duplicate") == 1
    st = step(serve, lambda: camera.send(frame_id=2))  # older, later in time: not a restart
    assert st["rejected"].get("out-of-order") == 1 and "camera-restart" not in camera.kinds()
    time.sleep(0.3)
    assert len(camera.commands) == n and st["last_frame_id"] == 3


def test_a_dead_camera_raises_its_event_and_shows_its_age(serve, camera):
    closed_loop(serve, camera, 3)
    t0, seen = time.monotonic(), len(camera.events)
    assert wait_for(lambda: "camera-stalled" in camera.kinds(seen), timeout=10)
    assert time.monotonic() - t0 < TIMEOUT_S + 3.0
    st = serve.status()
    assert st["camera"]["state"] == "stalled" and st["camera"]["frame_age_s"] > TIMEOUT_S and st["state"] == "closed"
    n = len(camera.commands)
    time.sleep(0.5)
    assert len(camera.commands) == n  # no command while stalled
    step(serve, camera.send)
    assert wait_for(lambda: "camera-resumed" in camera.kinds(seen), timeout=5)
    assert serve.status()["camera"]["state"] == "ok"


def test_a_frozen_dm_opens_the_loop(serve, camera):
    """The DM applies nothing, the camera names the latest command it received (as a naive RTC does)."""
    camera.follow = False
    assert serve.http.put("/loop", json={"state": "closed"}).status_code == 200
    for _ in range(200):
        if serve.status()["state"] != "closed":
            break
        n = len(camera.commands)
        step(serve, lambda: camera.send(named=False))
        wait_for(lambda: len(camera.commands) > n, timeout=2)
        with camera._lock:
            camera.applied = camera.commands[-1] if camera.commands else None  # names it, never applies it
    assert wait_for(lambda: "dm-not-following" in camera.kinds(), timeout=5), camera.kinds()
    st = serve.status()
    assert st["state"] == "open"
    drift = np.linalg.norm(camera.commands[-1].coefficients_rad)
    print(f"frozen DM: loop opened after {len(camera.commands)} commands, {drift:.3f} rad from the start")
    assert drift < 1.5, drift  # unguarded, the command integrated to 4.2 rad in 41 s


def test_a_dm_that_stops_taking_commands_is_caught_by_the_ids_frames_name(serve, camera):
    closed_loop(serve, camera, 3)
    camera.follow = False  # the DM stops: frames keep naming the last command it took
    t0 = time.monotonic()
    while time.monotonic() - t0 < TIMEOUT_S + 3 and "dm-not-following" not in camera.kinds():
        step(serve, camera.send)
        time.sleep(0.05)
    assert "dm-not-following" in camera.kinds()
    ev = next(e for e in camera.events if e["kind"] == "dm-not-following")
    assert ev["data"]["lag_s"] > TIMEOUT_S and serve.status()["state"] == "open"


def test_a_restart_is_bumpless_and_the_rtc_follows_the_new_epoch(tmp_path):
    """The daemon restarts under a converged loop; the RTC and its DM stay. Re-closing does not jump."""
    from lowfc.clients.rtc import RtcClient

    env = serve_env(tmp_path, "bump")
    inst = instrument(0.4, seed=3)
    first = Serve(env)
    rtc = RtcClient("bump", connect=[env["LOWFC_ZENOH_LISTEN"]]).open()
    try:
        rtc.on_command(lambda cmd: inst.apply_dm(cmd.coefficients_rad))
        time.sleep(0.5)
        assert first.http.put("/loop", json={"state": "closed"}).status_code == 200
        assert wait_for(lambda: rtc.publish_frame(inst.frame()) and inst.residual_rms_rad < 0.03, timeout=30,
                        step=0.04), inst.residual_rms_rad
        time.sleep(0.5)  # the last command applied and persisted (the state is written twice a second)
        old = rtc.latest_command
        first.stop()
        second = Serve(env)  # the same environment and state file; the DM holds the old offset
        st = second.status()
        assert st["state"] == "open" and st["daemon_epoch"] != old.daemon_epoch
        assert wait_for(lambda: rtc.publish_frame(inst.frame()) and second.status()["frames_accepted"] >= 3,
                        timeout=20, step=0.05)  # frames name the old run's last command: the offset taken over
        before = inst.residual_rms_rad
        assert second.http.put("/loop", json={"state": "closed"}).status_code == 200
        worst = before
        for _ in range(40):
            rtc.publish_frame(inst.frame())
            time.sleep(0.04)
            worst = max(worst, inst.residual_rms_rad)
        new = rtc.latest_command
        assert new.daemon_epoch == st["daemon_epoch"] and new.daemon_epoch > old.daemon_epoch
        assert rtc.daemon_epochs == 2  # it followed the new daemon though command_id started again from 1
        assert worst < before + 0.05, (before, worst)  # before the fix: 0.016 -> 0.49 rad for about a second
        first_new = next(c for c in rtc.commands(timeout=0.1) if c.daemon_epoch == new.daemon_epoch)
        step_limit = st["limits"]["max_step_rad"]
        jump = np.linalg.norm(first_new.coefficients_rad - old.coefficients_rad)
        print(f"restart: residual {before:.4f} rad before re-closing, at most {worst:.4f} after; first step "
              f"{jump:.4f} rad (offset {np.linalg.norm(old.coefficients_rad):.3f} rad)")
        assert jump < min(0.05, step_limit)
        second.stop()
    finally:
        rtc.close()
        for s in (first, locals().get("second")):
            if s is not None and s.proc.poll() is None:
                s.proc.kill()


def test_a_model_loaded_over_rest_survives_a_restart_with_lowfc_model_set(tmp_path):
    import shutil

    from tests.test_service_processes import ROOT

    models = tmp_path / "models"
    for name in ("configured", "loaded"):  # the shipped model twice, under two names
        shutil.copytree(ROOT / "models" / "nirc2-vortex-20", models / name)
    env = serve_env(tmp_path, "model", preset="keck-nirc2-lp-vortex", models_dir=models, model="configured")
    env["LOWFC_OVERRIDES"] = ""
    s = Serve(env)
    try:
        assert s.status()["model"] == "configured"
        r = s.http.post("/models/load", json={"name": "loaded"})
        assert r.status_code == 200 and r.json()["model"] == "loaded"
        s.stop()
        s = Serve(env)  # LOWFC_MODEL still says 'configured': the state file wins, as deploy/README.md says
        assert s.status()["model"] == "loaded"
    finally:
        s.stop()


def test_the_daemon_notifies_systemd_and_feeds_its_watchdog(tmp_path):
    import socket

    path = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(30)
        env = serve_env(tmp_path, "notify")
        env.update(NOTIFY_SOCKET=str(path), WATCHDOG_USEC="400000")  # WatchdogSec=0.4: a ping every 0.2 s
        s = Serve(env)
        got = [sock.recv(256).decode()]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            got.append(sock.recv(256).decode())
        s.stop()
        # every message sent until the process ended: pings sent while it was stopping come before STOPPING=1
        sock.settimeout(1.0)
        try:
            while True:
                got.append(sock.recv(256).decode())
        except socket.timeout:
            pass
    assert got[0] == "READY=1" and got[-1] == "STOPPING=1", got[-3:]
    assert got[1:-1].count("WATCHDOG=1") >= 5, got  # every half watchdog period: about 10 in 2 s


@pytest.mark.parametrize("setting,says", [("flux_ratio", "LOWFC_FLUX_RATIO"), ("max_step_rad", "LOWFC_MAX_STEP_RAD")])
def test_a_bad_limit_stops_serve_on_one_line(tmp_path, setting, says):
    import subprocess

    from tests.test_service_processes import exe

    env = serve_env(tmp_path, "bad", **{setting: "0.5" if setting == "flux_ratio" else "-1"})
    res = subprocess.run([exe(), "serve"], env=env, capture_output=True, text=True, timeout=120)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and says in lines[0] and "Traceback" not in res.stderr, res.stderr
