"""The loop's plausibility limits and watchdogs: what keeps garbage from moving the DM.

Pure computation with no clock: the pipeline passes the times in (wall-clock ns for the
acquisition-time window, a monotonic ns clock for the watchdogs). Every check answers with a
``Refusal`` (a short reason code, a message an operator can act on, and the numbers behind
it), or None.

- ``FrameSequence``: frame_id increases within a camera epoch; a new ``camera_epoch`` is a
  restart; a frame_id that jumps further ahead than the camera could have counted in the
  acquisition time between the frames is refused; a run of refused frames whose ids increase
  among themselves is the camera's real sequence (the frame before it was the outlier) and is
  followed.
- ``FrameReference``: a frame's flux (sum of its background-subtracted power) and background
  (its median pixel) within a factor ``flux_ratio`` of the range the last good frames spanned,
  with the detector's noise as slack.
- ``EstimateGate``: finite coefficients, an rms ceiling, a floor on the fraction of the frame
  a fitting estimator explains, and a ceiling on the innovation (the estimate against the
  previous one moved by the DM change since).
- ``DmResponse``: the integrator's windup check (a frozen DM).
- ``LoopLimits``: the settings, each with a safe default; None (or 0) disables one.

The defaults come from closed loops on the presets (keck-nirc2-k with 2F2F from 1e5 to 2e7
photons, keck-nirc2-lp-vortex with the shipped TD model, 0.5 rad bursts): legit frames stayed
within a factor 2.5 of the reference flux and 2.2 of its background, innovations within
0.62 + 1.24 |predicted| rad, 2F2F's fit quality above 0.31; byte-swapped frames were 100-150x
the flux and 300x the background, uniform noise saturated, and structureless noise at the
frame's own mean got a 2F2F quality of 0.00 and TD estimates 6.5 rad from the prediction.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np

__all__ = ["LoopLimits", "Refusal", "FrameSequence", "FrameReference", "EstimateGate", "DmResponse"]


@dataclass(frozen=True)
class LoopLimits:
    """Plausibility limits and watchdog times of the loop (``LOWFC_<FIELD>`` settings).

    Attributes
    ----------
    frame_time_window_s : float or None
        A frame's ``t_acq_ns`` must lie within this many seconds of the daemon's clock.
    max_frame_rate_hz : float or None
        frame_id may advance by at most 1000 plus this rate times the acquisition time
        between two frames.
    flux_ratio : float or None
        A frame's flux and background must lie within this factor of the range of the last
        ``reference_frames`` good frames (plus five times the detector noise).
    reference_frames : int
    min_fit_quality : float or None
        Estimators whose quality is the fraction of the frame their model explains (F&F,
        2F2F): an estimate below it is refused.
    max_estimate_rms_rad : float or None
        Estimates above this rms are refused (rad).
    max_estimate_jump_rad : float or None
        The innovation ceiling: an estimate further than this plus 1.5 times the predicted
        residual from the prediction (the previous estimate moved by the DM change) is refused.
    max_step_rad : float or None
        The largest DM change one frame may command (rms, rad), on top of the stroke limits.
    max_refusals : int or None
        After this many consecutive refused frames the loop opens (and holds the offset), and
        the references are learnt again.
    camera_timeout_s : float or None
        No frame for this long (or three exposures, whichever is longer): the camera is
        ``stalled`` (an event; the pairing history is forgotten).
    dm_timeout_s : float or None
        Frames that name their ``dm_command_id`` still name a command older than one
        published this long ago: the DM is not following, the loop opens.
    max_windup_ratio : float or None
        The command moved at least ``windup_motion_rad`` within ``windup_frames`` measurements,
        and more than this times the largest residual estimated meanwhile: the DM does not
        follow (it winds up), the loop opens. See ``DmResponse``.
    windup_motion_rad : float
    windup_frames : int
    """

    frame_time_window_s: float | None = 10.0
    max_frame_rate_hz: float | None = 1e5
    flux_ratio: float | None = 10.0
    reference_frames: int = 16
    min_fit_quality: float | None = 0.1
    max_estimate_rms_rad: float | None = 4.0
    max_estimate_jump_rad: float | None = 1.0
    max_step_rad: float | None = 1.0
    max_refusals: int | None = 5
    camera_timeout_s: float | None = 5.0
    dm_timeout_s: float | None = 2.0
    max_windup_ratio: float | None = 2.5
    windup_motion_rad: float = 0.5
    windup_frames: int = 200

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and (not np.isfinite(v) or v < 0):
                raise ValueError(f"loop limit {f.name} (LOWFC_{f.name.upper()}) must be a finite number >= 0 (0 or "
                                 f"None: off), got {v}")
            if v == 0 and f.name in _OFF_AT_ZERO:
                object.__setattr__(self, f.name, None)
        if self.flux_ratio is not None and self.flux_ratio <= 1:
            raise ValueError(f"flux_ratio (LOWFC_FLUX_RATIO) must be above 1 (0: off), got {self.flux_ratio}")
        if self.reference_frames < 1 or self.windup_frames < 2 or self.windup_motion_rad <= 0:
            raise ValueError("reference_frames >= 1, windup_frames >= 2 and windup_motion_rad > 0")

    @classmethod
    def off(cls) -> "LoopLimits":
        """No plausibility limit and no watchdog (the pure campaigns' and unit tests' loop)."""
        return cls(**{f.name: None for f in fields(cls) if f.name in _OFF_AT_ZERO})


_OFF_AT_ZERO = ("frame_time_window_s", "max_frame_rate_hz", "flux_ratio", "min_fit_quality", "max_estimate_rms_rad",
                "max_estimate_jump_rad", "max_step_rad", "max_refusals", "camera_timeout_s", "dm_timeout_s",
                "max_windup_ratio")


@dataclass(frozen=True)
class Refusal:
    reason: str
    message: str
    data: dict = field(default_factory=dict)


def check_time_window(t_acq_ns: int | None, wall_ns: int | None, window_s: float | None, what: str) -> Refusal | None:
    """A frame stamped further than ``window_s`` from the daemon's clock."""
    if window_s is None or t_acq_ns is None or wall_ns is None:
        return None
    ahead_s = (t_acq_ns - wall_ns) / 1e9
    if abs(ahead_s) <= window_s:
        return None
    side = "ahead of" if ahead_s > 0 else "behind"
    return Refusal("time-window", f"{what}: t_acq_ns is {abs(ahead_s):.3g} s {side} this host's clock (limit "
                                  f"+/-{window_s:g} s, LOWFC_FRAME_TIME_WINDOW_S): synchronise the clocks (NTP/PTP)",
                   {"ahead_s": ahead_s, "limit_s": window_s})


class FrameSequence:
    """frame_id increasing within a camera epoch.

    ``check`` says whether a frame may be taken (None) or why not, and whether it starts a new
    sequence (a restart); ``accept`` records a frame that was taken.
    """

    SLACK_FRAMES = 1000

    def __init__(self, max_rate_hz: float | None, resync_after: int | None):
        self.max_rate_hz = max_rate_hz
        self.resync_after = resync_after
        self.forget()

    def forget(self) -> None:
        self.last_id: int | None = None
        self.last_t_ns: int | None = None
        self.epoch = None
        self._run: list[tuple[int, int | None]] = []  # refused frames whose ids increase among themselves

    def check(self, frame_id: int, t_acq_ns: int | None, epoch) -> tuple[Refusal | None, str | None]:
        """(refusal, restart): restart is None, 'epoch' (a new camera epoch) or 'resync'."""
        if self.last_id is None:
            return None, None
        if epoch != self.epoch:
            return None, "epoch"
        refusal = self._order(frame_id, t_acq_ns)
        if refusal is None:
            self._run = []
            return None, None
        run = self._run
        if run and frame_id > run[-1][0] and (t_acq_ns is None or run[-1][1] is None or t_acq_ns >= run[-1][1]):
            run.append((frame_id, t_acq_ns))
        else:
            self._run = run = [(frame_id, t_acq_ns)]
        if self.resync_after is not None and len(run) >= self.resync_after:
            return None, "resync"
        return refusal, None

    def _order(self, frame_id: int, t_acq_ns: int | None) -> Refusal | None:
        last = self.last_id
        if frame_id <= last:
            reason = "duplicate" if frame_id == last else "out-of-order"
            return Refusal(reason, f"frame_id {frame_id} after {last} in the same camera epoch: {reason} (a restarted "
                                   "camera names a new camera_epoch)", {"frame_id": frame_id, "last_frame_id": last})
        if self.max_rate_hz is not None and t_acq_ns is not None and self.last_t_ns is not None:
            dt_s = max(0.0, (t_acq_ns - self.last_t_ns) / 1e9)
            allowed = self.SLACK_FRAMES + self.max_rate_hz * dt_s
            if frame_id - last > allowed:
                return Refusal("frame-id-jump", f"frame_id {frame_id} is {frame_id - last} ahead of {last} after "
                                                f"{dt_s:.3g} s of acquisition time (at most {allowed:.0f} at "
                                                f"{self.max_rate_hz:g} frames/s, LOWFC_MAX_FRAME_RATE_HZ)",
                               {"frame_id": frame_id, "last_frame_id": last, "dt_s": dt_s, "allowed": allowed})
        return None

    def accept(self, frame_id: int, t_acq_ns: int | None, epoch) -> None:
        self.last_id, self.last_t_ns, self.epoch = frame_id, t_acq_ns, epoch
        self._run = []


class FrameReference:
    """A frame's flux and background against the range of the last good frames.

    Parameters
    ----------
    ratio : float or None
    frames : int
        How many good frames make the reference.
    pixel_noise : float
        One pixel's noise without signal, in the frame's power units (read noise, background
        and one electron of quantisation, over the photons per frame).
    num_pixels : int
    """

    def __init__(self, ratio: float | None, frames: int, pixel_noise: float, num_pixels: int):
        self.ratio = ratio
        self._flux: deque = deque(maxlen=frames)
        self._background: deque = deque(maxlen=frames)
        self._slack = {"flux": 5.0 * pixel_noise * np.sqrt(num_pixels), "background": 5.0 * pixel_noise}

    def forget(self) -> None:
        self._flux.clear()
        self._background.clear()

    @staticmethod
    def statistics(power: np.ndarray) -> tuple[float, float]:
        """(flux, background): the sum of the power and its median pixel (the upper one of an even count:
        one partition, a fifth of np.median's time on a 64 x 64 frame)."""
        flat = power.ravel()
        k = flat.size // 2
        return float(flat.sum()), float(np.partition(flat, k)[k])

    def check(self, stats: tuple[float, float], what: str) -> Refusal | None:
        if self.ratio is None or not self._flux:
            return None
        for name, value, ref in (("flux", stats[0], self._flux), ("background", stats[1], self._background)):
            lo_ref, hi_ref = min(ref), max(ref)
            slack = self._slack[name]
            hi = hi_ref + (self.ratio - 1.0) * abs(hi_ref) + slack
            lo = lo_ref - (1.0 - 1.0 / self.ratio) * abs(lo_ref) - slack
            if not lo <= value <= hi:
                scale = max(abs(lo_ref), abs(hi_ref), slack)
                return Refusal(name, f"{what}: {name} {value:.4g} is outside {lo:.4g} .. {hi:.4g}, a factor "
                                     f"{self.ratio:g} around the last {len(ref)} good frames ({lo_ref:.4g} .. "
                                     f"{hi_ref:.4g}; LOWFC_FLUX_RATIO): byte order, scaling or the camera?",
                               {name: value, "low": lo, "high": hi, "times_reference": value / scale})
        return None

    def add(self, stats: tuple[float, float]) -> None:
        self._flux.append(stats[0])
        self._background.append(stats[1])


class EstimateGate:
    """Refuses estimates that cannot be right: non-finite, too large, badly fitted, or jumping."""

    JUMP_PER_RAD = 1.5  # the innovation ceiling grows with the predicted residual (estimates are poorer far out)

    def __init__(self, num_modes: int, max_rms_rad: float | None, min_fit_quality: float | None,
                 max_jump_rad: float | None):
        self.num_modes = int(num_modes)
        self.max_rms_rad = max_rms_rad
        self.min_fit_quality = min_fit_quality
        self.max_jump_rad = max_jump_rad
        self.forget()

    def forget(self) -> None:
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (estimate, command in effect) of the last good one

    def check(self, est, in_effect: np.ndarray | None, quality_is_fit: bool, what: str) -> Refusal | None:
        c = np.asarray(est.coefficients_rad, dtype=np.float64)
        probe = None if est.probe_rad is None else np.asarray(est.probe_rad, dtype=np.float64)
        if c.shape != (self.num_modes,) or not np.all(np.isfinite(c)) or (
                probe is not None and (probe.shape != (self.num_modes,) or not np.all(np.isfinite(probe)))):
            return Refusal("estimate-invalid", f"{what}: the estimate is not {self.num_modes} finite coefficients "
                                               f"(shape {c.shape})", {"shape": list(c.shape)})
        if probe is not None:
            return None  # a diversity move, no measurement: the step limit bounds it
        # the residual's own rms (an estimate in a turned DM's commands keeps it in info: lowfc.optics.geometry)
        rms = float(est.info.get("basis_residual_rms_rad", np.sqrt(np.sum(c * c))))
        if self.max_rms_rad is not None and rms > self.max_rms_rad:
            return Refusal("estimate-rms", f"{what}: estimated residual {rms:.3f} rad rms is above the ceiling "
                                           f"{self.max_rms_rad:g} rad (LOWFC_MAX_ESTIMATE_RMS_RAD)",
                           {"rms_rad": rms, "limit_rad": self.max_rms_rad})
        if quality_is_fit and self.min_fit_quality is not None and est.quality < self.min_fit_quality:
            return Refusal("fit-quality", f"{what}: the {est.algorithm} model explains {est.quality:.1%} of the frame "
                                          f"(floor {self.min_fit_quality:.0%}, LOWFC_MIN_FIT_QUALITY): not a frame "
                                          "of this instrument?", {"quality": est.quality, "limit": self.min_fit_quality})
        if self.max_jump_rad is not None and self._last is not None and in_effect is not None and est.sign_resolved:
            prev, prev_cmd = self._last
            predicted = prev + (in_effect - prev_cmd)
            jump = float(np.linalg.norm(c - predicted))
            limit = self.max_jump_rad + self.JUMP_PER_RAD * float(np.linalg.norm(predicted))
            if jump > limit:
                return Refusal("estimate-jump", f"{what}: the estimate is {jump:.3f} rad from the previous one moved by "
                                                f"the DM change since (limit {limit:.3f} rad, "
                                                "LOWFC_MAX_ESTIMATE_JUMP_RAD)",
                               {"jump_rad": jump, "limit_rad": limit})
        return None

    def accept(self, est, in_effect: np.ndarray | None) -> None:
        """Remember a good measurement (sign-resolved, not a probe) as the next prediction's start."""
        if est.probe_rad is None and est.sign_resolved and in_effect is not None:
            self._last = (np.asarray(est.coefficients_rad, dtype=np.float64).copy(), np.array(in_effect, np.float64))


class DmResponse:
    """Does the DM follow the commands? The integrator's windup check.

    A correcting integrator moves the command by about the residual it corrects, never much
    more: the sum of gain x estimate over a converging loop is the estimate it started from. A
    DM that does not apply the commands leaves the residual where it is, and the integrator
    moves the command on and on. So over a window of at most ``frames`` measurements (command C
    in effect during each, estimated residual e), once the command has moved ``motion_rad`` or
    more from the window's start, a move larger than ``ratio`` times the largest |e| estimated
    in the window is a DM that does not follow. (Estimators that under-estimate, TD by about
    half with higher orders, move up to twice |e|: the ratio stays above that.) A drift tracked
    faster than ``motion_rad`` in ``frames`` frames looks the same: raise the motion or switch
    the check off.
    """

    def __init__(self, ratio: float | None, motion_rad: float, frames: int):
        self.ratio = ratio
        self.motion_rad = float(motion_rad)
        self.frames = int(frames)
        self.forget()

    def forget(self) -> None:
        self._start: np.ndarray | None = None
        self._largest = 0.0
        self._count = 0

    def update(self, est, in_effect: np.ndarray | None) -> Refusal | None:
        if self.ratio is None:
            return None
        if est.probe_rad is not None or not est.sign_resolved or in_effect is None:
            self.forget()
            return None
        c = np.asarray(in_effect, dtype=np.float64)
        if self._start is None or self._count >= self.frames:
            self._start, self._largest, self._count = c.copy(), 0.0, 0
        self._count += 1
        self._largest = max(self._largest, est.residual_rms_rad)
        moved = float(np.linalg.norm(c - self._start))
        if moved < max(self.motion_rad, self.ratio * self._largest):
            return None
        frames, largest = self._count, self._largest
        self.forget()
        return Refusal("dm-not-following", f"the DM command moved {moved:.2f} rad in {frames} frames, "
                                           f"{moved / max(largest, 1e-12):.1f} times the largest residual estimated "
                                           f"meanwhile ({largest:.3f} rad; limit {self.ratio:g}, "
                                           "LOWFC_MAX_WINDUP_RATIO): the DM does not apply the commands, or the "
                                           "aberration drifts as fast",
                       {"moved_rad": moved, "largest_residual_rad": largest, "frames": frames, "ratio": self.ratio})
