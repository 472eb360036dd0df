"""Build a Pipeline and a Daemon for an instrument configuration."""

from __future__ import annotations

from ..control import IntegratorController
from ..control.limits import LoopLimits
from ..control.pipeline import Pipeline
from ..estimators import FrameCalibration, make_estimator, registry
from ..optics.instrument import Instrument
from ..optics.modes import basis_name
from .daemon import Daemon

__all__ = ["available_algorithms", "build_pipeline", "build_daemon", "selectable_algorithms"]

def available_algorithms(instrument: Instrument) -> list[str]:
    """The estimators a loop on this instrument builds when it starts (the registry's: training-free, not
    built on request, for its coronagraph; a vortex has none and needs Tokyo Drift)."""
    return registry.at_start(instrument.system.coronagraph)


def selectable_algorithms(pipeline: Pipeline, instrument: Instrument) -> list[str]:
    """What PUT /estimator accepts now: the installed estimators, and those built when first selected whose
    needs are met (the hybrid once a Tokyo Drift model is loaded)."""
    return registry.selectable(pipeline.estimators, instrument.system.coronagraph)


def build_pipeline(instrument: Instrument, algorithm: str | None = None, gain: float = 0.5, leak: float = 1.0,
                   first_step_gain: float = 0.2, extra_estimators: dict | None = None,
                   limits: LoopLimits | None = None, camera=None, raw_shape=None, estimators: dict | None = None,
                   frames_per_estimate: int = 1) -> Pipeline:
    """The loop for an instrument: its training-free estimators plus ``extra_estimators`` (a loaded TD), or
    exactly ``estimators`` where given, with the plausibility limits and watchdogs ``limits`` (default: the
    safe defaults); ``camera`` and ``raw_shape``: a raw camera's calibration (``lowfc.files.camera_files``),
    None where the camera's frames are the estimators' already; ``frames_per_estimate``: frames averaged per
    estimate."""
    if estimators is None:
        estimators = {a: make_estimator(a, instrument) for a in available_algorithms(instrument)}
    estimators = dict(estimators)
    estimators.update(extra_estimators or {})
    if not estimators:
        raise ValueError(f"no training-free estimator for a {instrument.system.coronagraph!r} coronagraph; "
                         "give a Tokyo Drift model (LOWFC_MODEL, a directory in the models directory)")
    algs = list(estimators)
    if algorithm is not None and algorithm not in estimators:
        algorithm = None  # e.g. a saved 'td' whose model is gone: the first available one
    ctl = IntegratorController(instrument.dm, gain=gain, leak=leak, first_step_gain=first_step_gain)
    return Pipeline(estimators, algorithm or algs[0], ctl, FrameCalibration.from_detector_config(instrument.config.detector),
                    accepted_dtypes=("uint16", "int32", "float32", "float64"), limits=limits,
                    instrument_config=(instrument.config.name, instrument.config.config_id), camera=camera,
                    raw_shape=raw_shape, dm_response=instrument.dm_response, frames_per_estimate=frames_per_estimate)


def build_daemon(instrument_name: str, instrument: Instrument, zenoh_config, heartbeat_timeout_s: float = 5.0,
                 **pipeline_options) -> Daemon:
    pipeline = build_pipeline(instrument, **pipeline_options)
    cfg = instrument.config

    def describe():
        return {"instrument": instrument_name, "preset": cfg.name, "config_id": cfg.config_id,
                "frame_shape": list(pipeline.raw_shape),  # what the camera must send
                "dtypes": list(pipeline.accepted_dtypes),
                "modes": {"basis": basis_name(cfg.dm), "first_noll": instrument.first_noll, "count": instrument.num_modes},
                "algorithms": selectable_algorithms(pipeline, instrument)}

    def configuration():
        return {"instrument": instrument_name, "preset": cfg.name, "config_id": cfg.config_id,
                "config": cfg.model_dump(mode="json")}

    return Daemon(instrument_name, pipeline, zenoh_config, describe=describe, configuration=configuration,
                  first_noll=instrument.first_noll, basis=basis_name(cfg.dm),
                  frame_peak=instrument.unocculted_peak, heartbeat_timeout_s=heartbeat_timeout_s)
