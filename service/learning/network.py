"""The Tokyo Drift network (the paper's section 3), configurable and small.

Two frames as two channels (and, when the normalisation asks for it, their difference as a
third) -> a stack of stride-2 convolutions (batch norm, ReLU) -> flattened,
concatenated with the DM actuation between the frames -> dense layers (ReLU) -> two heads:
per-mode magnitude (rad, non-negative, trained with MAE) and per-mode sign (logits, BCE).
The paper found that one regression head does not learn; the split is kept.

What the network sees (``InputNormalisation``: frames as log10 of the pixel power over the
unocculted peak, floored, plus a soft floor when one is set, mapped linearly to about [-1, 1];
with a difference scale, the current frame minus the previous one in contrast, asinh-compressed;
the actuation divided by a scale in rad), the symmetry views and the sign-flip resolution live
with the estimator that runs the network (``lowfc.estimators.td_inference``): training uses the
same definitions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

__all__ = ["NetworkConfig", "TokyoDriftNet", "magnitude_sign_loss"]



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


