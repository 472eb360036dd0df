"""The documents the control plane answers with, typed: ``/health``, ``/status`` (which every
change of the loop answers with too, and the status key and the telemetry stream carry) and
``/models``.

Both sides read these: the REST routes declare them (so ``/openapi.json`` has their schemas) and
``lowfc.clients.control.ControlClient`` returns them. pydantic only, so that the client library
imports them without the service's weight. A field the loop adds to its status must be added
here (``tests/test_api_schemas.py`` compares the two).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Building", "CameraStatus", "EstimateSummary", "Health", "LastOpened", "Latency", "LoopHealth", "LoopLimitsStatus",
           "ModelList", "ModelSummary", "ModesStatus", "Status"]


class _Doc(BaseModel):
    # a newer service may say more: an older client keeps what it knows
    model_config = ConfigDict(extra="ignore")


class Health(_Doc):
    """The loop thread's liveness (no auth): 200 while it beats, 503 when it is stuck or dead."""

    status: Literal["ok", "loop-stuck", "loop-dead"]
    ok: bool
    loop_heartbeat_age_s: float = Field(description="seconds since the loop thread last beat")
    heartbeat_timeout_s: float = Field(description="older than this, the loop is stuck (LOWFC_HEARTBEAT_TIMEOUT_S)")
    daemon_epoch: int = Field(description="this daemon run's boot id, the daemon_epoch of its commands")


class LoopHealth(Health):
    faults: int = Field(description="exceptions the loop thread caught and survived (the frame refused)")
    last_fault: str | None = Field(description="where and what the last one was")


class ModesStatus(_Doc):
    basis: str = Field(description="the DM's modal basis, that of every coefficient vector: zernike-noll, "
                                   "disk-harmonics or user")
    first_noll: int = Field(description="Noll index of the first corrected mode (Zernike modes; 2, meaning nothing, "
                                        "in the other bases)")
    count: int = Field(description="corrected modes: the length of every coefficient vector")


class CameraCalibrationStatus(_Doc):
    centre: str = Field(description="reference, each or none (LOWFC_CAMERA_CALIBRATION)")
    normalisation: str
    digest: str = Field(description="16 hex digits of sha256 over the calibration's settings and arrays: a lowfc "
                                    "record keeps it (CAMCALSH), and lowfc replay checks its --camera-calibration")
    offset_px: list[float] | None = Field(description="[dy, dx]: the PSF's centre in the latest raw frame from the "
                                                      "centre of the crop (None: no frame yet)")


class CameraStatus(_Doc):
    state: Literal["waiting", "ok", "stalled"] = Field(description="waiting: no frame yet; stalled: none for "
                                                                   "timeout_s (the loop opened)")
    frame_age_s: float | None = Field(description="seconds since the last frame arrived")
    epoch: int | str | None = Field(description="the camera_epoch of its frames")
    timeout_s: float | None = Field(description="the camera watchdog (LOWFC_CAMERA_TIMEOUT_S, at least three "
                                                "exposures); None: off")
    calibration: CameraCalibrationStatus | None = Field(
        None, description="the raw camera's calibration (None: the camera sends the estimators' frames)")


class LoopLimitsStatus(_Doc):
    """The plausibility limits and watchdogs in force (``lowfc.control.limits.LoopLimits``; None: off)."""

    frame_time_window_s: float | None
    max_frame_rate_hz: float | None
    flux_ratio: float | None
    reference_frames: int
    min_fit_quality: float | None
    max_estimate_rms_rad: float | None
    max_estimate_jump_rad: float | None
    max_step_rad: float | None
    max_refusals: int | None
    camera_timeout_s: float | None
    dm_timeout_s: float | None
    max_windup_ratio: float | None
    windup_motion_rad: float
    windup_frames: int


class EstimateSummary(_Doc):
    coefficients_rad: list[float] = Field(description="the residual in each corrected mode (rad)")
    residual_rms_rad: float
    quality: float = Field(description="the estimator's fit quality, 0 to 1")
    sign_resolved: bool = Field(description="false on a single frame: the even modes' signs are a guess")


class LastOpened(_Doc):
    """Why the loop last opened: an operator's request, or what the loop found."""

    reason: str = Field(description="operator, or the event that opened it: interlock (the residual grew), "
                                    "refusals (consecutive refused frames), dm-not-following (frames name old "
                                    "commands, or the integrator winds up), estimator-error")
    message: str
    frame_id: int | None = Field(description="the last frame taken when it opened")
    commands_out: int = Field(description="commands published by then")


class Building(_Doc):
    """An estimator being built on request (PUT /estimator model or hybrid): the loop runs the previous one."""

    algorithm: str
    state: Literal["building", "failed"] = Field(description="failed: it could not be built (message says why)")
    message: str
    elapsed_s: float = Field(description="seconds since the build started")


class Latency(_Doc):
    p50_ms: float | None = Field(None, description="frame arrival to command put, median of the recent frames")
    p99_ms: float | None = None


class Status(_Doc):
    """The loop: its instrument, state, settings, counters, watchdogs and last estimate."""

    instrument: str = Field(description="<inst> of the Zenoh keys")
    preset: str
    config_id: str = Field(description="hash of the instrument configuration the loop runs: a simulator's frames "
                                       "carry theirs (instrument_config) and are refused when it differs")
    frame_shape: list[int] = Field(description="[ny, nx] of the frames it takes")
    dtypes: list[str] = Field(description="the frame dtypes it takes")
    modes: ModesStatus
    algorithms: list[str] = Field(description="what PUT /estimator takes now")
    state: Literal["closed", "open", "paused"]
    algorithm: str
    gain: float = Field(description="integrator gain")
    first_step_gain: float = Field(description="gain while the even modes' signs are unresolved (one frame)")
    leak: float = Field(description="integrator leak (1: none)")
    frames_per_estimate: int = Field(1, description="frames under one DM command averaged into each estimate")
    frames_averaging: int = Field(0, description="frames of the average in progress")
    model: str | None = Field(description="the Tokyo Drift model loaded, if any")
    td_precision: str | None
    td_views: str | None
    frames_in: int = Field(description="frames taken from the mailbox (accepted + refused)")
    frames_accepted: int
    commands_out: int
    rejected: dict[str, int] = Field(description="refused frames by reason")
    last_frame_id: int | None
    last_command_id: int | None
    daemon_epoch: int | None
    camera: CameraStatus
    limits: LoopLimitsStatus
    building: Building | None = Field(None, description="an estimator being built on request; switched to when "
                                                      "built (None: none)")
    last_opened: LastOpened | None = Field(description="why the loop last opened (None: it never did)")
    last_estimate: EstimateSummary | None
    dropped: int = Field(description="frames replaced in the mailbox by a newer one before the loop took them")
    frames_received: int = Field(description="frames_in + dropped + frames_pending")
    frames_pending: int
    latency: Latency
    loop: LoopHealth


class ModelSummary(_Doc):
    """A directory of the models directory: its card's summary, or why it cannot be read."""

    name: str
    preset: str | None = None
    modes: dict | None = Field(None, description="the card's modes (num_modes, first_noll, basis, units)")
    frame_shape: list[int] | None = None
    parameters: int | None = None
    metrics: dict[str, list[dict]] | None = Field(None, description="the card's campaign rows, by campaign")
    error: str | None = Field(None, description="why it is not a usable model directory")


class ModelList(_Doc):
    models: list[ModelSummary]
    models_dir: str | None = Field(None, description="the service's models directory (LOWFC_MODELS_DIR)")
