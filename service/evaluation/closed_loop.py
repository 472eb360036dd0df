"""A batched closed loop: many trials of (frame -> estimate -> integrator -> DM) at once.

Each iteration renders the frames of every trial in one batched propagation, then runs the
estimator and a controller per trial. The DM command of iteration i is in effect during
frame i; the estimator sees frame i, frame i-1 and the command change between them, exactly
as the service will.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..control import IntegratorController
from ..estimators import FrameCalibration, FrameError

__all__ = ["LoopSettings", "TrialResult", "render_frames", "run_trials", "summarise", "CONVERGED_RMS_RAD"]

CONVERGED_RMS_RAD = 0.1


@dataclass(frozen=True)
class LoopSettings:
    """Closed-loop parameters of a campaign."""

    iterations: int = 20
    gain: float = 0.5
    leak: float = 1.0
    first_step_gain: float = 0.2
    noise: bool = False  # photon/read noise and ADC of the preset's detector


@dataclass
class TrialResult:
    initial_rms_rad: np.ndarray  # (T,)
    final_rms_rad: np.ndarray  # (T,)
    history_rms_rad: np.ndarray  # (T, iterations + 1): true residual before each frame and after the last
    estimate_ms: np.ndarray  # per estimate
    rejected_frames: int
    final_residual_rad: np.ndarray | None = None  # (T, modes): the residual coefficients after the last step


def render_frames(instrument, coefficients_rad: np.ndarray, noise: bool, extra_phase_rad=None, calib=None):
    """(frames in calibrated pixel power (T, ny, nx), saturation masks or None per frame) of modal
    errors (T, modes), with a static phase (T, pupil samples) outside the corrected modes, and the
    detector's noise and ADC when ``noise``."""
    c = np.atleast_2d(coefficients_rad)
    if extra_phase_rad is None:
        images = instrument.images(c)
    else:
        import torch

        extra = torch.as_tensor(extra_phase_rad, dtype=torch.float32).reshape(len(c), -1)  # no copy if float32 already
        images = instrument.propagator.images(instrument.phases(c, include_extra=False) + extra).numpy()
    if not noise:
        return images.astype(np.float64), [None] * len(c)
    if calib is None:
        calib = FrameCalibration.from_detector_config(instrument.config.detector)
    adu = instrument.detector.expose(images)
    return calib.to_power(adu), calib.saturated(adu)


def run_trials(instrument, estimator, initial_rad: np.ndarray, settings: LoopSettings,
               progress=None, extra_phase_rad: np.ndarray | None = None) -> TrialResult:
    """Run the closed loop from each initial aberration (rows of ``initial_rad``).

    ``extra_phase_rad`` (T, pupil samples): a static phase outside the corrected modes per trial
    (higher orders the DM does not correct); the residual is still measured over the corrected modes.
    """
    g = instrument.config.geometry
    if g.dm_rotation_deg != 0 or g.dm_actuation_scale != 1:
        raise ValueError("the campaigns correct the residual directly (an ideal DM): geometry.dm_rotation_deg and "
                         "geometry.dm_actuation_scale do not apply to them; leave them out (the camera's geometry "
                         "applies)")
    ab = np.atleast_2d(np.asarray(initial_rad, dtype=np.float64))
    T, n = ab.shape
    calib = FrameCalibration.from_detector_config(instrument.config.detector)
    if extra_phase_rad is not None:  # converted once, not every iteration
        import torch

        extra_phase_rad = torch.as_tensor(np.asarray(extra_phase_rad).reshape(T, -1), dtype=torch.float32)
    controllers = [IntegratorController(instrument.dm, settings.gain, settings.leak, settings.first_step_gain)
                   for _ in range(T)]
    commands = np.zeros((T, n))
    prev_frames: list = [None] * T
    prev_commands: list = [None] * T
    history = np.zeros((T, settings.iterations + 1))
    times = []
    rejected = 0
    for it in range(settings.iterations):
        history[:, it] = np.linalg.norm(ab + commands, axis=1)
        frames, masks = render_frames(instrument, ab + commands, settings.noise, extra_phase_rad, calib)
        new = commands.copy()
        for t in range(T):
            change = None if prev_frames[t] is None else commands[t] - prev_commands[t]
            t0 = time.perf_counter()
            try:
                est = estimator.estimate(frames[t], prev_frames[t], change,
                                         None if masks[t] is None or not masks[t].any() else masks[t])
            except FrameError:
                rejected += 1  # keep the command, drop the frame from the history
                continue
            times.append(time.perf_counter() - t0)
            step = controllers[t].update(est)
            prev_frames[t], prev_commands[t] = frames[t], commands[t].copy()
            new[t] = step.command_rad
        commands = new
        if progress is not None:
            progress()
    history[:, -1] = np.linalg.norm(ab + commands, axis=1)
    return TrialResult(history[:, 0].copy(), history[:, -1].copy(), history, 1e3 * np.asarray(times), rejected,
                       ab + commands)


def summarise(x: float, result: TrialResult) -> dict:
    """One table row: converged fraction and final rms statistics over the trials."""
    f = result.final_rms_rad
    finite = np.where(np.isfinite(f), f, np.inf)
    per_mode = {} if result.final_residual_rad is None else {
        "final_mode_abs_median_rad": np.median(np.abs(result.final_residual_rad), axis=0).round(5).tolist()}
    return {
        "x": float(x),
        "trials": int(f.size),
        "converged_fraction": float(np.mean(finite <= CONVERGED_RMS_RAD)),
        "final_rms_mean": float(np.mean(f)),
        "final_rms_sem": float(np.std(f, ddof=1) / np.sqrt(f.size)) if f.size > 1 else 0.0,
        "final_rms_median": float(np.median(f)),
        **per_mode,
    }
