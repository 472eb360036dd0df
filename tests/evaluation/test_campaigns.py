"""The campaigns in a reduced form: the documented JSON, a PNG, a header that states the noise."""

import importlib.util
import json

import numpy as np
import pytest

from lowfc.evaluation import run_campaign
from lowfc.evaluation.campaigns import mask_config
from lowfc.optics.presets import NIRC2_FOCAL_PLANE_MASKS_MAS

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
    from lowfc.evaluation.report import report

    run_campaign("2f2f-variants", tmp_path, trials=2, iterations=2)
    text = report(tmp_path)
    assert "`2f2f-variants`" in text and "| x | variant | trials | converged |" in text
    assert text.count("| exact |") == 5 and text.count("| literal |") == 5
    with pytest.raises(ValueError, match="no campaign JSON"):
        report(tmp_path / "empty")


def test_report_refreshes_the_table_blocks_of_a_document(tmp_path):
    from lowfc.evaluation.report import update_markdown

    run_campaign("2f2f-variants", tmp_path, trials=2, iterations=2)
    md = tmp_path / "results.md"
    md.write_text("# R\n\n<!-- table:2f2f-variants -->\nstale\n<!-- /table -->\n\ntext after\n")
    assert update_markdown(md, tmp_path) == 1
    text = md.read_text()
    assert "stale" not in text and "| literal |" in text and text.endswith("text after\n")
    refreshed = md.read_text()
    assert update_markdown(md, tmp_path) == 1 and md.read_text() == refreshed  # a second refresh changes nothing
    md.write_text("new block:\n<!-- table:2f2f-variants -->\n<!-- /table -->\nafter\n")  # an empty block is filled
    assert update_markdown(md, tmp_path) == 1
    text = md.read_text()
    assert "| literal |" in text and text.endswith("\n<!-- /table -->\nafter\n")
    md.write_text("<!-- table:nope -->\nx\n<!-- /table -->\n")
    with pytest.raises(ValueError, match="no .*nope.json"):
        update_markdown(md, tmp_path)
    # A block may name a sub-folder: another model's campaigns, beside the default model's.
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "2f2f-variants.json").write_text((tmp_path / "2f2f-variants.json").read_text())
    md.write_text("<!-- table:other/2f2f-variants -->\nstale\n<!-- /table -->\n")
    assert update_markdown(md, tmp_path) == 1 and "| literal |" in md.read_text()
    md.write_text("<!-- table:other/../../x -->\nstale\n<!-- /table -->\n")
    with pytest.raises(ValueError, match="points outside"):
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


def test_the_higher_orders_follow_the_corrected_modes_and_every_sibling_builds():
    """td-robust's static higher orders are the 24 Noll modes after the corrected ones, and each TD
    preset's classical Lyot sibling (F&F and 2F2F beside TD) matches its modes and band."""
    from types import SimpleNamespace

    from lowfc.files.instrument_files import apply_overrides
    from lowfc.evaluation.campaigns import LINEAR_SIBLINGS, higher_order_noll
    from lowfc.optics.instrument import Instrument
    from lowfc.optics.presets import get_preset

    assert higher_order_noll(SimpleNamespace(first_noll=2, num_modes=20)) == (22, 45)
    assert higher_order_noll(SimpleNamespace(first_noll=2, num_modes=35)) == (37, 60)
    for td_preset, (preset, overrides, _) in LINEAR_SIBLINGS.items():
        td = get_preset(td_preset)
        lyot = apply_overrides(get_preset(preset), [*overrides, f"dm.num_modes={td.dm.num_modes}"])
        assert lyot.coronagraph.kind == "lyot" and lyot.pupil.kind == td.pupil.kind
        inst = Instrument(lyot, seed=0)
        assert inst.num_modes == td.dm.num_modes and inst.images(np.zeros((1, inst.num_modes))).shape[1:] == inst.frame_shape
    vamp = apply_overrides(get_preset("subaru-vampires-lyot"), list(LINEAR_SIBLINGS["subaru-vampires-vvc-35"][1]))
    assert vamp.band.name == get_preset("subaru-vampires-vvc-35").band.name


def test_mode_response_measures_slope_correlation_and_sign():
    from lowfc.evaluation.campaigns import mode_response

    rng = np.random.default_rng(0)
    truth = rng.normal(size=(2000, 3))
    est = np.column_stack([truth[:, 0], 0.5 * truth[:, 1], rng.normal(size=2000)])  # exact, shrunk, blind
    exact, shrunk, blind = mode_response(est, truth)
    assert exact == {"slope": pytest.approx(1.0), "correlation": pytest.approx(1.0), "sign_accuracy": 1.0}
    assert shrunk["slope"] == pytest.approx(0.5) and shrunk["correlation"] == pytest.approx(1.0)
    assert abs(blind["correlation"]) < 0.1 and 0.45 < blind["sign_accuracy"] < 0.55
    flipped = mode_response(-truth, truth)[0]
    assert flipped["slope"] == pytest.approx(-1.0) and flipped["sign_accuracy"] == 0.0


@pytest.mark.parametrize("name, kwargs", [
    ("2f2f-vs-mask", {"iterations": 1}), ("first-step", {"iterations": 1}), ("td-modes", {}),
    ("2f2f-vs-rms", {"iterations": 1, "algorithms": ("2f2f",)}),
    ("ff-vs-rms", {"iterations": 1, "peer": False}),
    ("td", {"iterations": 2, "algorithms": ("td", "2f2f")}),
])
def test_a_campaign_makes_the_steps_its_progress_bar_counts_and_its_table_fits_80_columns(name, kwargs):
    """The bar's total (campaign_steps) is the number of progress() calls; the console table is one
    line a row at 80 columns, no cell cut, the per-mode lists left to the JSON."""
    import io

    from rich.console import Console

    from lowfc.evaluation.campaigns import CAMPAIGNS, campaign_steps, console_table

    calls = []
    header, rows = CAMPAIGNS[name](trials=2, progress=lambda: calls.append(1), **kwargs)
    assert len(calls) == campaign_steps(name, trials=2, **kwargs) > 0
    buf = io.StringIO()
    Console(file=buf, width=80, force_terminal=False).print(console_table(name, {"campaign": name, **header}, rows))
    lines = buf.getvalue().splitlines()
    assert all(len(line) <= 80 for line in lines) and not any("…" in line or "[" in line for line in lines)
    assert sum(line.startswith("│") for line in lines) == len(rows), "\n".join(lines)


def test_the_single_mode_campaign_runs_each_mode_alone():
    """td-single-mode (the shipped model, two iterations): a row per corrected mode (x its Noll index), over
    +-a for each level; no --trials."""
    from lowfc.evaluation.campaigns import campaign_td_single_mode

    header, rows = campaign_td_single_mode(levels=(0.3, 0.6), iterations=1)
    assert [r["x"] for r in rows] == list(range(2, 2 + len(rows))) and len(rows) == 20
    assert all(r["trials"] == 4 for r in rows) and header["levels_rad"] == [0.3, 0.6]
    # after one step (the first, a small diversity move) each row's error still sits in its own mode
    for k, r in enumerate(rows):
        per_mode = np.asarray(r["final_mode_abs_median_rad"])
        assert int(np.argmax(per_mode)) == k and 0.2 < per_mode[k] < 0.7
    with pytest.raises(ValueError, match="takes no --trials"):
        campaign_td_single_mode(trials=10)
