"""RTC clients against a real daemon on loopback: the library, the example bridge, a foreign client."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from lowfc.clients.rtc import RtcClient
from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_daemon
from lowfc.daemon.zenoh_config import make_config
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from tests.net import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
CFG = apply_overrides(get_preset("keck-nirc2-k"), ["detector.photons_per_frame=1e8"])




@pytest.fixture()
def daemon():
    ep = free_endpoint()
    d = build_daemon("rtc", Instrument(CFG), make_config(listen=[ep], connect=[]))
    d.start()
    with d.lock:
        d.pipeline.set_state(LoopState.CLOSED)
    yield d, ep
    d.stop()


def close_loop(send, inst, frames=40, period=0.03):
    for _ in range(frames):
        send()
        time.sleep(period)
    return inst.residual_rms_rad


def test_the_rtc_library_closes_the_loop(daemon):
    d, ep = daemon
    inst = Instrument(CFG, seed=1)
    inst.set_aberration(inst.random_aberration(0.4, np.random.default_rng(1)))
    with RtcClient("rtc", connect=[ep]) as rtc:
        time.sleep(0.3)
        assert rtc.daemon_alive() and rtc.status().state == "closed"
        rtc.on_command(lambda cmd: inst.apply_dm(cmd.coefficients_rad))
        residual = close_loop(lambda: rtc.publish_frame(inst.frame()), inst)
        assert residual < 0.05
        cmds = list(rtc.commands(timeout=0.5))
        assert cmds and cmds[-1].kind == "absolute" and rtc.latest_command.command_id == cmds[-1].command_id


def test_a_foreign_client_with_raw_zenoh_and_raw_json(daemon):
    """Nothing of lowfc on this side but the optics model standing in for the camera."""
    d, ep = daemon
    inst = Instrument(CFG, seed=2)
    inst.set_aberration(inst.random_aberration(0.4, np.random.default_rng(2)))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(conf)
    state = {"id": None}
    try:
        def on_cmd(sample):
            meta = json.loads(sample.attachment.to_bytes().decode("utf-8"))
            coeffs = np.frombuffer(sample.payload.to_bytes(), dtype="<f8")
            assert meta["kind"] == "absolute" and meta["units"] == "rad" and coeffs.size == 20
            inst.apply_dm(coeffs)
            state["id"] = meta["command_id"]

        sub = s.declare_subscriber("lowfc/rtc/dm/command", on_cmd)
        pub = s.declare_publisher("lowfc/rtc/camera/frame")
        time.sleep(0.3)
        counter = iter(range(1, 10_000))

        def send():
            img = inst.frame()
            meta = {"frame_id": next(counter), "shape": list(img.shape), "dtype": "uint16",
                    "t_acq_ns": time.time_ns(), "exposure_s": 0.05}
            if state["id"] is not None:
                meta["dm_command_id"] = state["id"]
            pub.put(img.astype("<u2").tobytes(), attachment=json.dumps(meta).encode("utf-8"))

        assert close_loop(send, inst) < 0.05
        assert d.status()["rejected"] == {}
        sub.undeclare()
        pub.undeclare()
    finally:
        s.close()


def test_the_example_bridge_runs():
    # the bridge renders keck-nirc2-k's own frames (1e7 photons): a daemon of that instrument; one with
    # another calibration refuses them (its model explains none of the frame)
    ep = free_endpoint()
    d = build_daemon("rtc", Instrument(get_preset("keck-nirc2-k")), make_config(listen=[ep], connect=[]))
    with d:
        with d.lock:
            d.pipeline.set_state(LoopState.CLOSED)
        res = subprocess.run([sys.executable, "-m", "lowfc.clients.examples.rtc_bridge", "--connect", ep, "--instrument",
                              "rtc", "--count", "25", "--rate", "25"], cwd=ROOT, capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr
        assert res.stdout.count("command ") >= 10, d.status()["rejected"]
