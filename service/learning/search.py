"""``lowfc train --search N``: hyper-parameter search, the paper's Bayesian optimisation with Hyperband.

Optuna's TPE sampler proposes the learning rate, batch size, conv channels, dense width and
depth, and the sign-loss weight; its Hyperband pruner stops trials whose validation loss after
an epoch is behind. The study lives in a SQLite file, so a search that is interrupted, or run
again with more trials, resumes where it stopped. Every trial trains on the same dataset (made
first if ``spec`` is given); the objective is the best validation MAE + BCE (``objective_value``).
``n_trials`` counts the trials of the study in all, finished ones included.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

__all__ = ["run_search", "suggest"]


def objective_value(row: dict) -> float:
    """What trials are compared on: validation MAE (rad) + BCE, unweighted, whatever each trial's
    sign_weight (a training setting only, or the search would learn to lower the weight)."""
    return row["val_mae_rad"] + row["val_bce"]


def suggest(trial) -> tuple[dict, dict]:
    """(TrainSettings fields, NetworkConfig fields) for one trial."""
    lr = trial.suggest_float("learning_rate", 3e-4, 6e-3, log=True)
    batch = trial.suggest_categorical("batch_size", [128, 256, 512])
    sign_weight = trial.suggest_float("sign_weight", 0.3, 3.0, log=True)
    width = trial.suggest_categorical("first_channels", [8, 16, 32])
    depth = trial.suggest_int("conv_layers", 3, 4)
    dense = trial.suggest_categorical("dense_width", [256, 512, 1024])
    dense_layers = trial.suggest_int("dense_layers", 1, 3)
    channels = tuple(min(width * 2**k, 256) for k in range(depth))
    return ({"learning_rate": lr, "batch_size": batch, "sign_weight": sign_weight},
            {"channels": channels, "dense": (dense,) * dense_layers})


def run_search(data_dir, spec, settings, n_trials: int, storage_file, workers: int = 2, console=None,
               study_name: str = "lowfc-td") -> dict:
    """Run (or resume) the study; returns the best trial's number, value and parameters."""
    import optuna

    from ..optics.instrument import Instrument
    from .dataset import load_arrays, read_spec, shard_path
    from .network import NetworkConfig
    from .symmetry import training_flip_group, training_symmetries
    from .train import train
    from .workflow import make_dataset

    if n_trials < 1:
        raise ValueError(f"--search takes a number of trials >= 1, got {n_trials}")
    if spec is not None:
        make_dataset(data_dir, spec, workers)
    spec = read_spec(data_dir)
    shards = [k for k in range(spec.num_shards) if shard_path(data_dir, k).exists()]
    arrays = load_arrays(data_dir, shards, settings.data_keys())
    inst = Instrument(spec.instrument_config, seed=0)
    norm = settings.normalisation(inst.unocculted_peak, spec.recipe.log_floor)
    symmetries = training_symmetries(inst, settings)
    flip_group = training_flip_group(inst, settings, symmetries)
    Path(storage_file).parent.mkdir(parents=True, exist_ok=True)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = f"sqlite:///{Path(storage_file).resolve()}"
    pruner = optuna.pruners.HyperbandPruner(min_resource=1, max_resource=settings.epochs, reduction_factor=3)
    study = optuna.create_study(study_name=study_name, storage=storage, load_if_exists=True, direction="minimize",
                                pruner=pruner)
    # The sampler's state is not stored: seed it past the trials already run, so a resumed search
    # does not propose its first trials again.
    study.sampler = optuna.samplers.TPESampler(seed=settings.seed + len(study.trials))

    def objective(trial):
        train_fields, net_fields = suggest(trial)
        net_cfg = NetworkConfig(frame_shape=tuple(inst.frame_shape), num_modes=inst.num_modes, in_channels=norm.channels,
                                **net_fields)

        def report(epoch, row):
            trial.report(objective_value(row), epoch)
            if trial.should_prune():
                raise optuna.TrialPruned()

        res = train(arrays, [spec.shard_size] * len(shards), net_cfg, norm, replace(settings, **train_fields),
                    epoch_callback=report, symmetries=symmetries, flip_group=flip_group)
        best = min(objective_value(h) for h in res.history)
        trial.set_user_attr("parameters", res.network.num_parameters())
        trial.set_user_attr("val_sign_accuracy", max(h["val_sign_accuracy"] for h in res.history))
        if console is not None:
            console.print(f"trial {trial.number}: val loss {best:.4f} with {trial.params}")
        return best

    done = len([t for t in study.trials if t.state.is_finished()])
    study.optimize(objective, n_trials=max(0, n_trials - done))
    b = study.best_trial
    return {"number": b.number, "value": b.value, "params": b.params, "trials": len(study.trials),
            "sampler": type(study.sampler).__name__, "pruner": type(study.pruner).__name__}
