"""``lowfc train`` (a Tokyo Drift model, optionally after its data, a search or on-policy rounds) and
``lowfc models`` (model directories)."""

from __future__ import annotations

from typing import Annotated, Literal, Optional

import typer

from .common import PresetOpt, SetOpt, _fail
from .data import (LoopGainOpt, LoopStepsOpt, PolicyOpt, RecipeOpt, ShardSizeOpt, WorkersOpt, _dataset_spec,
                   _gain_range)

models_app = typer.Typer(help="Tokyo Drift model directories.", no_args_is_help=True)


def train(
    out: Annotated[str, typer.Option(help="model directory to write (models/NAME)")],
    data: Annotated[str, typer.Option(
        help="dataset directory (made first when --pairs is given); several made before, comma-separated, are "
             "trained on together (one instrument and shard size: the loops of several rounds; the last one's "
             "last shards validate, the first one keeps the checkpoint)")],
    preset: PresetOpt = "keck-nirc2-lp-vortex", set_: SetOpt = None, recipe: RecipeOpt = "randomised",
    pairs: Annotated[Optional[int], typer.Option(help="make this many pairs first (missing shards only)")] = None,
    shard_size: ShardSizeOpt = 5000,
    seed: Annotated[int, typer.Option(help="data and training seed")] = 0,
    workers: WorkersOpt = 2,
    epochs: Annotated[int, typer.Option()] = 12,
    batch_size: Annotated[int, typer.Option()] = 256,
    learning_rate: Annotated[float, typer.Option()] = 2e-3,
    patience: Annotated[int, typer.Option(help="early stop after this many epochs without improvement")] = 4,
    relative_floor: Annotated[Optional[float], typer.Option(
        help="weigh each sample's magnitude error by 1 / (its rms + this, rad): precision relative to the error")] = None,
    max_minutes: Annotated[Optional[float], typer.Option(help="stop after this much training time")] = None,
    threads: Annotated[Optional[int], typer.Option(
        help="torch threads while training (default: this machine's cores, shared among torchrun's ranks; "
             "OMP_NUM_THREADS=1 for the data workers does not limit it)")] = None,
    precision: Annotated[Literal["fp32", "bf16"], typer.Option(  # lowfc.learning.train.TRAIN_PRECISIONS
        help="fp32, or bf16: the forward pass under bfloat16 autocast (for CPUs with AMX or AVX512-BF16; "
             "weights, optimiser and the exported graphs stay float32)")] = "fp32",
    augment: Annotated[bool, typer.Option(
        help="map each training pair by a random symmetry of the instrument (frame flips, mode signs)")] = False,
    resolve_flip: Annotated[bool, typer.Option(
        help="for a coronagraph whose frame hides a common sign flip (a vector vortex's even modes): score those "
             "signs up to the flip, train on pairs both ways in time, set the flip from the reversed pair")] = False,
    soft_floor: Annotated[float, typer.Option(
        help="contrast added to the frames before the log: squeezes the dark pixels' detector noise")] = 0.0,
    difference_scale: Annotated[float, typer.Option(
        help="> 0: the frame difference as a third input, asinh(difference / this contrast)")] = 0.0,
    channels: Annotated[str, typer.Option(help="conv channels, comma-separated")] = "16,32,64,128",
    dense: Annotated[str, typer.Option(help="dense layers, comma-separated")] = "512,512",
    resume: Annotated[bool, typer.Option(help="carry on from the checkpoint in DATA/checkpoints/NAME")] = False,
    rank_data: Annotated[Literal["shards", "all"], typer.Option(  # lowfc.learning.workflow.RANK_DATA
        help="under torchrun: 'shards' splits the training shards across the ranks, 'all' gives each rank all")] = "shards",
    search: Annotated[Optional[int], typer.Option(help="run an Optuna TPE + Hyperband search of this many trials")] = None,
    study: Annotated[str, typer.Option(help="SQLite file of the search (resumes)")] = "out/td-search.sqlite",
    init: Annotated[Optional[str], typer.Option(
        help="fine-tune this model directory (its network and weights; repeat its normalisation options)")] = None,
    policy: PolicyOpt = None, loop_steps: LoopStepsOpt = 10, loop_gain: LoopGainOpt = "0.2,1.0",
    loop_rounds: Annotated[int, typer.Option(
        help="then this many rounds of on-policy data (closed loops the last model steers) and fine-tuning")] = 0,
    loop_pairs: Annotated[int, typer.Option(help="pairs of each round")] = 50_000,
    loop_epochs: Annotated[int, typer.Option(help="fine-tuning epochs of each round")] = 3,
    loop_learning_rate: Annotated[float, typer.Option(help="peak learning rate of the rounds")] = 5e-4,
    loop_average: Annotated[int, typer.Option(
        help="the model is the mean of the weights of the last this many rounds (1: the last round's model)")] = 1,
    loop_recipe: Annotated[Optional[str], typer.Option(
        help="the rounds' loops run on this recipe's instruments (a name or a JSON file, as --recipe; "
             "default: the first training data's recipe)")] = None,
):
    """Train a Tokyo Drift model into a model directory (card and safetensors weights; its ONNX graph cached)."""
    from rich.console import Console

    console = Console()
    spec = _spec_to_make(preset, set_, recipe, pairs, shard_size, seed, policy, loop_steps, loop_gain)
    settings = _train_settings(epochs=epochs, batch_size=batch_size, learning_rate=learning_rate, patience=patience,
                               max_minutes=max_minutes, seed=seed, relative_floor_rad=relative_floor, augment=augment,
                               soft_floor=soft_floor, difference_scale=difference_scale, resolve_flip=resolve_flip,
                               threads=threads, precision=precision)
    net = _network(channels, dense)
    datasets = _datasets(data, pairs, search, init, policy, loop_rounds, loop_recipe)
    loop = _loop_rounds(loop_rounds, loop_pairs, loop_epochs, loop_learning_rate, loop_steps, loop_gain, loop_average,
                        loop_recipe)
    try:
        if search:
            _search(datasets, spec, settings, search, study, workers, console)
            return
        card = _fit(datasets, out, spec, settings, loop, net, workers, resume, console, rank_data, init)
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        _fail(str(e))
    if card is None:  # a rank other than 0 of a distributed run: rank 0 wrote the model
        return
    t = card.training
    console.print(f"wrote {out}: {card.parameters} parameters, best epoch {t['best_epoch']} "
                  f"({t['stopped']}), {t['total_minutes_data_and_training']:.1f} min with the data")


def _spec_to_make(preset, set_, recipe, pairs, shard_size, seed, policy, loop_steps, loop_gain):
    """The dataset that --pairs asks to make first (None: the data are there)."""
    try:
        return (_dataset_spec(preset, set_, recipe, pairs, shard_size, seed, policy, loop_steps, loop_gain)
                if pairs else None)
    except ValueError as e:
        _fail(str(e))


def _train_settings(**fields):
    from ..learning.train import TrainSettings

    try:
        return TrainSettings(**fields)
    except ValueError as e:
        _fail(str(e))


def _network(channels: str, dense: str) -> dict:
    """The network's shape: its conv channels and dense layers."""
    try:
        return {"channels": tuple(int(c) for c in channels.split(",")),
                "dense": tuple(int(c) for c in dense.split(","))}
    except ValueError:
        _fail(f"--channels and --dense are comma-separated whole numbers, got {channels!r} and {dense!r}")


def _datasets(data: str, pairs, search, init, policy, loop_rounds, loop_recipe) -> str | list[str]:
    """The --data directory (or several, trained on together), once the options are known to go together."""
    if search and (init or loop_rounds):
        _fail("--search trains new networks: it takes no --init or --loop-rounds")
    if loop_rounds and policy:
        _fail("--loop-rounds makes its own policies (the last model of each round): give no --policy")
    if loop_recipe is not None and not loop_rounds:
        _fail("--loop-recipe is the recipe of the --loop-rounds: give --loop-rounds too")
    data_dirs = [d for d in data.split(",") if d]
    if not data_dirs:
        _fail("--data names no dataset directory")
    if len(data_dirs) > 1 and (pairs or search or loop_rounds):
        _fail("several --data directories are trained on as they are: no --pairs, --search or --loop-rounds")
    return data_dirs[0] if len(data_dirs) == 1 else data_dirs


def _loop_rounds(rounds, pairs, epochs, learning_rate, steps, gain, average, recipe):
    from ..learning.workflow import LoopRounds, load_recipe

    try:
        return LoopRounds(rounds, pairs, epochs, learning_rate, steps, _gain_range(gain), average,
                          None if recipe is None else load_recipe(recipe))
    except ValueError as e:
        _fail(str(e))


def _search(data: str, spec, settings, trials: int, study: str, workers: int, console) -> None:
    from ..learning.search import run_search

    best = run_search(data, spec, settings, trials, study, workers=workers, console=console)
    console.print(f"best trial {best['number']}: validation loss {best['value']:.4f}, {best['params']}")


def _fit(datasets, out, spec, settings, loop, net, workers, resume, console, rank_data, init):
    """The model card written (None on a rank other than 0): plain training, or with on-policy rounds."""
    from ..learning.workflow import train_model, train_with_loop_rounds

    if loop.rounds:
        return train_with_loop_rounds(datasets, out, spec, settings, loop, net, workers, resume, console,
                                      init_model=init)
    return train_model(datasets, out, spec, settings, net, workers, resume, console, rank_data=rank_data,
                       init_model=init)


@models_app.command("export")
def models_export(
    directories: Annotated[list[str], typer.Argument(help="model directories (card.json, weights.safetensors)")],
    out: Annotated[Optional[str], typer.Option(help="also write the graph to this .onnx file (one directory)")] = None,
):
    """Export each model's ONNX graph from its weights into the cache (what the first load would do)."""
    import time
    from pathlib import Path

    from ..learning.model_dir import ModelDirectoryError, onnx_cache_dir, onnx_graph

    if out is not None and len(directories) != 1:
        _fail("--out writes one model's graph: give one directory")
    for d in directories:
        t0 = time.perf_counter()
        try:
            graph = onnx_graph(d)
        except ModelDirectoryError as e:
            _fail(str(e))
        typer.echo(f"{d}: {len(graph) / 1e6:.1f} MB graph in {onnx_cache_dir()} ({time.perf_counter() - t0:.1f} s)")
        if out is not None:
            Path(out).write_bytes(graph)
            typer.echo(f"wrote {out}")
