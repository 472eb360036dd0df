"""The correction daemon: Zenoh in and out around the pure Pipeline.

* subscribes to ``lowfc/<inst>/camera/frame`` with latest-wins semantics: a callback keeps
  only the newest sample in a one-slot mailbox (older unprocessed frames are dropped and
  counted, never queued), and the loop thread takes it;
* runs ``Pipeline.step`` on the loop thread, with one BLAS thread;
* publishes ``dm/command`` (absolute offsets, reliable, congestion control BLOCK),
  ``telemetry`` and ``events`` (JSON);
* answers the ``status`` and ``config`` queryables and holds the ``alive/daemon`` liveliness token;
* ``stop()`` (SIGTERM/SIGINT in ``run_forever``) ends the thread and closes the session.

The loop thread cannot die: whatever a message holds, every exception in decoding,
validation, estimation, control and publication is caught per frame and becomes a refusal
with a reason (or a counted fault). It beats a heartbeat; a supervisor thread feeds systemd's
watchdog (``WATCHDOG=1``) only while the heartbeat is fresh, so a stuck loop is restarted, and
runs the periodic hooks (the service persists the DM offset there). Every frame received is
accounted for: ``frames_received = frames_in + dropped + frames_pending``, where ``frames_in``
is accepted plus rejected (by reason) and ``frames_pending`` (0 to 2) are in the mailbox or
being processed.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from ..control.pipeline import Pipeline, PipelineEvent, StepResult
from . import systemd
from .codec import (
    COMMAND_BASES,
    CommandMessage,
    WireError,
    decode_frame,
    encode_command,
)
from .history import TelemetryHistory
from .zenoh_config import close_session, declare_loop_publisher, key

__all__ = ["Daemon", "LatestSlot", "frame_document"]


def frame_document(power: np.ndarray, frame_id: int, peak: float | None, floor: float = 1e-7,
                   max_px: int = 128) -> dict:
    """log10 of the frame's contrast (power / peak; / its maximum without a peak) as 8-bit base64.

    Frames larger than ``max_px`` are binned down. ``log10_min`` and ``log10_max`` give the
    colour bar: a byte b is ``log10_min + b / 255 * (log10_max - log10_min)``.
    """
    import base64

    a = np.asarray(power, dtype=np.float64)
    k = max(1, int(np.ceil(max(a.shape) / max_px)))
    if k > 1:
        ny, nx = (a.shape[0] // k) * k, (a.shape[1] // k) * k
        a = a[:ny, :nx].reshape(ny // k, k, nx // k, k).mean(axis=(1, 3))
    scale = peak if peak else max(float(a.max()), 1e-300)
    log = np.log10(np.maximum(a / scale, floor))
    lo, hi = float(log.min()), float(log.max())
    b = np.zeros(log.shape, np.uint8) if hi <= lo else np.round((log - lo) / (hi - lo) * 255).astype(np.uint8)
    return {"frame_id": int(frame_id), "shape": list(b.shape), "log10_min": lo, "log10_max": hi,
            "units": "log10 contrast" if peak else "log10 of the frame maximum", "data": base64.b64encode(b.tobytes()).decode()}


class LatestSlot:
    """A one-sample mailbox: put overwrites (counting what it drops), take blocks.

    ``received``, ``dropped`` and ``taken`` change under one lock: received = dropped + taken +
    (1 if an item waits else 0), always.
    """

    def __init__(self):
        self._cv = threading.Condition()
        self._item = None
        self.received = 0
        self.dropped = 0
        self.taken = 0
        self._closed = False

    def put(self, item) -> None:
        with self._cv:
            self.received += 1
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cv.notify()

    def take(self, timeout: float | None = None):
        with self._cv:
            if self._item is None and not self._closed:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            if item is not None:
                self.taken += 1
            return item

    def counts(self) -> tuple[int, int, int]:
        """(received, dropped, taken), one consistent reading."""
        with self._cv:
            return self.received, self.dropped, self.taken

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()


@dataclass
class _Latency:
    samples: list

    def add(self, ms: float) -> None:
        self.samples.append(ms)
        if len(self.samples) > 2048:
            del self.samples[:1024]

    def percentiles(self) -> dict:
        if not self.samples:
            return {}
        a = np.asarray(self.samples)
        return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


class Daemon:
    """Zenoh I/O of the correction loop.

    Parameters
    ----------
    instrument : str
        ``<inst>`` of the key expressions.
    pipeline : Pipeline
    zenoh_config : zenoh.Config
    describe : callable returning a dict
        Static part of the status document (instrument, preset, modes...).
    first_noll, basis : int, str
        The ``first_noll`` and ``basis`` (``codec.COMMAND_BASES``) of its DM commands: the instrument's modes.
    configuration : callable returning a dict, or None
        The ``config`` queryable's document: the instrument configuration the loop runs (a simulator
        renders it: ``lowfc sim`` without ``--preset``).
    heartbeat_timeout_s : float
        The loop thread is stuck when its heartbeat is older than this: /health answers 503 and
        systemd's watchdog is no longer fed.
    """

    TICK_S = 0.5  # the supervisor's period (or half systemd's watchdog period, if shorter)

    def __init__(self, instrument: str, pipeline: Pipeline, zenoh_config, describe=None, first_noll: int = 2,
                 frame_peak: float | None = None, frame_interval_s: float = 0.25, heartbeat_timeout_s: float = 5.0,
                 configuration=None, basis: str = "zernike-noll"):
        if basis not in COMMAND_BASES:
            raise ValueError(f"the daemon's modal basis must be one of {', '.join(COMMAND_BASES)}, got {basis!r}")
        self.instrument = instrument
        self.basis = basis  # the ``basis`` of its DM commands
        self.pipeline = pipeline
        self.epoch = time.time_ns()  # this run's boot id: the daemon_epoch of its commands
        pipeline.epoch = self.epoch
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self._heartbeat_ns = time.monotonic_ns()
        self._supervisor: threading.Thread | None = None
        self._ticks: list = []
        self.faults = 0  # exceptions caught on the loop thread outside the pipeline (publication, telemetry)
        self.last_fault: str | None = None
        self.first_noll = int(first_noll)
        self._config = zenoh_config
        self._describe = describe or (lambda: {})
        self._configuration = configuration
        self.lock = threading.RLock()  # guards the pipeline against the control plane
        self._slot = LatestSlot()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session = None
        self.latency = _Latency([])
        self.decode_rejects = 0
        self._listeners: list = []
        self.frame_peak = frame_peak  # pixel power of the unocculted peak: frames shown as contrast
        self.frame_interval_s = float(frame_interval_s)
        self._last_frame_doc = 0.0
        self.history = TelemetryHistory()  # the last 10 minutes, for dashboards that open later

    @property
    def session(self):
        """The open Zenoh session (None when stopped), for co-located helpers such as benchmarks."""
        return self._session

    @property
    def dropped(self) -> int:
        """Frames replaced in the latest-wins mailbox before the loop could take them."""
        return self._slot.dropped

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> "Daemon":
        s = zenoh.open(self._config)
        self._session = s
        k = lambda suffix: key(self.instrument, suffix)  # noqa: E731
        self._pub_cmd = declare_loop_publisher(s, k("dm/command"))
        self._pub_tel = s.declare_publisher(k("telemetry"))
        self._pub_evt = s.declare_publisher(k("events"), congestion_control=zenoh.CongestionControl.BLOCK,
                                            reliability=zenoh.Reliability.RELIABLE)
        self._sub = s.declare_subscriber(k("camera/frame"), self._on_frame)
        self._queryable = s.declare_queryable(k("status"), lambda q: self._reply(q, self.status))
        self._config_queryable = (None if self._configuration is None else
                                  s.declare_queryable(k("config"), lambda q: self._reply(q, self._configuration)))
        self._token = s.liveliness().declare_token(k("alive/daemon"))
        self._heartbeat_ns = time.monotonic_ns()
        self._thread = threading.Thread(target=self._loop, name="lowfc-loop", daemon=True)
        self._thread.start()
        self._supervisor = threading.Thread(target=self._supervise, name="lowfc-supervisor", daemon=True)
        self._supervisor.start()
        self.emit(PipelineEvent("daemon", f"daemon started for instrument {self.instrument} (epoch {self.epoch})",
                                {"daemon_epoch": self.epoch}))
        systemd.notify("READY=1")
        return self

    def stop(self) -> None:
        systemd.notify("STOPPING=1")
        self._stop.set()
        self._slot.close()
        for t in (self._thread, self._supervisor):
            if t is not None:
                t.join(timeout=2.0)
        self._run_ticks()  # the last state, e.g. the DM offset, persisted once more
        if self._session is not None:
            close_session(self._session, (self._token, self._queryable, self._config_queryable, self._sub,
                                          self._pub_cmd, self._pub_tel, self._pub_evt))
            self._session = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def run_forever(self) -> None:
        """Run until SIGTERM or SIGINT, then stop within a second."""
        done = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: done.set())
        with self:
            while not done.wait(0.2):
                pass

    # -- supervision ---------------------------------------------------------------------
    def add_tick(self, fn) -> None:
        """fn() every supervisor period and once at stop, off the loop thread (exceptions are counted)."""
        self._ticks.append(fn)

    def _run_ticks(self) -> None:
        for fn in list(self._ticks):
            try:
                fn()
            except Exception as e:
                self._fault("tick", e)

    def heartbeat_age_s(self) -> float:
        return (time.monotonic_ns() - self._heartbeat_ns) / 1e9

    def health(self) -> dict:
        """Is the loop thread alive and beating? (``ok`` false: /health answers 503)"""
        alive = self._thread is not None and self._thread.is_alive()
        age = self.heartbeat_age_s()
        ok = alive and age <= self.heartbeat_timeout_s
        return {"status": "ok" if ok else ("loop-stuck" if alive else "loop-dead"), "ok": ok,
                "loop_heartbeat_age_s": age, "heartbeat_timeout_s": self.heartbeat_timeout_s, "daemon_epoch": self.epoch}

    def _supervise(self) -> None:
        period = min(self.TICK_S, systemd.watchdog_interval_s() or self.TICK_S)
        while not self._stop.wait(period):
            if self.health()["ok"]:
                systemd.notify("WATCHDOG=1")  # a stuck loop stops feeding it: systemd restarts the daemon
            self._run_ticks()

    def _fault(self, where: str, e: BaseException) -> None:
        self.faults += 1
        self.last_fault = f"{where}: {e!r}"[:500]

    # -- I/O -----------------------------------------------------------------------------
    def _on_frame(self, sample) -> None:
        try:
            att = sample.attachment
            item = (sample.payload.to_bytes(), None if att is None else att.to_bytes(), time.perf_counter_ns())
        except Exception as e:  # Zenoh's thread: nothing may escape, but the frame is still counted
            item = (b"", None, time.perf_counter_ns())
            self._fault("receive", e)
        self._slot.put(item)

    def _reply(self, query, document) -> None:
        """Answer a queryable with ``document()`` as JSON."""
        try:
            query.reply(query.key_expr, json.dumps(document()).encode())
        except Exception as e:  # Zenoh's thread: a failed reply is counted, never raised
            self._fault(str(query.key_expr).rsplit("/", 1)[-1], e)

    def add_listener(self, fn) -> None:
        """fn(kind, document) for every telemetry and event document (the SSE stream uses it)."""
        self._listeners.append(fn)

    def remove_listener(self, fn) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def _send(self, publisher, kind: str, doc: dict) -> None:
        publisher.put(json.dumps(doc).encode())
        if kind == "telemetry":
            self.history.add(doc)
        self._notify(kind, doc)

    def emit(self, event: PipelineEvent) -> None:
        self._send(self._pub_evt, "event", {"kind": event.kind, "message": event.message, "data": event.data,
                                              "t_ns": time.time_ns()})

    def publish_command(self, result: StepResult) -> None:
        msg = CommandMessage(result.command_id, result.frame_id, result.command_rad, self.first_noll,
                             self.pipeline.algorithm, self.pipeline.controller.gain, time.time_ns(), self.epoch,
                             basis=self.basis)
        payload, att = encode_command(msg)
        self._pub_cmd.put(payload, attachment=att)

    def _loop(self) -> None:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):  # small matrices: one thread is fastest
            while not self._stop.is_set():
                self._heartbeat_ns = time.monotonic_ns()
                try:
                    item = self._slot.take(timeout=0.2)
                    if item is None:
                        self._watch()
                        continue
                    self._process(*item)
                except Exception as e:  # nothing ends the loop thread
                    self._fault("loop", e)

    def _watch(self) -> None:
        """The camera watchdog while no frame comes."""
        with self.lock:
            events = self.pipeline.watch(time.monotonic_ns())
        for ev in events:
            self.emit(ev)

    def _process(self, payload: bytes, att: bytes | None, t_in_ns: int) -> None:
        """One message: decoded, stepped, published. Every exception becomes a refusal or a fault."""
        try:
            msg = decode_frame(payload, att)
        except WireError as e:
            with self.lock:
                result = self.pipeline.reject_undecodable(e.reason, str(e))
            self._emit_all(result.events)
            return
        except Exception as e:  # decode_frame raises WireError only: a bug, still one refused frame
            with self.lock:
                result = self.pipeline.reject_undecodable("internal-error", f"frame decoding failed: {e!r}")
            self._emit_all(result.events)
            return
        try:
            with self.lock:
                counted = self.pipeline.frames_in
                result = self.pipeline.step(msg.image, msg.frame_id, msg.dm_command_id, msg.t_acq_ns,
                                            camera_epoch=msg.camera_epoch, dm_command_epoch=msg.dm_command_epoch,
                                            exposure_s=msg.exposure_s, wall_ns=time.time_ns(),
                                            mono_ns=time.monotonic_ns(), instrument_config=msg.instrument_config)
        except Exception as e:  # a pipeline bug: the frame is refused (counted once), nothing is commanded
            with self.lock:
                message = f"frame {msg.frame_id}: {e!r}"
                result = (self.pipeline.reject_undecodable("internal-error", message)
                          if self.pipeline.frames_in == counted else
                          self.pipeline.refuse(msg.frame_id, "internal-error", message))
            self._fault("step", e)
            self._emit_all(result.events)
            return
        try:
            self._publish(msg, result, t_in_ns)
        except Exception as e:
            self._fault("publish", e)

    def _emit_all(self, events) -> None:
        for ev in events:
            self.emit(ev)

    def _publish(self, msg, result: StepResult, t_in_ns: int) -> None:
        if result.command_id is not None:
            self.publish_command(result)
        latency_ms = (time.perf_counter_ns() - t_in_ns) / 1e6
        self.latency.add(latency_ms)
        self._emit_all(result.events)
        if self._listeners and result.accepted:
            self._maybe_frame_doc(msg)
        est = result.estimate
        self._send(self._pub_tel, "telemetry", {
            "frame_id": msg.frame_id, "command_id": result.command_id, "daemon_epoch": self.epoch,
            "algorithm": self.pipeline.algorithm,
            "state": self.pipeline.state.value, "accepted": result.accepted, "reject_reason": result.reject_reason,
            "estimate_rad": None if est is None else est.coefficients_rad.tolist(),
            "residual_rms_rad": None if est is None or est.probe_rad is not None else est.residual_rms_rad,
            "probe": est is not None and est.probe_rad is not None,
            "quality": None if est is None else est.quality, "latency_ms": latency_ms,
            "command_rad": None if result.command_rad is None else result.command_rad.tolist(),
            "t_ns": time.time_ns()})

    def _maybe_frame_doc(self, msg) -> None:
        """A decimated picture of the camera frame for dashboards (listeners only, never on Zenoh)."""
        now = time.monotonic()
        if now - self._last_frame_doc < self.frame_interval_s:
            return
        self._last_frame_doc = now
        # a raw camera's frame as the estimators saw it (dark-subtracted, centred, cropped, normalised)
        cal = self.pipeline.calibrated
        power = cal[1] if cal is not None and cal[0] == msg.frame_id else self.pipeline.calibration.to_power(msg.image)
        self._notify("frame", frame_document(power, msg.frame_id, self.frame_peak))

    def _notify(self, kind: str, doc: dict) -> None:
        """Hand a document to the listeners; one that fails is dropped, the loop thread goes on."""
        for fn in list(self._listeners):
            try:
                fn(kind, doc)
            except Exception:
                self.remove_listener(fn)

    def status(self) -> dict:
        with self.lock:
            st = self.pipeline.status(time.monotonic_ns())
            received, dropped, taken = self._slot.counts()
        st["dropped"] = dropped
        st["frames_received"] = received
        st["frames_pending"] = received - dropped - st["frames_in"]  # in the mailbox, or being processed
        st["latency"] = self.latency.percentiles()
        st["loop"] = {**self.health(), "faults": self.faults, "last_fault": self.last_fault}
        return {**self._describe(), **st}
