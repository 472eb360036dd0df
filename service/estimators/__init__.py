"""Wavefront estimators behind one interface: F&F, 2 Fast 2 Furious (and later Tokyo Drift).

Pure computation: no I/O, no threads (import-linter contract in pyproject.toml).
"""

from .base import Estimator, FrameCalibration, FrameError, ModalEstimate, validate_frame
from .fast_furious import FastAndFurious
from .model import LinearFieldModel, build_linear_model
from .two_fast import TwoFastTwoFurious

__all__ = ["Estimator", "FastAndFurious", "FrameCalibration", "FrameError", "LinearFieldModel", "ModalEstimate",
           "TwoFastTwoFurious", "build_linear_model", "make_estimator", "validate_frame"]


def make_estimator(algorithm: str, instrument, **options) -> Estimator:
    """Build an estimator by its API name: 'ff' or '2f2f' (options go to its constructor)."""
    if algorithm == "ff":
        return FastAndFurious.from_instrument(instrument, **options)
    if algorithm == "2f2f":
        return TwoFastTwoFurious.from_instrument(instrument, **options)
    raise ValueError(f"unknown algorithm {algorithm!r}; expected 'ff' or '2f2f'")
