"""Wavefront estimators behind one interface: F&F, 2 Fast 2 Furious, Tokyo Drift, the model-based fit
and the TD + model hybrid.

Pure computation: no I/O, no threads (import-linter contract in pyproject.toml).
"""

from .base import Estimator, FrameCalibration, FrameError, ModalEstimate, validate_frame
from .fast_furious import FastAndFurious
from .hybrid import Hybrid
from .model import LinearFieldModel, build_linear_model
from .model_based import ModelBased, build_field_operator
from .two_fast import TwoFastTwoFurious

__all__ = ["Estimator", "FastAndFurious", "FrameCalibration", "FrameError", "Hybrid", "LinearFieldModel", "ModalEstimate",
           "ModelBased", "TwoFastTwoFurious", "build_field_operator", "build_linear_model", "make_estimator",
           "validate_frame"]


def make_estimator(algorithm: str, instrument, td: Estimator | None = None, **options) -> Estimator:
    """Build an estimator by its API name: 'ff', '2f2f', 'model', or 'hybrid' (which needs ``td``, a loaded
    Tokyo Drift estimator); options go to its constructor (the model's for 'hybrid', plus ``switch_rms_rad``)."""
    if algorithm == "ff":
        return FastAndFurious.from_instrument(instrument, **options)
    if algorithm == "2f2f":
        return TwoFastTwoFurious.from_instrument(instrument, **options)
    if algorithm == "model":
        return ModelBased.from_instrument(instrument, **options)
    if algorithm == "hybrid":
        if td is None:
            raise ValueError("the hybrid needs a Tokyo Drift model: load one first")
        switch = options.pop("switch_rms_rad", 1.0)
        return Hybrid(td, ModelBased.from_instrument(instrument, **options), switch)
    raise ValueError(f"unknown algorithm {algorithm!r}; expected 'ff', '2f2f', 'model' or 'hybrid' "
                     "('td' is loaded from a model directory)")
