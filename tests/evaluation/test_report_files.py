"""``lowfc report`` over a folder: a benchmark's table, and a file it cannot read named in one line."""

import json
import subprocess
import sys

import pytest

from lowfc.evaluation.report import report


def test_the_renderer_benchmark_has_a_table_and_a_stray_json_is_named(tmp_path):
    doc = {"benchmark": "renderer", "preset": "keck-nirc2-lp-vortex", "rms_rad": 0.3, "seed": 1,
           "rows": [{"pair": "exact: 4 against 8 lines", "a": [], "b": [], "frame_rms_difference": 4.1e-4}]}
    (tmp_path / "bench-renderer.json").write_text(json.dumps(doc))
    assert "| exact: 4 against 8 lines | 0.041 % |" in report(tmp_path)
    (tmp_path / "notes.json").write_text(json.dumps({"rows": 3}))
    with pytest.raises(ValueError, match="notes.json: not a campaign or benchmark table"):
        report(tmp_path)
    (tmp_path / "notes.json").write_text("{")
    with pytest.raises(ValueError, match="notes.json: not a readable JSON file"):
        report(tmp_path)
    cli = subprocess.run([sys.executable, "-m", "lowfc.cli", "report", str(tmp_path)], capture_output=True, text=True)
    assert cli.returncode != 0 and "Traceback" not in cli.stderr + cli.stdout
    assert (cli.stderr + cli.stdout).strip().count("\n") == 0 and "notes.json" in cli.stderr + cli.stdout
