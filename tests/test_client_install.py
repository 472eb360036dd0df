"""The client library installs alone: ``pip install lowfc`` in a fresh virtual environment gives an RTC
machine ``lowfc.clients`` with zenoh, numpy, httpx and pydantic, and none of the service's weight."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_daemon
from lowfc.daemon.zenoh_config import make_config
from lowfc.files import instrument_from_spec
from tests.net import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "hcipy", "onnxruntime", "scipy", "fastapi", "uvicorn", "typer", "astropy", "matplotlib")


@pytest.mark.slow
def test_the_client_library_installs_alone_and_talks_to_a_daemon(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    res = subprocess.run([str(py), "-m", "pip", "install", "--quiet", str(ROOT)], capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    missing = subprocess.run([str(py), "-c", "import importlib.util as u; "
                              f"print([m for m in {HEAVY!r} if u.find_spec(m) is not None])"],
                             capture_output=True, text=True, cwd=tmp_path)
    assert missing.stdout.strip() == "[]", missing.stdout + missing.stderr
    cli = subprocess.run([str(venv / "bin" / "lowfc"), "serve"], capture_output=True, text=True, cwd=tmp_path)
    assert cli.returncode == 2 and cli.stderr.count("\n") == 1 and "lowfc[service]" in cli.stderr, cli.stderr

    # the light client against a real daemon of this environment: frames out, commands back
    inst = instrument_from_spec("keck-nirc2-k", ["detector.photons_per_frame=1e8"], seed=1)
    inst.set_aberration(inst.random_aberration(0.2, np.random.default_rng(1)))
    np.save(tmp_path / "frame.npy", inst.frame())
    ep = free_endpoint()
    script = textwrap.dedent(f"""
        import sys, time
        import numpy as np
        from lowfc.clients.rtc import RtcClient
        frame = np.load({str(tmp_path / "frame.npy")!r})
        with RtcClient("light", connect=[{ep!r}]) as rtc:
            time.sleep(0.5)
            for _ in range(10):
                rtc.publish_frame(frame, exposure_s=0.05)
                time.sleep(0.1)
            print(len(list(rtc.commands(timeout=1.0))), "torch" in sys.modules)
    """)
    with build_daemon("light", inst, make_config(listen=[ep], connect=[])) as daemon:
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        run = subprocess.run([str(py), "-c", script], capture_output=True, text=True, cwd=tmp_path, timeout=120)
        st = daemon.status()
    commands, torch_loaded = run.stdout.split()
    assert run.returncode == 0 and int(commands) >= 1 and torch_loaded == "False", run.stdout + run.stderr
    assert st["frames_accepted"] >= 1, st["rejected"]
