"""Control: the integrator with leak, stroke limits, the divergence interlock and the frames' pairing. Pure."""

from .controller import ControlStep, DivergenceMonitor, IntegratorController
from .pairing import FramePairing

__all__ = ["ControlStep", "DivergenceMonitor", "FramePairing", "IntegratorController"]
