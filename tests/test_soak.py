"""``lowfc bench soak`` in its reduced form (20 s; the documented run is 600 s, docs/results.md)."""

import json

import pytest
from typer.testing import CliRunner

from service.cli import app


@pytest.mark.slow
def test_a_short_soak_passes_every_check(tmp_path):
    out = tmp_path / "soak.json"
    res = CliRunner().invoke(app, ["bench", "soak", "--seconds", "20", "--json", str(out)])
    doc = json.loads(out.read_text())
    failed = [name for name, ok in doc["checks"].items() if not ok]
    assert res.exit_code == 0 and not failed, (failed, doc["exit_code"], doc["events"], doc["stderr_tail"])
    assert doc["passed"] and all(doc["checks"].values())
    assert doc["sent"] == doc["frames_received"] >= 15_000 and doc["sent_bad"] >= 150
    assert doc["refused_total"] >= 10 and not doc["commands_answering_refused_frames"]
    assert doc["residual_rms_rad_end"] < 0.1
