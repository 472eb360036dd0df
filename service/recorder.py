"""A telemetry recorder as a Zenoh client: what a loop says on the network, kept for the files.

    from lowfc.recorder import Recorder
    with Recorder("nirc2", make_config(listen=[], connect=["tcp/router:7447"])) as rec:
        time.sleep(60)
    record = rec.record()   # lowfc.files.telemetry_files.LoopRecord: write_fits, write_aot

It subscribes to ``lowfc/<inst>/camera/frame``, ``dm/command`` and ``telemetry`` and queries the
daemon's ``status`` when it opens. It only listens: it never publishes. A message that does not
decode is counted (``bad_messages``), not kept; at most ``max_frames`` frames are kept (the
recorder stops keeping anything beyond that, and says so in ``truncated``).
"""

from __future__ import annotations

import json
import threading

import zenoh

from .daemon.codec import WireError, decode_command, decode_frame
from .daemon.zenoh_config import close_session, key
from .files.telemetry_files import LoopRecord

__all__ = ["Recorder"]


class Recorder:
    def __init__(self, instrument: str, zenoh_config, max_frames: int = 100_000, status_timeout_s: float = 2.0):
        if max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        self.instrument = instrument
        self.max_frames = int(max_frames)
        self.status_timeout_s = float(status_timeout_s)
        self._config = zenoh_config
        self._lock = threading.Lock()
        self._record = LoopRecord(instrument)
        self._session = None
        self._subs = []
        self.bad_messages = 0
        self.truncated = False

    def open(self) -> "Recorder":
        s = zenoh.open(self._config)
        self._session = s
        k = lambda suffix: key(self.instrument, suffix)  # noqa: E731
        self._subs = [s.declare_subscriber(k("camera/frame"), self._on_frame),
                      s.declare_subscriber(k("dm/command"), self._on_command),
                      s.declare_subscriber(k("telemetry"), self._on_telemetry)]
        for reply in s.get(k("status"), timeout=self.status_timeout_s):
            if reply.ok is not None:
                try:
                    self._record.status = json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    self.bad_messages += 1
                break
        return self

    def close(self) -> None:
        if self._session is not None:
            close_session(self._session, self._subs)
            self._session = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def _keep(self, items: list, item) -> None:
        with self._lock:
            if len(self._record.frames) >= self.max_frames:
                self.truncated = True
                return
            items.append(item)

    @staticmethod
    def _parts(sample):
        att = sample.attachment
        return sample.payload.to_bytes(), None if att is None else att.to_bytes()

    def _on_frame(self, sample) -> None:
        try:
            self._keep(self._record.frames, decode_frame(*self._parts(sample)))
        except WireError:
            self.bad_messages += 1

    def _on_command(self, sample) -> None:
        try:
            self._keep(self._record.commands, decode_command(*self._parts(sample)))
        except WireError:
            self.bad_messages += 1

    def _on_telemetry(self, sample) -> None:
        try:
            doc = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.bad_messages += 1
            return
        self._keep(self._record.telemetry, doc)

    def record(self) -> LoopRecord:
        """A copy of what has been kept so far."""
        with self._lock:
            r = self._record
            return LoopRecord(r.instrument, dict(r.status), list(r.frames), list(r.commands), list(r.telemetry))
