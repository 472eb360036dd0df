"""Tokyo Drift in the running service: model loading over REST, refusals, the loop over real Zenoh."""

import json
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lowfc.simulator import Simulator
from lowfc.api import create_app
from lowfc.config import Settings
from lowfc.daemon.zenoh_config import make_config
from lowfc.optics.instrument import Instrument
from tests.net import free_endpoint, wait_for

from .conftest import tiny_config

AUTH = {"Authorization": "Bearer tok"}


@pytest.fixture()
def service_settings(tmp_path, tiny_model):
    models = tmp_path / "models"
    models.mkdir()
    shutil.copytree(tiny_model, models / "tiny-vortex")
    broken = shutil.copytree(tiny_model, models / "broken")
    (broken / "weights.safetensors").write_bytes(b"\0" * 64)
    wrong = shutil.copytree(tiny_model, models / "other-preset")
    for d, changes in ((broken, {}), (wrong, {"preset": "subaru-vampires-vvc"})):
        card = json.loads((d / "card.json").read_text())  # each card its own name: a wrong install would show
        card.update(name=d.name, **changes)
        (d / "card.json").write_text(json.dumps(card))
    inst_file = tmp_path / "tiny-vortex.json"
    inst_file.write_text(tiny_config().model_dump_json())
    endpoint = free_endpoint()
    return Settings(instrument="tdtest", preset=str(inst_file), zenoh_listen=[endpoint], models_dir=models,
                    state_file=tmp_path / "state.json", api_token="tok", cache_dir=tmp_path / "cache"), endpoint


def switched(c, algorithm: str, timeout: float = 120) -> dict:
    """PUT /estimator for one built on request: answered at once (202, status.building), then switched to."""
    r = c.put("/estimator", json={"algorithm": algorithm}, headers=AUTH)
    if r.status_code == 202:
        assert r.json()["building"]["algorithm"] == algorithm and r.json()["building"]["state"] == "building"
        assert wait_for(lambda: c.get("/status").json()["algorithm"] == algorithm, timeout=timeout, step=0.1), \
            c.get("/status").json()["building"]
    else:
        assert r.status_code == 200, r.text
    st = c.get("/status").json()
    assert st["algorithm"] == algorithm and st["building"] is None
    return st


def test_a_vortex_service_starts_on_the_model_that_fits_and_refuses_bad_ones(service_settings):
    settings, _ = service_settings
    with TestClient(create_app(settings)) as c:
        st = c.get("/status").json()
        assert st["algorithm"] == "td" and st["model"] == "tiny-vortex" and st["algorithms"] == ["hybrid", "model", "td"]
        names = {m["name"]: m for m in c.get("/models").json()["models"]}
        assert set(names) == {"tiny-vortex", "broken", "other-preset"} and names["tiny-vortex"]["frame_shape"] == [32, 32]
        r = c.post("/models/load", json={"name": "broken"}, headers=AUTH)
        assert r.status_code == 409 and "sha256" in r.json()["detail"] and "unchanged" in r.json()["detail"]
        r = c.put("/estimator", json={"algorithm": "td", "model": "other-preset"}, headers=AUTH)
        assert r.status_code == 409 and "preset" in r.json()["detail"]
        assert c.post("/models/load", json={"name": "missing"}, headers=AUTH).status_code == 404
        assert c.post("/models/load", json={"name": "tiny-vortex"}).status_code == 401
        st = c.get("/status").json()
        assert st["model"] == "tiny-vortex" and st["algorithm"] == "td"  # the running estimator is kept
        r = c.post("/models/load", json={"name": "tiny-vortex"}, headers=AUTH)
        assert r.status_code == 200 and r.json()["model"] == "tiny-vortex"
    assert json.loads(settings.state_file.read_text())["model"] == "tiny-vortex"


@pytest.mark.parametrize("precision", ["fp32", "int8"])
def test_td_runs_the_loop_over_zenoh(service_settings, precision):
    """Frames in, TD estimates and commands out through real Zenoh (the tiny model does not converge), with the
    graph of LOWFC_TD_PRECISION."""
    settings, endpoint = service_settings
    settings = settings.model_copy(update={"td_precision": precision})
    inst = Instrument(tiny_config(), seed=3)
    inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(3)))
    with TestClient(create_app(settings)) as c:
        assert c.get("/status").json()["td_precision"] == precision
        assert c.get("/status").json()["td_views"] == "single"  # the tiny card lists no symmetries to average over
        assert c.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
        sim = Simulator(inst, "tdtest", make_config(listen=[], connect=[endpoint]), rate_hz=40.0)
        with sim:
            assert wait_for(lambda: c.get("/status").json()["commands_out"] >= 6, timeout=30)
        st = c.get("/status").json()
        assert st["rejected"] == {} and st["last_estimate"]["coefficients_rad"] is not None
        assert sim.commands_received >= 6 and st["algorithm"] == "td"
        assert np.linalg.norm(inst.dm_command_rad) > 0  # the simulated DM moved


def test_model_and_hybrid_over_rest_close_the_loop_over_zenoh(service_settings):
    """'model' is built when first selected and corrects a vortex over real Zenoh; 'hybrid' pairs it with the
    loaded TD model; both survive a restart through the state file."""
    settings, endpoint = service_settings
    inst = Instrument(tiny_config(), seed=4)
    inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(4)))
    with TestClient(create_app(settings)) as c:
        r = c.put("/estimator", json={"algorithm": "model", "model": "tiny-vortex"}, headers=AUTH)
        assert r.status_code == 422 and any("'td' or 'hybrid'" in e["msg"] for e in r.json()["detail"])
        st = switched(c, "model")
        assert "model" in st["algorithms"]
        assert c.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
        sim = Simulator(inst, "tdtest", make_config(listen=[], connect=[endpoint]), rate_hz=40.0)
        with sim:
            assert wait_for(lambda: inst.residual_rms_rad < 0.05, timeout=60), inst.residual_rms_rad
        st = c.get("/status").json()
        assert st["rejected"] == {} and st["last_estimate"]["residual_rms_rad"] < 0.1
        assert c.post("/models/load", json={"name": "tiny-vortex"}, headers=AUTH).status_code == 200
        st = switched(c, "hybrid")
        assert st["model"] == "tiny-vortex"
    assert json.loads(settings.state_file.read_text())["algorithm"] == "hybrid"
    with TestClient(create_app(settings)) as c:
        st = c.get("/status").json()
        assert st["algorithm"] == "hybrid" and {"td", "hybrid"} <= set(st["algorithms"])


def test_the_hybrid_needs_a_td_model(tmp_path):
    """On a Lyot instrument with no model loaded, 'hybrid' is refused with the reason; 'model' works."""
    settings = Settings(instrument="nomodel", preset=str(_small_lyot(tmp_path)), zenoh_listen=[free_endpoint()],
                        models_dir=tmp_path / "models", state_file=tmp_path / "state.json", api_token="tok")
    with TestClient(create_app(settings)) as c:
        r = c.put("/estimator", json={"algorithm": "hybrid"}, headers=AUTH)
        assert r.status_code == 409 and "Tokyo Drift model" in r.json()["detail"]
        st = c.get("/status").json()
        assert st["algorithm"] == "2f2f" and st["algorithms"] == ["2f2f", "model"]  # no hybrid without a model
        switched(c, "model")


def _small_lyot(tmp_path):
    from lowfc.files import apply_overrides
    from lowfc.optics.presets import get_preset

    path = tmp_path / "small-lyot.json"
    path.write_text(apply_overrides(get_preset("keck-nirc2-k"), ["pupil_px=64", "detector.num_px=32"]).model_dump_json())
    return path


@pytest.mark.parametrize("views", ["group", "single"])
def test_the_shipped_model_runs_the_nirc2_loop_over_zenoh_with_the_views_asked_for(tmp_path, views):
    """The shipped model in the service on its own instrument: four symmetry views by default
    (LOWFC_TD_VIEWS=group), the pair alone with single; frames in and commands out over real Zenoh."""
    from pathlib import Path

    from lowfc.learning.model_dir import load_card, trained_instrument

    endpoint = free_endpoint()
    settings = Settings(instrument="nirc2td", preset="keck-nirc2-lp-vortex", zenoh_listen=[endpoint],
                        models_dir=Path("models"), model="nirc2-vortex-20", state_file=tmp_path / "state.json",
                        api_token="tok", td_views=views)
    inst = Instrument(trained_instrument(load_card("models/nirc2-vortex-20")), seed=4)
    inst.set_aberration(inst.random_aberration(0.4, np.random.default_rng(4)))
    with TestClient(create_app(settings)) as c:
        st = c.get("/status").json()
        assert st["model"] == "nirc2-vortex-20" and st["td_views"] == views and st["algorithm"] == "td"
        assert c.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
        sim = Simulator(inst, "nirc2td", make_config(listen=[], connect=[endpoint]), rate_hz=20.0)
        with sim:
            assert wait_for(lambda: c.get("/status").json()["commands_out"] >= 8, timeout=60)
        st = c.get("/status").json()
        assert st["rejected"] == {} and len(st["last_estimate"]["coefficients_rad"]) == 20
    assert inst.residual_rms_rad < 0.2  # from 0.4 rad: the loop corrects (gain 0.5, a probe first)


def test_a_model_build_answers_at_once_and_the_next_start_takes_the_cached_operator(service_settings, monkeypatch):
    """PUT /estimator model answers before the fit is built (202, status.building, an event), the loop runs the
    previous estimator meanwhile; the field operator is kept in the cache, keyed by the instrument, and the next
    service's build takes it instead of building again."""
    from lowfc.estimators import model_based

    settings, _ = service_settings
    builds, real = [], model_based.build_field_operator

    def counted(*a, **k):
        builds.append(a[0].config_id)
        return real(*a, **k)

    monkeypatch.setattr(model_based, "build_field_operator", counted)
    with TestClient(create_app(settings)) as c:
        r = c.put("/estimator", json={"algorithm": "model"}, headers=AUTH)
        assert r.status_code == 202 and r.json()["algorithm"] == "td"  # still TD while it builds
        assert "the loop runs td meanwhile" in r.json()["building"]["message"]
        again = c.put("/estimator", json={"algorithm": "model"}, headers=AUTH)  # the same build, not a second
        assert again.status_code in (200, 202)
        if again.status_code == 202:
            other = c.put("/estimator", json={"algorithm": "hybrid"}, headers=AUTH)
            assert other.status_code == 409 and "model is being built" in other.json()["detail"]
        assert wait_for(lambda: c.get("/status").json()["algorithm"] == "model", timeout=120, step=0.1)
    assert len(builds) == 1
    assert len(list((settings.cache_dir / "model-based").glob("*.npz"))) == 1
    with TestClient(create_app(settings)) as c:  # the saved algorithm is built at start: from the cache
        assert c.get("/status").json()["algorithm"] == "model"
    assert len(builds) == 1
    # a damaged cache file is not trusted: it is built again
    (f,) = (settings.cache_dir / "model-based").glob("*.npz")
    f.write_bytes(f.read_bytes()[:-100])
    with TestClient(create_app(settings)) as c:
        assert c.get("/status").json()["algorithm"] == "model"
    assert len(builds) == 2


def test_a_failed_build_is_said_and_the_loop_runs_on(service_settings, monkeypatch):
    from lowfc.estimators import model_based

    settings, _ = service_settings

    def broken(*a, **k):
        raise ValueError("no memory for the operator")

    monkeypatch.setattr(model_based, "build_field_operator", broken)
    with TestClient(create_app(settings)) as c:
        assert c.put("/estimator", json={"algorithm": "model"}, headers=AUTH).status_code == 202
        assert wait_for(lambda: (c.get("/status").json()["building"] or {}).get("state") == "failed", timeout=30)
        st = c.get("/status").json()
        assert st["algorithm"] == "td" and "no memory for the operator" in st["building"]["message"]
        st = c.put("/estimator", json={"algorithm": "td"}, headers=AUTH).json()  # the operator moves on
        assert st["building"] is None and st["algorithm"] == "td"
        monkeypatch.undo()
        switched(c, "model")  # asked again, it is built again
