"""deploy/: the router configuration routes real loops; the env file, units and compose file say real things."""

import configparser
import contextlib
import json
import secrets
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from fastapi.testclient import TestClient

from lowfc.simulator import Simulator
from lowfc.api import create_app
from lowfc.config import Settings
from lowfc.daemon.zenoh_config import make_config, router_config
from lowfc.files import apply_overrides, instrument_from_spec
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from tests.net import free_endpoint, wait_for
from tests.test_service_processes import exe

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
ZENOH = DEPLOY / "zenoh"
INSTALLED = "/etc/lowfc/zenoh/"  # where the shipped files say they live
ROLES = ("daemon", "rtc", "watch")  # deploy/zenoh/<role>.json5
AUTH = {"Authorization": "Bearer tok"}
SMALL = ["pupil_px=64", "detector.num_px=32", "detector.photons_per_frame=1e8"]


def role_user(role: str) -> str:
    """The user a shipped session file logs in as."""
    return json.loads(zenoh.Config.from_file(str(ZENOH / f"{role}.json5")).get_json("transport/auth/usrpwd/user"))


def install_zenoh(dest: Path) -> dict[str, str]:
    """The shipped deploy/zenoh files installed in ``dest`` in place of /etc/lowfc/zenoh, as deploy/README.md
    says: users.txt is users.txt.example with a fresh password a user (mode 0600), each role's session file
    carries its user's password (mode 0600), every /etc/lowfc/zenoh/ path points into ``dest``.
    Returns {user: password}."""
    dest.mkdir(parents=True, exist_ok=True)
    placeholders = dict(line.split(":", 1) for line in (ZENOH / "users.txt.example").read_text().splitlines())
    users = {user: secrets.token_urlsafe(24) for user in placeholders}
    dictionary = dest / "users.txt"
    dictionary.write_text("".join(f"{u}:{pw}\n" for u, pw in users.items()))
    dictionary.chmod(0o600)
    for name in ("router.json5", "router-tls.json5"):
        text = (ZENOH / name).read_text()
        assert INSTALLED + "users.txt" in text, name
        (dest / name).write_text(text.replace(INSTALLED, f"{dest}/"))
    for role in ROLES:
        user, text = role_user(role), (ZENOH / f"{role}.json5").read_text()
        assert text.count(f'"{placeholders[user]}"') == 1, (role, placeholders[user])  # the example's placeholder
        path = dest / f"{role}.json5"
        path.write_text(text.replace(f'"{placeholders[user]}"', json.dumps(users[user])).replace(INSTALLED, f"{dest}/"))
        path.chmod(0o600)
    return users


@contextlib.contextmanager
def running_router(config: Path, endpoint: str):
    """``lowfc router --config CONFIG --listen ENDPOINT`` in its own process, until the block ends."""
    proc = subprocess.Popen([exe(), "router", "--config", str(config), "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "listening" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        yield proc
    finally:
        proc.terminate()
        try:
            rc = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        assert rc == 0, proc.stderr.read()


@pytest.fixture()
def zenoh_etc(tmp_path) -> Path:
    """The shipped Zenoh files, installed in a temporary /etc/lowfc/zenoh."""
    install_zenoh(tmp_path / "zenoh")
    return tmp_path / "zenoh"


@pytest.fixture()
def router(zenoh_etc):
    """``lowfc router`` with the shipped configuration (its dictionary: the installed users.txt), in its own
    process, on a free loopback port."""
    endpoint = free_endpoint()
    with running_router(zenoh_etc / "router.json5", endpoint):
        yield endpoint


def _service(tmp_path, name: str, router_endpoint: str) -> TestClient:
    """A service that does not listen, knows only the router and logs in as the daemon (LOWFC_ZENOH_CONFIG)."""
    settings = Settings(instrument=name, overrides=SMALL, zenoh_listen=[], zenoh_connect=[router_endpoint],
                        zenoh_config=str(tmp_path / "zenoh" / "daemon.json5"),
                        state_file=tmp_path / f"{name}.json", models_dir=tmp_path / "models", api_token="tok")
    return TestClient(create_app(settings))


def _simulator(name: str, router_endpoint: str, rate: float, seed: int, login: Path | None = None) -> Simulator:
    """A simulator that knows only the router (or a listening daemon), logged in with the session file ``login``
    (the installed rtc.json5 for the shipped router)."""
    inst = Instrument(apply_overrides(get_preset("keck-nirc2-k"), SMALL), seed=seed)
    inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(seed)))
    conf = make_config(listen=[], connect=[router_endpoint], config_file=None if login is None else str(login))
    return Simulator(inst, name, conf, rate_hz=rate)


def test_the_router_configuration_loads_and_refuses_a_peer_file(tmp_path):
    conf = router_config(str(DEPLOY / "zenoh" / "router.json5"), ["tcp/127.0.0.1:1"])
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("access_control/default_permission") == '"deny"'
    peer = tmp_path / "peer.json5"
    peer.write_text('{mode: "peer"}')
    with pytest.raises(ValueError, match="not a router"):
        router_config(str(peer))


def test_two_instruments_through_one_router_do_not_cross_talk(tmp_path, router):
    """Two daemons and two simulators that only know the router: each loop sees its own frames and commands."""
    with _service(tmp_path, "alpha", router) as a, _service(tmp_path, "beta", router) as b:
        assert a.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
        rtc = tmp_path / "zenoh" / "rtc.json5"
        sim_a, sim_b = _simulator("alpha", router, 40.0, 1, rtc), _simulator("beta", router, 10.0, 2, rtc)
        with sim_a, sim_b:
            assert wait_for(lambda: a.get("/status").json()["commands_out"] >= 20, timeout=40)
            assert wait_for(lambda: b.get("/status").json()["frames_in"] >= 10, timeout=20)
            sa, sb = a.get("/status").json(), b.get("/status").json()
            sent_a, sent_b = sim_a.frame_id, sim_b.frame_id
        # Each daemon counted no more frames than its own simulator sent (cross-talk would add the
        # other's: alpha sends four times as fast as beta).
        assert 0 < sa["frames_in"] <= sent_a and 0 < sb["frames_in"] <= sent_b, (sa["frames_in"], sent_a,
                                                                                 sb["frames_in"], sent_b)
        assert sim_a.commands_received >= 20 and sim_b.commands_received == 0  # beta's loop is open
        assert sb["commands_out"] == 0 and sb["rejected"] == {} and sa["rejected"] == {}
        assert np.linalg.norm(sim_b.instrument.dm_command_rad) == 0


def test_the_env_file_names_only_settings(monkeypatch):
    env = {}
    for line in (DEPLOY / "lowfc.env").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            k, _, v = line.partition("=")
            env[k] = v
    fields = {f"LOWFC_{name.upper()}" for name in Settings.model_fields}
    assert set(env) <= fields, set(env) - fields
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    s = Settings()
    assert s.zenoh_listen == [] and s.zenoh_connect == ["tcp/zenoh-router.summit:7447"] and s.api_token
    assert s.zenoh_config == INSTALLED + "daemon.json5" and s.api_host == "127.0.0.1"  # logs in; REST on loopback
    instrument_from_spec(s.preset, s.overrides)  # the preset exists


def _unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str
    cp.read(DEPLOY / "systemd" / name)
    return cp


def _options(command: str) -> set[str]:
    """The --options a lowfc command accepts, from its own help."""
    out = subprocess.run([exe(), command, "--help"], capture_output=True, text=True, env={"COLUMNS": "200",
                         "PATH": str(Path(exe()).parent)}).stdout
    return {w.strip(",") for w in out.split() if w.startswith("--")}


@pytest.mark.parametrize("unit,command", [("lowfc-serve.service", "serve"), ("lowfc-sim.service", "sim"),
                                          ("lowfc-router.service", "router")])
def test_the_units_run_real_commands_and_restart(unit, command):
    svc = _unit(unit)["Service"]
    args = shlex.split(svc["ExecStart"])
    assert args[0].endswith("/lowfc") and args[1] == command
    flags = {a for a in args[2:] if a.startswith("--")}
    assert flags <= _options(command), flags - _options(command)
    assert svc["Restart"] in ("on-failure", "always") and float(svc["RestartSec"]) > 0
    if command == "serve":  # the daemon notifies systemd and feeds its watchdog while the loop beats
        assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
        assert float(svc["WatchdogSec"]) > Settings().heartbeat_timeout_s
    if command != "router":
        assert svc["EnvironmentFile"] == "/etc/lowfc/lowfc.env"
        for ref in (a[2:-1] for a in args if a.startswith("${")):
            assert ref in (DEPLOY / "lowfc.env").read_text(), ref


def test_the_compose_file_runs_the_three_services():
    doc = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = doc["services"]
    assert set(services) == {"router", "serve", "sim"}
    assert services["router"]["build"]["dockerfile"] == "deploy/Containerfile"
    assert services["router"]["command"][0] == "router" and services["sim"]["command"][0] == "sim"
    fields = {f"LOWFC_{name.upper()}" for name in Settings.model_fields}
    assert set(services["serve"]["environment"]) <= fields
    assert set(a for a in services["sim"]["command"] if a.startswith("--")) <= _options("sim")
    text = (DEPLOY / "Containerfile").read_text()
    assert "torch==2.13.0" in text and 'ENTRYPOINT ["lowfc"]' in text
