"""A real ``lowfc serve`` process driven from outside: a raw-Zenoh camera, its DM, listeners, raw HTTP."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import httpx
import numpy as np
import zenoh

from lowfc.daemon.codec import decode_command, encode_frame
from lowfc.daemon.zenoh_config import make_config
from lowfc.files import instrument_from_spec
from tests.net import free_port, wait_for
from tests.test_service_processes import exe

OVERRIDES = ["detector.photons_per_frame=1e8"]


def serve_env(tmp_path, instrument: str, **settings) -> dict:
    """The environment of a ``lowfc serve`` on free loopback ports (settings: LOWFC_<NAME> values)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LOWFC_")}
    env.update({"LOWFC_INSTRUMENT": instrument, "LOWFC_ZENOH_LISTEN": f"tcp/127.0.0.1:{free_port()}",
                "LOWFC_API_PORT": str(free_port()), "LOWFC_STATE_FILE": str(tmp_path / f"{instrument}-state.json"),
                "LOWFC_MODELS_DIR": str(tmp_path / "models"), "LOWFC_OVERRIDES": ",".join(OVERRIDES),
                "OMP_NUM_THREADS": "1"})
    env.update({f"LOWFC_{k.upper()}": str(v) for k, v in settings.items()})
    return env


class Serve:
    """``lowfc serve`` in its own process, its REST base URL and Zenoh endpoint."""

    def __init__(self, env: dict):
        self.env = env
        self.base = f"http://127.0.0.1:{env['LOWFC_API_PORT']}"
        self.endpoint = env["LOWFC_ZENOH_LISTEN"]
        self.proc = subprocess.Popen([exe(), "serve"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.http = httpx.Client(base_url=self.base, timeout=10)
        up = wait_for(self._up, timeout=120, step=0.2)
        assert up, f"lowfc serve did not come up: {self._stderr()}"

    def _up(self) -> bool:
        assert self.proc.poll() is None, f"lowfc serve exited: {self._stderr()}"
        try:
            return self.http.get("/health", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def _stderr(self) -> str:
        return self.proc.stderr.read() if self.proc.poll() is not None else ""

    def status(self) -> dict:
        return self.http.get("/status").json()

    def stop(self) -> str:
        """SIGTERM, wait, and the stderr (no traceback allowed)."""
        self.http.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=20)
        err = self.proc.stderr.read()
        assert "Traceback" not in err, err
        assert self.proc.returncode in (0, -signal.SIGTERM), (self.proc.returncode, err)
        return err


def instrument(rms_rad: float = 0.3, seed: int = 1):
    """The camera's instrument (the daemon's configuration) with a random aberration."""
    inst = instrument_from_spec("keck-nirc2-k", OVERRIDES, seed=seed)
    inst.set_aberration(inst.random_aberration(rms_rad, np.random.default_rng(seed)))
    return inst


class Camera:
    """A camera and its DM on raw Zenoh: frames out (congestion control BLOCK), commands and events in.

    ``follow`` applies every command received to the instrument (a working DM); frames name the
    command the DM holds (``dm_command_id``) unless told otherwise.
    """

    def __init__(self, instrument_name: str, endpoint: str, rms_rad: float = 0.3, seed: int = 1, follow=True):
        self.inst = instrument(rms_rad, seed)
        self.follow = follow
        self.epoch = time.time_ns()
        self.frame_id = 0
        self.commands: list = []
        self.events: list[dict] = []
        self.applied = None  # the command the DM holds
        self._lock = threading.Lock()
        self.session = zenoh.open(make_config(listen=[], connect=[endpoint]))
        k = f"lowfc/{instrument_name}/"
        self.pub = self.session.declare_publisher(k + "camera/frame", congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE)
        self._subs = [self.session.declare_subscriber(k + "dm/command", self._on_command),
                      self.session.declare_subscriber(k + "events", self._on_event)]
        time.sleep(0.5)

    def _on_command(self, sample) -> None:
        msg = decode_command(sample.payload.to_bytes(), sample.attachment.to_bytes())
        with self._lock:
            self.commands.append(msg)
            if self.follow:
                self.inst.apply_dm(msg.coefficients_rad)
                self.applied = msg

    def _on_event(self, sample) -> None:
        with self._lock:
            self.events.append(json.loads(sample.payload.to_bytes()))

    def kinds(self, since: int = 0) -> list[str]:
        """The kinds of the events received, from the ``since``-th on."""
        with self._lock:
            return [e["kind"] for e in self.events[since:]]

    def put(self, payload: bytes, attachment: bytes | None) -> None:
        self.pub.put(payload, attachment=attachment) if attachment is not None else self.pub.put(payload)

    def send(self, image=None, frame_id=None, t_acq_ns=None, named=True) -> int:
        """One frame (the instrument's, under the DM's command, unless ``image``); returns its id."""
        with self._lock:
            applied = self.applied
            image = self.inst.frame() if image is None else image
        self.frame_id = self.frame_id + 1 if frame_id is None else frame_id
        cid, epoch = (applied.command_id, applied.daemon_epoch) if named and applied is not None else (None, None)
        self.put(*encode_frame(image, self.frame_id, time.time_ns() if t_acq_ns is None else t_acq_ns, 0.05,
                               cid, "test", self.epoch, epoch))
        return self.frame_id

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.pub.undeclare()
        self.session.close()


def step(serve: Serve, send) -> dict:
    """Send one message and wait until the daemon has counted it; the status after."""
    n = serve.status()["frames_in"]
    send()
    assert wait_for(lambda: serve.status()["frames_in"] > n, timeout=20)
    return serve.status()


def closed_loop(serve: Serve, camera: Camera, frames: int) -> dict:
    """Close the loop and run it frame by frame (each frame waits for the daemon)."""
    assert serve.http.put("/loop", json={"state": "closed"}).status_code == 200
    st = None
    for _ in range(frames):
        before = len(camera.commands)
        st = step(serve, camera.send)
        if st["state"] == "closed":
            wait_for(lambda: len(camera.commands) > before, timeout=5)
    return st
