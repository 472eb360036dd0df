"""Shared pieces of the benchmarks: thread settings, timing, machine description."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

__all__ = ["best_time_s", "machine_info", "set_torch_threads", "write_json"]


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
