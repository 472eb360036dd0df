"""An operator's first night against a real ``lowfc serve`` (real processes, Zenoh and HTTP on loopback):
the simulator takes the daemon's instrument and a mismatched one is refused with the reason in /status,
an omitted gain keeps its value, ``lowfc ctl`` finds the service by LOWFC_API_PORT and speaks briefly,
409s list what /status lists, and CLI errors on a closed port or an empty record are one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lowfc.schemas import Status
from tests.net import free_port, wait_for
from tests.safety import Serve, serve_env
from tests.test_service_processes import exe

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("night")
    s = Serve(serve_env(tmp, "night", cache_dir=tmp / "cache"))
    yield s
    s.stop()


def lowfc(*args, env=None, timeout=120, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([exe(), *args], env=env, capture_output=True, text=True, timeout=timeout, cwd=cwd)


def one_line_error(res: subprocess.CompletedProcess, *words: str) -> None:
    """A refused command: exit status 2 and one 'error:' line naming ``words``, no traceback."""
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.stderr, res.stderr
    assert all(w in lines[0] for w in words), lines[0]


def ctl_env(serve: Serve) -> dict:
    """ctl's environment: the service's own settings (LOWFC_API_PORT), no LOWFC_URL."""
    return {k: v for k, v in serve.env.items() if k != "LOWFC_URL"}


def test_the_simulator_takes_the_daemons_instrument_and_another_is_refused_with_the_reason(serve):
    endpoint = serve.endpoint
    assert serve.http.put("/loop", json={"state": "closed"}).status_code == 200
    # the preset the daemon runs, without its settings (photons_per_frame=1e8): another configuration
    wrong = subprocess.Popen([exe(), "sim", "--instrument", "night", "--preset", "keck-nirc2-k", "--rate", "20",
                              "--connect", endpoint], env=serve.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        assert wait_for(lambda: serve.status()["state"] == "open", timeout=60, step=0.2), serve.status()
    finally:
        wrong.terminate()
        wrong.wait(timeout=20)
    wait_for(lambda: serve.status()["frames_pending"] == 0, timeout=5)
    st = Status.model_validate(serve.status())
    assert st.rejected.get("instrument-mismatch", 0) >= 5 and st.commands_out == 0, st.rejected
    assert st.last_opened.reason == "refusals" and "instrument-mismatch" in st.last_opened.message
    assert len(st.config_id) == 16
    mismatched = st.rejected["instrument-mismatch"]
    # without --preset it asks the daemon for its configuration (over Zenoh) and the loop converges
    assert serve.http.put("/loop", json={"state": "closed"}).status_code == 200
    right = subprocess.Popen([exe(), "sim", "--instrument", "night", "--rms", "0.3", "--rate", "20",
                              "--connect", endpoint], env=serve.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        def converged():
            s = serve.status()
            return s["commands_out"] > 10 and (s["last_estimate"] or {}).get("residual_rms_rad", 1) < 0.05
        assert wait_for(converged, timeout=90, step=0.3), serve.status()
    finally:
        right.terminate()
        out, err = right.communicate(timeout=20)
    st = serve.status()  # none of the right simulator's frames was refused
    assert st["state"] == "closed" and st["rejected"] == {"instrument-mismatch": mismatched}, st["rejected"]
    assert "Traceback" not in err and "keck-nirc2-k" in out, err
    # an operator's open is said as such
    assert serve.http.put("/loop", json={"state": "open"}).json()["last_opened"]["reason"] == "operator"


def test_an_omitted_gain_keeps_its_value_through_rest_and_ctl(serve):
    st = serve.http.put("/gains", json={"gain": 0.3, "leak": 0.99, "first_step_gain": 0.25}).json()
    assert (st["gain"], st["leak"], st["first_step_gain"]) == (0.3, 0.99, 0.25)
    st = serve.http.put("/gains", json={"gain": 0.4}).json()
    assert (st["gain"], st["leak"], st["first_step_gain"]) == (0.4, 0.99, 0.25)
    empty = serve.http.put("/gains", json={})
    assert empty.status_code == 422 and "a field left out keeps its value" in empty.text
    env = ctl_env(serve)
    res = lowfc("ctl", "gains", "--first-step-gain", "0.2", env=env)
    assert res.returncode == 0 and "gain 0.4 (first step 0.2) · leak 0.99" in res.stdout, res.stderr
    one_line_error(lowfc("ctl", "gains", "-0.2", env=env), "422", "gain", "greater than 0")
    one_line_error(lowfc("ctl", "gains", env=env), "give a gain")
    assert serve.status()["gain"] == 0.4  # nothing refused changed anything


def test_ctl_finds_the_service_by_its_port_and_prints_a_few_lines_or_the_document(serve):
    env = ctl_env(serve)
    short = lowfc("ctl", "status", env=env)
    assert short.returncode == 0 and short.stdout.startswith("loop "), short.stderr
    assert 3 <= len(short.stdout.splitlines()) <= 10 and "instrument night (keck-nirc2-k)" in short.stdout
    doc = lowfc("ctl", "status", "--json", env=env)
    assert Status.model_validate_json(doc.stdout).instrument == "night"
    models = lowfc("ctl", "models", env=env)  # this service's models directory is empty
    assert models.returncode == 0 and f"no models in the service's models directory {serve.env['LOWFC_MODELS_DIR']}" \
        in models.stdout
    one_line_error(lowfc("ctl", "status", env={**env, "LOWFC_API_PORT": str(free_port())}),
                   "cannot reach the control plane")
    one_line_error(lowfc("ctl", "status", env={**env, "LOWFC_API_PORT": "http"}), "LOWFC_API_PORT")


def test_a_409_lists_what_the_status_lists(serve):
    res = serve.http.put("/estimator", json={"algorithm": "ff"})  # F&F: no coronagraph; this is a Lyot
    assert res.status_code == 409
    listed = res.json()["detail"].split("available: ")[1].split(", ")
    assert listed == serve.status()["algorithms"] and "model" in listed
    refused = lowfc("ctl", "estimator", "ff", env=ctl_env(serve))
    one_line_error(refused, "409", "available: " + ", ".join(listed))


def test_defaults_resolve_from_the_installation_not_the_working_directory(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("LOWFC_")}
    shown = subprocess.run([sys.executable, "-c", "from lowfc.config import Settings; print(Settings().models_dir)"],
                           env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert Path(shown.stdout.strip()) == ROOT / "models", shown.stderr  # this test runs from the source tree
    bench = lowfc("bench", "estimators", "--algorithms", "td", "--frames", "64", "--repeats", "2", env=env,
                  cwd=tmp_path)
    assert bench.returncode == 0 and "td" in bench.stdout, bench.stderr
    router = lowfc("router", "--listen", f"tcp/127.0.0.1:{free_port()}", env=env, cwd=tmp_path)
    one_line_error(router, "router " + str(ROOT / "deploy" / "zenoh" / "router.json5"), "dictionary file")


def test_cli_errors_on_a_closed_port_or_an_empty_record_are_one_line(serve, tmp_path):
    closed = f"tcp/127.0.0.1:{free_port()}"
    one_line_error(lowfc("sim", "--connect", closed), "cannot reach", closed)
    one_line_error(lowfc("sim", "--preset", "keck-nirc2-k", "--connect", closed), "cannot reach")
    # a live endpoint, but no daemon for that instrument
    one_line_error(lowfc("sim", "--instrument", "nirc2", "--connect", serve.endpoint),
                   "no lowfc daemon answers on lowfc/nirc2/config")
    one_line_error(lowfc("record", str(tmp_path / "r"), "--instrument", "nirc2", "--seconds", "1",
                         "--connect", serve.endpoint), "nothing to record", "--instrument")
    assert not (tmp_path / "r.fits").exists()
    one_line_error(lowfc("record", str(tmp_path / "r"), "--seconds", "1", "--connect", closed), "cannot reach")
    for bad in (["--rms", "-1"], ["--rms", "nan"], ["--rate", "0"]):
        one_line_error(lowfc("sim", *bad, "--connect", closed), bad[0], "must be a finite number")


def test_switching_to_the_model_based_fit_answers_at_once_with_a_building_state(serve):
    """Last here: it leaves the service on 'model'."""
    res = lowfc("ctl", "estimator", "model", env=ctl_env(serve))
    assert res.returncode == 0 and "building model" in res.stdout and res.stdout.startswith("loop open · 2f2f"), \
        res.stdout + res.stderr
    assert serve.status()["building"]["state"] == "building"
    assert wait_for(lambda: serve.status()["algorithm"] == "model", timeout=180, step=0.2), serve.status()["building"]
    st = serve.status()
    assert st["building"] is None and list((Path(serve.env["LOWFC_CACHE_DIR"]) / "model-based").glob("*.npz"))
