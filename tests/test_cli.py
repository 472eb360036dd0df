"""The ``lowfc`` command, run as a user runs it (a subprocess of the installed script)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def lowfc(*args, timeout=300, columns=120):
    exe = shutil.which("lowfc") or str(Path(sys.executable).with_name("lowfc"))
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          env={**os.environ, "COLUMNS": str(columns)})


def fits_80_columns(stdout: str) -> bool:
    """Every line of a command's console output within 80 columns and no cell cut short."""
    return all(len(line) <= 80 for line in stdout.splitlines()) and "…" not in stdout


def test_demo_closes_the_loop_and_prints_the_residual():
    res = lowfc("demo", "--seconds", "5", "--rms", "0.4")
    assert res.returncode == 0, res.stderr
    assert "loop closed through PUT /loop" in res.stdout and "/docs" in res.stdout
    final = res.stdout.split("residual 0.400 -> ")[1].split(" rad rms")[0]
    assert float(final) < 0.1, res.stdout[-800:]
    assert "converged: <= 0.1 rad rms from frame" in res.stdout.splitlines()[-1], res.stdout[-800:]
    assert len(res.stdout.splitlines()) < 40  # a line when the residual moves, not one a frame


def test_render_writes_a_png_and_prints_strehl_and_contrast(tmp_path):
    out = tmp_path / "demo.png"
    res = lowfc("render", "--out", str(out), "--rms", "0.5")
    assert res.returncode == 0, res.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Strehl ratio" in res.stdout and "raw contrast" in res.stdout and str(out) in res.stdout


def test_render_refuses_bad_input_with_a_clear_message(tmp_path):
    res = lowfc("render", "--set", "coronagraph.fpm=corona7", "--out", str(tmp_path / "x.png"))
    assert res.returncode == 2 and "coronagraph.fpm 'corona7' is not in" in res.stderr
    for bad in ("-1", "nan"):
        res = lowfc("render", "--rms", bad, "--out", str(tmp_path / "x.png"))
        assert res.returncode == 2 and "--rms must be a finite number >= 0" in res.stderr
    assert not (tmp_path / "x.png").exists()


def test_bench_propagate_writes_the_documented_json(tmp_path):
    out = tmp_path / "bench.json"
    res = lowfc("bench", "propagate", "--pupils", "64", "--wavelengths", "1,2", "--coronagraphs", "none,lyot",
                "--batch", "4", "--repeats", "1", "--json", str(out), columns=80)
    assert res.returncode == 0, res.stderr
    assert fits_80_columns(res.stdout), res.stdout
    progress = res.stderr.splitlines()  # off a terminal: a line as each case starts, with the ETA
    assert progress[0] == "bench propagate (none, pupil 64 px, 1 wavelength(s)): 0/4 cases, 0 s elapsed, ETA unknown"
    assert progress[3].startswith("bench propagate (lyot, pupil 64 px, 2 wavelength(s)): 3/4 cases, ")
    assert "ETA" in progress[3] and "unknown" not in progress[3]
    data = json.loads(out.read_text())
    assert len(data["cases"]) == 4
    keys = {"coronagraph", "pupil_px", "wavelengths", "batch", "psf_per_s", "hcipy_psf_per_s", "max_err_rel_peak"}
    for case in data["cases"]:
        assert keys <= set(case)
        assert case["psf_per_s"] > 0 and case["hcipy_psf_per_s"] > 0
        assert case["max_err_rel_peak"] <= 1e-5
    assert data["settings"]["hcipy_blas_threads"] == 1


def test_presets_show_is_a_loadable_instrument_file(tmp_path):
    res = lowfc("presets", "show", "subaru-vampires", "--set", "band.name=F750")
    assert res.returncode == 0, res.stderr
    path = tmp_path / "inst.yaml"
    path.write_text(res.stdout)
    from lowfc.files import load_instrument_file

    assert load_instrument_file(path).wavelength_um == pytest.approx(0.750)


def test_bench_estimators_writes_the_documented_json(tmp_path):
    out = tmp_path / "est.json"
    res = lowfc("bench", "estimators", "--frames", "64", "--repeats", "5", "--json", str(out), columns=80)
    assert res.returncode == 0, res.stderr
    assert fits_80_columns(res.stdout), res.stdout
    rows = json.loads(out.read_text())["rows"]
    assert {r["algorithm"] for r in rows} == {"ff", "2f2f", "td", "model", "hybrid"}
    for r in rows:
        assert {"algorithm", "frame_px", "modes", "median_ms", "p99_ms"} <= set(r)
        assert 0 < r["median_ms"] <= r["p99_ms"] and r["frame_px"] == 64 and r["modes"] == 20
    td = {(r["runtime"], r["precision"], r["views"]): r for r in rows if r["algorithm"] == "td"}
    assert set(td) == {("onnxruntime", p, v) for p in ("fp32", "int8") for v in (4, 2, 1)} | {("torch", "fp32", 4)}
    fp32 = td[("onnxruntime", "fp32", 4)]
    assert fp32["model"] == "nirc2-vortex-20" and 0 < fp32["weights_mb"] <= 10 and fp32["case"] == "fp32, 4 views"
    for v in (4, 2, 1):
        int8 = td[("onnxruntime", "int8", v)]
        assert int8["coefficients_compared"] == 8 * 20 and 0 <= int8["median_abs_dev_from_fp32_rad"] < 0.01
    fits = {(r["algorithm"], r["case"]) for r in rows if r["algorithm"] in ("model", "hybrid")}
    assert fits == {(a, c) for a in ("model", "hybrid") for c in ("closed loop", "independent pairs")}
    res = lowfc("bench", "estimators", "--algorithms", "td", "--model", str(tmp_path / "none"))
    assert res.returncode == 2 and "no model directory" in res.stderr and "none" in res.stderr


def test_bench_train_times_both_layouts_and_bf16_of_the_shipped_network(tmp_path):
    out = tmp_path / "train.json"
    res = lowfc("bench", "train", "--model", "models/nirc2-vortex-20", "--batch", "16", "--steps", "2",
                "--repeats", "1", "--threads", "1", "--json", str(out), columns=80)
    assert res.returncode == 0, res.stderr
    assert fits_80_columns(res.stdout) and "bench train (" in res.stderr and ": 0/6 runs" in res.stderr
    doc = json.loads(out.read_text())
    assert doc["settings"]["network"]["in_channels"] == 3 and doc["settings"]["torch_threads"] == 1
    card = json.loads((ROOT / "models/nirc2-vortex-20/card.json").read_text())
    assert doc["settings"]["parameters"] == card["parameters"]
    assert [(c["layout"], c["precision"]) for c in doc["cases"]] == [("contiguous", "fp32"), ("channels-last", "fp32"),
                                                                    ("channels-last", "bf16")]
    for c in doc["cases"]:
        assert c["samples_per_s"] > 0 and c["ms_per_step"] == pytest.approx(16e3 / c["samples_per_s"])
    assert doc["cases"][0]["speedup"] == 1.0 and "samples/s" in res.stdout
    res = lowfc("bench", "train", "--batch", "0")
    assert res.returncode == 2 and "batch, steps and repeats must be >= 1" in res.stderr


def test_evaluate_runs_a_reduced_campaign_and_refuses_bad_options(tmp_path):
    res = lowfc("evaluate", "2f2f-variants", "--trials", "2", "--iterations", "2", "--out", str(tmp_path), columns=80)
    assert res.returncode == 0, res.stderr
    # 2 variants x 5 rms levels x 2 iterations; the table one line a row (10) within 80 columns
    assert res.stderr.splitlines()[0] == "2f2f-variants: 0/20 loop iterations, 0 s elapsed, ETA unknown"
    assert fits_80_columns(res.stdout) and sum(line.startswith("│") for line in res.stdout.splitlines()) == 10
    assert (tmp_path / "2f2f-variants.json").exists() and (tmp_path / "2f2f-variants.png").exists()
    res = lowfc("evaluate", "2f2f-vs-everything", "--out", str(tmp_path))
    assert res.returncode == 2 and "unknown campaign" in res.stderr
    res = lowfc("evaluate", "2f2f-vs-rms", "--photons", "-5", "--out", str(tmp_path))
    assert res.returncode == 2 and "--photons must be positive" in res.stderr


def test_bench_loop_writes_the_documented_json(tmp_path):
    out = tmp_path / "loop.json"
    res = lowfc("bench", "loop", "--frames", "64", "--algorithms", "ff", "--seconds", "1", "--latency-frames", "20",
                "--json", str(out), columns=80)
    assert res.returncode == 0, res.stderr
    assert fits_80_columns(res.stdout) and "bench loop (ff, 64x64 px, 1 s of throughput): 0/1 cases" in res.stderr
    doc = json.loads(out.read_text())
    assert doc["zenoh_echo_p50_ms"] > 0
    (row,) = doc["rows"]
    assert {"algorithm", "frame_px", "p50_ms", "p99_ms", "frames_per_s", "dropped", "estimator_median_ms"} <= set(row)
    assert row["frames_per_s"] > 0 and row["p50_ms"] >= doc["zenoh_echo_p50_ms"] * 0.5 and row["latency_lost"] == 0


def test_train_refuses_to_make_data_into_several_directories(tmp_path):
    res = lowfc("train", "--out", str(tmp_path / "m"), "--data", f"{tmp_path / 'a'},{tmp_path / 'b'}",
                "--pairs", "100")
    assert res.returncode == 2 and "several --data directories" in res.stderr
    assert not (tmp_path / "m").exists() and not (tmp_path / "a").exists()


def test_bench_build_times_the_operator_built_then_read_from_the_cache(tmp_path):
    out = tmp_path / "build.json"
    res = lowfc("bench", "build", "--presets", "keck-nirc2-k", "--json", str(out), columns=80)
    assert res.returncode == 0, res.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["preset"] == "keck-nirc2-k" and row["identical"] and row["file_mb"] > 0
    assert row["built_s"] > 0 and row["cached_s"] > 0 and row["speedup"] == pytest.approx(row["built_s"] / row["cached_s"])
    assert fits_80_columns(res.stdout) and "same" in res.stdout and "bench build (keck-nirc2-k" in res.stderr
    res = lowfc("bench", "build", "--presets", "keck-nirc2-nothing")
    assert res.returncode == 2 and res.stderr.startswith("error: ") and len(res.stderr.splitlines()) == 1


def test_a_night_from_its_screens_to_its_table(tmp_path):
    small = ["pupil_px=48", "detector.num_px=32", "conditions.ao.simulator=ideal", "conditions.ao.exposure_steps=4",
             "conditions.ao.samples_per_exposure=2", "conditions.ao.warmup_steps=0"]
    sets = [a for s in small for a in ("--set", s)]
    lib = tmp_path / "screens"
    res = lowfc("data", "screens", str(lib), "--preset", "keck-k-night", *sets, "--exposures", "6",
                "--shard-exposures", "3", "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert "6 exposures (2 shards)" in res.stdout and (lib / "library.json").exists()
    res = lowfc("data", "screens-stats", str(lib), "--preset", "keck-k-night", *sets, "--json",
                str(tmp_path / "stats.json"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "stats.json").read_text())["rms_nm"] > 0
    res = lowfc("evaluate", "night", "--preset", "keck-k-night", *sets, "--screens", str(lib), "--frames", "12",
                "--algorithm", "2f2f,ff", "--average", "2", "--out", str(tmp_path / "night"), columns=80)
    assert res.returncode == 0, res.stderr
    assert fits_80_columns(res.stdout), res.stdout
    doc = json.loads((tmp_path / "night" / "night.json").read_text())
    assert doc["header"]["frames_per_estimate"] == 2 and len(doc["rows"]) == 6
    for args, message in [
        (("evaluate", "night", "--preset", "keck-k-night", "--frames", "12"), "give --screens"),
        (("evaluate", "night", "--preset", "keck-k-night", *sets, "--screens", str(lib), "--set",
          "conditions.ao.r0_m=0.1"), "ao.r0_m"),
        (("evaluate", "td", "--frames", "5"), "are the night's"),
        (("evaluate", "night", "--trials", "5"), "night takes"),
        (("data", "screens", str(tmp_path / "x"), "--preset", "keck-nirc2-k"), "no conditions.ao"),
        (("sim", "--preset", "keck-k-night", "--screens", str(tmp_path / "nowhere")), "not a screen library"),
    ]:
        res = lowfc(*args)
        assert res.returncode == 2 and message in res.stderr, (args, res.stderr)
        assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
