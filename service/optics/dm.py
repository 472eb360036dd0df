"""Modal deformable mirror with stroke limits.

A command is a vector of Zernike coefficients in radians rms of wavefront *phase* at
lambda_0 (not mirror surface: a reflection doubles the surface, hcipy's
``DeformableMirror`` phase is 2k x surface). The DM adds its phase to the aberration:
residual = aberration + command, so a perfect correction is command = -aberration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ModalDM", "StrokeReport"]


@dataclass(frozen=True)
class StrokeReport:
    """What the stroke limits did to a requested command."""

    clipped_modes: tuple[int, ...]  # indices (0-based, in the corrected set) clipped per mode
    total_scaled: bool  # the whole command was scaled down to the total stroke

    @property
    def saturated(self) -> bool:
        return bool(self.clipped_modes) or self.total_scaled


class ModalDM:
    """Stroke limits of a modal DM.

    Parameters
    ----------
    num_modes : int
    stroke_limit_rad : float
        Largest |coefficient| of any single mode (rad rms).
    total_stroke_rad : float
        Largest rms of the whole command, sqrt(sum c^2) (rad).
    """

    def __init__(self, num_modes: int, stroke_limit_rad: float, total_stroke_rad: float):
        if stroke_limit_rad <= 0 or total_stroke_rad <= 0:
            raise ValueError("DM stroke limits must be positive")
        self.num_modes = int(num_modes)
        self.stroke_limit_rad = float(stroke_limit_rad)
        self.total_stroke_rad = float(total_stroke_rad)

    def validate(self, command) -> np.ndarray:
        """The command as float64, or a ValueError that says what is wrong with it."""
        c = np.asarray(command, dtype=np.float64)
        if c.shape != (self.num_modes,):
            raise ValueError(f"a DM command has {self.num_modes} modal coefficients, got shape {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("a DM command contains NaN or infinite coefficients")
        return c

    def clip(self, command) -> tuple[np.ndarray, StrokeReport]:
        """Apply the per-mode then the total stroke limit; returns the command the DM can make."""
        c = self.validate(command)
        over = np.flatnonzero(np.abs(c) > self.stroke_limit_rad)
        c = np.clip(c, -self.stroke_limit_rad, self.stroke_limit_rad)
        rms = float(np.sqrt(np.sum(c * c)))
        scaled = rms > self.total_stroke_rad
        if scaled:
            c = c * (self.total_stroke_rad / rms)
        return c, StrokeReport(tuple(int(i) for i in over), scaled)
