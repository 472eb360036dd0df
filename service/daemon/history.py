"""The recent telemetry the dashboards draw from before they opened: a few numbers a point, decimated."""

from __future__ import annotations

import threading
from collections import deque

__all__ = ["TelemetryHistory"]


class TelemetryHistory:
    """The last ``span_s`` seconds of telemetry, at most one point every ``min_interval_s`` (the first
    document of each interval): ``t_ns`` (wall clock), ``residual_rms_rad``, ``latency_ms``,
    ``estimate_rad``, ``state``. Bounded whatever the loop rate: span_s / min_interval_s points."""

    def __init__(self, span_s: float = 600.0, min_interval_s: float = 0.1):
        if not (span_s > 0 and min_interval_s > 0):
            raise ValueError(f"span_s and min_interval_s must be positive, got {span_s}, {min_interval_s}")
        self.span_ns = int(span_s * 1e9)
        self.interval_ns = int(min_interval_s * 1e9)
        self._points: deque = deque(maxlen=int(span_s / min_interval_s) + 1)
        self._lock = threading.Lock()

    def add(self, doc: dict) -> None:
        t = doc["t_ns"]
        with self._lock:
            if self._points and t - self._points[-1]["t_ns"] < self.interval_ns:
                return
            self._points.append({k: doc.get(k) for k in ("t_ns", "residual_rms_rad", "latency_ms", "estimate_rad",
                                                         "state")})

    def since(self, now_ns: int, seconds: float) -> list[dict]:
        """The points of the last ``seconds`` (at most the span), oldest first."""
        start = now_ns - min(int(seconds * 1e9), self.span_ns)
        with self._lock:
            return [p for p in self._points if p["t_ns"] >= start]
