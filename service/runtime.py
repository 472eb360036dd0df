"""The running service: instrument model, daemon, persisted loop configuration.

``CorrectionService(settings)`` builds everything from the settings; the control plane
calls its methods, which take the daemon's lock so a change lands between two frames. The
loop configuration (algorithm, gain, leak) survives a restart through a small JSON state file
written atomically; a restarted daemon always starts with the loop open.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from .config import Settings
from .control.pipeline import LoopState, PipelineEvent
from .daemon.build import build_daemon
from .daemon.zenoh_config import make_config
from .files import instrument_from_spec

__all__ = ["CorrectionService"]


class CorrectionService:
    def __init__(self, settings: Settings):
        self.settings = settings
        self.instrument = instrument_from_spec(settings.preset, settings.overrides)
        saved = self._load_state()
        zconf = make_config(listen=settings.zenoh_listen, connect=settings.zenoh_connect,
                            config_file=settings.zenoh_config)
        self.daemon = build_daemon(settings.instrument, self.instrument, zconf,
                                   algorithm=saved.get("algorithm", settings.algorithm),
                                   gain=saved.get("gain", settings.gain), leak=saved.get("leak", settings.leak))
        self.pipeline = self.daemon.pipeline

    # -- persistence ---------------------------------------------------------------------
    def _load_state(self) -> dict:
        p = Path(self.settings.state_file)
        if not p.is_file():
            return {}
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return {}  # a broken state file must not stop the service: defaults apply
        return {k: data[k] for k in ("algorithm", "gain", "leak") if k in data}

    def save_state(self) -> None:
        p = Path(self.settings.state_file)
        p.parent.mkdir(parents=True, exist_ok=True)
        doc = {"algorithm": self.pipeline.algorithm, "gain": self.pipeline.controller.gain,
               "leak": self.pipeline.controller.leak}
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=p.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
        os.replace(tmp, p)  # atomic on POSIX

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        self.daemon.start()

    def stop(self) -> None:
        self.daemon.stop()

    # -- control -------------------------------------------------------------------------
    def status(self) -> dict:
        return self.daemon.status()

    def set_loop(self, state: str) -> dict:
        with self.daemon.lock:
            event = self.pipeline.set_state(LoopState(state))
        self.daemon.emit(event)
        return self.status()

    def reset(self) -> dict:
        with self.daemon.lock:
            result = self.pipeline.reset()
        self.daemon.publish_command(result)
        for ev in result.events:
            self.daemon.emit(ev)
        return self.status()

    def set_algorithm(self, algorithm: str) -> dict:
        with self.daemon.lock:
            event = self.pipeline.set_algorithm(algorithm)
        self.daemon.emit(event)
        self.save_state()
        return self.status()

    def set_gains(self, gain: float, leak: float) -> dict:
        with self.daemon.lock:
            self.pipeline.controller.set_gains(gain, leak)
        self.daemon.emit(PipelineEvent("gains", f"gain {gain}, leak {leak}", {"gain": gain, "leak": leak}))
        self.save_state()
        return self.status()

    def models(self) -> list[dict]:
        """Model cards found in the models directory (Tokyo Drift models, issue 5)."""
        root = Path(self.settings.models_dir)
        out = []
        for card in sorted(root.glob("*/model_card.json")) if root.is_dir() else []:
            try:
                doc = json.loads(card.read_text())
            except (OSError, json.JSONDecodeError):
                continue
            out.append({"name": card.parent.name, "preset": doc.get("preset"), "modes": doc.get("modes"),
                        "metrics": doc.get("metrics", {})})
        return out
