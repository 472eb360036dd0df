"""``lowfc bench soak`` in its reduced form (20 s; the documented run is 600 s, docs/results.md), as its
own process: the camera's threads share no interpreter with the test session's."""

import json
import subprocess

import pytest

from tests.test_service_processes import exe


@pytest.mark.slow
def test_a_short_soak_passes_every_check(tmp_path):
    out = tmp_path / "soak.json"
    res = subprocess.run([exe(), "bench", "soak", "--seconds", "20", "--json", str(out)], capture_output=True,
                         text=True, timeout=300)
    doc = json.loads(out.read_text())
    failed = [name for name, ok in doc["checks"].items() if not ok]
    assert res.returncode == 0 and not failed, (failed, doc["exit_code"], doc["events"], doc["stderr_tail"],
                                                res.stderr[-2000:])
    assert doc["sent"] == doc["frames_received"] >= 15_000 and doc["sent_bad"] >= 150
    assert doc["refused_total"] >= 10 and not doc["commands_answering_refused_frames"]
    assert doc["residual_rms_rad_end"] < 0.1 and "Traceback" not in res.stderr
