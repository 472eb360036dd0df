"""Shared pieces of the benchmarks: thread settings, timing, machine description."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

__all__ = ["bench_config", "best_time_s", "machine_info", "set_torch_threads", "write_json"]


def bench_config(algorithm: str):
    """The instrument a benchmark runs an estimator of the registry on: NIRC2 in K behind corona100 for one
    that applies to a classical Lyot, the Keck pupil without a coronagraph (4 px per lambda/D) for one that
    needs none, the L' vortex (the shipped Tokyo Drift model's) for any other."""
    from ..estimators import registry
    from ..evaluation.campaigns import ff_config
    from ..optics.presets import get_preset

    kinds = registry.spec(algorithm).coronagraphs or ()
    if "lyot" in kinds:
        return get_preset("keck-nirc2-k")
    if "none" in kinds:
        return ff_config()
    return get_preset("keck-nirc2-lp-vortex")


def set_torch_threads(threads: int | None) -> int:
    """Set torch's intra-op threads (default: every core) and return the count used."""
    import torch

    n = threads or os.cpu_count() or 1
    torch.set_num_threads(n)
    return n


def best_time_s(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Best wall time of ``repeats`` calls after ``warmup`` untimed ones (the least disturbed run)."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def machine_info() -> dict:
    import hcipy
    import numpy
    import torch

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "numpy": numpy.__version__, "hcipy": hcipy.__version__}


def write_json(result: dict, json_path: str | None, console) -> None:
    """Write a benchmark's result document, if a path was given, and say where."""
    if not json_path:
        return
    import json
    from pathlib import Path

    Path(json_path).parent.mkdir(parents=True, exist_ok=True)
    Path(json_path).write_text(json.dumps(result, indent=2))
    console.print(f"wrote {json_path}")
