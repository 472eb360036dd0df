"""Training of the Tokyo Drift network: epochs, validation, early stopping, resumable checkpoints.

The data of a dataset directory is loaded in memory (frames stay float16 until a batch is
made), split by shard (the last shards validate), and the network trained with AdamW under a
cosine learning rate. Each epoch logs the training and validation losses (MAE of the magnitudes
in rad, BCE of the signs) and the validation sign accuracy over the modes with |target| above
``sign_accuracy_min_rad``. A checkpoint is written at the end of every epoch (safetensors for the
tensors, JSON for the rest: no pickle) and ``resume`` carries on from it; training stops
early when the validation loss has not improved for ``patience`` epochs or the time budget
runs out, and the best epoch's weights are kept.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from .network import InputNormalisation, NetworkConfig, TokyoDriftNet, magnitude_sign_loss

__all__ = ["TrainSettings", "TrainResult", "train", "evaluate_loss"]


@dataclass(frozen=True)
class TrainSettings:
    epochs: int = 12
    batch_size: int = 256
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    sign_weight: float = 1.0
    patience: int = 4
    max_minutes: float | None = None
    validation_fraction: float = 0.05
    sign_accuracy_min_rad: float = 0.05
    seed: int = 0
    threads: int | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainResult:
    network: TokyoDriftNet
    history: list = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0
    samples_per_s: float = 0.0
    stopped: str = ""


class _Data:
    """In-memory frames (float16), actuations and targets, normalised per batch."""

    def __init__(self, arrays: dict, norm: InputNormalisation):
        self.frames = torch.from_numpy(np.ascontiguousarray(arrays["log_contrast"]))
        self.act = torch.from_numpy(np.ascontiguousarray(arrays["actuation_rad"], dtype=np.float32))
        self.target = torch.from_numpy(np.ascontiguousarray(arrays["target_rad"], dtype=np.float32))
        self.norm = norm

    def __len__(self) -> int:
        return self.target.shape[0]

    def batch(self, idx: torch.Tensor):
        f = self.norm.frames_from_log(self.frames[idx].float())
        return f, self.norm.actuation(self.act[idx]), self.target[idx]


def _split(num_samples_per_shard: list[int], fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Train / validation indices by shard: the last shards (at least one when there are two) validate."""
    n_shards = len(num_samples_per_shard)
    n_val = max(1 if n_shards > 1 else 0, int(round(fraction * n_shards)))
    bounds = np.cumsum([0] + list(num_samples_per_shard))
    if n_val == 0:  # one shard: hold out its tail
        n = bounds[-1]
        cut = int(n * (1 - fraction))
        return np.arange(cut), np.arange(cut, n)
    cut = bounds[n_shards - n_val]
    return np.arange(cut), np.arange(cut, bounds[-1])


@torch.no_grad()
def evaluate_loss(net: TokyoDriftNet, data: _Data, idx: np.ndarray, settings: TrainSettings,
                  batch: int = 1024) -> dict:
    net.eval()
    tot = {"mae": 0.0, "bce": 0.0, "correct": 0, "counted": 0}
    for i in range(0, len(idx), batch):
        f, a, t = data.batch(torch.as_tensor(idx[i:i + batch]))
        mag, logit = net(f, a)
        _, mae, bce = magnitude_sign_loss(mag, logit, t, settings.sign_weight)
        tot["mae"] += float(mae) * len(t)
        tot["bce"] += float(bce) * len(t)
        sel = t.abs() > settings.sign_accuracy_min_rad
        tot["correct"] += int(((logit > 0) == (t > 0))[sel].sum())
        tot["counted"] += int(sel.sum())
    n = max(len(idx), 1)
    return {"val_mae_rad": tot["mae"] / n, "val_bce": tot["bce"] / n,
            "val_loss": (tot["mae"] + settings.sign_weight * tot["bce"]) / n,
            "val_sign_accuracy": tot["correct"] / max(tot["counted"], 1)}


# -- checkpoints: safetensors for tensors, JSON for the rest ------------------------------
def _save_checkpoint(directory: Path, net, opt, sched, best_state, meta: dict) -> None:
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().clone().contiguous() for k, v in net.state_dict().items()}
    tensors.update({f"best.{k}": v.clone().contiguous() for k, v in best_state.items()})
    osd = opt.state_dict()
    for pid, st in osd["state"].items():
        for k, v in st.items():
            tensors[f"optim.{pid}.{k}"] = (v if torch.is_tensor(v) else torch.tensor(v)).clone().contiguous()
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / "checkpoint.part.safetensors"
    save_file(tensors, str(tmp))
    os.replace(tmp, directory / "checkpoint.safetensors")
    doc = {**meta, "optim_param_groups": osd["param_groups"], "scheduler": sched.state_dict()}
    (directory / "checkpoint.part.json").write_text(json.dumps(doc))
    os.replace(directory / "checkpoint.part.json", directory / "checkpoint.json")


def _load_checkpoint(directory: Path, net, opt, sched):
    from safetensors.torch import load_file

    meta = json.loads((directory / "checkpoint.json").read_text())
    t = load_file(str(directory / "checkpoint.safetensors"))
    net.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    best = {k[5:]: v for k, v in t.items() if k.startswith("best.")}
    state: dict = {}
    for k, v in t.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["optim_param_groups"]})
    sched.load_state_dict(meta["scheduler"])
    return meta, best


def train(arrays: dict, shard_sizes: list[int], net_config: NetworkConfig, norm: InputNormalisation,
          settings: TrainSettings, checkpoint_dir=None, resume: bool = False, progress=None,
          epoch_callback=None) -> TrainResult:
    """Train a network on in-memory arrays (``dataset.load_arrays``); see the module docstring.

    ``progress(fraction_of_epoch)`` is called during an epoch, ``epoch_callback(epoch, row)``
    after each one (an Optuna pruner hooks in there and may raise to stop the run).
    """
    if settings.threads:
        torch.set_num_threads(settings.threads)
    torch.manual_seed(settings.seed)
    data = _Data(arrays, norm)
    tr, va = _split(shard_sizes, settings.validation_fraction)
    net = TokyoDriftNet(net_config)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(tr) / settings.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=settings.learning_rate,
                                                total_steps=settings.epochs * steps_per_epoch, pct_start=0.15)
    history, start_epoch, best_loss, best_epoch, spent = [], 0, float("inf"), -1, 0.0
    best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    ckdir = None if checkpoint_dir is None else Path(checkpoint_dir)
    if resume and ckdir is not None and (ckdir / "checkpoint.json").exists():
        meta, best_state = _load_checkpoint(ckdir, net, opt, sched)
        history, start_epoch = meta["history"], meta["epoch"] + 1
        best_loss, best_epoch, spent = meta["best_loss"], meta["best_epoch"], meta["seconds"]
    gen = torch.Generator().manual_seed(settings.seed)
    for _ in range(start_epoch):  # the same shuffles as an uninterrupted run
        torch.randperm(len(tr), generator=gen)
    stopped, seen = "epochs", 0
    t_start = time.perf_counter() - spent
    for epoch in range(start_epoch, settings.epochs):
        net.train()
        order = torch.as_tensor(tr)[torch.randperm(len(tr), generator=gen)]
        sums = np.zeros(3)
        for s in range(steps_per_epoch):
            idx = order[s * settings.batch_size:(s + 1) * settings.batch_size]
            f, a, t = data.batch(idx)
            mag, logit = net(f, a)
            loss, mae, bce = magnitude_sign_loss(mag, logit, t, settings.sign_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            sums += (loss.item(), mae.item(), bce.item())
            seen += len(idx)
            if progress is not None and s % 20 == 0:
                progress(epoch + s / steps_per_epoch)
        row = {"epoch": epoch, "train_loss": sums[0] / steps_per_epoch, "train_mae_rad": sums[1] / steps_per_epoch,
               "train_bce": sums[2] / steps_per_epoch, **evaluate_loss(net, data, va, settings),
               "lr": float(opt.param_groups[0]["lr"]), "seconds": time.perf_counter() - t_start}
        history.append(row)
        if row["val_loss"] < best_loss:
            best_loss, best_epoch = row["val_loss"], epoch
            best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        if ckdir is not None:
            _save_checkpoint(ckdir, net, opt, sched, best_state,
                             {"epoch": epoch, "history": history, "best_loss": best_loss, "best_epoch": best_epoch,
                              "seconds": row["seconds"], "settings": settings.to_dict(),
                              "network": net_config.to_dict(), "normalisation": norm.to_dict()})
        if epoch_callback is not None:
            epoch_callback(epoch, row)
        if epoch - best_epoch >= settings.patience:
            stopped = f"early stop: no validation improvement for {settings.patience} epochs"
            break
        if settings.max_minutes is not None and row["seconds"] > 60 * settings.max_minutes:
            stopped = f"time budget of {settings.max_minutes:g} min"
            break
    net.load_state_dict(best_state)
    net.eval()
    seconds = time.perf_counter() - t_start
    return TrainResult(net, history, best_epoch, seconds, seen / max(seconds - spent, 1e-9), stopped)
