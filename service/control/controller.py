"""Integrator controller with gain and leak, stroke limits, and a divergence check.

With the Instrument's convention (residual = aberration + command) and an estimate of the
residual in the current frame, the leaky integrator is

    command_next = leak * command - gain * estimate

where, when the frame was taken under an older command than the latest (the DM applies commands
later than the camera sees them, or the camera repeats frames), the estimate is first carried to
the latest command: residual under it = estimate + (command - command in effect). Without that a
measurement of an old DM state is integrated once per frame that shows it, and the loop
overshoots; with it, a stale frame asks for no more than the correction still missing.

clipped to the DM's per-mode and total strokes, and, with ``max_step_rad``, the change from the
previous command scaled down to at most that rms (a rate limit: no single frame, however wrong,
moves the DM further). While the estimator cannot resolve the
even-mode signs (the first frame), a smaller ``first_step_gain`` applies: a cautious first
step is the cheapest way to stay in range when the even sign was guessed wrong, and its even
part is the diversity that resolves the sign on the next frame.

The divergence monitor trips when the estimated residual rms has grown for
``divergence_frames`` consecutive frames *and* is above ``divergence_floor_rad``: the service
opens the loop on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..optics.dm import ModalDM, StrokeReport

__all__ = ["ControlStep", "DivergenceMonitor", "IntegratorController"]


@dataclass(frozen=True)
class ControlStep:
    """One controller update: the new absolute command and what happened on the way."""

    command_rad: np.ndarray
    delta_rad: np.ndarray
    gain_used: float
    stroke: StrokeReport
    diverging: bool
    step_limited: bool = False  # the change was scaled down to max_step_rad


class DivergenceMonitor:
    """Trips when the estimated residual grows for N consecutive frames above a floor."""

    def __init__(self, frames: int = 5, floor_rad: float = 0.3):
        if frames < 2:
            raise ValueError(f"divergence frames must be at least 2, got {frames}")
        self.frames = int(frames)
        self.floor_rad = float(floor_rad)
        self.reset()

    def reset(self) -> None:
        self._last = None
        self._growing = 0

    def update(self, residual_rms_rad: float) -> bool:
        r = float(residual_rms_rad)
        if self._last is not None and r > self._last:
            self._growing += 1
        else:
            self._growing = 0
        self._last = r
        return self._growing >= self.frames - 1 and r > self.floor_rad


class IntegratorController:
    """Leaky integrator over modal coefficients with the DM's stroke limits.

    Parameters
    ----------
    dm : ModalDM
        Stroke limits (and the number of modes).
    gain : float in (0, 1]
    leak : float in (0, 1]
    first_step_gain : float in (0, 1]
        Gain while the estimate's even signs are unresolved.
    divergence_frames, divergence_floor_rad : see ``DivergenceMonitor``.
    max_step_rad : float or None
        The largest change of the command in one update (rms over the modes, rad); None: no limit.
    """

    def __init__(self, dm: ModalDM, gain: float = 0.5, leak: float = 1.0, first_step_gain: float = 0.2,
                 divergence_frames: int = 5, divergence_floor_rad: float = 0.3, max_step_rad: float | None = None):
        self.dm = dm
        if max_step_rad is not None and not max_step_rad > 0:
            raise ValueError(f"max_step_rad must be positive (None: no limit), got {max_step_rad}")
        self.max_step_rad = None if max_step_rad is None else float(max_step_rad)
        self.set_gains(gain, leak, first_step_gain)
        self.monitor = DivergenceMonitor(divergence_frames, divergence_floor_rad)
        self.command_rad = np.zeros(dm.num_modes)

    def set_gains(self, gain: float, leak: float | None = None, first_step_gain: float | None = None) -> None:
        """Change the gains; refused (ValueError) outside (0, 1], leaving them unchanged."""
        leak = self.leak if leak is None else leak
        first = self.first_step_gain if first_step_gain is None else first_step_gain
        for name, value in (("gain", gain), ("leak", leak), ("first_step_gain", first)):
            if not (0.0 < float(value) <= 1.0):
                raise ValueError(f"{name} must be in (0, 1], got {value}")
        self.gain, self.leak, self.first_step_gain = float(gain), float(leak), float(first)

    def reset(self, command_rad=None) -> None:
        """Forget the history; start from zero or from a given command."""
        self.command_rad = np.zeros(self.dm.num_modes) if command_rad is None else self.dm.clip(command_rad)[0]
        self.monitor.reset()

    def update(self, estimate, command_in_effect=None) -> ControlStep:
        """Integrate one ModalEstimate into the next absolute command.

        ``command_in_effect``: the command during the frame the estimate measured (None: the latest).
        The next command corrects the command in effect, not the latest one: a camera slower than
        the loop (or behind it) repeats a measurement of one DM state frame after frame, and
        integrating each would apply it at an effective gain of 1 (and an unresolved sign at full
        gain); from the command in effect every frame of one state asks for the same command.
        """
        c = np.asarray(estimate.coefficients_rad, dtype=np.float64)
        if c.shape != (self.dm.num_modes,) or not np.all(np.isfinite(c)):
            raise ValueError(f"an estimate has {self.dm.num_modes} finite coefficients, got shape {c.shape}")
        base = self.command_rad if command_in_effect is None else np.asarray(command_in_effect, dtype=np.float64)
        gain = self.gain if estimate.sign_resolved else min(self.gain, self.first_step_gain)
        target = self.leak * base - gain * c
        if estimate.probe_rad is not None:
            target = target + np.asarray(estimate.probe_rad, dtype=np.float64)
        command, report = self.dm.clip(target)
        delta = command - self.command_rad
        size = float(np.sqrt(delta @ delta))
        limited = self.max_step_rad is not None and size > self.max_step_rad
        if limited:  # both ends lie within the strokes (a convex set), so does every point between
            delta = delta * (self.max_step_rad / size)
            command = self.command_rad + delta
        self.command_rad = command
        # a probe (no measurement) says nothing about divergence
        diverging = False if estimate.probe_rad is not None else self.monitor.update(estimate.residual_rms_rad)
        return ControlStep(command, delta, gain, report, diverging, limited)
