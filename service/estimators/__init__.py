"""Wavefront estimators behind one interface: F&F, 2 Fast 2 Furious, Tokyo Drift, the model-based fit
and the TD + model hybrid; ``registry`` lists them (what each needs, where it applies, how it is built).

Pure computation: no I/O, no threads (import-linter contract in pyproject.toml).
"""

from .base import Estimator, FrameCalibration, FrameError, ModalEstimate, validate_frame
from .fast_furious import FastAndFurious
from .hybrid import Hybrid
from .model import LinearFieldModel, build_linear_model
from .model_based import ModelBased, build_field_operator
from .registry import EstimatorSpec, make_estimator
from .two_fast import TwoFastTwoFurious

__all__ = ["Estimator", "EstimatorSpec", "FastAndFurious", "FrameCalibration", "FrameError", "Hybrid",
           "LinearFieldModel", "ModalEstimate", "ModelBased", "TwoFastTwoFurious", "build_field_operator",
           "build_linear_model", "make_estimator", "validate_frame"]

