"""The running service: instrument model, daemon, persisted loop configuration.

``CorrectionService(settings)`` builds everything from the settings; the control plane
calls its methods, which take the daemon's lock so a change lands between two frames. The
loop configuration (algorithm, gain, leak, Tokyo Drift model) and the DM offset in effect
survive a restart through a small JSON state file written atomically (on every change of the
configuration, and at most twice a second while the offset changes, off the loop thread). The
state file wins over the settings (``LOWFC_MODEL``, ``LOWFC_GAIN``...), which are the defaults of
a first start. A restarted daemon starts with the loop open and takes over the last offset
(``Pipeline.restore``): closing the loop again continues from where the DM is.

The model-based estimators (``model``, ``hybrid``) are built when first selected (tens of
seconds the first time: one propagation per pupil sample; its field operator is then kept in
the cache, ``LOWFC_CACHE_DIR``, keyed by the instrument configuration, and the next build
takes seconds), on a thread of its own while the loop runs on: ``PUT /estimator`` answers at
once, and ``/status`` shows ``building`` until the estimator is installed and switched to.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .config import Settings
from .control.pipeline import LoopState, PipelineEvent
from .estimators import make_estimator, registry
from .daemon.build import build_daemon
from .daemon.zenoh_config import make_config
from .files import instrument_from_spec

__all__ = ["CorrectionService", "ModelNotFound"]


class ModelNotFound(LookupError):
    """No such model directory in the models directory."""


class BuildInProgress(RuntimeError):
    """Another estimator is being built: one build at a time."""


class CorrectionService:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.instrument = instrument_from_spec(settings.preset, settings.overrides)
        self.building: dict | None = None  # the estimator being built on request: status.building
        self._build_lock = threading.Lock()
        self._requested: str | None = None  # the algorithm asked for last (a build switches only to it)
        saved = self._load_state()
        self._running = False
        self._start_events: list[PipelineEvent] = []
        zconf = make_config(listen=settings.zenoh_listen, connect=settings.zenoh_connect,
                            config_file=settings.zenoh_config)
        td = None
        if saved.get("model"):  # the model of the last run (loaded over REST, say) wins, if it still loads
            try:
                td = self._read_td(saved["model"])
            except (LookupError, ValueError) as e:
                self._start_events.append(PipelineEvent("model", f"the state file's model {saved['model']!r} does not "
                                                                 f"load ({e}); the configured default is used"))
        td = td or self._startup_td(settings.model)  # LOWFC_MODEL: the model of a first start
        extra = {} if td is None else {"td": td}
        self._model_based = None
        algorithm = saved.get("algorithm", settings.algorithm)
        if algorithm in registry.on_request():
            try:
                extra[algorithm] = self._build_on_request(algorithm, td)
            except ValueError:
                algorithm = None  # e.g. a saved hybrid whose TD model is gone: the first available one
        self.daemon = build_daemon(settings.instrument, self.instrument, zconf, algorithm=algorithm,
                                   gain=saved.get("gain", settings.gain), leak=saved.get("leak", settings.leak),
                                   **{k: saved[k] for k in ("first_step_gain",) if k in saved},
                                   extra_estimators=extra, limits=settings.loop_limits(), **self._camera(settings),
                                   heartbeat_timeout_s=settings.heartbeat_timeout_s)
        self.pipeline = self.daemon.pipeline
        self.pipeline.averager.set_frames(saved.get("frames_per_estimate", settings.frames_per_estimate))
        self._restore_offset(saved.get("dm"))
        self._saved_offset = self.pipeline.offset()[:2]
        self.daemon.add_tick(self._persist_offset)

    def _camera(self, settings) -> dict:
        """The raw camera's calibration (LOWFC_CAMERA_CALIBRATION), as build_pipeline takes it."""
        if settings.camera_calibration is None:
            return {}
        from .files.camera_files import load_camera_calibration

        camera, raw_shape = load_camera_calibration(settings.camera_calibration, self.instrument)
        return {"camera": camera, "raw_shape": raw_shape}

    # -- persistence ---------------------------------------------------------------------
    def _load_state(self) -> dict:
        """The state file's entries that are valid; a broken file or entry must not stop the service."""
        p = Path(self.settings.state_file)
        if not p.is_file():
            return {}
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError):
            return {}  # defaults apply
        if not isinstance(data, dict):
            return {}
        state = {k: data[k] for k in ("algorithm", "model", "dm") if k in data}
        for k in ("gain", "leak", "first_step_gain"):
            v = data.get(k)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= 1:
                state[k] = float(v)
        v = data.get("frames_per_estimate")
        if isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 1000:
            state["frames_per_estimate"] = v
        return state

    def _restore_offset(self, dm) -> None:
        """Take over the DM offset the previous run left (not published: the DM holds it)."""
        if not isinstance(dm, dict):
            return
        c = dm.get("command_rad")
        try:
            c = np.asarray(c, dtype=np.float64)
            if c.shape != (self.pipeline.num_modes,) or not np.all(np.isfinite(c)):
                raise ValueError(f"{c.shape} coefficients")
            if dm.get("basis", "zernike-noll") != self.daemon.basis:  # a state file before bases: Zernike
                raise ValueError(f"{dm.get('basis')!r} modes, this instrument's are {self.daemon.basis}")
            if dm.get("first_noll", self.instrument.first_noll) != self.instrument.first_noll:
                raise ValueError(f"modes from Noll {dm.get('first_noll')}, this instrument's from "
                                 f"{self.instrument.first_noll}")
        except (TypeError, ValueError) as e:
            self._start_events.append(PipelineEvent("restore", f"the state file's DM offset is not usable ({e}): "
                                                               "starting from zero"))
            return
        cid = dm.get("command_id")
        self._start_events.append(self.pipeline.restore(c, dm.get("epoch"), cid if isinstance(cid, int) else None))

    def _persist_offset(self) -> None:
        """The supervisor's tick: write the state when the DM offset changed since the last write."""
        with self.daemon.lock:
            current = self.pipeline.offset()[:2]
        if current != self._saved_offset:
            self.save_state()

    def save_state(self) -> None:
        p = Path(self.settings.state_file)
        p.parent.mkdir(parents=True, exist_ok=True)
        with self.daemon.lock:
            td = self.pipeline.estimators.get("td")
            epoch, command_id, command = self.pipeline.offset()
            doc = {"algorithm": self.pipeline.algorithm, "gain": self.pipeline.controller.gain,
                   "leak": self.pipeline.controller.leak,
                   "first_step_gain": self.pipeline.controller.first_step_gain, "model": getattr(td, "model_name", None),
                   "frames_per_estimate": self.pipeline.averager.frames,
                   "dm": {"epoch": epoch, "command_id": command_id, "command_rad": command.tolist(),
                          "units": "rad", "basis": self.daemon.basis, "first_noll": self.instrument.first_noll}}
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
        os.replace(tmp, p)  # atomic on POSIX
        self._saved_offset = (epoch, command_id)

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        """Start the daemon (once: a second call does nothing)."""
        if self._running:
            return
        self.daemon.start()
        self._running = True
        for ev in self._start_events:
            self.daemon.emit(ev)

    def stop(self) -> None:
        """Stop the daemon (the state persisted once more); a second call does nothing."""
        if self._running:
            self._running = False
            self.daemon.stop()

    # -- control -------------------------------------------------------------------------
    def status(self) -> dict:
        b = self.building
        building = None if b is None else {"algorithm": b["algorithm"], "state": b["state"], "message": b["message"],
                                           "elapsed_s": self._build_age(b)}
        return {**self.daemon.status(), "building": building}

    def set_loop(self, state: str) -> dict:
        with self.daemon.lock:
            event = self.pipeline.set_state(LoopState(state))
        self.daemon.emit(event)
        return self.status()

    def reset(self) -> dict:
        with self.daemon.lock:
            result = self.pipeline.reset(time.monotonic_ns())
        self.daemon.publish_command(result)
        for ev in result.events:
            self.daemon.emit(ev)
        return self.status()

    def _build_on_request(self, algorithm: str, td):
        """An estimator of the registry's built when first selected. The model-based fit ('model', seconds
        to build) is built once: the hybrid of ``td`` and it shares it."""
        if registry.spec(algorithm).needs_td_model and td is None:
            raise ValueError(f"{algorithm} needs a Tokyo Drift model: POST /models/load, or give one as 'model'")
        if algorithm == "model" and self._model_based is not None:
            return self._model_based
        if algorithm == "hybrid":
            options = {"model_based": self._build_on_request("model", None)}
        else:
            from .files.operator_store import OperatorStore

            options = {"operator_store": OperatorStore(self.settings.cache_dir)}
        est = make_estimator(algorithm, self.instrument, td=td, **options)
        if algorithm == "model":
            self._model_based = est
        return est

    def set_algorithm(self, algorithm: str) -> dict:
        """Switch the estimator from the next frame. One built on request and not built yet is built on a
        thread (status.building), and switched to when it is ready unless another was asked for since;
        BuildInProgress while another one builds, ValueError where it cannot be built (a hybrid with no
        Tokyo Drift model)."""
        with self.daemon.lock:
            td = self.pipeline.estimators.get("td")
            built = algorithm in self.pipeline.estimators
        if algorithm in registry.on_request() and not built:
            if registry.spec(algorithm).needs_td_model and td is None:
                raise ValueError(f"{algorithm} needs a Tokyo Drift model: POST /models/load, or give one as 'model'")
            with self._build_lock:
                now = self.building
                if now is not None and now["state"] == "building":
                    if now["algorithm"] != algorithm:
                        raise BuildInProgress(f"{now['algorithm']} is being built (for {self._build_age(now):.0f} s): "
                                              f"switch to {algorithm} once it is done")
                    return self.status()
                self._requested = algorithm
                self.building = {"algorithm": algorithm, "state": "building", "since_ns": time.monotonic_ns(),
                                 "message": f"building {algorithm}; the loop runs {self.pipeline.algorithm} meanwhile"}
            self.daemon.emit(PipelineEvent("building", self.building["message"], {"algorithm": algorithm}))
            threading.Thread(target=self._build_then_switch, args=(algorithm, td), name=f"lowfc-build-{algorithm}",
                             daemon=True).start()
            return self.status()
        self._requested = algorithm
        with self._build_lock:
            if self.building is not None and self.building["state"] == "failed":
                self.building = None  # the operator chose another: the failure is in the events
        with self.daemon.lock:
            event = self.pipeline.set_algorithm(algorithm)
        self.daemon.emit(event)
        self.save_state()
        return self.status()

    @staticmethod
    def _build_age(building: dict) -> float:
        return (time.monotonic_ns() - building["since_ns"]) / 1e9

    def _build_then_switch(self, algorithm: str, td) -> None:
        """The build thread: build, install, switch (if still asked for); a failure is said in status.building."""
        t0 = time.monotonic()
        try:
            est = self._build_on_request(algorithm, td)
            with self.daemon.lock:
                installed = self.pipeline.install_estimator(algorithm, est, "model-based")
                switch = self._requested == algorithm
                event = self.pipeline.set_algorithm(algorithm) if switch else None
        except Exception as e:  # a failed build must not be silent, nor take anything down
            message = f"{algorithm} could not be built: {e}; the loop runs {self.pipeline.algorithm}"
            with self._build_lock:
                self.building = {**self.building, "state": "failed", "message": message}
            self.daemon.emit(PipelineEvent("build-failed", message, {"algorithm": algorithm}))
            return
        with self._build_lock:
            self.building = None
        self.daemon.emit(PipelineEvent(installed.kind, f"{installed.message} (built in {time.monotonic() - t0:.1f} s)",
                                       installed.data))
        if event is not None:
            self.daemon.emit(event)
            self.save_state()

    def set_gains(self, gain: float | None = None, leak: float | None = None,
                  first_step_gain: float | None = None) -> dict:
        """Change the controller's gains; one left None keeps its value."""
        with self.daemon.lock:
            ctl = self.pipeline.controller
            ctl.set_gains(ctl.gain if gain is None else gain, leak, first_step_gain)
            now = {"gain": ctl.gain, "leak": ctl.leak, "first_step_gain": ctl.first_step_gain}
        self.daemon.emit(PipelineEvent("gains", f"gain {now['gain']}, leak {now['leak']}, first step "
                                                f"{now['first_step_gain']}", now))
        self.save_state()
        return self.status()

    def set_averaging(self, frames_per_estimate: int) -> dict:
        """Frames averaged per estimate; the average in progress starts again."""
        with self.daemon.lock:
            self.pipeline.averager.set_frames(frames_per_estimate)
        n = self.pipeline.averager.frames
        self.daemon.emit(PipelineEvent("averaging", f"{n} frame(s) averaged per estimate", {"frames_per_estimate": n}))
        self.save_state()
        return self.status()

    def models(self) -> list[dict]:
        """The Tokyo Drift model directories in the models directory, with their cards' summaries."""
        from .learning.model_dir import list_models

        return list_models(self.settings.models_dir)

    def _model_path(self, name: str) -> Path:
        """The model directory ``name`` of the models directory, symlinks resolved: ModelNotFound for a name
        that is none of its entries (odd names included: too long, NUL), ModelDirectoryError for an entry
        that resolves outside it (a symlink out is refused, never followed)."""
        from .learning.model_dir import ModelDirectoryError

        shown = name if len(name) <= 80 else name[:80] + "..."
        if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
            raise ModelNotFound(f"a model is named by its directory in the models directory, got {shown!r}")
        root = Path(self.settings.models_dir)
        try:
            path = root / name
            if path.is_dir():
                resolved, base = path.resolve(strict=True), root.resolve(strict=True)
            else:
                resolved = None
        except (OSError, ValueError) as e:  # ENAMETOOLONG, a loop of links, ...: not a model of the directory
            why = getattr(e, "strerror", None) or e
            raise ModelNotFound(f"no model {shown!r} in the models directory ({why})") from None
        if resolved is None:
            names = ", ".join(m["name"] for m in self.models()) or "empty"
            raise ModelNotFound(f"no model {shown!r} in the models directory ({names})")
        if not resolved.is_relative_to(base):
            raise ModelDirectoryError(f"{shown!r} resolves outside the models directory {base} (a symbolic link "
                                      "out of it): refused")
        return resolved

    def _read_td(self, name: str):
        """A TD estimator from the models directory (ModelNotFound, or ModelDirectoryError naming what is wrong)."""
        from .learning.model_dir import load_td_estimator

        est = load_td_estimator(self._model_path(name), self.instrument, precision=self.settings.td_precision,
                                cache_dir=self.settings.cache_dir, views=self.settings.td_views)
        est.model_name = name  # the directory's name, what /models lists and the state file keeps
        return est

    def _startup_td(self, name: str | None):
        """The TD estimator to start with: the configured model (its errors stop the start), or, for an
        instrument with no training-free estimator, the first model in the directory that fits and loads."""
        from .daemon.build import available_algorithms
        from .learning.model_dir import ModelDirectoryError

        if name is not None:
            return self._read_td(name)
        if available_algorithms(self.instrument):
            return None
        for m in self.models():
            try:
                return self._read_td(m["name"])
            except (ModelDirectoryError, ModelNotFound):
                continue
        return None

    def load_model(self, name: str) -> dict:
        """Load a TD model into the loop; a bad one is refused and the running estimator is kept."""
        est = self._read_td(name)  # reads and checks outside the lock: the loop runs on meanwhile
        with self.daemon.lock:
            event = self.pipeline.install_estimator("td", est, name)
            if "hybrid" in self.pipeline.estimators:  # the hybrid follows the loaded model
                self.pipeline.install_estimator("hybrid", self._build_on_request("hybrid", est), name)
        self.daemon.emit(event)
        self.save_state()
        return self.status()
