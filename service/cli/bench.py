"""``lowfc bench NAME``: the benchmarks (lowfc.bench), each a table and optionally a JSON file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import AlgorithmsOpt, JsonOpt, PresetOpt, _choose, _fail

bench_app = typer.Typer(help="Benchmarks: print a table, optionally write JSON.", no_args_is_help=True)

FramesOpt = Annotated[str, typer.Option(help="comma-separated frame sizes (px)")]
ThreadsOpt = Annotated[Optional[int], typer.Option(help="torch threads (default: all cores)")]


@bench_app.command("propagate")
def bench_propagate(
    json_path: JsonOpt = None,
    pupils: Annotated[str, typer.Option(help="comma-separated pupil sizes (px)")] = "128,256",
    wavelengths: Annotated[str, typer.Option(help="comma-separated numbers of wavelengths")] = "1,5",
    coronagraphs: Annotated[str, typer.Option(help="comma-separated: none,lyot,vortex")] = "none,lyot,vortex",
    batch: Annotated[int, typer.Option(help="phase screens per batched call")] = 64,
    repeats: Annotated[int, typer.Option(help="timed repeats; the best is kept")] = 5,
    threads: ThreadsOpt = None,
):
    """Batched torch propagator vs hcipy one at a time: PSF/s and largest difference."""
    from ..bench import propagate

    try:
        cgs = tuple(c.strip() for c in coronagraphs.split(","))
        bad = [c for c in cgs if c not in propagate.CORONAGRAPHS]
        if bad:
            _fail(f"unknown coronagraph(s) {bad}; choose from {', '.join(propagate.CORONAGRAPHS)}")
        propagate.run(json_path, pupils=tuple(int(p) for p in pupils.split(",")),
                      wavelengths=tuple(int(w) for w in wavelengths.split(",")), coronagraphs=cgs, batch=batch,
                      repeats=repeats, torch_threads=threads)
    except ValueError as e:
        _fail(str(e))


@bench_app.command("estimators")
def bench_estimators(
    json_path: JsonOpt = None,
    frames: FramesOpt = "64,128",
    algorithms: AlgorithmsOpt = None,
    modes: Annotated[int, typer.Option(help="corrected modes")] = 20,
    repeats: Annotated[int, typer.Option(help="timed estimates per case")] = 200,
    model: Annotated[Optional[str], typer.Option(
        help="td: the model directory (its own instrument and frame size); several comma-separated: their "
             "ensemble [default: nirc2-vortex-20 of the models directory, LOWFC_MODELS_DIR]", show_default=False)
    ] = None,
):
    """Per-frame estimate time (median, p99) of each algorithm, one BLAS thread."""
    import os

    from ..bench import estimators
    from ..config import default_models_dir

    model = model or str(Path(os.environ.get("LOWFC_MODELS_DIR") or default_models_dir()) / "nirc2-vortex-20")

    algs = _choose(algorithms, estimators.default_algorithms())
    try:
        estimators.run(json_path, algorithms=algs, frames=tuple(int(f) for f in frames.split(",")), modes=modes,
                       repeats=repeats, model=model)
    except ValueError as e:
        _fail(str(e))


@bench_app.command("train")
def bench_train(
    json_path: JsonOpt = None,
    model: Annotated[Optional[str], typer.Option(
        help="a model directory whose network to time (default: the shipped model's shape)")] = None,
    batch: Annotated[int, typer.Option(help="samples per step")] = 256,
    steps: Annotated[int, typer.Option(help="optimiser steps per timed run")] = 10,
    repeats: Annotated[int, typer.Option(help="timed runs; the best is kept")] = 3,
    threads: ThreadsOpt = None,
):
    """Training throughput of a TD network (samples/s): the default and channels-last conv layouts, and
    channels-last under bfloat16 autocast (lowfc train --precision bf16)."""
    from ..bench import train as bench

    try:
        bench.run(json_path, model=model, batch=batch, steps=steps, repeats=repeats, torch_threads=threads)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


@bench_app.command("data")
def bench_data(
    directory: Annotated[str, typer.Argument(help="a dataset directory (lowfc data generate)")],
    json_path: JsonOpt = None,
    shards: Annotated[int, typer.Option(help="how many of its first shards to load")] = 6,
    repeats: Annotated[int, typer.Option(help="timed runs of each way; the best is kept")] = 3,
):
    """Loading a dataset's training arrays: np.load and a concatenation, against dataset.read_shards (straight
    into the result, CRC checked); seconds, MB/s and peak memory. Then the frames' map to the network's
    inputs (train.PairData) against the two passes of before."""
    from ..bench import data as bench

    try:
        bench.run(directory, json_path, shards=shards, repeats=repeats)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))


@bench_app.command("loop")
def bench_loop(
    json_path: JsonOpt = None,
    frames: FramesOpt = "64,128",
    algorithms: AlgorithmsOpt = None,
    seconds: Annotated[float, typer.Option(help="throughput run per case (s)")] = 60.0,
    latency_frames: Annotated[int, typer.Option(help="frames timed one at a time per case")] = 300,
    offer_hz: Annotated[float, typer.Option(help="frame rate offered in the throughput phase (0: as fast as possible)")] = 1000.0,
):
    """End-to-end frame -> command latency and throughput through real Zenoh, with the echo floor."""
    from ..bench import loop

    algs = _choose(algorithms, loop.default_algorithms())
    if seconds <= 0 or latency_frames < 10 or offer_hz < 0:
        _fail("--seconds > 0, --latency-frames >= 10 and --offer-hz >= 0, please")
    try:
        loop.run(json_path, algorithms=algs, frames=tuple(int(f) for f in frames.split(",")), seconds=seconds,
                 latency_frames=latency_frames, offer_hz=offer_hz)
    except ValueError as e:  # e.g. the TD model is missing or does not fit
        _fail(str(e))


@bench_app.command("pipeline")
def bench_pipeline(
    json_path: JsonOpt = None,
    algorithms: AlgorithmsOpt = None,
    frames: FramesOpt = "64",
    repeats: Annotated[int, typer.Option(help="frames timed per case")] = 600,
):
    """Pipeline.step per frame with the loop's plausibility limits and watchdogs on and off, and on a raw
    camera through its calibration, in one run."""
    from ..bench import pipeline

    algs = _choose(algorithms, pipeline.default_algorithms())
    if repeats < 100:
        _fail(f"--repeats must be at least 100, got {repeats}")
    try:
        sizes = tuple(int(f) for f in frames.split(","))
    except ValueError:
        _fail(f"--frames is comma-separated integers, got {frames!r}")
    pipeline.run(json_path, algorithms=algs, frames=sizes, repeats=repeats)


@bench_app.command("build")
def bench_build(
    json_path: JsonOpt = None,
    presets: Annotated[str, typer.Option(help="comma-separated presets")] = "keck-nirc2-k,keck-nirc2-lp-vortex",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override an instrument field (every preset)")] = None,
):
    """The model-based fit's field operator: built (an empty cache), then read from the on-disk cache as a
    restarted service reads it; seconds, file size, and the same operator both ways."""
    from ..bench import build

    try:
        build.run(json_path, presets=tuple(p.strip() for p in presets.split(",") if p.strip()),
                  overrides=tuple(set_ or ()))
    except ValueError as e:
        _fail(str(e))


@bench_app.command("renderer")
def bench_renderer(
    json_path: JsonOpt = None,
    preset: Annotated[str, typer.Option("--preset", "-p", help="preset or instrument file")] = "keck-nirc2-lp-vortex",
    rms: Annotated[float, typer.Option(help="the aberration's rms over the preset's modes, rad")] = 0.3,
    seed: Annotated[int, typer.Option(help="seed of the aberration")] = 1,
):
    """How far apart two renderer settings put the same frame (supersampling, exact or point-sampled pupils,
    pupil samples): the renderer's convergence."""
    from ..bench import renderer

    try:
        renderer.run(json_path, preset=preset, rms=rms, seed=seed)
    except ValueError as e:
        _fail(str(e))


@bench_app.command("soak")
def bench_soak(
    json_path: JsonOpt = None,
    seconds: Annotated[float, typer.Option(help="how long the camera sends")] = 600.0,
    rate: Annotated[float, typer.Option(help="messages per second the camera sends")] = 1000.0,
    malformed: Annotated[float, typer.Option(help="fraction of messages that are not frames")] = 0.01,
    implausible: Annotated[float, typer.Option(help="fraction of frames with a valid header over bad content")] = 0.01,
    preset: PresetOpt = "keck-nirc2-k",
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override an instrument field")] = None,
    seed: Annotated[int, typer.Option(help="seed of the aberration, the noise and the mix")] = 0,
):
    """A closed loop against a real `lowfc serve` under a hostile camera: deaths, accounting, memory."""
    from ..bench import soak

    try:
        result = soak.run(json_path, seconds=seconds, rate_hz=rate, malformed=malformed, implausible=implausible,
                          preset=preset, overrides=tuple(set_ or ("detector.photons_per_frame=1e8",)), seed=seed)
    except (ValueError, RuntimeError) as e:
        _fail(str(e))
    if not result["passed"]:
        _fail("soak failed: " + ", ".join(k for k, ok in result["checks"].items() if not ok))
