"""Control: the integrator with leak, stroke limits and the divergence interlock. Pure."""

from .controller import ControlStep, DivergenceMonitor, IntegratorController

__all__ = ["ControlStep", "DivergenceMonitor", "IntegratorController"]
