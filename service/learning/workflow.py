"""What ``lowfc data generate`` and ``lowfc train`` do: datasets from a preset, models from datasets.

``make_dataset`` writes the shards missing from a dataset directory, in ``workers`` processes
(one torch thread each: the batched propagator runs faster that way on two cores than one
process with two threads). ``train_model`` makes any missing shards, trains, exports, and
writes the model directory with a card that records the time spent on data and on training,
the machine, and the command that retrains it.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import platform
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .dataset import DatasetSpec, generate, read_spec, shard_path
from .network import NetworkConfig
from ..estimators.td_inference import InputNormalisation
from .recipe import DataRecipe

__all__ = ["RECIPES", "load_recipe", "make_dataset", "train_model"]

RECIPES = {"ideal": DataRecipe, "randomised": DataRecipe.randomised, "mixed": DataRecipe.mixed}


def load_recipe(name_or_file: str) -> DataRecipe:
    """A named recipe ('ideal', 'randomised', 'mixed') or a JSON file of DataRecipe fields.

    The file may name a ``base`` recipe; its other fields then override that recipe's (a file
    without one gives every field that differs from DataRecipe's defaults)."""
    if name_or_file in RECIPES:
        return RECIPES[name_or_file]()
    p = Path(name_or_file)
    if not p.exists():
        raise ValueError(f"recipe {name_or_file!r} is neither {' nor '.join(RECIPES)} nor a JSON file")
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"recipe file {p}: not JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"recipe file {p}: a JSON object of recipe fields, not {type(doc).__name__}")
    base = doc.pop("base", None)
    if base is None:
        return DataRecipe.model_validate(doc)
    if base not in RECIPES:
        raise ValueError(f"recipe file {p}: base {base!r} is not one of {', '.join(RECIPES)}")
    return RECIPES[base](**doc)


def _worker(directory: str, spec_doc: dict, shards: list[int], queue) -> None:
    import torch

    torch.set_num_threads(1)
    spec = DatasetSpec.from_dict(spec_doc)
    generate(directory, spec, shards, progress=lambda k: queue.put(k), write_dataset_file=False)


def make_dataset(directory, spec: DatasetSpec, workers: int = 2, progress=None) -> dict:
    """Make the missing shards of a dataset directory; returns {shards_made, seconds, pairs_per_s}."""
    from .dataset import write_spec

    if spec.policy is not None:  # refused here, with the field that differs, not inside a worker
        from ..optics.instrument import Instrument

        spec.policy.load(Instrument(spec.instrument_config, seed=0))
    write_spec(directory, spec)
    todo = [k for k in range(spec.num_shards) if not shard_path(directory, k).exists()]
    t0 = time.perf_counter()
    if todo:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        parts = [todo[i::workers] for i in range(max(1, min(workers, len(todo))))]
        procs = [ctx.Process(target=_worker, args=(str(directory), spec.to_dict(), p, queue)) for p in parts]
        for p in procs:
            p.start()
        done = 0
        try:
            while done < len(todo):
                try:
                    queue.get(timeout=5.0)
                except Exception:
                    if not any(p.is_alive() for p in procs):
                        break
                    continue
                done += 1
                if progress is not None:
                    progress(done, len(todo))
        finally:
            for p in procs:
                p.join(timeout=60)
                if p.is_alive():
                    p.kill()
        missing = [k for k in todo if not shard_path(directory, k).exists()]
        if missing:
            raise RuntimeError(f"shard workers stopped with {len(missing)} shard(s) not made (first {missing[0]})")
    dt = time.perf_counter() - t0
    if todo:
        from .dataset import record_generation

        record_generation(directory, dt, len(todo))
    return {"shards_made": len(todo), "seconds": dt, "pairs_per_s": len(todo) * spec.shard_size / dt if todo else 0.0}


def machine() -> dict:
    import os

    import torch

    return {"cpu_count": os.cpu_count(), "machine": platform.machine(), "processor": platform.processor(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "gpu": False}


def checkpoint_dir(data_dir, out_dir) -> Path:
    """Where a training run keeps its checkpoint: beside the data, not in the (committed) model directory."""
    return Path(data_dir) / "checkpoints" / Path(out_dir).name


RANK_DATA = ("shards", "all")


def _rank_part(data_dir, spec: DatasetSpec, shards: list[int], settings, ranks, rank_data: str):
    """(arrays, RankShards or None, shards loaded): what this rank trains on (train.py's docstring)."""
    from .dataset import load_arrays
    from .train import RankShards, validation_shards

    keys = settings.data_keys()
    if ranks.world == 1 or rank_data == "all":
        return load_arrays(data_dir, shards, keys), None, shards
    n_val = validation_shards(len(shards), settings.validation_fraction)
    train_sh, val_sh = shards[:len(shards) - n_val], shards[len(shards) - n_val:]
    if settings.batch_size < ranks.world:
        raise ValueError(f"a batch of {settings.batch_size} cannot be shared by {ranks.world} ranks")
    if len(train_sh) < ranks.world:
        raise ValueError(f"{ranks.world} ranks need at least {ranks.world} training shards, {data_dir} has "
                         f"{len(train_sh)} (+ {len(val_sh)} validating): make more shards or use --rank-data all")
    mine = train_sh[ranks.rank::ranks.world]
    part = RankShards(len(mine) * spec.shard_size, len(val_sh) * spec.shard_size, len(train_sh) * spec.shard_size)
    return load_arrays(data_dir, mine + val_sh, keys), part, mine


def train_model(data_dir, out_dir, spec: DatasetSpec | None, settings, net_kwargs: dict | None = None,
                workers: int = 2, resume: bool = False, console=None, command: list[str] | None = None,
                rank_data: str = "shards", init_model=None):
    """Generate what is missing, train, and write the model directory; returns its card.

    ``data_dir``: a dataset directory, or a list of them made before (``spec`` None), of one
    instrument and shard size, trained on together: the on-policy loops of several rounds, say
    (``datasets``). ``rank_data`` (under torchrun): ``shards`` splits the training shards across the ranks,
    ``all`` gives every rank all of them (see ``train``'s module docstring). ``init_model``: a
    model directory to fine-tune (its network, its normalisation, which the settings must
    repeat, and its weights); the card then adds its cost to this run's. The cost counts the
    generation of each dataset once in a lineage: ``training.datasets_counted`` lists the
    identities (``DatasetSpec.identity``) of the datasets whose generation the card's cost
    includes, and a dataset the initial model's list holds (the loops of earlier rounds) adds
    only its training. A card from before the list counts none, so its datasets count again.
    """
    from ..optics.instrument import Instrument
    from ..progress import ProgressReport
    from .model_dir import WEIGHTS, save_model
    from .symmetry import training_flip_group, training_symmetries
    from .train import Ranks, train

    data_dirs = [Path(d) for d in data_dir] if isinstance(data_dir, (list, tuple)) else [Path(data_dir)]
    data_dir, out_dir = data_dirs[0], Path(out_dir)
    ranks = Ranks.from_env()
    _check_request(data_dirs, spec, ranks, rank_data)
    if not ranks.root:
        console = None
    t0 = time.perf_counter()
    if init_model is not None and spec is not None:  # refused before any shard is made, not after
        from .model_dir import check_matches, load_card

        check_matches(load_card(init_model), Instrument(spec.instrument_config, seed=0))
    gen = _make_data(data_dir, spec, workers, disable=not ranks.root)
    spec = read_spec(data_dir)
    if len(data_dirs) > 1:
        arrays, shards = datasets(data_dirs, settings.data_keys())
        rank_shards, loaded = None, shards
    else:
        shards = [k for k in range(spec.num_shards) if shard_path(data_dir, k).exists()]
        arrays, rank_shards, loaded = _rank_part(data_dir, spec, shards, settings, ranks, rank_data)
    inst = Instrument(spec.instrument_config, seed=0)
    norm = settings.normalisation(inst.unocculted_peak, spec.recipe.log_floor)
    net_cfg = NetworkConfig(frame_shape=tuple(inst.frame_shape), num_modes=inst.num_modes,
                            in_channels=norm.channels, **(net_kwargs or {}))
    init, init_card = None, None
    if init_model is not None:
        init_card, init_net, net_cfg, norm = _initial_network(init_model, inst, norm)
        init = (f"{init_card.name} {init_card.file_sha256(WEIGHTS)}", init_net.state_dict())
        resolves = init_card.flip_group().size > 0
        if resolves != settings.resolve_flip:
            raise ValueError(f"{init_model} {'resolves' if resolves else 'does not resolve'} the invisible sign "
                             f"flip: fine-tune it {'with' if resolves else 'without'} --resolve-flip")
    symmetries = training_symmetries(inst, settings)
    flip_group = training_flip_group(inst, settings, symmetries)
    with ProgressReport("training", settings.epochs, unit="epochs", disable=not ranks.root) as bar:
        result = train(arrays, [spec.shard_size] * len(shards), net_cfg, norm, settings,
                       checkpoint_dir(data_dir, out_dir), resume, progress=bar.update,
                       epoch_callback=_epoch_printer(console), symmetries=symmetries, rank_shards=rank_shards,
                       init=init, flip_group=flip_group, in_place=True)
    data = _data_record(data_dirs, gen, workers)
    card = _new_card(out_dir.name, spec.instrument_config, inst, norm, data, settings, result, symmetries,
                     flip_group, command, t0)
    if init_card is not None:
        _add_lineage(card, init_model, init_card, data.get("datasets", [data]))
    if ranks.world > 1:
        card["training"]["rank_data"] = rank_data
        card["training"]["rank0_shards"] = loaded if rank_shards is not None else "all"
    if not ranks.root:
        return None  # rank 0 writes the model directory
    return save_model(out_dir, result.network, card)


def _check_request(data_dirs, spec, ranks, rank_data: str) -> None:
    if rank_data not in RANK_DATA:
        raise ValueError(f"rank_data must be one of {', '.join(RANK_DATA)}, got {rank_data!r}")
    if len(data_dirs) > 1 and (spec is not None or ranks.world > 1):
        raise ValueError("several datasets are trained on as they are, on one rank: no data is made for them "
                         "(lowfc data generate makes each) and they do not run under torchrun")
    if ranks.world > 1 and spec is not None:
        raise ValueError("training on several ranks reads an existing dataset: make it first (lowfc data generate, "
                         "one job per shard range), then run lowfc train --data under torchrun")


def _make_data(data_dir, spec, workers: int, disable: bool) -> dict:
    """Make the shards of ``spec`` that are missing (none without a spec); the generation's record."""
    if spec is None:
        return {"shards_made": 0, "seconds": 0.0, "pairs_per_s": 0.0}
    from ..progress import ProgressReport

    missing = sum(not shard_path(data_dir, k).exists() for k in range(spec.num_shards))
    with ProgressReport("training data", missing, unit="shards to make", disable=disable) as bar:
        return make_dataset(data_dir, spec, workers, lambda d, n: bar.update(d))


def _epoch_printer(console):
    if console is None:
        return None
    return lambda e, row: console.print(
        f"epoch {e}: train {row['train_loss']:.4f}, val {row['val_loss']:.4f} "
        f"(MAE {row['val_mae_rad']:.4f} rad, BCE {row['val_bce']:.4f}), "
        f"sign accuracy {row['val_sign_accuracy']:.3f}, {row['seconds'] / 60:.1f} min")


def _new_card(name: str, cfg, inst, norm, data: dict, settings, result, symmetries, flip_group, command,
              t0: float) -> dict:
    """The card of a model just trained (``ModelCard``'s fields, before the weights' hash)."""
    from ..optics.modes import basis_name

    sets = data.get("datasets", [data])  # one record per dataset trained on
    card = {
        "name": name, "algorithm": "td", "preset": cfg.name, "instrument": cfg.model_dump(mode="json"),
        "coronagraph": cfg.coronagraph.kind,
        "modes": {"basis": basis_name(cfg.dm), "first_noll": inst.first_noll, "num_modes": inst.num_modes, "units": "rad"},
        "frame_shape": list(inst.frame_shape), "normalisation": norm.to_dict(),
        "inputs": {"frames": f"(B, {norm.channels}, ny, nx): channel 0 the current frame, 1 the previous, normalised"
                             + (", 2 their difference" if norm.channels == 3 else ""),
                   "actuation": "(B, modes): DM command change previous -> current, / actuation_scale_rad"},
        "outputs": {"magnitude": "(B, modes) rad", "sign_logits": "(B, modes): P(coefficient > 0) = sigmoid"
                    + ("; the sign_flip_group's common sign is set from the reversed pair" if flip_group else "")},
        "data": data,
        "training": {"settings": settings.to_dict(), "seconds": result.seconds, "samples_per_s": result.samples_per_s,
                     "best_epoch": result.best_epoch, "stopped": result.stopped, "history": result.history,
                     "total_minutes_data_and_training": (data["generation_seconds"] + result.seconds) / 60,
                     "datasets_counted": [e["identity"] for e in sets],
                     "minutes_this_run": (time.perf_counter() - t0) / 60,
                     "hardware": {**machine(), "torch_threads": result.threads},
                     "ranks": result.ranks, "augmentation": [sym.to_dict() for sym in symmetries]},
        "command": shlex.join(command if command is not None else ["lowfc"] + sys.argv[1:]),
        "metrics": {},
    }
    if flip_group:
        card["sign_flip_group"] = {
            "modes": [int(j) for j in flip_group], "noll": [inst.first_noll + int(j) for j in flip_group],
            "resolution": "reverse pair: the network on the pair reversed in time estimates the previous error; of "
                          "the flips of both, the one whose difference is nearest the DM change is kept"}
    return card


def _add_lineage(card: dict, init_model, init_card, sets: list[dict]) -> None:
    """The fine-tuned model's card: the initial model's chain, and the cost of both (each dataset's
    generation counted once in the lineage)."""
    from .model_dir import WEIGHTS

    before = float(init_card.training.get("total_minutes_data_and_training", 0.0))
    lineage = init_card.to_dict()
    card["init"] = {"model": str(init_model), "name": init_card.name,
                    "weights_sha256": init_card.file_sha256(WEIGHTS), "command": init_card.command,
                    "total_minutes_data_and_training": before,
                    # how the initial model was made, so the card tells the whole chain
                    **{k: lineage[k] for k in LINEAGE if k in lineage}}
    counted = list(init_card.training.get("datasets_counted", []))
    again = sum(e["generation_seconds"] for e in sets if e["identity"] in counted)
    card["training"]["total_minutes_data_and_training"] += before - again / 60
    card["training"]["datasets_counted"] = counted + [e["identity"] for e in sets if e["identity"] not in counted]
    card["training"]["generation_seconds_counted_before"] = again


LINEAGE = ("init", "loop_rounds", "averaged")  # what a card's ``init`` repeats of the initial model's card


def datasets(directories, keys) -> tuple[dict, list[int]]:
    """(arrays, shard indices) of several dataset directories trained on as one, in the order given
    (validation takes the last shards, so the last directory's). They must share the instrument,
    the shard size and the stored contrast floor (the recipes and policies may differ)."""
    from .dataset import read_shards, shard_indices

    seen = [Path(d).resolve() for d in directories]
    if len(set(seen)) < len(seen):
        raise ValueError(f"a dataset is given twice among {', '.join(map(str, directories))}")
    specs = [read_spec(d) for d in directories]
    first = specs[0].instrument_config.model_dump(mode="json")
    for d, sp in zip(directories[1:], specs[1:]):
        if sp.recipe.log_floor != specs[0].recipe.log_floor:
            raise ValueError(f"{d} stores contrasts floored at {sp.recipe.log_floor}, {directories[0]} at "
                             f"{specs[0].recipe.log_floor}: datasets trained on together must share the floor")
        if sp.instrument_config.model_dump(mode="json") != first:
            raise ValueError(f"{d} was made on another instrument than {directories[0]}: datasets trained on together "
                             f"must share it")
        if sp.shard_size != specs[0].shard_size:
            raise ValueError(f"{d} holds shards of {sp.shard_size} pairs, {directories[0]} of {specs[0].shard_size}: "
                             f"datasets trained on together must share the shard size")
    paths = [shard_path(d, k) for d in directories for k in shard_indices(d)]
    return read_shards(paths, keys), list(range(len(paths)))


def _data_record(directories, gen: dict, workers: int) -> dict:
    """The card's ``data``: the first dataset's fields as for one; with several, ``pairs`` and
    ``generation_seconds`` are their sums and ``datasets`` lists each."""
    from .dataset import generation_record

    def one(d: Path) -> dict:
        sp = read_spec(d)
        pairs = sum(shard_path(d, k).exists() for k in range(sp.num_shards)) * sp.shard_size
        return {"directory": str(d), "identity": sp.identity(), "recipe": sp.recipe.model_dump(mode="json"),
                "seed": sp.seed, "pairs": pairs,
                "shard_size": sp.shard_size, "generation_seconds": generation_record(d)["seconds"],
                **({} if sp.policy is None else {"policy": sp.policy.model_dump(mode="json")})}

    each = [one(d) for d in directories]
    record = {**each[0], "generation_seconds_this_run": gen["seconds"], "generation_pairs_per_s": gen["pairs_per_s"],
              "workers": workers}
    if len(each) > 1:
        record.update(pairs=sum(e["pairs"] for e in each),
                      generation_seconds=sum(e["generation_seconds"] for e in each), datasets=each)
    return record


@dataclass(frozen=True)
class LoopRounds:
    """On-policy rounds after the first training (``train_with_loop_rounds``): each makes
    ``pairs`` pairs along closed loops steered by the last model (``steps`` per loop, the loop
    gain uniform in ``gain_range``) and fine-tunes that model on them for ``epochs`` epochs at a
    peak learning rate of ``learning_rate``. ``average``: the model written is the mean of the
    weights of the last ``average`` rounds' models (1: the last round's own). Each round's
    fine-tuning moves the network by a step as large as the one before, so the last model is one
    draw among its neighbours; the mean of the chain's last steps is the steadier estimate
    (Polyak averaging, as in stochastic weight averaging). ``recipe``: the instruments the rounds'
    loops run on (None: the first training data's recipe)."""

    rounds: int = 0
    pairs: int = 50_000
    epochs: int = 3
    learning_rate: float = 5e-4
    steps: int = 10
    gain_range: tuple[float, float] = (0.2, 1.0)
    average: int = 1
    recipe: DataRecipe | None = None

    def __post_init__(self):
        if self.rounds < 0 or self.pairs < self.steps or self.epochs < 1 or not self.learning_rate > 0:
            raise ValueError(f"loop rounds: rounds >= 0, pairs >= steps, epochs >= 1 and learning_rate > 0, got "
                             f"{self.rounds}, {self.pairs}, {self.epochs} and {self.learning_rate}")
        if not 1 <= self.average <= max(self.rounds, 1):
            raise ValueError(f"loop rounds: the model averages 1 to {max(self.rounds, 1)} rounds (the rounds run), "
                             f"got {self.average}")
        from .dataset import LoopPolicy

        LoopPolicy(model="-", weights_sha256="-", steps=self.steps, gain_range=self.gain_range)  # their checks

    def to_dict(self) -> dict:
        d = {**asdict(self), "gain_range": list(self.gain_range)}
        if self.recipe is None:
            d.pop("recipe")
        else:
            d["recipe"] = self.recipe.model_dump(mode="json")
        return d


def round_paths(data_dir, out_dir, k: int, rounds: int, averaged: bool = False) -> tuple[Path, Path]:
    """(data, model) directories of round k: round 0 trains on ``data_dir``; round k's data is
    ``data_dir/rounds/NAME-loopK`` (NAME the model's: chains to two models from one dataset do not
    meet); every model but the last is ``data_dir/rounds/NAME-rK``, and the last too when the
    rounds are ``averaged`` (``out_dir`` is then their mean)."""
    base, name = Path(data_dir) / "rounds", Path(out_dir).name
    last = k == rounds and not averaged
    return (Path(data_dir) if k == 0 else base / f"{name}-loop{k}"), (Path(out_dir) if last else base / f"{name}-r{k}")


def train_with_loop_rounds(data_dir, out_dir, spec: DatasetSpec | None, settings, loop: LoopRounds,
                           net_kwargs: dict | None = None, workers: int = 2, resume: bool = False, console=None,
                           command: list[str] | None = None, init_model=None) -> dict:
    """Train on the data (round 0), then ``loop.rounds`` rounds of on-policy data and fine-tuning
    (DAgger: the training data follows the states the model's own loop visits). Each round's
    card adds the cost of the ones before it; returns the last card, written to ``out_dir``."""
    from .dataset import LoopPolicy
    from .train import Ranks

    if loop.rounds and Ranks.from_env().world > 1:
        raise ValueError("loop rounds run on one process: train the first model under torchrun, then the rounds "
                         "(lowfc data generate --policy, lowfc train --init) one by one")
    if loop.rounds == 0:
        return train_model(data_dir, out_dir, spec, settings, net_kwargs, workers, resume, console, command,
                           init_model=init_model)
    base = spec or read_spec(data_dir)
    if base.shard_size % loop.steps:  # refused before the first training, not after it
        raise ValueError(f"a round's shards hold whole loops: the shard size {base.shard_size} is not a multiple "
                         f"of the {loop.steps} steps per loop")
    command = command if command is not None else ["lowfc"] + sys.argv[1:]
    averaged = loop.average > 1
    _, model = round_paths(data_dir, out_dir, 0, loop.rounds, averaged)
    card = train_model(data_dir, model, spec, settings, net_kwargs, workers, resume, console, command,
                       init_model=init_model)
    tune = dataclasses.replace(settings, epochs=loop.epochs, learning_rate=loop.learning_rate)
    loop_recipe = base.recipe if loop.recipe is None else loop.recipe
    for k in range(1, loop.rounds + 1):
        data_k, model_k = round_paths(data_dir, out_dir, k, loop.rounds, averaged)
        policy = LoopPolicy.of_model(model, steps=loop.steps, gain_range=loop.gain_range)
        spec_k = DatasetSpec(base.instrument_config, loop_recipe, base.seed + k, base.shard_size,
                             pairs_to_shards(loop.pairs, base.shard_size), policy)
        if console is not None:
            console.print(f"round {k} of {loop.rounds}: on-policy data from {model}")
        card = train_model(data_k, model_k, spec_k, tune, None, workers, resume, console, command, init_model=model)
        model = model_k
    from .model_dir import write_card

    made = rounds_summary(data_dir, out_dir, loop.rounds, averaged)
    if averaged:
        card = average_models([round_paths(data_dir, out_dir, k, loop.rounds, True)[1]
                               for k in range(loop.rounds - loop.average + 1, loop.rounds + 1)], out_dir)
    card.loop_rounds = {**loop.to_dict(), "made": made}
    return write_card(out_dir, card)


def average_models(directories, out_dir):
    """Write ``out_dir``: the mean of the weights (and the batch-norm statistics) of model
    directories of one network, with the card of the last (renamed, without its campaign
    metrics), ``averaged`` listing them (names and weight hashes); its cost is the last one's,
    which includes the others'. Returns the card."""
    import torch

    from .model_dir import WEIGHTS, load_network, save_model

    loaded = [load_network(d) for d in directories]
    cards, nets = [c for c, _ in loaded], [n for _, n in loaded]
    if any(n.config != nets[0].config for n in nets):
        raise ValueError(f"the models {[str(d) for d in directories]} are not one network: they cannot be averaged")
    states = [n.state_dict() for n in nets]
    mean = {k: (torch.stack([st[k] for st in states]).mean(0) if v.is_floating_point() else v)
            for k, v in states[-1].items()}  # integer entries (batch-norm step counts): the last model's
    net = nets[-1]
    net.load_state_dict(mean)
    card = {**{k: v for k, v in cards[-1].to_dict().items() if k != "metrics"},  # campaigns measure a model,
            "name": Path(out_dir).name,                                                # not its mean
            "averaged": [{"name": c.name, "weights_sha256": c.file_sha256(WEIGHTS)} for c in cards]}
    return save_model(out_dir, net.eval(), card)


def rounds_summary(data_dir, out_dir, rounds: int, averaged: bool = False) -> list[dict]:
    """One row per round of a ``train_with_loop_rounds`` run, read from the rounds' cards: the
    model (name, weight hash), its data (directory, pairs, seed), the minutes of data and of
    training, the epochs run and the best validation MAE, so the last card tells the whole chain."""
    from .model_dir import WEIGHTS, load_card

    rows = []
    for k in range(rounds + 1):
        c = load_card(round_paths(data_dir, out_dir, k, rounds, averaged)[1])
        t, best = c.training, c.training["history"][c.training["best_epoch"]]
        rows.append({"round": k, "name": c.name, "weights_sha256": c.file_sha256(WEIGHTS),
                     "data": c.data["directory"], "pairs": c.data["pairs"], "seed": c.data["seed"],
                     "generation_minutes": c.data["generation_seconds"] / 60, "training_minutes": t["seconds"] / 60,
                     "epochs_run": len(t["history"]), "stopped": t["stopped"], "val_mae_rad": best["val_mae_rad"],
                     "val_sign_accuracy": best["val_sign_accuracy"]})
    return rows


def _initial_network(directory, instrument, norm):
    """(card, network, its config, its normalisation) of a model to fine-tune, checked against the
    data's instrument and the normalisation the settings make. The instrument's peak is a float32
    sum whose last digits depend on the thread count: float fields within 1e-5 (relative) agree,
    and the model's own normalisation is kept."""
    from .model_dir import check_matches, load_network

    card, net = load_network(directory)
    check_matches(card, instrument)
    have, want = card.normalisation.model_dump(), norm.to_dict()
    same = set(have) == set(want) and all(
        np.isclose(have[k], want[k], rtol=1e-5, atol=0)
        if isinstance(want[k], float) and isinstance(have[k], (int, float)) else have[k] == want[k] for k in want)
    if not same:
        raise ValueError(f"{directory} normalises its inputs as {have}, these settings as {want}: give the same "
                         f"--soft-floor and --difference-scale")
    return card, net, net.config, InputNormalisation(**have)


def campaign_metrics_into_card(out_dir, name: str, rows: list[dict]) -> None:
    """Record a campaign's rows in a model card (``metrics[name]``), rewriting its hash-free part only."""
    from .model_dir import load_card, write_card

    card = load_card(out_dir)
    card.metrics[name] = [{k: r[k] for k in ("x", "trials", "converged_fraction", "final_rms_mean",
                                             "final_rms_median") if k in r} for r in rows]
    write_card(out_dir, card)


def pairs_to_shards(pairs: int, shard_size: int) -> int:
    return max(1, int(np.ceil(pairs / shard_size)))
