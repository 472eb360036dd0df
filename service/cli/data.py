"""``lowfc data``: Tokyo Drift training data (made, scored), and the options that describe it, which
``lowfc train`` takes too."""

from __future__ import annotations

import time
from typing import Annotated, Optional

import typer

from .common import PresetOpt, SetOpt, _fail

data_app = typer.Typer(help="Tokyo Drift training data.", no_args_is_help=True)

RecipeOpt = Annotated[str, typer.Option(help="'ideal', 'randomised', 'mixed' (randomised, a quarter ideal) or a JSON file of recipe "
                                             "fields, with a 'base' recipe name that they change")]
ShardSizeOpt = Annotated[int, typer.Option(help="pairs per shard file")]
WorkersOpt = Annotated[int, typer.Option(help="processes making shards")]
PolicyOpt = Annotated[Optional[str], typer.Option(
    help="on-policy data: the pairs of closed loops that this model directory steers")]
LoopStepsOpt = Annotated[int, typer.Option(help="with --policy: pairs per loop (divides --shard-size)")]
LoopGainOpt = Annotated[str, typer.Option(help="with --policy: LOW,HIGH range of the loop gain")]


def _dataset_spec(preset, set_, recipe, pairs, shard_size, seed, policy=None, loop_steps=10, loop_gain="0.2,1.0"):
    from ..files import resolve_instrument_config
    from ..learning.dataset import DatasetSpec, LoopPolicy
    from ..learning.workflow import load_recipe, pairs_to_shards

    if pairs < 1 or shard_size < 1:
        _fail("--pairs and --shard-size must be positive")
    cfg = resolve_instrument_config(preset, set_)
    loop = None
    if policy is not None:
        loop = LoopPolicy.of_model(policy, steps=loop_steps, gain_range=_gain_range(loop_gain))
    return DatasetSpec(cfg, load_recipe(recipe), seed, shard_size, pairs_to_shards(pairs, shard_size), loop)


def _gain_range(text: str) -> tuple[float, float]:
    try:
        gains = tuple(float(g) for g in text.split(","))
    except ValueError:
        gains = ()
    if len(gains) != 2:
        _fail(f"--loop-gain is LOW,HIGH, got {text!r}")
    return gains


@data_app.command("generate")
def data_generate(
    directory: Annotated[str, typer.Argument(help="dataset directory (shards and dataset.json)")],
    preset: PresetOpt = "keck-nirc2-lp-vortex", set_: SetOpt = None, recipe: RecipeOpt = "randomised",
    pairs: Annotated[int, typer.Option(help="training pairs in all")] = 200_000,
    shard_size: ShardSizeOpt = 5000,
    seed: Annotated[int, typer.Option(help="base seed; shard k is drawn with (seed, k)")] = 0,
    workers: WorkersOpt = 2,
    shards: Annotated[Optional[str], typer.Option(help="only these shards, e.g. 0-9 (a job array's slice)")] = None,
    policy: PolicyOpt = None, loop_steps: LoopStepsOpt = 10, loop_gain: LoopGainOpt = "0.2,1.0",
):
    """Make Tokyo Drift training pairs (resumable: shards on disk are kept)."""
    from rich.console import Console

    from ..learning.dataset import generate, shard_path
    from ..learning.workflow import make_dataset
    from ..progress import ProgressReport

    try:
        spec = _dataset_spec(preset, set_, recipe, pairs, shard_size, seed, policy, loop_steps, loop_gain)
        if shards:
            a, _, b = shards.partition("-")
            ks = list(range(int(a), int(b or a) + 1))
        else:
            ks = list(range(spec.num_shards))
        missing = sum(not shard_path(directory, k).exists() for k in ks)  # those on disk are kept
        with ProgressReport(f"data generate ({len(ks) - missing} shard(s) on disk)", missing,
                            unit="shards to make") as bar:
            if shards:
                res = generate(directory, spec, ks, progress=lambda k: bar.advance())
            else:
                res = make_dataset(directory, spec, workers, lambda d, n: bar.update(d))
    except typer.Exit:  # a RuntimeError too: a refusal already said
        raise
    except (ValueError, RuntimeError) as e:
        _fail(str(e))
    Console().print(f"{res['shards_made']} shard(s) made in {res['seconds']:.0f} s "
                    f"({res['pairs_per_s']:.0f} pairs/s) in {directory}")


@data_app.command("score")
def data_score(
    directory: Annotated[str, typer.Argument(help="dataset directory (random or on-policy pairs)")],
    model: Annotated[str, typer.Option(help="TD model directory (trained for the data's instrument)")],
    rms: Annotated[str, typer.Option(help="LOW,HIGH: only the pairs whose current error rms (rad) lies in it")] = "0.05,0.3",
    gain: Annotated[float, typer.Option(help="loop gain of the step_left column")] = 0.6,
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the rows to this JSON file")] = None,
):
    """A model's estimates of a dataset's pairs against the truth, per regime: slope, correlation, signs, MAE,
    what a loop step leaves, and the share of the error that the higher orders explain linearly."""
    from rich.console import Console

    from ..bench.common import write_json
    from ..learning.scoring import score_model_on_data

    try:
        lo, hi = (float(v) for v in rms.split(","))
    except ValueError:
        _fail(f"--rms takes LOW,HIGH in rad, got {rms!r}")
    try:
        doc = score_model_on_data(model, directory, (lo, hi), gain)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    console = Console()
    console.print(_score_table(doc, f"lowfc data score: {doc['model_name']} on {directory} ({doc['pairs']} pairs; "
                                    f"current error {lo:g}-{hi:g} rad rms; step at gain {gain:g})"))
    write_json(doc, json_path, console)


def _score_table(doc: dict, title: str):
    from rich.table import Table

    table = Table(title=title)
    cols = ("pairs", "slope", "correlation", "sign_accuracy", "mae_rad", "step_left", "higher_order_share")
    table.add_column("regime")
    for head in ("pairs", "slope", "corr", "signs", "MAE rad", "step left", "HO share"):
        table.add_column(head, justify="right")
    for r in doc["rows"]:
        cells = [str(r["pairs"])] + [("-" if r.get(c) is None else f"{r[c]:.3f}") for c in cols[1:]]
        table.add_row(r["regime"], *cells)
    return table


@data_app.command("screens")
def data_screens(
    directory: Annotated[str, typer.Argument(help="library directory (shards and library.json); never committed")],
    preset: PresetOpt = "keck-l-night", set_: SetOpt = None,
    exposures: Annotated[int, typer.Option(help="exposures (science frames) in all")] = 5000,
    shard_exposures: Annotated[int, typer.Option(help="exposures per shard (one AO run each)")] = 250,
    seed: Annotated[int, typer.Option(help="base seed; shard k is its AO run with seed + 1000 k")] = 0,
    workers: WorkersOpt = 2,
):
    """Make a library of AO residual screens for an instrument's night conditions (conditions.ao), resumable: the
    intact shards on disk are kept."""
    from rich.console import Console

    from ..optics.ao_residuals import single_threaded

    single_threaded()  # before OOPAO's numba is imported: one AO loop per worker and core
    from ..files import resolve_instrument_config
    from ..files.screen_library import make_library
    from ..optics.instrument import build_optical_system
    from ..progress import ProgressReport

    try:
        cfg = resolve_instrument_config(preset, set_)
        if cfg.conditions is None or cfg.conditions.ao is None:
            _fail(f"instrument {cfg.name!r} has no conditions.ao (the AO set-up): use a night preset (keck-l-night, "
                  "scexao-night) or set conditions.ao")
        ao = cfg.conditions.ao
        if ao.simulator == "oopao":
            from ..optics.ao_residuals import oopao_available

            if not oopao_available():
                _fail("conditions.ao.simulator oopao needs OOPAO: pip install 'lowfc[ao]' (GPL-3.0-or-later), or "
                      "--set conditions.ao.simulator=ideal")
        pupil = build_optical_system(cfg).pupil
        shards = -(-exposures // max(shard_exposures, 1))
        t0 = time.perf_counter()
        with ProgressReport(f"data screens ({ao.simulator}, {ao.subapertures} subapertures)", shards,
                            unit="shards") as bar:
            m = make_library(directory, ao, cfg.telescope_diameter_m, pupil, exposures=exposures,
                             shard_exposures=shard_exposures, seed=seed, workers=workers,
                             progress=lambda k: bar.advance())
    except typer.Exit:
        raise
    except (ValueError, RuntimeError, ImportError) as e:
        _fail(str(e))
    except OSError as e:
        _fail(f"screen library {directory}: {e.strerror or e}")
    Console().print(f"{m['exposures']} exposures ({len(m['shards'])} shards) in {directory}, "
                    f"{time.perf_counter() - t0:.0f} s")


@data_app.command("screens-stats")
def data_screens_stats(
    directory: Annotated[str, typer.Argument(help="a screen library (lowfc data screens)")],
    preset: PresetOpt = "keck-l-night", set_: SetOpt = None,
    exposures: Annotated[int, typer.Option(help="the first exposures to read")] = 1000,
    seed: Annotated[int, typer.Option(help="the seed the library was made with")] = 0,
    json_path: Annotated[Optional[str], typer.Option("--json", help="write the statistics to this JSON file")] = None,
):
    """A screen library's residual for a night's instrument: rms, its low-order part a frame and how it
    correlates from frame to frame, the spatial PSD against von Karman's inside and beyond the control radius."""
    import json

    from ..evaluation.night import library_statistics

    if exposures < 1:
        _fail(f"--exposures must be at least 1, got {exposures}")
    from ..files import resolve_instrument_config
    from ..files.screen_library import LibraryMismatch, ScreenLibrary, library_identity
    from ..optics.instrument import Instrument

    try:
        cfg = resolve_instrument_config(preset, set_)
        if cfg.conditions is None or cfg.conditions.ao is None:
            _fail(f"instrument {cfg.name!r} has no conditions.ao")
        pupil = Instrument(cfg.observed()).system.pupil
        lib = ScreenLibrary(directory, expect=library_identity(cfg.conditions.ao, cfg.telescope_diameter_m, pupil,
                                                               seed))
        doc = library_statistics(cfg, lib, exposures)
    except typer.Exit:
        raise
    except (ValueError, FileNotFoundError, LibraryMismatch) as e:
        _fail(str(e))
    text = json.dumps(doc, indent=1)
    typer.echo(text)
    if json_path:
        from pathlib import Path

        Path(json_path).write_text(text)
