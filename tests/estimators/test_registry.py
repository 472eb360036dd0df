"""One registry names the estimators: one registered in one place is offered by the API, the CLI and the bench."""

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from lowfc.api import create_app
from lowfc.cli import app
from lowfc.config import Settings
from lowfc.estimators import Estimator, EstimatorSpec, ModalEstimate, make_estimator, registry
from tests.net import free_endpoint


class Zero(Estimator):
    """Says the residual is zero: the least estimator there is."""

    name = "zero"

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None):
        self.check_inputs(frame, previous, dm_change_rad)
        return ModalEstimate(np.zeros(self.num_modes), 1.0, True, self.name)


@pytest.fixture()
def zero():
    spec = registry.register(EstimatorSpec(
        "zero", "says the residual is zero", coronagraphs=("lyot",),
        build=lambda inst, td=None, **options: Zero(inst.frame_shape, inst.num_modes, inst.first_noll)))
    yield spec
    registry.unregister("zero")


def test_the_shipped_registry():
    assert registry.names() == ("ff", "2f2f", "td", "model", "hybrid")
    assert registry.at_start("none") == ["ff", "2f2f"] and registry.at_start("lyot") == ["2f2f"]
    assert registry.at_start("vortex") == [] and registry.on_request() == ("model", "hybrid")
    assert registry.selectable(["2f2f"], "lyot") == ["2f2f", "model"]
    assert registry.selectable(["td"], "vortex") == ["hybrid", "model", "td"]
    with pytest.raises(ValueError, match="unknown algorithm 'x'; one of ff, 2f2f, td, model, hybrid"):
        registry.spec("x")
    with pytest.raises(ValueError, match="registered already"):
        registry.register(EstimatorSpec("ff", "again", build=lambda inst, **o: None))
    with pytest.raises(ValueError, match="loaded from a model directory"):
        make_estimator("td", None)


def test_an_estimator_registered_in_one_place_is_offered_everywhere(zero, tmp_path):
    settings = Settings(instrument="reg", zenoh_listen=[free_endpoint()], state_file=tmp_path / "state.json",
                        models_dir=tmp_path / "models", api_token="t")
    auth = {"Authorization": "Bearer t"}
    with TestClient(create_app(settings)) as c:  # keck-nirc2-k, a classical Lyot: built at start
        assert "zero" in c.get("/status").json()["algorithms"]
        r = c.put("/estimator", json={"algorithm": "zero"}, headers=auth)
        assert r.status_code == 200 and r.json()["algorithm"] == "zero"
        r = c.put("/estimator", json={"algorithm": "nothing"}, headers=auth)
        assert r.status_code == 422 and "zero" in r.json()["detail"][0]["msg"]
    runner = CliRunner()
    out = tmp_path / "estimators.json"
    res = runner.invoke(app, ["bench", "estimators", "--algorithms", "zero", "--frames", "64", "--repeats", "20",
                              "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert [r["algorithm"] for r in json.loads(out.read_text())["rows"]] == ["zero"]
    out = tmp_path / "pipeline.json"
    res = runner.invoke(app, ["bench", "pipeline", "--algorithms", "zero", "--repeats", "100", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert {r["algorithm"] for r in json.loads(out.read_text())["rows"]} == {"zero"}
    res = runner.invoke(app, ["bench", "pipeline", "--algorithms", "nothing"])
    assert res.exit_code == 2 and "choose from ff, 2f2f, zero" in res.output
