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

Faults: a bad or implausible frame, or an implausible estimate, is refused with a reason and
changes nothing (no command; state and history kept); an estimator exception is refused too and
opens the loop; a divergence trip, ``max_refusals`` consecutive refusals, and a DM that does not
follow each open the loop and hold the offset. The limits and watchdogs are ``LoopLimits``
(service/control/limits.py); the DM change per frame is rate-limited by ``max_step_rad``.

Identity: a frame_id increases within a ``camera_epoch`` (a new epoch is a camera restart);
the daemon's ``epoch`` tells its commands from those of the daemon before a restart, whose last
offset ``restore`` takes over so that a restart is bumpless.

Accounting: every frame given to ``step`` or ``reject_undecodable`` is counted in ``frames_in``
and ends either accepted or refused with exactly one reason.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import asdict, dataclass, field, replace
from enum import Enum

import numpy as np

from ..estimators import (
    Estimator,
    FrameCalibration,
    FrameError,
    ModalEstimate,
    validate_frame,
)
from ..estimators.calibration import CameraCalibration
from .controller import IntegratorController
from .limits import (
    DmResponse,
    EstimateGate,
    FrameReference,
    FrameSequence,
    LoopLimits,
    Refusal,
    check_time_window,
)
from .pairing import FrameAverager, FramePairing

__all__ = ["LoopState", "Pipeline", "PipelineEvent", "StepResult"]

_KEPT_COMMANDS = 1024  # a second of commands at 1 kHz: a frame naming an older one is refused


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
        Its step limit is set from ``limits.max_step_rad``.
    calibration : FrameCalibration
        ADU -> pixel power, the saturation level and the detector noise.
    accepted_dtypes : tuple of str
        Camera dtypes accepted.
    max_saturated_fraction : float
        A frame with more saturated pixels than this is rejected.
    limits : LoopLimits
        Plausibility limits and watchdogs (default: the safe defaults; ``LoopLimits.off()``: none).
    instrument_config : (preset name, config_id) or None
        The instrument configuration the estimators model: a frame that names another
        ``instrument_config`` (a simulator of another instrument) is refused.
    frames_per_estimate : int
        Frames under one DM command averaged into each estimate (``FrameAverager``); the frames
        before the last are accepted without an estimate.
    """

    def __init__(self, estimators: dict[str, Estimator], algorithm: str, controller: IntegratorController,
                 calibration: FrameCalibration, accepted_dtypes=("uint16", "int32", "float32", "float64"),
                 max_saturated_fraction: float = 0.25, limits: LoopLimits | None = None,
                 instrument_config: tuple[str, str] | None = None, camera: CameraCalibration | None = None,
                 raw_shape: tuple[int, int] | None = None, dm_response: np.ndarray | None = None,
                 frames_per_estimate: int = 1):
        if not estimators:
            raise ValueError("a pipeline needs at least one estimator")
        shapes = {e.frame_shape for e in estimators.values()}
        modes = {e.num_modes for e in estimators.values()}
        if len(shapes) != 1 or len(modes) != 1:
            raise ValueError(f"estimators disagree on frame shape {shapes} or modes {modes}")
        self.estimators = dict(estimators)
        self.frame_shape = shapes.pop()
        self.num_modes = modes.pop()
        self.limits = limits = LoopLimits() if limits is None else limits
        self.controller = controller
        controller.max_step_rad = limits.max_step_rad
        self.calibration = calibration
        # a raw camera (a larger frame, a dark, bad pixels, an off-centre PSF): its frames of raw_shape made
        # the estimators' by the camera calibration; None: the camera's frames are the estimators' already
        if camera is not None and (raw_shape is None or camera.frame_px != self.frame_shape[0]):
            raise ValueError(f"a camera calibration needs the raw frame shape and a crop of the estimators' "
                             f"{self.frame_shape[0]} px (got {raw_shape}, {camera.frame_px} px)")
        self.camera = camera
        self._camera_digest = None if camera is None else camera.digest  # what a record of this loop names
        # G (lowfc.optics.geometry): the estimators' coefficients a DM command makes; None: the identity
        self.dm_response = None if dm_response is None else np.asarray(dm_response, dtype=np.float64)
        if self.dm_response is not None and self.dm_response.shape != (self.num_modes,) * 2:
            raise ValueError(f"the DM response matrix has shape {self.dm_response.shape}, the estimators "
                             f"{self.num_modes} modes")
        self._dm_response_inv = None if dm_response is None else np.linalg.inv(self.dm_response)
        self.raw_shape = tuple(raw_shape) if camera is not None else self.frame_shape
        self.camera_offset_px: tuple[float, float] | None = None  # the PSF's offset in the latest raw frame
        self.calibrated: tuple[int, np.ndarray] | None = None  # (frame id, the estimators' frame) of a raw camera
        self.accepted_dtypes = tuple(accepted_dtypes)
        self.max_saturated_fraction = float(max_saturated_fraction)
        self.instrument_config = instrument_config
        self._algorithm = None
        self.set_algorithm(algorithm)
        self.state = LoopState.OPEN
        self.last_opened: dict | None = None  # why the loop last opened (status)
        self.epoch = None  # the daemon's boot id, set by the daemon: its commands' daemon_epoch
        self.frames_in = 0
        self.commands_out = 0
        self.rejected: Counter = Counter()
        self.last_estimate: ModalEstimate | None = None
        self._commands: OrderedDict[int, tuple[np.ndarray, int | None]] = OrderedDict()  # id -> (command, mono ns)
        self._next_command_id = 1
        self._last_command_id: int | None = None
        self._restored: tuple[object, int | None, np.ndarray] | None = None  # (epoch, command_id, offset) taken over
        self.pairing = FramePairing()  # the earlier frame each frame is estimated with (control.pairing)
        self.averager = FrameAverager(frames_per_estimate)  # frames averaged per estimate (control.pairing)
        # A camera that names the command in effect (dm_command_id) and restarts names none until it
        # has one again: its DM may have restarted too, so the command is unknown until then. (A
        # camera that never names one is assumed to see the last published command.)
        self._names_commands = False
        self._restarted = False
        self.sequence = FrameSequence(limits.max_frame_rate_hz, limits.max_refusals)
        self.reference = FrameReference(limits.flux_ratio, limits.reference_frames, calibration.pixel_noise,
                                        int(np.prod(self.frame_shape)))
        self.gate = EstimateGate(self.num_modes, limits.max_estimate_rms_rad, limits.min_fit_quality,
                                 limits.max_estimate_jump_rad)
        self.response = DmResponse(limits.max_windup_ratio, limits.windup_motion_rad, limits.windup_frames)
        self._refusals = 0  # consecutive
        self._last_arrival_ns: int | None = None
        self._last_exposure_s = 0.0
        self.camera_stalled = False

    # -- configuration -------------------------------------------------------------------
    @property
    def algorithm(self) -> str:
        return self._algorithm

    def set_algorithm(self, name: str) -> PipelineEvent:
        if name not in self.estimators:
            raise ValueError(f"unknown algorithm {name!r}; available: {', '.join(sorted(self.estimators))}")
        old, self._algorithm = self._algorithm, name
        if old is not None and old != name:
            self._forget_references()  # another estimator, other biases: predictions start again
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

    def set_state(self, state: LoopState | str, why: PipelineEvent | None = None) -> PipelineEvent:
        """Change the loop state; ``why``: the event that opens it (None: an operator's request)."""
        new = LoopState(state)
        old, self.state = self.state, new
        if new is LoopState.OPEN and old is not LoopState.OPEN:
            self.last_opened = {"reason": "operator" if why is None else why.kind,
                                "message": "opened on request (PUT /loop)" if why is None else why.message,
                                "frame_id": self.sequence.last_id, "commands_out": self.commands_out}
        if new is not LoopState.CLOSED:
            self.controller.monitor.reset()
        self.response.forget()
        self._refusals = 0
        if new is LoopState.PAUSED:
            self.pairing.forget()  # no stale pairing across a pause
            self.averager.forget()
            self.gate.forget()
        return PipelineEvent("loop", f"loop {old.value} -> {new.value}", {"state": new.value})

    def _open(self, why: PipelineEvent) -> tuple[PipelineEvent, PipelineEvent]:
        """Open the loop for a reason the loop found (the offset held): the state event and the reason's."""
        return self.set_state(LoopState.OPEN, why), why

    def _forget_references(self) -> None:
        self.reference.forget()
        self.gate.forget()
        self.response.forget()

    def _forget_registration(self) -> None:
        if self.camera is not None:  # a registration taken from the first frame is taken again
            self.camera.forget_registration()

    def reset(self, mono_ns: int | None = None) -> StepResult:
        """Zero the low-order offset (returned for publication) and forget the history: the pairing,
        the frame ids (a camera locked out by an outlier frame is taken again), the plausibility
        references and the refusal count."""
        self.controller.reset()
        self.pairing.forget()
        self.averager.forget()
        self._restored = None
        self.sequence.forget()
        self._forget_references()
        self._forget_registration()
        self._refusals = 0
        cid = self._register(self.controller.command_rad, mono_ns)
        return StepResult(None, True, command_id=cid, command_rad=self.controller.command_rad.copy(),
                          events=(PipelineEvent("reset", "low-order offset zeroed, history forgotten"),))

    def restore(self, command_rad, epoch=None, command_id: int | None = None) -> PipelineEvent:
        """Take over the DM offset of the daemon before a restart (not published: the DM holds it).

        The integrator continues from it, so closing the loop again is bumpless; frames that name
        that daemon's ``command_id`` (with its ``epoch``) are paired with it, and a camera that names
        no command is assumed to see it.
        """
        self.controller.reset(command_rad)
        command = self.controller.command_rad.copy()
        self._restored = (epoch, None if command_id is None else int(command_id), command)
        rms = float(np.sqrt(command @ command))
        return PipelineEvent("restore", f"DM offset of the previous run taken over ({rms:.3f} rad rms, command "
                                        f"{command_id} of epoch {epoch}): the loop continues from it when closed",
                             {"rms_rad": rms, "command_id": command_id, "epoch": epoch})

    def offset(self) -> tuple[object, int | None, np.ndarray]:
        """(daemon epoch, command_id, command): the DM offset now in effect, to persist for a restart; the
        offset taken over by ``restore`` until this run publishes one."""
        if self._last_command_id is None and self._restored is not None:
            return self._restored[0], self._restored[1], self._restored[2].copy()
        return self.epoch, self._last_command_id, self.controller.command_rad.copy()

    # -- frames --------------------------------------------------------------------------
    @property
    def command_rad(self) -> np.ndarray:
        return self.controller.command_rad.copy()

    def _register(self, command: np.ndarray, mono_ns: int | None) -> int:
        cid = self._next_command_id
        self._next_command_id += 1
        self._commands[cid] = (np.array(command, dtype=np.float64), mono_ns)
        while len(self._commands) > _KEPT_COMMANDS:
            self._commands.popitem(last=False)
        self._last_command_id = cid
        self.commands_out += 1
        return cid

    def reject_undecodable(self, reason: str, message: str) -> StepResult:
        """Count a message that never became a frame (bad attachment, size...): nothing else changes."""
        self.frames_in += 1
        return self.refuse(None, reason, message)

    def refuse(self, frame_id, reason: str, message: str, events=(), data: dict | None = None) -> StepResult:
        """Refuse a frame already counted in ``frames_in`` (the daemon's too, for a step that raised): the
        reason counted, the consecutive refusals too (``max_refusals`` of them open the loop)."""
        self.rejected[reason] += 1
        events = (PipelineEvent("reject", message, {"reason": reason, **(data or {})}),) + tuple(events)
        self._refusals += 1
        n = self.limits.max_refusals
        if n is not None and self._refusals >= n:
            self._refusals = 0
            self._forget_references()  # learnt again from the next frames
            self._forget_registration()
            if self.state is LoopState.CLOSED:
                events += self._open(PipelineEvent(
                    "refusals", f"{n} consecutive frames refused (the last: {reason}): loop opened, offset held; "
                                "the plausibility references are learnt again", {"refusals": n, "reason": reason}))
        return StepResult(frame_id, False, reason, message, events=events)

    def _refuse(self, frame_id, refusal: Refusal, events=()) -> StepResult:
        return self.refuse(frame_id, refusal.reason, refusal.message, events, refusal.data)

    def _command_in_effect(self, dm_command_id: int | None, dm_command_epoch) -> np.ndarray | None:
        """The command during the exposure, or None where it is not known (no pairing then)."""
        restored = self._restored
        if dm_command_id is not None:
            self._names_commands, self._restarted = True, False
            if restored is not None and dm_command_id == restored[1] and dm_command_epoch in (None, restored[0]) \
                    and (dm_command_epoch is not None or dm_command_id not in self._commands):
                return restored[2]  # the previous daemon's last command, which the DM still holds
            if dm_command_epoch is not None and dm_command_epoch != self.epoch:
                return None  # a command of another daemon run
            entry = self._commands.get(dm_command_id)
            return None if entry is None else entry[0]
        if self._restarted and self._names_commands:
            return None  # a restarted camera (and maybe DM) that names no command yet: unknown
        if self._last_command_id is None:  # nothing published yet: the DM is at the offset taken over, or zero
            return np.zeros(self.num_modes) if restored is None else restored[2]
        entry = self._commands.get(self._last_command_id)
        return None if entry is None else entry[0]

    def _forgotten_command(self, dm_command_id: int | None, dm_command_epoch, what: str) -> Refusal | None:
        """A frame naming one of this run's commands older than those kept: its DM state is unknown, and an
        estimate taken as under the latest command would be integrated again on every such frame."""
        if dm_command_id is None or not self._commands or dm_command_epoch not in (None, self.epoch):
            return None
        restored = self._restored
        if restored is not None and dm_command_id == restored[1]:
            return None
        oldest = next(iter(self._commands))
        if dm_command_id >= oldest:
            return None
        return Refusal("dm-command-forgotten", f"{what} was taken under DM command {dm_command_id}, older than the "
                                               f"last {len(self._commands)} published ({oldest}..."
                                               f"{self._last_command_id}): the DM or the camera is far behind",
                       {"dm_command_id": dm_command_id, "oldest_kept": oldest})

    def _timeout_s(self, limit: float | None) -> float | None:
        """A watchdog time, never shorter than three exposures of the camera."""
        return None if limit is None else max(limit, 3.0 * self._last_exposure_s)

    def _dm_lag(self, dm_command_id: int | None, dm_command_epoch, mono_ns: int | None) -> PipelineEvent | None:
        """The DM is not following: the frame names a command older than one published dm_timeout_s ago."""
        timeout = self._timeout_s(self.limits.dm_timeout_s)
        if (timeout is None or mono_ns is None or dm_command_id is None or self._last_command_id is None
                or dm_command_epoch not in (None, self.epoch) or dm_command_id >= self._last_command_id):
            return None
        # the next command after the named one, or (when that is no longer kept) the oldest kept, published later
        entry = self._commands.get(dm_command_id + 1) or next(iter(self._commands.values()))
        if entry[1] is None:
            return None
        lag_s = (mono_ns - entry[1]) / 1e9
        if lag_s <= timeout:
            return None
        return PipelineEvent("dm-not-following", f"frames still name DM command {dm_command_id} although command "
                                                 f"{dm_command_id + 1} was published {lag_s:.1f} s ago (timeout "
                                                 f"{timeout:g} s, LOWFC_DM_TIMEOUT_S): the DM does not apply the "
                                                 "commands; loop opened, offset held",
                             {"dm_command_id": dm_command_id, "last_command_id": self._last_command_id,
                              "lag_s": lag_s, "timeout_s": timeout})

    def watch(self, mono_ns: int) -> tuple[PipelineEvent, ...]:
        """The camera watchdog, called by the daemon while no frame comes: a camera silent for longer
        than ``camera_timeout_s`` (or three exposures) is stalled: an event, the pairing forgotten."""
        timeout = self._timeout_s(self.limits.camera_timeout_s)
        if timeout is None or self._last_arrival_ns is None or self.camera_stalled:
            return ()
        age_s = (mono_ns - self._last_arrival_ns) / 1e9
        if age_s <= timeout:
            return ()
        self.camera_stalled = True
        self.pairing.forget()
        self.averager.forget()
        self.gate.forget()
        self.response.forget()
        return (PipelineEvent("camera-stalled", f"no frame for {age_s:.1f} s (timeout {timeout:g} s, "
                                                "LOWFC_CAMERA_TIMEOUT_S): camera stalled, no command until frames "
                                                "return; the pairing history is forgotten",
                              {"frame_age_s": age_s, "timeout_s": timeout, "state": self.state.value}),)

    def _arrived(self, mono_ns: int | None, exposure_s: float | None) -> tuple[PipelineEvent, ...]:
        events = ()
        if mono_ns is not None:
            if self.camera_stalled:
                age_s = (mono_ns - self._last_arrival_ns) / 1e9
                events = (PipelineEvent("camera-resumed", f"frames again after {age_s:.1f} s",
                                        {"silent_s": age_s}),)
            self._last_arrival_ns = mono_ns
        self.camera_stalled = False
        if exposure_s is not None and np.isfinite(exposure_s) and exposure_s >= 0:
            self._last_exposure_s = float(exposure_s)
        return events

    def step(self, image: np.ndarray, frame_id: int, dm_command_id: int | None = None,
             t_acq_ns: int | None = None, *, camera_epoch=None, dm_command_epoch=None,
             exposure_s: float | None = None, wall_ns: int | None = None, mono_ns: int | None = None,
             instrument_config: str | None = None) -> StepResult:
        """Process one decoded frame (camera ADU, its dtype) and say what to publish.

        ``wall_ns`` (the daemon's clock, for the acquisition-time window) and ``mono_ns`` (a
        monotonic clock at arrival, for the watchdogs) come from the daemon; without them those
        checks are skipped. A frame_id that does not increase within a ``camera_epoch`` is refused
        (a duplicate or out of order); a new epoch is a camera restart: the frame is taken and the
        pairing history forgotten. A frame whose ``instrument_config`` (a simulator's config_id) is
        not this loop's is refused (``instrument-mismatch``).
        """
        self.frames_in += 1
        arrived = self._arrived(mono_ns, exposure_s)
        what = f"frame {frame_id}"
        checked = (self._other_instrument(instrument_config, what)
                   or self._check_frame(np.asarray(image), frame_id, t_acq_ns, camera_epoch, wall_ns, what))
        if isinstance(checked, Refusal):
            return self._refuse(frame_id, checked, arrived)
        power, stats, mask, restart = checked
        refusal = self._forgotten_command(dm_command_id, dm_command_epoch, what)
        if refusal is not None:
            return self._refuse(frame_id, refusal, arrived)
        events = arrived + self._restart_events(restart, frame_id, camera_epoch)
        self.sequence.accept(frame_id, t_acq_ns, camera_epoch)
        in_effect = self._command_in_effect(dm_command_id, dm_command_epoch)
        if self.state is LoopState.PAUSED:
            return self._accept(frame_id, stats, events)
        averaged = self.averager.add(power, in_effect, mask)
        if averaged is None:  # more frames to average under this command
            return self._accept(frame_id, stats, events)
        power, mask = averaged
        est = self._estimate(power, in_effect, mask, frame_id, what)
        if isinstance(est, tuple):  # (refusal, the events it brings)
            return self._refuse(frame_id, est[0], events + est[1])
        self.last_estimate = est
        if self.state is not LoopState.CLOSED:
            return self._accept(frame_id, stats, events, est)
        trip = self._dm_lag(dm_command_id, dm_command_epoch, mono_ns)
        response = self.response.update(est, in_effect)
        if trip is None and response is not None:
            trip = PipelineEvent(response.reason, response.message + "; loop opened, offset held", response.data)
        if trip is not None:
            return self._accept(frame_id, stats, events + self._open(trip), est)
        if in_effect is None and self._last_command_id is not None:
            # the DM state of this frame is unknown (a restarted camera that names no command yet, a command
            # of another daemon run): integrating the estimate on the latest command would compound, frame
            # after frame, until the camera names one; the latest command is published again, for it to name
            cid = self._register(self.controller.command_rad, mono_ns)
            return self._accept(frame_id, stats, events, est, cid, self.controller.command_rad.copy())
        held = self.controller.command_rad.copy()
        step = self.controller.update(est, in_effect)
        if step.diverging:
            self.controller.reset(held)
            events += self._open(PipelineEvent(
                "interlock", f"estimated residual grew for {self.controller.monitor.frames} frames to "
                             f"{est.residual_rms_rad:.3f} rad: loop opened, offset held",
                {"residual_rms_rad": est.residual_rms_rad}))
            return self._accept(frame_id, stats, events, est)
        cid = self._register(step.command_rad, mono_ns)
        self.averager.consumed(in_effect)  # late frames under the estimate's command are not averaged again
        return self._accept(frame_id, stats, events, est, cid, step.command_rad.copy())

    def _other_instrument(self, config_id: str | None, what: str) -> Refusal | None:
        if config_id is None or self.instrument_config is None or config_id == self.instrument_config[1]:
            return None
        name, mine = self.instrument_config
        return Refusal("instrument-mismatch", f"{what} was rendered for instrument configuration {config_id}; this "
                                              f"loop runs {name} ({mine}): the simulator or camera runs another "
                                              "instrument or other settings (lowfc sim takes the daemon's "
                                              "configuration when --preset is not given)",
                       {"instrument_config": config_id, "config_id": mine})

    def _check_frame(self, a: np.ndarray, frame_id: int, t_acq_ns, camera_epoch, wall_ns, what: str):
        """A Refusal, or (power, flux statistics, saturation mask, restart) of a frame that may be used."""
        if a.dtype.name not in self.accepted_dtypes:
            return Refusal("dtype", f"frame dtype {a.dtype.name} is not accepted ({', '.join(self.accepted_dtypes)})")
        refusal = check_time_window(t_acq_ns, wall_ns, self.limits.frame_time_window_s, what)
        if refusal is not None:
            return refusal
        refusal, restart = self.sequence.check(frame_id, t_acq_ns, camera_epoch)
        if refusal is not None:
            return refusal
        try:
            validate_frame(a, self.raw_shape, what)
        except FrameError as e:
            return Refusal(e.reason, str(e))
        saturated = self.calibration.saturated(a)
        if saturated.mean() > self.max_saturated_fraction:
            return Refusal("saturated", f"{what}: {saturated.mean():.0%} of the pixels are saturated (limit "
                                        f"{self.max_saturated_fraction:.0%})", {"fraction": float(saturated.mean())})
        if self.camera is not None:
            try:
                cal = self.camera.apply(a, what, masked=saturated)
            except FrameError as e:  # no PSF, a PSF at the edge, no light
                return Refusal(e.reason, str(e))
            self.camera_offset_px = cal.offset_px
            self.calibrated = (frame_id, cal.power)
            power, saturated = cal.power, (np.zeros(self.frame_shape, bool) if cal.mask is None else cal.mask)
            if saturated.mean() > self.max_saturated_fraction:  # the crop's, bad pixels included
                return Refusal("saturated", f"{what}: {saturated.mean():.0%} of the crop's pixels are saturated or "
                                            f"bad (limit {self.max_saturated_fraction:.0%})",
                               {"fraction": float(saturated.mean())})
        else:
            power = self.calibration.to_power(a)
        stats = None if self.reference.ratio is None else FrameReference.statistics(power)
        refusal = self.reference.check(stats, what)
        if refusal is not None:
            return refusal
        return power, stats, (saturated if saturated.any() else None), restart

    def _estimate(self, power: np.ndarray, in_effect: np.ndarray | None, mask, frame_id: int, what: str):
        """The active estimator's estimate, checked; or (Refusal, events). The frame becomes the pairing's."""
        # an unknown command: no pairing for it, nor with it
        previous, change, prev_mask = self.pairing.pair(in_effect)
        both = mask if prev_mask is None else (prev_mask if mask is None else mask | prev_mask)
        estimator = self.estimators[self._algorithm]
        try:
            est = estimator.estimate(power, previous, self._to_basis(change), mask=both)
        except FrameError as e:
            return Refusal(e.reason, str(e)), ()
        except Exception as e:  # an estimator bug must not take the daemon down
            self.pairing.forget()
            self.averager.forget()
            message = f"{self._algorithm} failed on {what}: {e!r}; loop opened"
            fault = PipelineEvent("estimator-error", message, {"algorithm": self._algorithm})
            return Refusal("estimator-fault", message), (self._open(fault) if self.state is LoopState.CLOSED
                                                         else (fault,))
        est = self._to_command(est)
        refusal = self.gate.check(est, in_effect, getattr(estimator, "quality_is_fit", False), what)
        if refusal is not None:
            return refusal, ()
        self.gate.accept(est, in_effect)
        self.pairing.remember(power, in_effect, mask)
        return est

    def _to_basis(self, change: np.ndarray | None) -> np.ndarray | None:
        """A DM change (command coordinates) as the estimators' coefficients: G du."""
        return change if change is None or self.dm_response is None else self.dm_response @ change

    def _to_command(self, est: ModalEstimate) -> ModalEstimate:
        """An estimate in the command coordinates the controller integrates: G^-1 e (and its probe)."""
        if self._dm_response_inv is None:
            return est
        probe = None if est.probe_rad is None else self._dm_response_inv @ est.probe_rad
        return replace(est, coefficients_rad=self._dm_response_inv @ est.coefficients_rad, probe_rad=probe,
                       info={**est.info, "basis_residual_rms_rad": est.residual_rms_rad})

    def _accept(self, frame_id, stats, events, est=None, command_id=None, command_rad=None) -> StepResult:
        self._refusals = 0
        if stats is not None:
            self.reference.add(stats)
        return StepResult(frame_id, True, estimate=est, command_id=command_id, command_rad=command_rad,
                          events=events)

    def _restart_events(self, restart: str | None, frame_id: int, camera_epoch) -> tuple[PipelineEvent, ...]:
        if restart is None:
            return ()
        self.pairing.forget()
        self.averager.forget()
        self._restarted = True
        self.gate.forget()
        self.response.forget()
        last = self.sequence.last_id
        if restart == "epoch":
            message = (f"camera epoch {self.sequence.epoch} -> {camera_epoch} (frame_id {last} -> {frame_id}): camera "
                       "restarted, pairing history forgotten")
        else:
            message = (f"{self.limits.max_refusals} consecutive frames counted up to frame_id {frame_id} while the "
                       f"sequence stood at {last}: following the camera from there (frame {last} was an outlier, or "
                       "the camera restarted without a new camera_epoch); pairing history forgotten")
        return (PipelineEvent("camera-restart", message, {"frame_id": frame_id, "last_frame_id": last,
                                                          "camera_epoch": camera_epoch, "why": restart}),)

    def status(self, mono_ns: int | None = None) -> dict:
        td = self.estimators.get("td")
        age = None if mono_ns is None or self._last_arrival_ns is None else (mono_ns - self._last_arrival_ns) / 1e9
        camera = "waiting" if self._last_arrival_ns is None else ("stalled" if self.camera_stalled else "ok")
        return {"state": self.state.value, "algorithm": self._algorithm, "gain": self.controller.gain,
                "frames_per_estimate": self.averager.frames, "frames_averaging": self.averager.held,
                "first_step_gain": self.controller.first_step_gain,
                "model": getattr(td, "model_name", None), "td_precision": getattr(td, "precision", None),
                "td_views": getattr(td, "views_used", None),
                "leak": self.controller.leak, "frames_in": self.frames_in,
                "frames_accepted": self.frames_in - sum(self.rejected.values()), "commands_out": self.commands_out,
                "rejected": dict(self.rejected), "last_frame_id": self.sequence.last_id,
                "last_command_id": self._last_command_id, "daemon_epoch": self.epoch,
                "camera": {"state": camera, "frame_age_s": age, "epoch": self.sequence.epoch,
                           "timeout_s": self._timeout_s(self.limits.camera_timeout_s),
                           "calibration": None if self.camera is None else {
                               "centre": self.camera.centre, "normalisation": self.camera.normalisation,
                               "digest": self._camera_digest,
                               "offset_px": None if self.camera_offset_px is None else list(self.camera_offset_px)}},
                "limits": asdict(self.limits), "last_opened": self.last_opened,
                "last_estimate": None if self.last_estimate is None else {
                    "coefficients_rad": self.last_estimate.coefficients_rad.tolist(),
                    "residual_rms_rad": self.last_estimate.residual_rms_rad,
                    "quality": self.last_estimate.quality, "sign_resolved": self.last_estimate.sign_resolved}}
