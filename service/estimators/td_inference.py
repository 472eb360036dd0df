"""What Tokyo Drift's inference needs, beside the network: the input map, the symmetry views and the
sign-flip resolution (what a model card says of them: ``lowfc.estimators.card``).

Training (``lowfc.learning``) imports these; the estimator never imports training. numpy only:
the map and the symmetries also act on torch tensors, through the tensors' own methods, so that
training and inference share one definition to the bit.

- ``InputNormalisation``: pixel power -> the network's input channels, and the actuation scale.
- ``FrameSymmetry``, ``symmetry_group``, ``view_symmetries``, ``SymmetryViews``: the instrument's frame
  symmetries (found by ``lowfc.learning.symmetry.find_symmetries`` and listed in the card), the
  group they generate, and an estimate averaged over its views.
- ``reverse_pair``, ``resolve_sign_flip``, ``pair_estimate``: a batch of pairs through the network,
  with a sign flip that no single frame shows set from the pair and the DM change.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # training's tensors, in annotations only
    import torch

__all__ = ["FrameSymmetry", "HiddenSignFlip", "InputNormalisation", "SymmetryViews", "VIEWS", "group_flip",
           "pair_estimate", "resolve_sign_flip", "reverse_pair", "symmetry_group", "view_symmetries"]


def _is_tensor(x) -> bool:
    """A torch tensor (training's), told apart without importing torch."""
    return type(x).__module__.split(".")[0] == "torch"


# TD's views of a pair: its symmetry group's, averaged; the pair and its half turn; or the pair alone
VIEWS = ("group", "half-turn", "single")


class HiddenSignFlip(ValueError):
    """A set of symmetries whose group holds a sign flip that no frame shows (``symmetry_group``)."""


@dataclass(frozen=True)
class InputNormalisation:
    """Pixel power -> network input, and the actuation scale.

    ``peak``: the unocculted, unaberrated peak pixel power of the instrument (the frames'
    calibrated power units); ``log_floor``: contrast floor; ``actuation_scale_rad``.
    ``soft_floor``: a contrast added to the floored contrast before the log (0: none). Where a
    detector's noise puts dark pixels at a few times ``log_floor`` or at the floor itself, the
    log alone spreads that noise over decades; log10(contrast + soft_floor) squeezes it below
    about the soft floor and keeps the log above it. The data shards store the floored log
    contrast, so the soft floor is a choice of training, applied to stored data as to frames.
    ``difference_scale``: when above 0, a third input channel, the frame difference (current minus
    previous, floored contrasts) as asinh(difference / scale) / asinh(1 / scale): linear below
    the scale, logarithmic above, signed, 1 at a difference of 1. The DM change is the diversity:
    what it did to the frame is linear in the unknown field, which the difference shows as it is
    (a difference of logs shows a ratio), and a static field outside the corrected modes enters it
    only through its product with the diversity.
    """

    peak: float
    log_floor: float = 1e-7
    actuation_scale_rad: float = 1.0
    soft_floor: float = 0.0
    difference_scale: float = 0.0

    def __post_init__(self):
        if (not self.peak > 0 or not self.log_floor > 0 or not self.actuation_scale_rad > 0
                or not self.soft_floor >= 0 or not self.difference_scale >= 0):
            raise ValueError(f"normalisation: peak, log_floor and actuation_scale_rad must be > 0, soft_floor and "
                             f"difference_scale >= 0; got {self.peak}, {self.log_floor}, {self.actuation_scale_rad}, "
                             f"{self.soft_floor}, {self.difference_scale}")

    @property
    def channels(self) -> int:
        """Input channels: the current and the previous frame, and their difference when asked for."""
        return 3 if self.difference_scale > 0 else 2

    @property
    def _half(self) -> float:
        """Half the span of the input's log10: the lowest input maps to -1, contrast 1 to +1."""
        return -0.5 * float(np.log10(self.log_floor + self.soft_floor))

    def log_contrast(self, power: np.ndarray) -> np.ndarray:
        """What the data shards store: log10(power / peak), floored."""
        return np.log10(np.maximum(np.asarray(power, dtype=np.float64) / self.peak, self.log_floor))

    def frames_from_log(self, log_c):
        """Stored log10 contrast (numpy or torch) -> network input in [-1, 1]."""
        return self.scale_log(self.soft_log(log_c))

    def soft_log(self, log_c):
        """Stored log10 contrast -> log10 of the contrast plus the soft floor (unchanged without one)."""
        if self.soft_floor <= 0:
            return log_c
        x = 10.0 ** log_c + self.soft_floor
        return x.log10() if _is_tensor(x) else np.log10(x)

    def scale_log(self, log_c):
        """``soft_log``'s output -> network input in [-1, 1] (the linear part of the map)."""
        half = self._half
        return (log_c + half) / half

    def contrast(self, power: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Pixel power -> floored contrast, float32 (what the stored log is the log of)."""
        a = np.multiply(power, np.float32(1.0 / self.peak), out=out, dtype=np.float32, casting="same_kind")
        return np.maximum(a, np.float32(self.log_floor), out=a)

    def frames(self, power: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Pixel power -> network input, float32 (the same map as ``frames_from_log(log_contrast)``),
        into ``out`` when given (a preallocated float32 buffer of the frame's shape)."""
        c = self.contrast(power, out=out)
        return self.frames_of_contrast(c, out=c)

    def frames_of_contrast(self, contrast: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Floored contrast (``contrast``) -> a frame's network input, float32, into ``out`` (which
        may be ``contrast`` itself)."""
        a = np.add(contrast, np.float32(self.soft_floor), out=out, dtype=np.float32, casting="same_kind")
        np.log10(a, out=a)
        half = np.float32(self._half)
        a += half
        a *= np.float32(1.0) / half
        return a

    def difference(self, contrast, previous_contrast, out=None):
        """Floored contrasts (numpy float32 or torch) -> the difference channel, into ``out`` (numpy)."""
        s = self.difference_scale
        if _is_tensor(contrast):
            return ((contrast - previous_contrast) / s).asinh() / float(np.arcsinh(1.0 / s))
        a = np.subtract(contrast, previous_contrast, out=out, dtype=np.float32, casting="same_kind")
        a *= np.float32(1.0 / s)
        np.arcsinh(a, out=a)
        a *= np.float32(1.0 / np.arcsinh(1.0 / s))
        return a

    def difference_from_log(self, log_pair):
        """Stored log contrast (B, 2, ny, nx), torch -> the difference channel (B, 1, ny, nx)."""
        c = 10.0 ** log_pair.float()
        return self.difference(c[:, :1], c[:, 1:2])

    def from_stored(self, log_pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Stored log contrast (B, 2, ny, nx), torch -> (``soft_log`` of it, float32; the difference
        channel, or None with two channels): the same values to the bit as ``soft_log`` and
        ``difference_from_log``, from one power of ten and with in-place arithmetic on it."""
        c = 10.0 ** log_pair.float()  # torch.pow(10.0, ...): a tensor's own operator
        diff = None
        if self.channels == 3:
            diff = (c[:, :1] - c[:, 1:2]).div_(self.difference_scale).asinh_()
            diff.div_(float(np.arcsinh(1.0 / self.difference_scale)))
        if self.soft_floor <= 0:
            return log_pair.float(), diff
        return c.add_(self.soft_floor).log10_(), diff

    def inputs(self, power: np.ndarray, previous: np.ndarray) -> np.ndarray:
        """(B, ny, nx) power frames, current and previous -> the network's (B, channels, ny, nx) input."""
        c, cp = self.contrast(power), self.contrast(previous)
        parts = [self.frames_of_contrast(c), self.frames_of_contrast(cp)]
        if self.channels == 3:
            parts.append(self.difference(c, cp))
        return np.stack(parts, axis=1)

    def actuation(self, a):
        return a / self.actuation_scale_rad

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class FrameSymmetry:
    """One symmetry: flip the frames along ``frame_axes`` ((0,) y, (1,) x) and multiply the
    coefficients (actuation and target) by ``mode_signs``."""

    name: str
    frame_axes: tuple[int, ...]
    mode_signs: tuple[float, ...]

    def apply(self, frames: torch.Tensor, actuation: torch.Tensor, target: torch.Tensor):
        """The mapped batch: frames (B, C, ny, nx) flipped, coefficients (B, M) signed."""
        signs = actuation.new_tensor(self.mode_signs)
        return frames.flip([a + 2 for a in self.frame_axes]), actuation * signs, target * signs

    def to_dict(self) -> dict:
        return {"name": self.name, "frame_axes": list(self.frame_axes), "mode_signs": list(self.mode_signs)}

    @classmethod
    def from_dict(cls, d: dict) -> "FrameSymmetry":
        return cls(str(d["name"]), tuple(int(a) for a in d["frame_axes"]), tuple(float(s) for s in d["mode_signs"]))


def symmetry_group(symmetries) -> list[FrameSymmetry]:
    """The group that ``symmetries`` generate, less the identity: every product of them, each once.

    Two symmetries compose into one whose frame flip is the combination of theirs (flips along the
    same axis cancel) and whose mode signs are the products of theirs: the half turn is the
    product of the two conjugate flips. An element that leaves the frame as it is but flips signs
    is a flip no frame shows (``invisible_sign_flip``): averaging an estimate over it would cancel
    those modes, so such a set is refused.
    """
    elements: dict[tuple[tuple[int, ...], tuple[float, ...]], FrameSymmetry] = {}
    todo = list(symmetries)[::-1]  # the given ones first (their names kept), then their products
    while todo:
        s = todo.pop()
        key = (tuple(sorted(s.frame_axes)), tuple(float(v) for v in s.mode_signs))
        if key in elements:
            continue
        if not key[0]:
            if any(v < 0 for v in key[1]):
                raise HiddenSignFlip(f"the symmetries {[t.name for t in symmetries]} include a sign flip that no "
                                     f"frame shows (a product with no frame flip): an estimate cannot be averaged over it")
            continue  # the identity
        elements[key] = s
        for t in list(elements.values()):
            axes = tuple(sorted(set(s.frame_axes) ^ set(t.frame_axes)))
            signs = tuple(float(a * b) for a, b in zip(s.mode_signs, t.mode_signs))
            if (axes, signs) not in elements:
                todo.insert(0, FrameSymmetry(f"{t.name} + {s.name}", axes, signs))
    return sorted(elements.values(), key=lambda e: (len(e.frame_axes), e.frame_axes))


def view_symmetries(symmetries, views: str) -> list[FrameSymmetry]:
    """What an estimate is averaged over (``SymmetryViews`` of the result): "group", every
    element of ``symmetries``' group; "half-turn", the element that turns the frame by half a turn,
    alone (a group of two views, half the cost); "single", none."""
    if views == "group":
        return list(symmetries)
    if views == "half-turn":
        return [e for e in symmetry_group(symmetries) if tuple(sorted(e.frame_axes)) == (0, 1)]
    if views == "single":
        return []
    raise ValueError(f"views must be one of {', '.join(VIEWS)}, got {views!r}")


def reverse_pair(frames):
    """Network inputs (B, C, ny, nx), numpy or torch -> the same pairs in reverse time: the current
    and the previous frame swapped, the difference channel (odd in the pair) negated. With the
    actuation negated, and the previous frame's error as the target, a valid sample again."""
    if _is_tensor(frames):
        out = frames[:, [1, 0] + list(range(2, frames.shape[1]))].clone()
    else:
        out = frames[:, [1, 0] + list(range(2, frames.shape[1]))].copy()
    if frames.shape[1] == 3:
        out[:, 2] = -out[:, 2]
    return out


def resolve_sign_flip(current: np.ndarray, previous: np.ndarray, change_rad: np.ndarray, group) -> np.ndarray:
    """The common sign of ``group``'s modes from a pair (the Fast and Furious argument, on estimates).

    ``current`` (B, M): the estimate of the current frame's error from the pair; ``previous``: the
    estimate of the previous frame's error from the reversed pair; both are known up to a flip of
    the group's signs. The DM change is known with its sign: of the four choices of the two
    flips, the one whose difference current - previous over the group is nearest the change
    gives the current sign. Returns ``current`` with the group's sign so set (a copy).
    """
    current = np.array(current, dtype=np.float64, copy=True)
    g = np.asarray(group, dtype=int)
    if g.size:
        current[:, g] *= group_flip(current, previous, change_rad, g)[:, None]
    return current


def group_flip(current: np.ndarray, previous: np.ndarray, change_rad: np.ndarray, group) -> np.ndarray:
    """``resolve_sign_flip``'s choice: +1 or -1 per sample, the factor on ``current``'s group."""
    g = np.asarray(group, dtype=int)
    c, p = np.asarray(current, dtype=np.float64)[:, g], np.asarray(previous, dtype=np.float64)[:, g]
    d = np.asarray(change_rad, dtype=np.float64)[:, g]
    miss = np.stack([np.linalg.norm(s1 * c - s0 * p - d, axis=1) for s1 in (1, -1) for s0 in (1, -1)])
    return np.where(miss.argmin(axis=0) < 2, 1.0, -1.0)


class SymmetryViews:
    """An estimate averaged over the instrument's frame symmetries (group averaging).

    Each element of the group (``symmetry_group`` of the symmetries a card lists) maps a
    pair onto another valid pair: the frames flipped, the DM change signed per mode. The network
    reads every view in one batch; each view's estimate is mapped back (the same signs) and the
    estimates are averaged. The average is exactly equivariant, as the optics are: the view of a
    pair gets the mapped estimate of the pair. A network trained with the symmetries as augmentation
    is so only approximately, and its errors on the views of one pair differ: the average has less
    of them. ``size`` views (the identity first) cost one batch of ``size`` pairs a pair.
    """

    def __init__(self, symmetries, num_modes: int):
        elements = symmetry_group(symmetries)
        for e in elements:
            if len(e.mode_signs) != num_modes:
                raise ValueError(f"the symmetry {e.name!r} signs {len(e.mode_signs)} modes, the model has {num_modes}")
        self.names = ["identity"] + [e.name for e in elements]
        # each view's index into one pair (C, ny, nx): reversed along its frame axes
        self._index = [(slice(None),) + tuple(slice(None, None, -1) if a in e else slice(None) for a in (0, 1))
                       for e in [()] + [e.frame_axes for e in elements]]
        self.signs = np.array([np.ones(num_modes)] + [e.mode_signs for e in elements], dtype=np.float64)
        self.size = len(self.names)

    def stack(self, inputs: np.ndarray, actuation: np.ndarray, out_inputs=None, out_actuation=None):
        """Pairs (B, C, ny, nx) and actuations (B, M) -> their views, pair by pair ((B * size, ...):
        row b * size + k is view k of pair b), into ``out_*`` when given."""
        b, v = inputs.shape[0], self.size
        xs = np.empty((b * v,) + inputs.shape[1:], np.float32) if out_inputs is None else out_inputs
        acts = np.empty((b * v, actuation.shape[1]), np.float32) if out_actuation is None else out_actuation
        for i in range(b):
            for k, index in enumerate(self._index):
                xs[i * v + k] = inputs[i][index]
        np.multiply(actuation[:, None, :], self.signs[None], out=acts.reshape(b, v, -1), casting="same_kind")
        return xs, acts

    def mean(self, magnitude: np.ndarray, logits: np.ndarray):
        """The network's outputs on ``stack``'s views -> (coefficients (B, M) rad, logits (B, M)), each
        view's mapped back and averaged (the logits of P(positive) too)."""
        m = self.signs.shape[1]
        raw = np.asarray(logits, dtype=np.float64).reshape(-1, self.size, m)
        mag = np.asarray(magnitude, dtype=np.float64).reshape(raw.shape)
        # each view's estimate as one view reads it (a zero logit positive), then mapped back
        coeff = np.where(raw >= 0, mag, -mag) * self.signs
        return np.add.reduce(coeff, axis=1) / self.size, np.add.reduce(raw * self.signs, axis=1) / self.size


def pair_estimate(run, inputs: np.ndarray, change_rad: np.ndarray, actuation_scale_rad: float, flip_group=(),
                  views: SymmetryViews | None = None):
    """(coefficients (B, M) rad, sign logits (B, M)) of a batch of normalised pairs.

    ``run(inputs, actuation)`` is the network (torch or ONNX Runtime) on float32 numpy arrays,
    returning numpy (magnitude, logits). With a ``flip_group`` the batch runs with its reversed
    pairs beside it and the group's sign is set by ``resolve_sign_flip``. With ``views``
    (``SymmetryViews``), it runs on every view of each pair and the mapped estimates are averaged;
    the two do not go together (a model with a flip group reads a single view).
    """
    d = np.asarray(change_rad, dtype=np.float64)
    x, a = inputs, d / actuation_scale_rad
    group = np.asarray(flip_group, dtype=int)
    if views is not None and views.size > 1:
        if group.size:
            raise ValueError("a model with a sign flip group reads a single view of each pair")
        mag, logit = run(*views.stack(np.ascontiguousarray(x, dtype=np.float32), a))
        return views.mean(mag, logit)
    if group.size:
        x, a = np.concatenate([x, reverse_pair(x)]), np.concatenate([a, -a])
    mag, logit = run(np.ascontiguousarray(x, dtype=np.float32), np.ascontiguousarray(a, dtype=np.float32))
    logit = np.asarray(logit, dtype=np.float64)
    coeff = np.asarray(mag, dtype=np.float64) * np.where(logit >= 0, 1.0, -1.0)
    n = inputs.shape[0]
    if not group.size:
        return coeff, logit
    # the group's sign set, and its logits with it, so that P(positive) agrees with the coefficients
    s = group_flip(coeff[:n], coeff[n:], d, group)[:, None]
    coeff, logit = coeff[:n].copy(), logit[:n].copy()
    coeff[:, group] *= s
    logit[:, group] *= s
    return coeff, logit
