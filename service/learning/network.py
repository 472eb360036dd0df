"""The Tokyo Drift network (the paper's section 3), configurable and small.

Two frames as two channels (and, when the normalisation asks for it, their difference as a
third) -> a stack of stride-2 convolutions (batch norm, ReLU) -> flattened,
concatenated with the DM actuation between the frames -> dense layers (ReLU) -> two heads:
per-mode magnitude (rad, non-negative, trained with MAE) and per-mode sign (logits, BCE).
The paper found that one regression head does not learn; the split is kept.

``InputNormalisation`` is the one definition of what the network sees, saved in the model
card: frames as log10 of the pixel power over the unocculted peak, floored, plus a soft floor
when one is set, mapped linearly to about [-1, 1]; with a difference scale, the current frame
minus the previous one in contrast, asinh-compressed; the actuation divided by a scale in rad.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["InputNormalisation", "NetworkConfig", "TokyoDriftNet", "magnitude_sign_loss", "reverse_pair",
           "resolve_sign_flip", "group_flip", "pair_estimate", "card_flip_group", "SymmetryViews"]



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
        log10 = torch.log10 if isinstance(log_c, torch.Tensor) else np.log10
        return log10(10.0 ** log_c + self.soft_floor)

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
        if isinstance(contrast, torch.Tensor):
            return torch.asinh((contrast - previous_contrast) / s) / float(np.arcsinh(1.0 / s))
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
        c = torch.pow(10.0, log_pair.float())
        diff = None
        if self.channels == 3:
            diff = torch.sub(c[:, :1], c[:, 1:2]).div_(self.difference_scale).asinh_()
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
class NetworkConfig:
    """Architecture; ``channels`` are the stride-2 conv layers, ``dense`` the hidden layers."""

    frame_shape: tuple[int, int]
    num_modes: int
    channels: tuple[int, ...] = (16, 32, 64, 128)
    kernel: int = 3
    dense: tuple[int, ...] = (512, 512)
    dropout: float = 0.0
    in_channels: int = 2  # InputNormalisation.channels

    def __post_init__(self):
        ny, nx = self.frame_shape
        k = 2 ** len(self.channels)
        if ny % k or nx % k:
            raise ValueError(f"frame {ny}x{nx} must be divisible by 2^{len(self.channels)} = {k} "
                             f"for {len(self.channels)} stride-2 convolutions")
        if self.kernel % 2 != 1:
            raise ValueError(f"kernel must be odd, got {self.kernel}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["frame_shape"] = list(self.frame_shape)
        d["channels"], d["dense"] = list(self.channels), list(self.dense)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        return cls(frame_shape=tuple(d["frame_shape"]), num_modes=int(d["num_modes"]), channels=tuple(d["channels"]),
                   kernel=int(d["kernel"]), dense=tuple(d["dense"]), dropout=float(d.get("dropout", 0.0)),
                   in_channels=int(d.get("in_channels", 2)))


class TokyoDriftNet(nn.Module):
    """forward(frames (B, in_channels, ny, nx), actuation (B, M)) -> (magnitude (B, M), sign logits (B, M))."""

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        layers, c_in = [], config.in_channels
        for c in config.channels:
            layers += [nn.Conv2d(c_in, c, config.kernel, stride=2, padding=config.kernel // 2, bias=False),
                       nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        self.features = nn.Sequential(*layers)
        ny, nx = config.frame_shape
        k = 2 ** len(config.channels)
        flat = c_in * (ny // k) * (nx // k)
        dense, d_in = [], flat + config.num_modes
        for h in config.dense:
            dense += [nn.Linear(d_in, h), nn.ReLU(inplace=True)]
            if config.dropout > 0:
                dense.append(nn.Dropout(config.dropout))
            d_in = h
        self.dense = nn.Sequential(*dense)
        self.magnitude = nn.Linear(d_in, config.num_modes)
        self.sign = nn.Linear(d_in, config.num_modes)

    def forward(self, frames: torch.Tensor, actuation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.flatten(self.features(frames), 1)
        h = self.dense(torch.cat([h, actuation], dim=1))
        return nn.functional.softplus(self.magnitude(h)), self.sign(h)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def magnitude_sign_loss(magnitude: torch.Tensor, sign_logits: torch.Tensor, target_rad: torch.Tensor,
                        sign_weight: float = 1.0, relative_floor_rad: float | None = None,
                        flip_group: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, MAE of the magnitudes in rad, BCE of the signs) for a batch of targets.

    ``relative_floor_rad``: the magnitude term of the total weighs each sample by
    1 / (its error rms + floor), so that the network is as precise, relative to the error, on
    small errors (where a loop converges or stalls) as on large ones; the MAE returned stays the
    plain one, in rad.

    ``flip_group`` (bool (M,)): modes whose common sign a frame does not show
    (``symmetry.invisible_sign_flip``). Their signs are scored up to that flip: each sample's BCE
    over the group is the lower of the target's and the flipped target's, so the network learns
    the signs within the group and ``resolve_sign_flip`` sets the common one from the pair.
    """
    dev = (magnitude - target_rad.abs()).abs()
    mae = dev.mean()
    positive = (target_rad > 0).to(sign_logits.dtype)
    if flip_group is None or not bool(flip_group.any()):
        bce = nn.functional.binary_cross_entropy_with_logits(sign_logits, positive)
    else:
        each = nn.functional.binary_cross_entropy_with_logits(sign_logits, positive, reduction="none")
        flipped = nn.functional.binary_cross_entropy_with_logits(sign_logits, 1.0 - positive, reduction="none")
        g = flip_group.to(each.dtype)
        group = torch.minimum((each * g).sum(dim=1), (flipped * g).sum(dim=1))
        bce = ((each * (1.0 - g)).sum(dim=1) + group).mean() / target_rad.shape[1]
    if relative_floor_rad is None:
        return mae + sign_weight * bce, mae, bce
    w = 1.0 / (target_rad.norm(dim=1) + relative_floor_rad)
    weighted = (dev.mean(dim=1) * w).sum() / w.sum() * (relative_floor_rad * 10)  # ~ rad scale at 0.1 rad rms
    return weighted + sign_weight * bce, mae, bce


def reverse_pair(frames):
    """Network inputs (B, C, ny, nx), numpy or torch -> the same pairs in reverse time: the current
    and the previous frame swapped, the difference channel (odd in the pair) negated. With the
    actuation negated, and the previous frame's error as the target, a valid sample again."""
    if isinstance(frames, torch.Tensor):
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

    Each element of the group (``symmetry.symmetry_group`` of the symmetries a card lists) maps a
    pair onto another valid pair: the frames flipped, the DM change signed per mode. The network
    reads every view in one batch; each view's estimate is mapped back (the same signs) and the
    estimates are averaged. The average is exactly equivariant, as the optics are: the view of a
    pair gets the mapped estimate of the pair. A network trained with the symmetries as augmentation
    is so only approximately, and its errors on the views of one pair differ: the average has less
    of them. ``size`` views (the identity first) cost one batch of ``size`` pairs a pair.
    """

    def __init__(self, symmetries, num_modes: int):
        from .symmetry import symmetry_group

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


def card_flip_group(card: dict, num_modes: int) -> np.ndarray:
    """The mode positions of a model card's ``sign_flip_group`` (empty without one), checked."""
    group = card.get("sign_flip_group")
    if group is None:
        return np.zeros(0, dtype=int)
    modes = group.get("modes") if isinstance(group, dict) else None
    if (not isinstance(modes, list) or not all(isinstance(j, int) and not isinstance(j, bool) for j in modes)
            or len(set(modes)) != len(modes) or any(not 0 <= j < num_modes for j in modes)):
        raise ValueError(f"the card's sign_flip_group must be {{'modes': [distinct positions among the {num_modes} "
                         f"corrected modes], ...}}, got {group!r}")
    return np.asarray(modes, dtype=int)
