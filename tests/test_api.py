"""The REST control plane with its lifespan running the real daemon (Zenoh on loopback)."""


import pytest
from fastapi.testclient import TestClient

from lowfc.api import create_app
from lowfc.config import Settings
from tests.net import free_endpoint




@pytest.fixture()
def settings(tmp_path):
    return Settings(instrument="api", zenoh_listen=[free_endpoint()], state_file=tmp_path / "state.json",
                    models_dir=tmp_path / "models", api_token="s3cret")


AUTH = {"Authorization": "Bearer s3cret"}


def test_status_and_health(settings):
    with TestClient(create_app(settings)) as c:
        health = c.get("/health").json()
        assert health["status"] == "ok" and health["ok"] and health["loop_heartbeat_age_s"] < 1.0
        st = c.get("/status").json()
        assert st["state"] == "open" and st["algorithm"] == "2f2f" and st["modes"]["count"] == 20
        assert st["frame_shape"] == [64, 64] and "uint16" in st["dtypes"] and st["rejected"] == {}
        assert c.get("/openapi.json").json()["info"]["title"] == "lowfc control plane"


def test_mutations_need_the_token(settings):
    with TestClient(create_app(settings)) as c:
        r = c.put("/loop", json={"state": "closed"})
        assert r.status_code == 401 and "Bearer" in r.json()["detail"]
        r = c.put("/loop", json={"state": "closed"}, headers={"Authorization": "Bearer nope"})
        assert r.status_code == 403
        assert c.get("/status").json()["state"] == "open"
        assert c.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
        assert c.put("/loop", json={"state": "paused"}, headers=AUTH).json()["state"] == "paused"


@pytest.mark.parametrize("path,body,field", [
    ("/loop", {"state": "shut"}, "state"),
    ("/gains", {"gain": 1.5}, "gain"),
    ("/gains", {"gain": 0.5, "leak": 0}, "leak"),
    ("/averaging", {"frames_per_estimate": 0}, "frames_per_estimate"),
    ("/averaging", {"frames_per_estimate": 2.5}, "frames_per_estimate"),
    ("/estimator", {"algorithm": "magic"}, "algorithm"),
    ("/models/load", {"name": "../etc"}, "name"),
])
def test_bad_bodies_get_422_naming_the_field(settings, path, body, field):
    with TestClient(create_app(settings)) as c:
        method = c.post if path.endswith("load") else c.put
        r = method(path, json=body, headers=AUTH)
        assert r.status_code == 422
        assert any(field in err["loc"] for err in r.json()["detail"]), r.json()


def test_gains_and_algorithm_persist_across_a_restart(settings):
    with TestClient(create_app(settings)) as c:
        assert c.put("/gains", json={"gain": 0.3, "leak": 0.99}, headers=AUTH).json()["gain"] == 0.3
        assert c.put("/gains", json={"first_step_gain": 0.15}, headers=AUTH).json()["leak"] == 0.99
        assert c.put("/averaging", json={"frames_per_estimate": 4}, headers=AUTH).json()["frames_per_estimate"] == 4
        assert c.put("/loop", json={"state": "closed"}, headers=AUTH).status_code == 200
        r = c.put("/estimator", json={"algorithm": "ff"}, headers=AUTH)
        assert r.status_code == 409 and "lyot" in r.json()["detail"]
        r = c.put("/estimator", json={"algorithm": "td"}, headers=AUTH)
        assert r.status_code == 409 and "Tokyo Drift" in r.json()["detail"]
    with TestClient(create_app(settings)) as c:
        st = c.get("/status").json()
        assert (st["gain"], st["leak"], st["first_step_gain"], st["state"]) == (0.3, 0.99, 0.15, "open")  # opens
        assert st["frames_per_estimate"] == 4
        assert st["last_opened"] is None  # it starts open: it never opened


def test_reset_and_models(settings):
    with TestClient(create_app(settings)) as c:
        st = c.post("/loop/reset", headers=AUTH).json()
        assert st["commands_out"] == 1
        assert c.get("/models").json() == {"models": [], "models_dir": str(settings.models_dir)}
        r = c.post("/models/load", json={"name": "nirc2-vortex-20"}, headers=AUTH)
        assert r.status_code == 404 and "no model" in r.json()["detail"]


def test_a_broken_state_file_does_not_stop_the_service(settings):
    settings.state_file.write_text("{not json")
    with TestClient(create_app(settings)) as c:
        assert c.get("/status").json()["gain"] == 0.5


def test_the_dashboard_is_served_with_nothing_from_outside(settings):
    from lowfc.api.app import STATIC

    with TestClient(create_app(settings)) as c:
        r = c.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "/static/dashboard.js" in r.text
        for name in ("dashboard.js", "dashboard.css"):
            assert c.get(f"/static/{name}").status_code == 200
    for f in STATIC.iterdir():  # no script, style or font fetched from the network at run time
        text = f.read_text()
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, f.name


def test_frame_documents_are_8_bit_log_contrast():
    import base64

    import numpy as np

    from lowfc.daemon.daemon import frame_document

    power = np.full((64, 64), 1e-6)
    power[32, 32] = 1e-2
    doc = frame_document(power, 7, peak=1e-2)
    assert doc["shape"] == [64, 64] and doc["frame_id"] == 7 and doc["units"] == "log10 contrast"
    assert doc["log10_max"] == 0.0 and doc["log10_min"] == -4.0
    b = np.frombuffer(base64.b64decode(doc["data"]), np.uint8).reshape(64, 64)
    assert b[32, 32] == 255 and b[0, 0] == 0
    big = frame_document(np.ones((256, 256)), 1, peak=None)
    assert big["shape"] == [128, 128] and big["units"] == "log10 of the frame maximum"


def test_health_answers_503_while_the_loop_thread_is_stuck(settings):
    from tests.net import wait_for

    settings = settings.model_copy(update={"heartbeat_timeout_s": 0.5})
    with TestClient(create_app(settings)) as c:
        daemon = c.app.state.service.daemon
        assert c.get("/health").status_code == 200
        with daemon.lock:  # the loop thread blocks on it (its idle watchdog takes it every 0.2 s)
            assert wait_for(lambda: c.get("/health").status_code == 503, timeout=5)
            doc = c.get("/health").json()
            assert doc["status"] == "loop-stuck" and not doc["ok"] and doc["loop_heartbeat_age_s"] > 0.5
        assert wait_for(lambda: c.get("/health").status_code == 200, timeout=5)
        schema = c.get("/openapi.json").json()["paths"]["/health"]["get"]["responses"]
        assert {"200", "503"} <= set(schema)


def test_the_state_file_keeps_the_dm_offset_and_a_bad_one_is_ignored(settings):
    import json

    import numpy as np

    with TestClient(create_app(settings)) as c:
        svc = c.app.state.service
        with svc.daemon.lock:
            svc.pipeline.restore(np.full(20, 0.01), "run-a", 7)
        svc.save_state()
    saved = json.loads(settings.state_file.read_text())["dm"]
    assert saved["epoch"] == "run-a" and saved["command_id"] == 7 and np.allclose(saved["command_rad"], 0.01)
    assert saved["basis"] == "zernike-noll" and saved["first_noll"] == 2
    with TestClient(create_app(settings)) as c:  # a restart takes it over (not published)
        assert np.allclose(c.app.state.service.pipeline.command_rad, 0.01)
        assert c.get("/status").json()["commands_out"] == 0
    doc = json.loads(settings.state_file.read_text())
    doc["dm"]["command_rad"] = [float("nan")] * 20
    settings.state_file.write_text(json.dumps(doc))
    with TestClient(create_app(settings)) as c:  # an unusable offset: zero, and an event says why
        assert not np.any(c.app.state.service.pipeline.command_rad)
    doc["dm"]["command_rad"], doc["dm"]["basis"] = [0.01] * 20, "disk-harmonics"  # another DM's modes
    settings.state_file.write_text(json.dumps(doc))
    with TestClient(create_app(settings)) as c:
        svc = c.app.state.service
        assert not np.any(svc.pipeline.command_rad)
        assert any("'disk-harmonics' modes, this instrument's are zernike-noll" in e.message for e in svc._start_events)
