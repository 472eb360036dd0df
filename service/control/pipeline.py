"""The loop pipeline: frame -> validation -> estimator -> controller -> interlock -> command.

Pure computation with no clock, network or thread: the daemon hands it decoded frames and
publishes what it returns. It owns the loop state machine (open / closed / paused), the
frame history that pairs each frame with the DM command in effect during it, the counters,
and the events an operator needs to see.

Pairing: a frame may say which command was in effect during its exposure
(``dm_command_id``); without it, the last command published before it arrived is assumed.
The diversity given to the estimator is the difference of the commands in effect during the
two frames, so a frame taken before the latest command took effect is never paired with the
wrong diversity.

Faults: a bad frame is rejected with a reason and changes nothing (no estimate, no command,
state and history kept); an estimator exception opens the loop; a divergence trip opens the
loop and holds the last good offset.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from ..estimators import Estimator, FrameCalibration, FrameError, ModalEstimate, validate_frame
from .controller import IntegratorController

__all__ = ["LoopState", "Pipeline", "PipelineEvent", "StepResult"]

_KEPT_COMMANDS = 64


class LoopState(str, Enum):
    OPEN = "open"
    CLOSED = "closed"
    PAUSED = "paused"


@dataclass(frozen=True)
class PipelineEvent:
    kind: str
    message: str
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StepResult:
    """What one frame produced."""

    frame_id: int | None
    accepted: bool
    reject_reason: str | None = None
    reject_message: str | None = None
    estimate: ModalEstimate | None = None
    command_id: int | None = None  # set when a command is to be published
    command_rad: np.ndarray | None = None
    events: tuple[PipelineEvent, ...] = ()


class Pipeline:
    """Frame-by-frame loop logic behind the daemon.

    Parameters
    ----------
    estimators : dict name -> Estimator
        The algorithms available ('ff', '2f2f', ...); all for the same frame shape and modes.
    algorithm : str
        The active one.
    controller : IntegratorController
    calibration : FrameCalibration
        ADU -> pixel power, and the saturation level.
    accepted_dtypes : tuple of str
        Camera dtypes accepted.
    max_saturated_fraction : float
        A frame with more saturated pixels than this is rejected.
    """

    def __init__(self, estimators: dict[str, Estimator], algorithm: str, controller: IntegratorController,
                 calibration: FrameCalibration, accepted_dtypes=("uint16", "int32", "float32", "float64"),
                 max_saturated_fraction: float = 0.25):
        if not estimators:
            raise ValueError("a pipeline needs at least one estimator")
        shapes = {e.frame_shape for e in estimators.values()}
        modes = {e.num_modes for e in estimators.values()}
        if len(shapes) != 1 or len(modes) != 1:
            raise ValueError(f"estimators disagree on frame shape {shapes} or modes {modes}")
        self.estimators = dict(estimators)
        self.frame_shape = shapes.pop()
        self.num_modes = modes.pop()
        self.controller = controller
        self.calibration = calibration
        self.accepted_dtypes = tuple(accepted_dtypes)
        self.max_saturated_fraction = float(max_saturated_fraction)
        self._algorithm = None
        self.set_algorithm(algorithm)
        self.state = LoopState.OPEN
        self.frames_in = 0
        self.commands_out = 0
        self.rejected: Counter = Counter()
        self.last_estimate: ModalEstimate | None = None
        self._commands: OrderedDict[int, np.ndarray] = OrderedDict()
        self._next_command_id = 1
        self._last_command_id: int | None = None
        self._last_frame_id: int | None = None
        self._last_t_acq_ns: int | None = None
        self._previous: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None  # power, command, mask
        # A camera that names the command in effect (dm_command_id) and restarts names none until it
        # has one again: its DM may have restarted too, so the command is unknown until then. (A
        # camera that never names one is assumed to see the last published command.)
        self._names_commands = False
        self._restarted = False

    # -- configuration -------------------------------------------------------------------
    @property
    def algorithm(self) -> str:
        return self._algorithm

    def set_algorithm(self, name: str) -> PipelineEvent:
        if name not in self.estimators:
            raise ValueError(f"unknown algorithm {name!r}; available: {', '.join(sorted(self.estimators))}")
        old, self._algorithm = self._algorithm, name
        return PipelineEvent("algorithm", f"algorithm {old} -> {name}, from the next frame", {"algorithm": name})

    def install_estimator(self, name: str, estimator: Estimator, description: str = "") -> PipelineEvent:
        """Add or replace an estimator (a loaded model); refused, changing nothing, if it does not fit.

        Replacing the active one takes effect on the next frame; the frame history is kept.
        """
        if estimator.frame_shape != self.frame_shape or estimator.num_modes != self.num_modes:
            raise ValueError(f"estimator {name!r} is for {estimator.frame_shape} frames and {estimator.num_modes} modes; "
                             f"this loop has {self.frame_shape} and {self.num_modes}")
        self.estimators[name] = estimator
        return PipelineEvent("model", f"{name} estimator installed{': ' + description if description else ''}",
                             {"algorithm": name, "model": description or None})

    def set_state(self, state: LoopState | str) -> PipelineEvent:
        new = LoopState(state)
        old, self.state = self.state, new
        if new is not LoopState.CLOSED:
            self.controller.monitor.reset()
        if new is LoopState.PAUSED:
            self._previous = None  # no stale pairing across a pause
        return PipelineEvent("loop", f"loop {old.value} -> {new.value}", {"state": new.value})

    def reset(self) -> StepResult:
        """Zero the low-order offset (returned for publication) and forget the history."""
        self.controller.reset()
        self._previous = None
        cid = self._register(self.controller.command_rad)
        return StepResult(None, True, command_id=cid, command_rad=self.controller.command_rad.copy(),
                          events=(PipelineEvent("reset", "low-order offset zeroed, history forgotten"),))

    # -- frames --------------------------------------------------------------------------
    @property
    def command_rad(self) -> np.ndarray:
        return self.controller.command_rad.copy()

    def _register(self, command: np.ndarray) -> int:
        cid = self._next_command_id
        self._next_command_id += 1
        self._commands[cid] = np.array(command, dtype=np.float64)
        while len(self._commands) > _KEPT_COMMANDS:
            self._commands.popitem(last=False)
        self._last_command_id = cid
        self.commands_out += 1
        return cid

    def reject_undecodable(self, reason: str, message: str) -> StepResult:
        """Count a message that never became a frame (bad attachment, size...): nothing else changes."""
        self.frames_in += 1
        return self._reject(None, reason, message)

    def _reject(self, frame_id, reason: str, message: str, events=()) -> StepResult:
        self.rejected[reason] += 1
        return StepResult(frame_id, False, reason, message, events=(PipelineEvent("reject", message,
                                                                                  {"reason": reason}),) + tuple(events))

    def _command_in_effect(self, dm_command_id: int | None) -> np.ndarray | None:
        """The command during the exposure, or None where it is not known (no pairing then)."""
        if dm_command_id is not None:
            self._names_commands, self._restarted = True, False
        elif self._restarted and self._names_commands:
            return None  # a restarted camera (and maybe DM) that names no command yet: unknown
        else:
            dm_command_id = self._last_command_id
        if dm_command_id is None:
            return np.zeros(self.num_modes)  # nothing published yet: the DM is at its zero offset
        return self._commands.get(dm_command_id)

    def step(self, image: np.ndarray, frame_id: int, dm_command_id: int | None = None,
             t_acq_ns: int | None = None) -> StepResult:
        """Process one decoded frame (camera ADU, its dtype) and say what to publish.

        A frame_id that does not increase is a duplicate or out of order, and rejected, unless
        its acquisition time is later than the last frame's: then the camera restarted and
        counts again from the start; the frame is taken and the pairing history forgotten.
        """
        self.frames_in += 1
        a = np.asarray(image)
        if a.dtype.name not in self.accepted_dtypes:
            return self._reject(frame_id, "dtype", f"frame dtype {a.dtype.name} is not accepted "
                                                   f"({', '.join(self.accepted_dtypes)})")
        restart = ()
        if self._last_frame_id is not None and frame_id <= self._last_frame_id:
            if t_acq_ns is not None and self._last_t_acq_ns is not None and t_acq_ns > self._last_t_acq_ns:
                self._previous = None
                self._restarted = True
                restart = (PipelineEvent("camera-restart", f"frame_id went back from {self._last_frame_id} to "
                                                           f"{frame_id} with a later acquisition time: camera "
                                                           "restarted, pairing history forgotten"),)
            else:
                reason = "duplicate" if frame_id == self._last_frame_id else "out-of-order"
                return self._reject(frame_id, reason, f"frame_id {frame_id} after {self._last_frame_id}: {reason}")
        try:
            validate_frame(a, self.frame_shape, f"frame {frame_id}")
        except FrameError as e:
            return self._reject(frame_id, e.reason, str(e))
        saturated = self.calibration.saturated(a)
        if saturated.mean() > self.max_saturated_fraction:
            return self._reject(frame_id, "saturated", f"frame {frame_id}: {saturated.mean():.0%} of the pixels are "
                                                       f"saturated (limit {self.max_saturated_fraction:.0%})")
        in_effect = self._command_in_effect(dm_command_id)
        self._last_frame_id = frame_id
        self._last_t_acq_ns = t_acq_ns
        power = self.calibration.to_power(a)
        mask = saturated if saturated.any() else None
        if self.state is LoopState.PAUSED:
            return StepResult(frame_id, True, events=restart)
        known = in_effect is not None
        if not known:  # a command we no longer (or never) knew: no pairing for this frame, nor with it
            prev = None
        else:
            prev = self._previous
        previous, change, prev_mask = (None, None, None) if prev is None else (prev[0], in_effect - prev[1], prev[2])
        both = mask if prev_mask is None else (prev_mask if mask is None else mask | prev_mask)
        estimator = self.estimators[self._algorithm]
        try:
            est = estimator.estimate(power, previous, change, mask=both)
        except FrameError as e:
            return self._reject(frame_id, e.reason, str(e))
        except Exception as e:  # an estimator bug must not take the daemon down
            events = (self.set_state(LoopState.OPEN),
                      PipelineEvent("estimator-error", f"{self._algorithm} failed on frame {frame_id}: {e!r}; "
                                                       "loop opened", {"algorithm": self._algorithm}))
            self._previous = None
            return StepResult(frame_id, True, events=events)
        self._previous = (power, in_effect, mask) if known else None
        self.last_estimate = est
        if self.state is not LoopState.CLOSED:
            return StepResult(frame_id, True, estimate=est, events=restart)
        held = self.controller.command_rad.copy()
        step = self.controller.update(est)
        if step.diverging:
            self.controller.reset(held)
            events = (self.set_state(LoopState.OPEN),
                      PipelineEvent("interlock", f"estimated residual grew for {self.controller.monitor.frames} "
                                                 f"frames to {est.residual_rms_rad:.3f} rad: loop opened, offset held",
                                    {"residual_rms_rad": est.residual_rms_rad}))
            return StepResult(frame_id, True, estimate=est, events=events)
        cid = self._register(step.command_rad)
        return StepResult(frame_id, True, estimate=est, command_id=cid, command_rad=step.command_rad.copy(),
                          events=restart)

    def status(self) -> dict:
        td = self.estimators.get("td")
        return {"state": self.state.value, "algorithm": self._algorithm, "gain": self.controller.gain,
                "model": getattr(td, "model_name", None), "td_precision": getattr(td, "precision", None),
                "td_views": getattr(td, "views_used", None),
                "leak": self.controller.leak, "frames_in": self.frames_in, "commands_out": self.commands_out,
                "rejected": dict(self.rejected), "last_frame_id": self._last_frame_id,
                "last_command_id": self._last_command_id,
                "last_estimate": None if self.last_estimate is None else {
                    "coefficients_rad": self.last_estimate.coefficients_rad.tolist(),
                    "residual_rms_rad": self.last_estimate.residual_rms_rad,
                    "quality": self.last_estimate.quality, "sign_resolved": self.last_estimate.sign_resolved}}
