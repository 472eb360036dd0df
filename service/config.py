"""Service settings: one pydantic-settings class, environment prefix LOWFC_.

Every field can be set as ``LOWFC_<FIELD>`` (e.g. ``LOWFC_INSTRUMENT=nirc2``,
``LOWFC_API_PORT=8080``, ``LOWFC_ZENOH_CONNECT=tcp/10.0.0.5:7447``) or passed to the
constructor. Lists are comma-separated in the environment.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from typing_extensions import Annotated

from .control.limits import LoopLimits
from .daemon.zenoh_config import DEFAULT_ENDPOINT

__all__ = ["Settings", "source_tree_path"]

_LIMITS = LoopLimits()
_SOURCE_TREE = Path(__file__).resolve().parent.parent  # the repository, when lowfc runs from its source tree


def source_tree_path(*parts: str) -> Path | None:
    """A path of the source tree lowfc runs from (an editable install: its models/, deploy/), None where
    lowfc is installed from a wheel or the path is not there. Defaults resolve from it, not from the
    working directory."""
    p = _SOURCE_TREE.joinpath(*parts)
    return p if (_SOURCE_TREE / "pyproject.toml").is_file() and p.exists() else None


def default_models_dir() -> Path:
    return source_tree_path("models") or Path("models").resolve()


def _split(v):
    if isinstance(v, str):
        return [s.strip() for s in v.split(",") if s.strip()]
    return v


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="LOWFC_", extra="forbid")

    instrument: str = Field("sim", description="<inst> of the Zenoh key expressions")
    preset: str = Field("keck-nirc2-k", description="instrument preset name or a .yaml/.json instrument file")
    overrides: Annotated[list[str], NoDecode] = Field(default_factory=list, description="field=value overrides")
    zenoh_listen: Annotated[list[str], NoDecode] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    zenoh_connect: Annotated[list[str], NoDecode] = Field(default_factory=list)
    zenoh_config: str | None = Field(None, description="a json5 Zenoh config file (routers)")
    api_host: str = "127.0.0.1"
    api_port: int = Field(8000, ge=0, le=65535)
    api_token: str | None = Field(None, description="bearer token required by mutating endpoints")
    api_max_body_bytes: int = Field(
        65536, ge=1, description="largest request body, bytes: 413 above it, from Content-Length before any of it is "
                                 "read, and while a chunked body streams")
    api_body_timeout_s: float = Field(
        5.0, gt=0, description="seconds a request body has to arrive whole: 408 after, and the connection closed")
    api_header_timeout_s: float = Field(
        10.0, gt=0, description="seconds a connection has to send its request line and headers (lowfc serve): 408, "
                                "and the connection closed")
    api_allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="host names accepted in the Host header, and in the Origin or Referer of a "
                                          "mutating request, comma-separated, besides the loopback names, api_host "
                                          "(unless a wildcard) and this machine's hostname and FQDN; * accepts any")

    @field_validator("api_allowed_hosts", mode="before")
    @classmethod
    def _hosts(cls, v):
        return _split(v)

    models_dir: Path = Field(default_factory=default_models_dir,
                             description="the models directory (default: the models/ of the source tree lowfc runs "
                                         "from, else ./models)")
    cache_dir: Path | None = Field(None, description="where a Tokyo Drift model's ONNX graph, exported from its weights "
                                                     "on first load, is kept (default: $XDG_CACHE_HOME/lowfc or "
                                                     "~/.cache/lowfc)")
    state_file: Path = Path("lowfc-state.json")
    algorithm: str | None = None
    model: str | None = Field(None, description="Tokyo Drift model to load at start (a directory in models_dir)")
    td_precision: Literal["fp32", "int8"] = Field(
        "fp32", description="Tokyo Drift's dense layers: fp32 (the exported graph) or int8 (quantised at load, faster)")
    td_views: Literal["group", "half-turn", "single"] = Field(
        "group", description="Tokyo Drift's estimate: averaged over the instrument's frame symmetries (group), over "
                             "the pair and its half turn (half-turn, half the views), or of the pair alone (single)")
    camera_calibration: Path | None = Field(
        None, description="a camera calibration file (YAML/JSON: the raw frame shape, dark, flat, bad pixels, "
                          "centring, normalisation; docs/operators.md): the camera sends raw frames of that shape")
    gain: float = Field(0.5, gt=0, le=1)
    leak: float = Field(1.0, gt=0, le=1)
    frames_per_estimate: int = Field(1, ge=1, le=1000, description="frames under one DM command averaged into each "
                                                                   "estimate (in speckle or photon noise: 4-8)")
    # -- the loop's plausibility limits and watchdogs (service/control/limits.py; 0 switches one off) --
    frame_time_window_s: float = Field(_LIMITS.frame_time_window_s, ge=0,
                                       description="a frame's t_acq_ns within this many seconds of this host's clock")
    max_frame_rate_hz: float = Field(_LIMITS.max_frame_rate_hz, ge=0,
                                     description="frame_id may advance by 1000 plus this rate times the acquisition "
                                                 "time between two frames")
    flux_ratio: float = Field(_LIMITS.flux_ratio, ge=0,
                              description="a frame's flux and background within this factor of the last good frames' "
                                          "range (plus 5x the detector noise)")
    reference_frames: int = Field(_LIMITS.reference_frames, ge=1, description="good frames in the flux reference")
    min_fit_quality: float = Field(_LIMITS.min_fit_quality, ge=0, le=1,
                                   description="F&F and 2F2F: the least fraction of the frame their model must explain")
    max_estimate_rms_rad: float = Field(_LIMITS.max_estimate_rms_rad, ge=0,
                                        description="estimates above this rms (rad) are refused")
    max_estimate_jump_rad: float = Field(_LIMITS.max_estimate_jump_rad, ge=0,
                                         description="an estimate further than this plus 1.5x the predicted residual "
                                                     "from the prediction (the previous one moved by the DM change) "
                                                     "is refused, rad")
    max_step_rad: float = Field(_LIMITS.max_step_rad, ge=0,
                                description="the largest DM change one frame may command, rms rad (a rate limit)")
    max_refusals: int = Field(_LIMITS.max_refusals, ge=0,
                              description="consecutive refused frames that open the loop (the offset held)")
    camera_timeout_s: float = Field(_LIMITS.camera_timeout_s, ge=0,
                                    description="no frame for this long (or 3 exposures): the camera is stalled")
    dm_timeout_s: float = Field(_LIMITS.dm_timeout_s, ge=0,
                                description="frames naming a command older than one published this long ago (or 3 "
                                            "exposures): the DM is not following, the loop opens")
    max_windup_ratio: float = Field(_LIMITS.max_windup_ratio, ge=0,
                                    description="the DM command moved more than this times the largest residual "
                                                "estimated meanwhile (and windup_motion_rad): the DM is not following, "
                                                "the loop opens")
    windup_motion_rad: float = Field(_LIMITS.windup_motion_rad, gt=0,
                                     description="the least command motion (rad) the windup check judges")
    windup_frames: int = Field(_LIMITS.windup_frames, ge=2, description="the windup check's window, frames")
    heartbeat_timeout_s: float = Field(5.0, gt=0, description="a loop-thread heartbeat older than this: /health 503, "
                                                              "systemd's watchdog no longer fed")

    def loop_limits(self) -> LoopLimits:
        """The loop's limits from these settings."""
        return LoopLimits(**{f.name: getattr(self, f.name) for f in fields(LoopLimits)})

    @field_validator("overrides", "zenoh_listen", "zenoh_connect", mode="before")
    @classmethod
    def _lists(cls, v):
        return _split(v)
