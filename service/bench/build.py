"""``lowfc bench build``: the model-based fit's field operator built, then read from the on-disk cache.

What ``PUT /estimator model`` (or ``hybrid``) costs the service: the first time on an instrument
configuration the operator is built (a propagation per pupil sample and a factorisation: tens of
seconds), then it is read from ``<cache>/model-based/`` (``lowfc.files.operator_store``). Per
preset: both times through the service's own path (``make_estimator`` with an ``OperatorStore``, a
fresh empty cache for the build), the file's size, and whether the operator read back is the one
built (the sha256 of its arrays).
"""

from __future__ import annotations

import tempfile
import time

from .common import machine_info, write_json

__all__ = ["run", "time_build"]


def time_build(preset: str, inst, overrides=()) -> dict:
    """The times of ``inst`` (the instrument of ``preset`` and ``overrides``)."""
    from ..estimators import make_estimator
    from ..files.operator_store import OperatorStore, operator_digest

    with tempfile.TemporaryDirectory(prefix="lowfc-bench-build-") as cache:
        t0 = time.perf_counter()
        built = make_estimator("model", inst, operator_store=OperatorStore(cache))
        t_build = time.perf_counter() - t0
        file_mb = sum(f.stat().st_size for f in OperatorStore(cache).directory.glob("*.npz")) / 1e6
        t0 = time.perf_counter()
        cached = make_estimator("model", inst, operator_store=OperatorStore(cache))  # a restarted service's
        t_cached = time.perf_counter() - t0
    return {"preset": preset, "overrides": list(overrides), "config_id": inst.config.config_id,
            "modes": inst.num_modes, "frame_px": inst.frame_shape[0], "built_s": t_build, "cached_s": t_cached,
            "speedup": t_build / t_cached, "file_mb": file_mb,
            "identical": operator_digest(built.op) == operator_digest(cached.op)}


def run(json_path: str | None = None, *, presets=("keck-nirc2-k", "keck-nirc2-lp-vortex"), overrides=(),
        console=None) -> dict:
    from rich.console import Console
    from threadpoolctl import threadpool_limits

    from ..files import instrument_from_spec
    from ..progress import ProgressReport
    from ..tables import fitted_table

    console = console or Console()
    instruments = {p: instrument_from_spec(p, list(overrides), seed=0) for p in presets}  # a bad one refused first
    rows = []
    bar = ProgressReport("bench build", len(presets), unit="presets", announce=False)
    with threadpool_limits(limits=1, user_api="blas"), bar:  # as the loop process runs
        for preset in bar.each(presets, lambda p: f"{p}, built then read"):
            rows.append(time_build(preset, instruments[preset], overrides))
    result = {"benchmark": "build", "machine": machine_info(), "rows": rows,
              "settings": {"estimator": "model", "blas_threads": 1, "overrides": list(overrides)}}
    heads = ["preset", "modes", "frame px", "built s", "cached s", "speed-up", "file MB", "same operator"]
    cells = [[r["preset"], str(r["modes"]), str(r["frame_px"]), f"{r['built_s']:.1f}", f"{r['cached_s']:.3f}",
              f"{r['speedup']:.0f}x", f"{r['file_mb']:.1f}", "yes" if r["identical"] else "NO"] for r in rows]
    console.print(fitted_table("lowfc bench build: the model-based fit's operator, built and from the cache",
                               heads, cells, left=(0, 7), fold=(1, 2)))
    write_json(result, json_path, console)
    return result
