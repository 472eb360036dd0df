"""``lowfc bench data``: how fast a dataset's shards load for training, and with how much memory.

It reads the arrays that ``lowfc train`` reads (frames, DM changes, targets) from the first ``shards``
shards of a dataset directory in two ways, taking turns: ``np.load`` of each shard then one
concatenation (how the shards were loaded before ``dataset.read_shards``), and ``read_shards``, which
reads each array straight into its place in the result and checks its CRC. Best of ``repeats`` runs
each, after one untimed run of each way, so both read from the page cache: the figure is the CPU cost
of loading, not the disk's speed. The peak memory is what ``tracemalloc`` sees numpy
allocate during one run, beside the result's own size.
"""

from __future__ import annotations

from .common import best_time_s, machine_info, write_json

__all__ = ["KEYS", "run"]

KEYS = ("log_contrast", "actuation_rad", "target_rad")


def _np_load_then_concatenate(paths) -> dict:
    import numpy as np

    parts = {k: [] for k in KEYS}
    for p in paths:
        with np.load(p) as z:
            for k in KEYS:
                parts[k].append(z[k])
    return {k: np.concatenate(v) for k, v in parts.items()}


def _peak_bytes(fn) -> int:
    import tracemalloc

    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def run(directory, json_path: str | None = None, shards: int = 6, repeats: int = 3) -> dict:
    from rich.console import Console
    from rich.table import Table

    from ..learning.dataset import read_shards, shard_indices, shard_path

    if shards < 1 or repeats < 1:
        raise ValueError(f"--shards and --repeats must be at least 1, got {shards} and {repeats}")
    paths = [shard_path(directory, k) for k in shard_indices(directory)[:shards]]
    ways = {"np.load + concatenate": lambda: _np_load_then_concatenate(paths),
            "read_shards": lambda: read_shards(paths, KEYS)}
    first = ways["read_shards"]()  # also the warm-up of the page cache
    result_bytes, pairs = sum(a.nbytes for a in first.values()), len(first["target_rad"])
    del first
    ways["np.load + concatenate"]()
    times = {name: float("inf") for name in ways}
    for _ in range(repeats):  # taking turns, so that both see the same machine
        for name, fn in ways.items():
            times[name] = min(times[name], best_time_s(fn, 1, warmup=0))
    rows = []
    for name, fn in ways.items():
        t = times[name]
        rows.append({"method": name, "seconds": t, "MB_per_s": result_bytes / 1e6 / t,
                     "seconds_per_100k_pairs": t * 1e5 / pairs, "peak_MB": _peak_bytes(fn) / 1e6})
    doc = {"benchmark": "data", "directory": str(directory), "shards": len(paths), "pairs": pairs,
           "result_MB": result_bytes / 1e6, "repeats": repeats, "machine": machine_info(), "rows": rows}
    console = Console()
    table = Table(title=f"lowfc bench data: {len(paths)} shards of {directory} ({pairs} pairs, "
                        f"{result_bytes / 1e6:.0f} MB of training arrays), best of {repeats}")
    for head in ("method", "s", "MB/s", "s per 100k pairs", "peak MB"):
        table.add_column(head, justify="left" if head == "method" else "right")
    for r in rows:
        table.add_row(r["method"], f"{r['seconds']:.2f}", f"{r['MB_per_s']:.0f}", f"{r['seconds_per_100k_pairs']:.1f}",
                      f"{r['peak_MB']:.0f}")
    console.print(table)
    write_json(doc, json_path, console)
    return doc
