"""The campaigns in a reduced form: the documented JSON, a PNG, a header that states the noise."""

import importlib.util
import json

import numpy as np
import pytest

from service.evaluation import run_campaign
from service.evaluation.campaigns import mask_config
from service.optics.presets import NIRC2_FOCAL_PLANE_MASKS_MAS

ROW_KEYS = {"x", "trials", "converged_fraction", "final_rms_mean", "final_rms_sem", "final_rms_median"}


def test_2f2f_variants_reduced(tmp_path):
    doc = run_campaign("2f2f-variants", tmp_path, trials=2, iterations=3)
    assert (tmp_path / "2f2f-variants.png").read_bytes()[:4] == b"\x89PNG"
    assert doc["json_path"] == str(tmp_path / "2f2f-variants.json")
    assert json.loads((tmp_path / "2f2f-variants.json").read_text()) == {k: doc[k] for k in ("header", "rows")}
    assert {r["variant"] for r in doc["rows"]} == {"exact", "literal"}
    for r in doc["rows"]:
        assert ROW_KEYS <= set(r) and r["trials"] == 2
    h = doc["header"]
    assert h["noise"].startswith("noise-free") and h["iterations"] == 3 and h["bandwidth_fraction"] > 0


def test_report_renders_the_tables(tmp_path):
    from service.evaluation.report import report

    run_campaign("2f2f-variants", tmp_path, trials=2, iterations=2)
    text = report(tmp_path)
    assert "`2f2f-variants`" in text and "| x | variant | trials | converged |" in text
    assert text.count("| exact |") == 5 and text.count("| literal |") == 5
    with pytest.raises(ValueError, match="no campaign JSON"):
        report(tmp_path / "empty")


def test_report_refreshes_the_table_blocks_of_a_document(tmp_path):
    from service.evaluation.report import update_markdown

    run_campaign("2f2f-variants", tmp_path, trials=2, iterations=2)
    md = tmp_path / "results.md"
    md.write_text("# R\n\n<!-- table:2f2f-variants -->\nstale\n<!-- /table -->\n\ntext after\n")
    assert update_markdown(md, tmp_path) == 1
    text = md.read_text()
    assert "stale" not in text and "| literal |" in text and text.endswith("text after\n")
    md.write_text("<!-- table:nope -->\nx\n<!-- /table -->\n")
    with pytest.raises(ValueError, match="no .*nope.json"):
        update_markdown(md, tmp_path)


def test_2f2f_vs_rms_with_photons_states_the_noise(tmp_path):
    doc = run_campaign("2f2f-vs-rms", tmp_path, trials=2, iterations=2, photons=1e8)
    assert doc["header"]["noise"]["photons_per_frame"] == 1e8
    assert [r["x"] for r in doc["rows"]] == pytest.approx(np.arange(0.5, 1.51, 0.1))
    assert (tmp_path / "2f2f-vs-rms-1e08.json").exists()


def test_mask_frames_cover_the_spot():
    for mask, diameter in NIRC2_FOCAL_PLANE_MASKS_MAS.items():
        cfg = mask_config(mask)
        half_field_lod = cfg.detector.num_px / 2 / cfg.px_per_lod
        assert half_field_lod >= 1.5 * cfg.fpm_radius_lod - 1 / cfg.px_per_lod  # 1.5 spot radii, to a pixel
        assert cfg.detector.num_px >= 64 and cfg.px_per_lod == pytest.approx(2.0)
        assert cfg.fpm_radius_lod == pytest.approx(diameter / 2 / cfg.lod_mas)


@pytest.mark.slow
def test_2f2f_vs_mask_reduced(tmp_path):
    doc = run_campaign("2f2f-vs-mask", tmp_path, trials=2, iterations=2)
    assert len(doc["rows"]) == len(NIRC2_FOCAL_PLANE_MASKS_MAS)
    assert [r["x"] for r in doc["rows"]] == sorted(r["x"] for r in doc["rows"])


@pytest.mark.skipif(importlib.util.find_spec("pripy") is None, reason="pip install --no-deps pripy==0.1.8")
def test_ff_vs_rms_runs_pripy_beside_lowfc(tmp_path):
    doc = run_campaign("ff-vs-rms", tmp_path, trials=2, iterations=4)
    assert doc["header"]["peer"].startswith("pripy 0.1.8")
    for r in doc["rows"]:
        assert {"pripy_converged_fraction", "pripy_final_rms_median"} <= set(r)
    # the peer actually corrects: at 0.5 rad its residual after 4 iterations is well below the start
    assert doc["rows"][0]["pripy_final_rms_median"] < 0.4


def test_unknown_campaign_and_bad_trials_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown campaign 'nope'"):
        run_campaign("nope", tmp_path)
    with pytest.raises(ValueError, match="--trials must be at least 2"):
        run_campaign("2f2f-vs-rms", tmp_path, trials=1)
