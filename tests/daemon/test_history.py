"""The telemetry history the dashboards draw from: bounded, decimated, by time."""

import pytest

from lowfc.daemon.history import TelemetryHistory


def test_the_history_keeps_a_point_every_interval_over_its_span():
    h = TelemetryHistory(span_s=10.0, min_interval_s=0.1)
    for k in range(2000):  # 1 kHz for 2 s, then nothing
        h.add({"t_ns": k * 1_000_000, "residual_rms_rad": 0.1, "latency_ms": 1.0, "estimate_rad": [0.0], "x": 1})
    pts = h.since(2_000_000_000, 600.0)
    assert len(pts) == 20 and [p["t_ns"] for p in pts[:2]] == [0, 100_000_000]
    assert set(pts[0]) == {"t_ns", "residual_rms_rad", "latency_ms", "estimate_rad", "state"}
    assert len(h.since(2_000_000_000, 0.5)) == 5
    for k in range(200):  # 20 s more at 10 Hz: the oldest go
        h.add({"t_ns": 2_000_000_000 + k * 100_000_000})
    assert len(h.since(22_000_000_000, 600.0)) <= 101 and h.since(22_000_000_000, 600.0)[0]["t_ns"] >= 2e9
    with pytest.raises(ValueError):
        TelemetryHistory(span_s=0)
