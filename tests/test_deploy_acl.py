"""deploy/zenoh: the shipped router lets only the daemon move the DM, only the RTC send frames, the watcher
read; a session without valid credentials cannot join. Real routers (``lowfc router`` processes with the
shipped files, installed as deploy/README.md says), real sessions from the shipped role files, on loopback."""

import json
import shutil
import subprocess
import time

import numpy as np
import pytest
import zenoh

from lowfc.recorder import Recorder
from lowfc.simulator import Simulator
from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_daemon
from lowfc.daemon.zenoh_config import declare_loop_publisher, make_config, router_config
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from tests.net import free_endpoint, free_port, wait_for
from tests.test_deploy import INSTALLED, ROLES, SMALL, ZENOH, install_zenoh, role_user, running_router
from tests.test_service_processes import exe

# The message names Zenoh 1.x's access control accepts (zenoh-config's AclMessage)
ACL_MESSAGES = {"put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"}


def _json(conf, path):
    return json.loads(conf.get_json(path))


# -- the files ----------------------------------------------------------------------------------------------

def test_the_shipped_router_is_closed_by_default():
    conf = router_config(str(ZENOH / "router.json5"))
    assert _json(conf, "mode") == "router" and _json(conf, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert _json(conf, "scouting/multicast/enabled") is False and _json(conf, "scouting/gossip/enabled") is False
    assert _json(conf, "timestamping/enabled")["router"] is True
    assert _json(conf, "transport/auth/usrpwd/dictionary_file") == INSTALLED + "users.txt"
    acl = _json(conf, "access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" and set(r["messages"]) <= ACL_MESSAGES
               and r["flows"] in (["ingress"], ["egress"]) for r in acl["rules"])
    example = [line.split(":", 1) for line in (ZENOH / "users.txt.example").read_text().splitlines()]
    assert {tuple(s["usernames"]) for s in acl["subjects"]} == {(u,) for u, _ in example}  # subjects are the users
    assert all(pw.startswith("CHANGE-ME") for _, pw in example)  # placeholders, never a password
    rules = {r["id"] for r in acl["rules"]}
    assert {r for p in acl["policies"] for r in p["rules"]} == rules  # every rule is someone's


def test_the_tls_router_has_the_same_rules_over_mutual_tls():
    plain, tls = router_config(str(ZENOH / "router.json5")), router_config(str(ZENOH / "router-tls.json5"))
    a, b = _json(plain, "access_control"), _json(tls, "access_control")
    assert (a["enabled"], a["default_permission"], a["rules"], a["policies"]) == \
        (b["enabled"], b["default_permission"], b["rules"], b["policies"])  # kept in step
    assert all(s["cert_common_names"] == s["usernames"] for s in b["subjects"])  # a certificate per user
    drop = lambda subjects: [{k: v for k, v in s.items() if k != "cert_common_names"} for s in subjects]  # noqa: E731
    assert drop(b["subjects"]) == drop(a["subjects"]) and all(s["cert_common_names"] is None for s in a["subjects"])
    assert _json(tls, "transport/link/protocols") == ["tls"] and _json(tls, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert _json(tls, "transport/link/tls/enable_mtls") is True
    assert _json(tls, "transport/auth/usrpwd") == _json(plain, "transport/auth/usrpwd")
    for k in ("scouting/multicast/enabled", "scouting/gossip/enabled", "timestamping/enabled"):
        assert tls.get_json(k) == plain.get_json(k)


@pytest.mark.parametrize("role", ROLES)
def test_the_role_files_log_in_and_make_config_keeps_them(role):
    path = str(ZENOH / f"{role}.json5")
    conf = zenoh.Config.from_file(path)
    assert _json(conf, "mode") == "client" and _json(conf, "connect/endpoints") == ["tcp/zenoh-router.summit:7447"]
    assert _json(conf, "scouting/multicast/enabled") is False and _json(conf, "scouting/gossip/enabled") is False
    assert role_user(role) == f"lowfc-{role}"
    assert _json(conf, "transport/link/tls/connect_certificate") == f"{INSTALLED}tls/{role}.pem"
    # LOWFC_ZENOH_CONNECT / --connect replace the file's router; an empty setting keeps it; the login stays
    over = make_config(listen=[], connect=["tcp/127.0.0.1:1"], config_file=path)
    assert _json(over, "connect/endpoints") == ["tcp/127.0.0.1:1"] and _json(over, "listen/endpoints") == []
    kept = make_config(listen=[], connect=[], config_file=path)
    assert _json(kept, "connect/endpoints") == ["tcp/zenoh-router.summit:7447"]
    for c in (over, kept):
        assert _json(c, "mode") == "client" and _json(c, "scouting/multicast/enabled") is False
        assert _json(c, "transport/auth/usrpwd") == _json(conf, "transport/auth/usrpwd")


def test_the_containers_mount_the_logins():
    import yaml

    services = yaml.safe_load((ZENOH.parent / "compose.yaml").read_text())["services"]
    for name, svc in services.items():
        assert any(v.endswith(":/etc/lowfc/zenoh:ro") for v in svc["volumes"]), name  # the site's files, read-only
    assert services["router"]["command"] == ["router", "--config", INSTALLED + "router.json5"]
    assert services["serve"]["environment"]["LOWFC_ZENOH_CONFIG"] == INSTALLED + "daemon.json5"
    assert services["serve"]["ports"] == ["127.0.0.1:8000:8000"]  # the control plane on the host's loopback
    text = (ZENOH.parent / "Containerfile").read_text()
    assert "COPY deploy/zenoh/*.json5 deploy/zenoh/users.txt.example /etc/lowfc/zenoh/" in text
    assert "users.txt " not in text.replace("users.txt.example", "")  # no dictionary in the image


@pytest.mark.parametrize("dictionary,why", [(None, "No such file"), ("# the users\nlowfc-daemon:pw\n", "invalid format")])
def test_the_router_does_not_start_without_its_dictionary(tmp_path, dictionary, why):
    """No users.txt (the image as built), or one with a comment line: `lowfc router` exits 2, nothing listens."""
    users = tmp_path / "users.txt"
    if dictionary is not None:
        users.write_text(dictionary)
    config = tmp_path / "router.json5"
    config.write_text((ZENOH / "router.json5").read_text().replace(INSTALLED + "users.txt", str(users)))
    out = subprocess.run([exe(), "router", "--config", str(config), "--listen", free_endpoint()], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 2 and "listening" not in out.stdout and why in out.stderr, (out.stdout, out.stderr)


# -- a running router ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The shipped files installed in a temporary /etc/lowfc/zenoh: (folder, {user: password})."""
    etc = tmp_path_factory.mktemp("etc") / "zenoh"
    return etc, install_zenoh(etc)


@pytest.fixture(scope="module")
def router(installed):
    """``lowfc router`` with the installed router.json5, in its own process, on a free loopback port."""
    endpoint = free_endpoint()
    with running_router(installed[0] / "router.json5", endpoint):
        yield endpoint


@pytest.fixture()
def open_session(installed):
    """open_session(role, endpoint): a zenoh session from the installed role file; all closed at the end."""
    sessions = []

    def _open(role, endpoint, **insert):
        conf = make_config(listen=[], connect=[endpoint], config_file=str(installed[0] / f"{role}.json5"))
        for k, v in insert.items():
            conf.insert_json5(k.replace("__", "/"), json.dumps(v))
        s = zenoh.open(conf)
        sessions.append(s)
        return s

    yield _open
    for s in sessions:
        s.close()


def _subscribe(session, key):
    got = []
    session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got


def _until_received(put, got, payload, timeout=10.0):
    """Put ``payload`` until it arrives (subscriptions take a moment to reach the router)."""
    return wait_for(lambda: put(payload) or payload in got, timeout=timeout, step=0.1)


def _put_all(foreign, key, tag) -> set[bytes]:
    """Every way a foreign session sends: a plain put (sent to the router whatever the session knows of
    subscribers) and a loop publisher; each returns without error. Returns the payloads sent."""
    sent = set()
    for name, s in foreign.items():
        payload = f"{tag}-{name}-put".encode()
        assert s.put(key, payload) is None
        sent.add(payload)
    pubs = {name: declare_loop_publisher(s, key) for name, s in foreign.items()}
    time.sleep(0.5)  # a publisher learns of the subscribers the router lets it see
    for name, pub in pubs.items():
        payload = f"{tag}-{name}-pub".encode()
        assert pub.put(payload) is None
        sent.add(payload)
        pub.undeclare()
    return sent


def test_the_daemon_moves_the_dm_and_nobody_else_does(router, open_session):
    """(a) the daemon's commands reach the RTC; (b) the RTC's and the watcher's are dropped by the router,
    silently (no error), while the daemon's, before and after them, arrive."""
    key = "lowfc/acl1/dm/command"
    got = _subscribe(open_session("rtc", router), key)
    daemon = open_session("daemon", router)
    pub = declare_loop_publisher(daemon, key)
    assert _until_received(pub.put, got, b"daemon-1")  # (a), and the positive control of (b)
    foreign = {"rtc": open_session("rtc", router), "watch": open_session("watch", router)}
    sent = _put_all(foreign, key, "foreign")
    assert _until_received(lambda p: daemon.put(key, p), got, b"daemon-2")  # plain puts of the daemon arrive too
    time.sleep(0.5)
    assert set(got) == {b"daemon-1", b"daemon-2"} and not sent & set(got), got
    # the refused sessions are alive: their allowed traffic still flows (the RTC's frames reach the daemon)
    frames = _subscribe(daemon, "lowfc/acl1/camera/frame")
    assert _until_received(lambda p: foreign["rtc"].put("lowfc/acl1/camera/frame", p), frames, b"frame")


def test_without_the_acl_the_same_foreign_commands_would_arrive(installed, open_session, tmp_path):
    """The control of the test above: the router with access control switched off (the login still required)
    delivers exactly those foreign puts, so their absence above is the ACL's doing."""
    text = (installed[0] / "router.json5").read_text()
    assert text.count("enabled: true,") == 1
    (tmp_path / "open.json5").write_text(text.replace("enabled: true,", "enabled: false,"))
    endpoint = free_endpoint()
    with running_router(tmp_path / "open.json5", endpoint):
        key = "lowfc/acl2/dm/command"
        got = _subscribe(open_session("rtc", endpoint), key)
        daemon = open_session("daemon", endpoint)
        assert _until_received(lambda p: daemon.put(key, p), got, b"daemon-1")
        foreign = {"rtc": open_session("rtc", endpoint), "watch": open_session("watch", endpoint)}
        sent = _put_all(foreign, key, "foreign")
        assert len(sent) == 4 and wait_for(lambda: sent <= set(got), timeout=5), got
        assert set(got) == sent | {b"daemon-1"}


def test_no_session_without_valid_credentials(router, installed, open_session):
    """(c) a wrong password, an unknown user, no password, no login at all: the client session is refused
    while it opens (zenoh.ZError); a peer that tries opens alone, with no router, and reaches nobody."""
    users = installed[1]
    assert open_session("daemon", router).info.routers_zid()  # the right password gets in
    bad = {"wrong password": {"transport__auth__usrpwd__password": users["lowfc-daemon"] + "x"},
           "another user's password": {"transport__auth__usrpwd__password": users["lowfc-rtc"]},
           "unknown user": {"transport__auth__usrpwd__user": "lowfc-root"},
           "no password": {"transport__auth__usrpwd__password": None},
           "no login": {"transport__auth__usrpwd": {"user": None, "password": None}}}
    for why, insert in bad.items():
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            open_session("daemon", router, **insert)
            pytest.fail(f"{why}: the session opened")
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(make_config(listen=[], connect=[router]))  # lowfc's plain client, as before the login
    got = _subscribe(open_session("rtc", router), "lowfc/acl3/dm/command")
    peer = zenoh.open(make_config(listen=[], connect=[router], mode="peer"))
    try:
        time.sleep(1.0)
        assert peer.info.routers_zid() == [] and peer.info.peers_zid() == []
        peer.put("lowfc/acl3/dm/command", b"peer")
        time.sleep(0.5)
        assert got == []
    finally:
        peer.close()


def test_frames_reach_the_daemon_and_the_watcher_only_reads(router, open_session):
    """(d) the RTC's frames reach the daemon; the watcher reads the daemon's telemetry; the watcher's frames
    and the RTC's telemetry are dropped."""
    daemon, rtc, watch = open_session("daemon", router), open_session("rtc", router), open_session("watch", router)
    frames = _subscribe(daemon, "lowfc/acl4/camera/frame")
    telemetry = _subscribe(watch, "lowfc/acl4/telemetry")
    everything = _subscribe(open_session("watch", router), "lowfc/**")
    fpub = declare_loop_publisher(rtc, "lowfc/acl4/camera/frame", block=False)
    assert _until_received(fpub.put, frames, b"rtc-frame-1")
    tpub = daemon.declare_publisher("lowfc/acl4/telemetry")
    assert _until_received(tpub.put, telemetry, b"telemetry-1")
    sent = _put_all({"watch": watch}, "lowfc/acl4/camera/frame", "frame")
    sent |= _put_all({"rtc": rtc}, "lowfc/acl4/telemetry", "telemetry")
    assert _until_received(fpub.put, frames, b"rtc-frame-2") and _until_received(tpub.put, telemetry, b"telemetry-2")
    time.sleep(0.5)
    assert set(frames) == {b"rtc-frame-1", b"rtc-frame-2"}, frames
    assert set(telemetry) == {b"telemetry-1", b"telemetry-2"}, telemetry
    assert {b"rtc-frame-2", b"telemetry-2"} <= set(everything)  # lowfc/** reads the lot
    assert not sent & set(everything), everything


def test_only_the_daemon_answers_status_and_is_alive(router, open_session):
    """A queryable or a liveliness token of the RTC or the watcher never reaches the others."""
    daemon = open_session("daemon", router)
    daemon.declare_queryable("lowfc/acl5/status", lambda q: q.reply(q.key_expr, b"daemon"))
    tokens = [daemon.liveliness().declare_token("lowfc/acl5/alive/daemon")]  # a token lives as long as its object
    for role in ("rtc", "watch"):
        s = open_session(role, router)
        s.declare_queryable("lowfc/acl5/status", lambda q, role=role: q.reply(q.key_expr, role.encode()))
        s.declare_queryable("lowfc/fake/status", lambda q, role=role: q.reply(q.key_expr, role.encode()))
        tokens.append(s.liveliness().declare_token(f"lowfc/{role}/alive/daemon"))
    time.sleep(0.5)
    for role in ("rtc", "watch"):
        s = open_session(role, router)
        replies = [r.ok.payload.to_bytes() for r in s.get("lowfc/*/status", timeout=3) if r.ok is not None]
        assert replies == [b"daemon"], (role, replies)
        alive = [str(r.ok.key_expr) for r in s.liveliness().get("lowfc/*/alive/daemon", timeout=3) if r.ok is not None]
        assert alive == ["lowfc/acl5/alive/daemon"], (role, alive)
    assert len(tokens) == 3


def test_a_closed_loop_through_the_acl_router(router, installed):
    """(e) a daemon logged in as lowfc-daemon and a simulator logged in as lowfc-rtc close the loop through the
    ACL'd router; a recorder logged in as lowfc-watch (what `lowfc record` runs) gets the status and the lot."""
    etc = installed[0]
    conf = lambda role: make_config(listen=[], connect=[router], config_file=str(etc / f"{role}.json5"))  # noqa: E731
    cfg = apply_overrides(get_preset("keck-nirc2-k"), SMALL)
    daemon = build_daemon("acl6", Instrument(cfg), conf("daemon"))
    sim_inst = Instrument(cfg, seed=3)
    sim_inst.set_aberration(sim_inst.random_aberration(0.3, np.random.default_rng(4)))
    sim = Simulator(sim_inst, "acl6", conf("rtc"), rate_hz=40)
    with daemon, sim:
        start = sim.residual_rms_rad
        assert wait_for(lambda: daemon.pipeline.frames_in >= 3, timeout=20)
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        rec = Recorder("acl6", conf("watch"), status_timeout_s=5)
        with rec:
            assert wait_for(lambda: sim.commands_received >= 8, timeout=30), sim.commands_received
            assert wait_for(lambda: sim.residual_rms_rad < 0.5 * start, timeout=30), (start, sim.residual_rms_rad)
            assert wait_for(lambda: len(rec.record().commands) >= 2 and len(rec.record().telemetry) >= 2, timeout=10)
        record = rec.record()
        assert record.status["instrument"] == "acl6" and record.status["state"] in ("open", "closed")
        assert len(record.frames) >= 2 and rec.bad_messages == 0
        st = daemon.status()
        assert st["rejected"] == {} and st["commands_out"] >= 8


# -- TLS ----------------------------------------------------------------------------------------------------

def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _certificates(tls_dir):
    """The site CA, the router's certificate (for 127.0.0.1) and one client certificate a role (common name: its
    user), as deploy/README.md makes them."""
    tls_dir.mkdir(exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=lowfc test CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=tls_dir)
    names = {"router": ("zenoh-router", "extendedKeyUsage=serverAuth\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n")}
    names.update({role: (f"lowfc-{role}", "extendedKeyUsage=clientAuth\n") for role in ROLES})
    for name, (cn, ext) in names.items():
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}", cwd=tls_dir)
        (tls_dir / f"{name}.ext").write_text("basicConstraints=CA:FALSE\n" + ext)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=tls_dir)
    # a daemon certificate that no one signed: the right common name, the wrong issuer
    _openssl("req", "-x509", *ec, "-keyout", "rogue.key", "-out", "rogue.pem", "-days", "2",
             "-subj", "/CN=lowfc-daemon", "-addext", "extendedKeyUsage=clientAuth", cwd=tls_dir)
    for p in tls_dir.glob("*.key"):
        p.chmod(0o600)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make the certificates")
def test_the_tls_variant_needs_a_certificate_and_the_password(installed, open_session):
    etc = installed[0]
    _certificates(etc / "tls")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with running_router(etc / "router-tls.json5", endpoint):
        key = "lowfc/acl7/dm/command"
        got = _subscribe(open_session("rtc", endpoint), key)
        daemon = open_session("daemon", endpoint)
        assert _until_received(lambda p: daemon.put(key, p), got, b"daemon-1")
        # the RTC's password with the daemon's certificate: it gets in, but is no subject: all it sends is dropped
        mixed = open_session("rtc", endpoint, transport__link__tls__connect_certificate=str(etc / "tls/daemon.pem"),
                             transport__link__tls__connect_private_key=str(etc / "tls/daemon.key"))
        sent = _put_all({"mixed": mixed}, key, "mixed")
        assert _until_received(lambda p: daemon.put(key, p), got, b"daemon-2")
        time.sleep(0.5)
        assert set(got) == {b"daemon-1", b"daemon-2"} and not sent & set(got), got
        refused = {"no client certificate": {"transport__link__tls__connect_certificate": None,
                                             "transport__link__tls__connect_private_key": None},
                   "a self-signed daemon certificate": {
                       "transport__link__tls__connect_certificate": str(etc / "tls/rogue.pem"),
                       "transport__link__tls__connect_private_key": str(etc / "tls/rogue.key")},
                   "the daemon's certificate, a wrong password": {"transport__auth__usrpwd__password": "x"},
                   "plain tcp": {"connect__endpoints": [endpoint.replace("tls/", "tcp/")]}}
        for why, insert in refused.items():
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                open_session("daemon", endpoint, **insert)
                pytest.fail(f"{why}: the session opened")
