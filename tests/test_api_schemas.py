"""The control plane's documents are typed: /openapi.json gives their schemas, and what the loop
says is what the schema declares, field for field (a field added on one side only fails here)."""

from dataclasses import fields

import pytest
from fastapi.testclient import TestClient

from lowfc.api import create_app
from lowfc.config import Settings
from lowfc.control.limits import LoopLimits
from lowfc.schemas import Health, ModelList, Status
from tests.net import free_endpoint


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("schemas")
    settings = Settings(instrument="schemas", zenoh_listen=[free_endpoint()], state_file=tmp / "state.json",
                        models_dir=tmp / "models", api_token="s3cret")
    (tmp / "models" / "broken").mkdir(parents=True)  # listed, with the reason it cannot be read
    (tmp / "models" / "broken" / "card.json").write_text("{not json")
    with TestClient(create_app(settings)) as c:
        yield c


def _ref(spec, path, method="get", code="200"):
    schema = spec["paths"][path][method]["responses"][code]["content"]["application/json"]["schema"]
    return schema["$ref"].rsplit("/", 1)[-1]


def test_openapi_names_the_schema_of_every_document(client):
    spec = client.get("/openapi.json").json()
    assert _ref(spec, "/status") == "Status" and _ref(spec, "/models") == "ModelList"
    assert _ref(spec, "/health") == "Health" and _ref(spec, "/health", code="503") == "Health"
    for path, method in (("/loop", "put"), ("/loop/reset", "post"), ("/gains", "put"), ("/averaging", "put"), ("/estimator", "put"),
                         ("/models/load", "post")):
        assert _ref(spec, path, method) == "Status", path
    status = spec["components"]["schemas"]["Status"]
    assert {"state", "camera", "limits", "last_estimate", "loop"} <= set(status["required"])
    assert status["properties"]["state"]["enum"] == ["closed", "open", "paused"]


def _same_keys(doc: dict, model, where="status"):
    assert set(doc) == set(model.model_fields), (where, set(doc) ^ set(model.model_fields))
    for name, field in model.model_fields.items():
        sub = field.annotation
        if isinstance(doc[name], dict) and isinstance(sub, type) and hasattr(sub, "model_fields"):
            _same_keys(doc[name], sub, f"{where}.{name}")


def test_the_loops_status_is_what_the_schema_declares(client):
    from lowfc.schemas import CameraStatus, LoopHealth, LoopLimitsStatus, ModesStatus

    app = client.app
    doc = app.state.service.status()  # what the loop says, before the route filters it
    assert set(doc) == set(Status.model_fields), set(doc) ^ set(Status.model_fields)
    for name, model in (("camera", CameraStatus), ("limits", LoopLimitsStatus), ("loop", LoopHealth),
                        ("modes", ModesStatus)):
        _same_keys(doc[name], model, name)
    assert set(LoopLimitsStatus.model_fields) == {f.name for f in fields(LoopLimits)}
    typed = Status.model_validate(client.get("/status").json())
    assert typed.state == "open" and typed.modes.count == 20 and typed.last_estimate is None


def test_health_and_models_validate(client):
    assert Health.model_validate(client.get("/health").json()).ok
    listed = ModelList.model_validate(client.get("/models").json()).models
    assert [m.name for m in listed] == ["broken"] and "not valid JSON" in listed[0].error


def test_the_dashboard_reads_only_fields_the_status_declares():
    import re
    from pathlib import Path

    import lowfc.api

    js = (Path(lowfc.api.__file__).parent / "static" / "dashboard.js").read_text()
    read = set(re.findall(r"\bst\.([a-z_]+)", js))
    assert read and read <= set(Status.model_fields), read - set(Status.model_fields)
