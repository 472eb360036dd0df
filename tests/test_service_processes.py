"""`lowfc serve` and `lowfc sim` as separate processes, closing the loop over loopback."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from tests.net import free_port

ROOT = Path(__file__).resolve().parents[1]




def exe():
    return shutil.which("lowfc") or str(Path(sys.executable).with_name("lowfc"))


def test_serve_and_sim_close_the_loop_through_the_network(tmp_path):
    zport, aport = free_port(), free_port()
    env = {**os.environ, "LOWFC_INSTRUMENT": "proc", "LOWFC_ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
           "LOWFC_API_PORT": str(aport), "LOWFC_STATE_FILE": str(tmp_path / "state.json"),
           "LOWFC_API_TOKEN": "tok", "LOWFC_OVERRIDES": "detector.photons_per_frame=1e8"}
    serve = subprocess.Popen([exe(), "serve"], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    sim = None
    try:
        base = f"http://127.0.0.1:{aport}"
        for _ in range(300):
            try:
                if httpx.get(base + "/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        else:
            raise AssertionError("lowfc serve did not come up: " + serve.stderr.read())
        sim = subprocess.Popen([exe(), "sim", "--instrument", "proc", "--rate", "25", "--rms", "0.4",
                                "--connect", f"tcp/127.0.0.1:{zport}", "--set", "detector.photons_per_frame=1e8"],
                               env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 60
        while time.time() < deadline and httpx.get(base + "/status").json()["frames_in"] < 5:
            time.sleep(0.2)
        ctl = subprocess.run([exe(), "ctl", "loop", "closed", "--url", base], env={**env, "LOWFC_API_TOKEN": "nope"},
                             capture_output=True, text=True, timeout=60)
        assert ctl.returncode == 2 and "403" in ctl.stderr  # a wrong token is refused, and says so
        ctl = subprocess.run([exe(), "ctl", "loop", "closed", "--json", "--url", base], env=env, capture_output=True,
                             text=True, timeout=60)
        assert ctl.returncode == 0 and json.loads(ctl.stdout)["state"] == "closed", ctl.stderr
        bad = subprocess.run([exe(), "ctl", "gains", "1.5", "--url", base], env=env, capture_output=True, text=True,
                             timeout=60)
        assert bad.returncode == 2 and "422" in bad.stderr and "gain" in bad.stderr
        residual = None
        while time.time() < deadline:
            st = httpx.get(base + "/status").json()
            residual = (st["last_estimate"] or {}).get("residual_rms_rad")
            if st["commands_out"] > 20 and residual is not None and residual < 0.05:
                break
            time.sleep(0.3)
        assert residual is not None and residual < 0.05, st
        assert st["rejected"] == {} and st["latency"]["p50_ms"] > 0
        from lowfc.clients.control import ControlClient
        from lowfc.schemas import Health, Status

        with ControlClient(base, "tok") as c:  # the client reads the documents typed, as the routes declare them
            typed, health = c.status(), c.health()
            assert isinstance(typed, Status) and typed.state == "closed" and typed.last_estimate is not None
            assert isinstance(health, Health) and health.ok and [m.name for m in c.models()] == ["nirc2-vortex-20"]
            assert c.set_gains(0.4, 0.99).gain == 0.4
        shown = subprocess.run([exe(), "ctl", "status", "--json", "--url", base], env=env, capture_output=True,
                               text=True, timeout=60)
        assert Status.model_validate_json(shown.stdout).gain == 0.4, shown.stderr
    finally:
        for p in (sim, serve):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t0 = time.time()
        for p in (sim, serve):
            if p is not None:
                p.wait(timeout=15)
        assert time.time() - t0 < 15
    # uvicorn shuts down gracefully on SIGTERM (lifespan: daemon stopped, session closed),
    # then re-raises the signal so that the exit status says why it stopped
    assert serve.returncode in (0, -signal.SIGTERM) and sim.returncode == 0
    err = serve.stderr.read() + sim.stderr.read()
    assert "Traceback" not in err, err
