"""Training of the Tokyo Drift network: epochs, validation, early stopping, resumable checkpoints.

The data of a dataset directory is loaded in memory (frames stay float16 until a batch is
made), split by shard (the last shards validate), and the network trained with AdamW under a
one-cycle learning rate (15 % warm-up, then cosine annealing). Each epoch logs the training and validation losses (MAE of the magnitudes
in rad, BCE of the signs) and the validation sign accuracy over the modes with |target| above
``sign_accuracy_min_rad``. A checkpoint is written at the end of every epoch (one safetensors file:
the tensors, and the rest as JSON in its metadata; no pickle) and ``resume`` carries on from it,
refusing a checkpoint of another run (settings, network, data size); training stops
early when the validation loss has not improved for ``patience`` epochs or the time budget
runs out, and the best epoch's weights are kept.

Several ranks (``torchrun --nproc_per_node N lowfc train ...``): DistributedDataParallel on an
existing engine, gloo on CPU, nccl on GPU; DDP averages the gradients. Two placements of the data
(``workflow.train_model``'s ``rank_data``):

- ``shards`` (the default): the training shards are split across the ranks (rank r holds
  shards r, r + N, ... of them, 1/N of the data in memory) and each rank draws its share of
  every global batch from its own shards (``RankShards``). The steps per epoch are those of the
  whole data; a rank with fewer samples wraps round its own. The loss curve is that of one rank
  up to the draw of the batches.
- ``all``: every rank holds all the data, draws the same shuffled order and takes its share of
  every batch (rank r takes samples r, r + N, ...), so N ranks follow the 1-rank run of the
  same global batch (up to batch-norm statistics, which are each rank's).

Every rank validates on the whole validation split (the same weights give the same
decisions); rank 0 alone writes checkpoints and reports progress.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from .network import NetworkConfig, TokyoDriftNet, magnitude_sign_loss
from ..estimators.td_inference import InputNormalisation, reverse_pair
from .symmetry import apply_symmetries

__all__ = ["TRAIN_PRECISIONS", "PairData", "Ranks", "RankShards", "TrainSettings", "TrainResult", "train", "training_step",
           "evaluate_loss", "validation_shards", "sign_hits"]

CHECKPOINT = "checkpoint.safetensors"
TRAIN_PRECISIONS = ("fp32", "bf16")  # TrainSettings.precision


@dataclass(frozen=True)
class TrainSettings:
    epochs: int = 12
    batch_size: int = 256
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    sign_weight: float = 1.0
    relative_floor_rad: float | None = None  # see network.magnitude_sign_loss
    augment: bool = False  # each training sample mapped by a random symmetry of the instrument (symmetry.py)
    # The signs a frame cannot show (symmetry.invisible_sign_flip) scored up to their common flip, half of
    # each batch's pairs in reverse time; the estimator sets that flip from the pair (network.resolve_sign_flip).
    resolve_flip: bool = False
    soft_floor: float = 0.0  # contrast added before the log of the frames (network.InputNormalisation)
    difference_scale: float = 0.0  # > 0: the frame difference as a third input channel (the same)
    patience: int = 4
    max_minutes: float | None = None
    validation_fraction: float = 0.05
    sign_accuracy_min_rad: float = 0.05
    seed: int = 0
    # torch's threads while training (None: the cores this process may run on, shared among the ranks;
    # not OMP_NUM_THREADS, which the loop and the data workers set to 1 for numpy's small matrices)
    threads: int | None = None
    # "bf16": the forward pass under bfloat16 autocast (weights, optimiser and loss in float32), for CPUs
    # with bfloat16 matrix units (AMX, AVX512-BF16); "fp32": everything in float32. Validation and the
    # exported graphs are float32 either way.
    precision: str = "fp32"

    def __post_init__(self):
        if self.precision not in TRAIN_PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(TRAIN_PRECISIONS)}, got {self.precision!r}")
        for name in ("epochs", "batch_size", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be at least 1 (or None: the machine's cores), got {self.threads}")
        if not self.soft_floor >= 0 or not self.difference_scale >= 0:
            raise ValueError(f"soft_floor and difference_scale are contrasts, >= 0, got {self.soft_floor} and "
                             f"{self.difference_scale}")
        if not self.learning_rate > 0 or not 0 < self.validation_fraction < 1:
            raise ValueError(f"learning_rate must be > 0 and validation_fraction in (0, 1), got "
                             f"{self.learning_rate} and {self.validation_fraction}")

    def to_dict(self) -> dict:
        return asdict(self)

    def data_keys(self) -> tuple[str, ...]:
        """The arrays of a dataset that training reads (the previous frame's error for reversed pairs)."""
        return ("log_contrast", "actuation_rad", "target_rad") + (("initial_rad",) if self.resolve_flip else ())

    def normalisation(self, peak: float, log_floor: float) -> InputNormalisation:
        """The network's input map for an instrument's peak and a dataset's floor, with these settings'."""
        return InputNormalisation(peak=peak, log_floor=log_floor, soft_floor=self.soft_floor,
                                  difference_scale=self.difference_scale)


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training ranks (one rank without ``torchrun``)."""

    rank: int = 0
    world: int = 1

    @classmethod
    def from_env(cls) -> "Ranks":
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        return cls(dist.get_rank(), dist.get_world_size())

    @property
    def root(self) -> bool:
        return self.rank == 0

    def mean(self, values) -> np.ndarray:
        """The mean over the ranks of a small float vector."""
        v = np.asarray(values, dtype=np.float64)
        if self.world == 1:
            return v
        import torch.distributed as dist

        t = torch.as_tensor(v)
        dist.all_reduce(t)
        return t.numpy() / self.world

    def any(self, flag: bool) -> bool:
        """True on every rank if it is true on one (a stop decision all ranks must share)."""
        return bool(self.mean([float(flag)])[0] > 0)


def training_threads(settings: TrainSettings, world: int = 1) -> int:
    """torch's threads for a training run: ``settings.threads``, or the cores this process may run on
    shared among ``world`` ranks. On the 2-core machine the shipped models train on, the shipped
    network trains about 1.7 times faster on both cores than on one (docs/results.md, Speed), where
    numpy's small matrices are fastest on one."""
    if settings.threads:
        return int(settings.threads)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, world))


@dataclass
class TrainResult:
    network: TokyoDriftNet
    history: list = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0
    samples_per_s: float = 0.0
    stopped: str = ""
    ranks: int = 1
    threads: int = 1  # torch's, while training (``training_threads``)


class PairData:
    """In-memory frames (float16), actuations and targets, normalised per batch. The non-linear
    parts of the map (the soft floor, the difference channel) are made once at load, into copies,
    or with ``in_place`` the soft floor over the stored frames themselves (``arrays["log_contrast"]``
    then holds the soft log: for a caller that drops its arrays, one copy of the frames fewer in
    memory, 4.4 GB for the 270 000 pairs of the shipped model's last step)."""

    def __init__(self, arrays: dict, norm: InputNormalisation, in_place: bool = False):
        stored = torch.from_numpy(np.ascontiguousarray(arrays["log_contrast"]))
        self.frames = stored if norm.soft_floor <= 0 or in_place else torch.empty_like(stored)
        self.difference = None if norm.channels == 2 else torch.empty_like(stored[:, :1])
        if norm.soft_floor > 0 or self.difference is not None:
            # Chunks of 256 pairs keep the float32 intermediates in cache (lowfc bench data times this
            # against the two passes over chunks of 4096 of before).
            for i in range(0, stored.shape[0], 256):
                frames, difference = norm.from_stored(stored[i:i + 256])
                if norm.soft_floor > 0:
                    self.frames[i:i + 256] = frames
                if self.difference is not None:
                    self.difference[i:i + 256] = difference
        self.act = torch.from_numpy(np.ascontiguousarray(arrays["actuation_rad"], dtype=np.float32))
        self.target = torch.from_numpy(np.ascontiguousarray(arrays["target_rad"], dtype=np.float32))
        self.initial = (None if "initial_rad" not in arrays
                        else torch.from_numpy(np.ascontiguousarray(arrays["initial_rad"], dtype=np.float32)))
        self.norm = norm

    def __len__(self) -> int:
        return self.target.shape[0]

    def batch(self, idx: torch.Tensor):
        f = self.norm.scale_log(self.frames[idx].float())
        if self.difference is not None:
            f = torch.cat([f, self.difference[idx].float()], dim=1)
        return f, self.norm.actuation(self.act[idx]), self.target[idx]

    def reversed_in_part(self, idx: torch.Tensor, f, a, t, generator: torch.Generator):
        """A random half of a batch's pairs in reverse time (``network.reverse_pair``): the previous
        frame's error, ``initial_rad``, is their target."""
        if self.initial is None:
            raise ValueError("reversed pairs need the data's initial_rad (the previous frame's error)")
        sel = torch.rand(len(idx), generator=generator) < 0.5
        f, a, t = f.clone(), a.clone(), t.clone()
        f[sel], a[sel], t[sel] = reverse_pair(f[sel]), -a[sel], self.initial[idx[sel]]
        return f, a, t


def training_step(model, opt, frames, actuation, target, settings: TrainSettings, channels_last: bool = True,
                  flip_group: torch.Tensor | None = None):
    """One optimiser step on a batch; returns (loss, MAE, BCE). The frames go in channels-last when
    the network's weights are (``train`` puts them so; ``lowfc bench train`` times both layouts), the
    forward pass under bfloat16 autocast with ``settings.precision`` "bf16"."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=settings.precision == "bf16"):
        mag, logit = model(frames.contiguous(memory_format=fmt), actuation)
    mag, logit = mag.float(), logit.float()  # the loss in float32 (no copy when they are already)
    loss, mae, bce = magnitude_sign_loss(mag, logit, target, settings.sign_weight, settings.relative_floor_rad,
                                         flip_group)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss, mae, bce


def validation_shards(n_shards: int, fraction: float) -> int:
    """How many of the last shards validate (at least one when there are two)."""
    return max(1 if n_shards > 1 else 0, int(round(fraction * n_shards)))


@dataclass(frozen=True)
class RankShards:
    """This rank's part of a dataset split across ranks: the arrays given to ``train`` hold its
    ``local_train`` training samples first, then the validation samples; ``global_train`` is the
    training samples of all ranks (what sets the steps per epoch)."""

    local_train: int
    validation: int
    global_train: int


def _split(num_samples_per_shard: list[int], fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Train / validation indices by shard: the last shards (at least one when there are two) validate."""
    n_shards = len(num_samples_per_shard)
    n_val = validation_shards(n_shards, fraction)
    bounds = np.cumsum([0] + list(num_samples_per_shard))
    if n_val == 0:  # one shard: hold out its tail
        n = bounds[-1]
        cut = int(n * (1 - fraction))
        return np.arange(cut), np.arange(cut, n)
    cut = bounds[n_shards - n_val]
    return np.arange(cut), np.arange(cut, bounds[-1])


def sign_hits(logits: torch.Tensor, target: torch.Tensor, min_rad: float, flip_group: torch.Tensor | None = None):
    """(right signs, signs counted) over the targets above ``min_rad``. With ``flip_group``, each
    sample's group counts with the better of its two flips, as the loss scores it: this measures
    the signs within the group, not the common one (which the estimator sets from the pair), and
    is above a coin toss's 0.5 for a network that reads nothing there."""
    sel = target.abs() > min_rad
    right = ((logits > 0) == (target > 0)) & sel
    if flip_group is None:
        return int(right.sum()), int(sel.sum())
    g = flip_group[None, :]
    in_g, counted_g = (right & g).sum(dim=1), (sel & g).sum(dim=1)
    return int((right & ~g).sum() + torch.maximum(in_g, counted_g - in_g).sum()), int(sel.sum())


@torch.no_grad()
def evaluate_loss(net: TokyoDriftNet, data: PairData, idx: np.ndarray, settings: TrainSettings,
                  batch: int = 1024, flip_group: torch.Tensor | None = None) -> dict:
    """Validation losses and sign accuracy (with ``flip_group``, its signs up to their common flip,
    the better of the two per sample, as the loss scores them)."""
    net.eval()
    tot = {"loss": 0.0, "mae": 0.0, "bce": 0.0, "correct": 0, "counted": 0}
    for i in range(0, len(idx), batch):
        f, a, t = data.batch(torch.as_tensor(idx[i:i + batch]))
        mag, logit = net(f.contiguous(memory_format=torch.channels_last), a)
        loss, mae, bce = magnitude_sign_loss(mag, logit, t, settings.sign_weight, settings.relative_floor_rad,
                                             flip_group)
        tot["loss"] += float(loss) * len(t)
        tot["mae"] += float(mae) * len(t)
        tot["bce"] += float(bce) * len(t)
        correct, counted = sign_hits(logit, t, settings.sign_accuracy_min_rad, flip_group)
        tot["correct"] += correct
        tot["counted"] += counted
    n = max(len(idx), 1)
    return {"val_mae_rad": tot["mae"] / n, "val_bce": tot["bce"] / n,
            "val_loss": tot["loss"] / n,
            "val_sign_accuracy": tot["correct"] / max(tot["counted"], 1)}


# -- checkpoints: safetensors for tensors, JSON for the rest ------------------------------
def _save_checkpoint(directory: Path, net, opt, sched, best_state, meta: dict) -> None:
    """One safetensors file: the tensors, and the rest as JSON in its metadata (written whole, atomically)."""
    from safetensors.torch import save_file

    tensors = {f"model.{k}": v.detach().clone().contiguous() for k, v in net.state_dict().items()}
    tensors.update({f"best.{k}": v.clone().contiguous() for k, v in best_state.items()})
    osd = opt.state_dict()
    for pid, st in osd["state"].items():
        for k, v in st.items():
            tensors[f"optim.{pid}.{k}"] = (v if torch.is_tensor(v) else torch.tensor(v)).clone().contiguous()
    directory.mkdir(parents=True, exist_ok=True)
    doc = {**meta, "optim_param_groups": osd["param_groups"], "scheduler": sched.state_dict()}
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="checkpoint.", suffix=".part")
    os.close(fd)
    save_file(tensors, tmp, metadata={"lowfc": json.dumps(doc)})
    os.replace(tmp, directory / CHECKPOINT)


def _load_checkpoint(directory: Path, net, opt, sched, expect: dict):
    """Restore a checkpoint; refused (ValueError naming the field) when it is of another run."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = directory / CHECKPOINT
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["lowfc"])
    for k, v in expect.items():
        if meta.get(k) != v:
            raise ValueError(f"{path} is a checkpoint of another run: its {k} is {meta.get(k)!r}, this run's {v!r}; "
                             "train without --resume, or into another model directory")
    t = load_file(str(path))
    net.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
    best = {k[5:]: v for k, v in t.items() if k.startswith("best.")}
    state: dict = {}
    for k, v in t.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": meta["optim_param_groups"]})
    sched.load_state_dict(meta["scheduler"])
    torch.set_rng_state(torch.tensor(meta["torch_rng_state"], dtype=torch.uint8))
    return meta, best


def train(arrays: dict, shard_sizes: list[int], net_config: NetworkConfig, norm: InputNormalisation,
          settings: TrainSettings, checkpoint_dir=None, resume: bool = False, progress=None,
          epoch_callback=None, symmetries=(), rank_shards: RankShards | None = None,
          init: tuple[str, dict] | None = None, flip_group=(), in_place: bool = False) -> TrainResult:
    """Train a network on in-memory arrays (``dataset.load_arrays``); see the module docstring.

    ``symmetries`` (``symmetry.find_symmetries`` of the data's instrument): with
    ``settings.augment``, each training sample of each batch is mapped by a random one of them
    or left as it is (validation samples never are). ``rank_shards``: the arrays are this rank's
    shards (see the module docstring); ``shard_sizes`` is then unused. ``flip_group`` (mode
    positions, ``symmetry.invisible_sign_flip``): with ``settings.resolve_flip``, its signs are
    scored up to their common flip and half of each training batch is in reverse time (the
    arrays then need ``initial_rad``). ``in_place``: the frames' soft floor is applied over
    ``arrays["log_contrast"]`` (``PairData``), for a caller done with its arrays.

    ``progress(fraction_of_epoch)`` is called during an epoch, ``epoch_callback(epoch, row)``
    after each one (an Optuna pruner hooks in there and may raise to stop the run).
    """
    job = _TrainJob(arrays, shard_sizes, net_config, norm, settings, checkpoint_dir, resume, progress,
                    epoch_callback, symmetries, rank_shards, init, flip_group, in_place)
    ranks = Ranks.from_env()
    threads_before, threads = torch.get_num_threads(), training_threads(settings, ranks.world)
    torch.set_num_threads(threads)
    try:
        result = _train(job, ranks)
    finally:
        torch.set_num_threads(threads_before)  # what the process ran with, for what it does next
    result.threads = threads
    return result


@dataclass
class _TrainJob:
    """``train``'s arguments (see there)."""

    arrays: dict
    shard_sizes: list
    net_config: NetworkConfig
    norm: InputNormalisation
    settings: TrainSettings
    checkpoint_dir: object
    resume: bool
    progress: object
    epoch_callback: object
    symmetries: object
    rank_shards: RankShards | None
    init: tuple[str, dict] | None
    flip_group: object
    in_place: bool

    def checked(self) -> tuple[list, torch.Tensor | None]:
        """(the symmetries trained with, the flip group as a mode mask or None), the settings checked against them."""
        cfg, settings = self.net_config, self.settings
        if cfg.in_channels != self.norm.channels:
            raise ValueError(f"the network takes {cfg.in_channels} input channels, the normalisation makes "
                             f"{self.norm.channels}")
        if settings.augment and not self.symmetries:
            raise ValueError("augment is set but no symmetry of the instrument was given (symmetry.find_symmetries)")
        if settings.resolve_flip and not len(self.flip_group):
            raise ValueError("resolve_flip is set but no sign flip is invisible in this instrument's frames "
                             "(symmetry.invisible_sign_flip found none)")
        group = None
        if settings.resolve_flip:
            group = torch.zeros(cfg.num_modes, dtype=torch.bool)
            group[list(self.flip_group)] = True
        return (list(self.symmetries) if settings.augment else []), group

    def split(self, data: "PairData") -> tuple[np.ndarray, np.ndarray, int]:
        """(training indices, validation indices, training samples over all ranks)."""
        rs = self.rank_shards
        if rs is None:
            tr, va = _split(self.shard_sizes, self.settings.validation_fraction)
            return tr, va, len(tr)
        if len(data) != rs.local_train + rs.validation or rs.local_train < 1:
            raise ValueError(f"this rank's arrays hold {len(data)} samples, not {rs.local_train} training "
                             f"(at least one) + {rs.validation} validation")
        return np.arange(rs.local_train), np.arange(rs.local_train, len(data)), rs.global_train

    def network(self, ranks: Ranks) -> tuple[TokyoDriftNet, torch.nn.Module]:
        """(the network, what trains it: the network or its DDP wrapper), from the initial weights if given."""
        net = TokyoDriftNet(self.net_config)
        if self.init is not None:
            try:
                net.load_state_dict(self.init[1])
            except RuntimeError as e:
                raise ValueError(f"the initial weights ({self.init[0]}) do not fit the network: {e}") from None
        # The conv layers train 1.3-1.4 times faster on this CPU with channels-last tensors (``lowfc bench
        # train``); the network is handed back in the default layout for saving and export.
        net.to(memory_format=torch.channels_last)
        if ranks.world > 1:  # the same initial weights everywhere (seeded), gradients averaged by DDP
            return net, torch.nn.parallel.DistributedDataParallel(net)
        return net, net

    def run_id(self, samples: int, symmetries: list, group) -> dict:
        """What a checkpoint must match to be resumed by this run."""
        # (resolve_flip and precision only when not their defaults: checkpoints written before the options
        # existed still resume)
        run_id = {"settings": {k: v for k, v in self.settings.to_dict().items()
                               if k not in ("max_minutes", "threads") and not (k == "resolve_flip" and not v)
                               and not (k == "precision" and v == "fp32")},
                  "network": self.net_config.to_dict(), "normalisation": self.norm.to_dict(), "samples": samples}
        rs = self.rank_shards
        if rs is not None:
            run_id["rank_shards"] = [rs.local_train, rs.validation, rs.global_train]
        if symmetries:
            run_id["symmetries"] = [sym.to_dict() for sym in symmetries]
        if group is not None:
            run_id["flip_group"] = [int(j) for j in self.flip_group]
        if self.init is not None:
            run_id["init"] = self.init[0]
        return run_id


@dataclass
class _Progress:
    """Where a run stands: its history, best epoch and weights, time spent, why it stopped."""

    best_state: dict
    history: list = field(default_factory=list)
    start_epoch: int = 0
    best_loss: float = float("inf")
    best_epoch: int = -1
    spent: float = 0.0
    stopped: str = "epochs"

    def resume(self, ckdir: Path, net, opt, sched, run_id: dict, epochs: int) -> None:
        meta, self.best_state = _load_checkpoint(ckdir, net, opt, sched, run_id)
        self.history, self.start_epoch = meta["history"], meta["epoch"] + 1
        self.best_loss, self.best_epoch, self.spent = meta["best_loss"], meta["best_epoch"], meta["seconds"]
        self.stopped = meta.get("stopped") or self.stopped
        if meta.get("stopped"):  # that run had ended: nothing more to train
            self.start_epoch = epochs

    def record(self, epoch: int, row: dict, net) -> None:
        self.history.append(row)
        if row["val_loss"] < self.best_loss:
            self.best_loss, self.best_epoch = row["val_loss"], epoch
            self.best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}

    def end(self, epoch: int, row: dict, settings: TrainSettings, ranks: Ranks) -> str | None:
        """Why the run ends after this epoch, or None."""
        if epoch - self.best_epoch >= settings.patience:
            return f"early stop: no validation improvement for {settings.patience} epochs"
        if epoch < settings.epochs - 1 and ranks.any(  # past the budget with epochs left (every rank alike)
                settings.max_minutes is not None and row["seconds"] > 60 * settings.max_minutes):
            return f"time budget of {settings.max_minutes:g} min"
        return None

    def checkpoint(self, epoch: int, row: dict, end: str | None) -> dict:
        return {"epoch": epoch, "history": self.history, "best_loss": self.best_loss, "best_epoch": self.best_epoch,
                "seconds": row["seconds"], "stopped": end if end and end.startswith("early") else None,  # a budget resumes
                "torch_rng_state": torch.get_rng_state().tolist()}


def _train(job: _TrainJob, ranks: Ranks) -> TrainResult:
    settings = job.settings
    symmetries, group = job.checked()
    torch.manual_seed(settings.seed)
    data = PairData(job.arrays, job.norm, job.in_place)
    tr, va, global_train = job.split(data)
    net, model = job.network(ranks)
    progress = job.progress if ranks.root else None
    opt = torch.optim.AdamW(net.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay)
    steps_per_epoch = max(1, math.ceil(global_train / settings.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=settings.learning_rate,
                                                total_steps=settings.epochs * steps_per_epoch, pct_start=0.15)
    run = _Progress({k: v.detach().clone() for k, v in net.state_dict().items()})
    ckdir = None if job.checkpoint_dir is None else Path(job.checkpoint_dir)
    run_id = job.run_id(len(data), symmetries, group)
    if job.resume and ckdir is not None and (ckdir / CHECKPOINT).exists():
        run.resume(ckdir, net, opt, sched, run_id, settings.epochs)
    batches = _Batches(data, tr, settings, ranks, local=job.rank_shards is not None, group=group,
                       symmetries=symmetries, skip_epochs=run.start_epoch)
    seen = 0
    t_start = time.perf_counter() - run.spent
    for epoch in range(run.start_epoch, settings.epochs):
        net.train()
        sums = np.zeros(3)
        for s, (idx, f, a, t) in enumerate(batches.epoch(epoch, steps_per_epoch)):
            loss, mae, bce = training_step(model, opt, f, a, t, settings, flip_group=group)
            sched.step()
            sums += (loss.item(), mae.item(), bce.item())
            seen += len(idx)
            if progress is not None and s % 20 == 0:
                progress(epoch + s / steps_per_epoch)
        sums = ranks.mean(sums)
        row = {"epoch": epoch, "train_loss": sums[0] / steps_per_epoch, "train_mae_rad": sums[1] / steps_per_epoch,
               "train_bce": sums[2] / steps_per_epoch, **evaluate_loss(net, data, va, settings, flip_group=group),
               "lr": float(opt.param_groups[0]["lr"]), "seconds": time.perf_counter() - t_start}
        run.record(epoch, row, net)
        end = run.end(epoch, row, settings, ranks)
        if ckdir is not None and ranks.root:
            _save_checkpoint(ckdir, net, opt, sched, run.best_state, {**run_id, **run.checkpoint(epoch, row, end)})
        if job.epoch_callback is not None:
            job.epoch_callback(epoch, row)
        if end is not None:
            run.stopped = end
            break
    net.load_state_dict(run.best_state)
    net.to(memory_format=torch.contiguous_format)
    net.eval()
    seconds = time.perf_counter() - t_start
    seen = ranks.mean([seen])[0] * ranks.world
    return TrainResult(net, run.history, run.best_epoch, seconds, seen / max(seconds - run.spent, 1e-9), run.stopped,
                       ranks.world)


class _Batches:
    """The training batches of each epoch, shuffled as an uninterrupted run shuffles them (a resumed
    run replays the skipped epochs' shuffles), reversed in time in part and mapped by symmetries.

    Rank-local shards (``local``): each rank shuffles its own samples (its own seed) and draws its
    share of every global batch from them, ``share`` samples a step, wrapping round.
    """

    def __init__(self, data: "PairData", tr: np.ndarray, settings: TrainSettings, ranks: Ranks, local: bool,
                 group, symmetries: list, skip_epochs: int):
        self.data, self.tr, self.settings, self.ranks, self.local = data, tr, settings, ranks, local
        self.group, self.symmetries = group, symmetries
        self.gen = torch.Generator().manual_seed(settings.seed + (1000003 * ranks.rank if local else 0))
        self.share = settings.batch_size // ranks.world + (ranks.rank < settings.batch_size % ranks.world)
        self.aug_gen = torch.Generator()
        for _ in range(skip_epochs):  # the same shuffles as an uninterrupted run
            torch.randperm(len(tr), generator=self.gen)

    def epoch(self, epoch: int, steps: int):
        """(indices, frames, actuations, targets) of each step of ``epoch``."""
        settings, ranks = self.settings, self.ranks
        order = torch.as_tensor(self.tr)[torch.randperm(len(self.tr), generator=self.gen)]
        self.aug_gen.manual_seed(settings.seed + 7919 * (epoch + 1) + 104729 * ranks.rank)  # resumes exactly
        for s in range(steps):
            if self.local:
                idx = order[torch.arange(s * self.share, (s + 1) * self.share) % len(order)]
            else:
                idx = order[s * settings.batch_size:(s + 1) * settings.batch_size][ranks.rank::ranks.world]
            f, a, t = self.data.batch(idx)
            if self.group is not None:
                f, a, t = self.data.reversed_in_part(idx, f, a, t, self.aug_gen)
            if self.symmetries:
                f, a, t = apply_symmetries(f, a, t, self.symmetries, self.aug_gen)
            yield idx, f, a, t
