"""``lowfc bench data``: how fast a dataset's shards load for training, and with how much memory.

It reads the arrays that ``lowfc train`` reads (frames, DM changes, targets) from the first ``shards``
shards of a dataset directory in two ways, taking turns: ``np.load`` of each shard then one
concatenation (how the shards were loaded before ``dataset.read_shards``), and ``read_shards``, which
reads each array straight into its place in the result and checks its CRC. Best of ``repeats`` runs
each, after one untimed run of each way, so both read from the page cache: the figure is the CPU cost
of loading, not the disk's speed. The peak memory is what ``tracemalloc`` sees numpy
allocate during one run, beside the result's own size.

Then it times what ``lowfc train`` does next with the frames, the map to the network's input
channels with the shipped recipe's ``--soft-floor 1e-4 --difference-scale 3e-4`` (``train.PairData``),
on torch's threads as training runs it: the two passes of before (a power of ten per channel, chunks of
4096 pairs) against ``PairData`` (one power of ten, chunks of 256), into new arrays and in place over
the stored frames (which ``lowfc train`` does; the copy that it overwrites is made outside the timing).
"""

from __future__ import annotations

from .common import best_time_s, machine_info, set_torch_threads, write_json

__all__ = ["KEYS", "run"]

KEYS = ("log_contrast", "actuation_rad", "target_rad")
SOFT_FLOOR, DIFFERENCE_SCALE = 1e-4, 3e-4  # the shipped recipe's --soft-floor and --difference-scale


def _np_load_then_concatenate(paths) -> dict:
    import numpy as np

    parts = {k: [] for k in KEYS}
    for p in paths:
        with np.load(p) as z:
            for k in KEYS:
                parts[k].append(z[k])
    return {k: np.concatenate(v) for k, v in parts.items()}


def _two_passes(stored, norm) -> tuple:
    """The input map of ``PairData`` before ``InputNormalisation.from_stored``: kept as the reference."""
    import torch

    frames, difference = torch.empty_like(stored), torch.empty_like(stored[:, :1])
    for i in range(0, stored.shape[0], 4096):
        chunk = stored[i:i + 4096]
        frames[i:i + 4096] = norm.soft_log(chunk.float())
        difference[i:i + 4096] = norm.difference_from_log(chunk)
    return frames, difference


def _mapping_rows(arrays: dict, repeats: int) -> list[dict]:
    import time

    import torch

    from ..estimators.td_inference import InputNormalisation
    from ..learning.train import PairData

    norm = InputNormalisation(peak=1.0, soft_floor=SOFT_FLOOR, difference_scale=DIFFERENCE_SCALE)
    stored = torch.from_numpy(arrays["log_contrast"])

    def in_place():
        own = dict(arrays, log_contrast=arrays["log_contrast"].copy())
        t0 = time.perf_counter()
        PairData(own, norm, in_place=True)
        return time.perf_counter() - t0

    def timed(fn):
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    ways = {"two passes, chunks of 4096 (before)": lambda: timed(lambda: _two_passes(stored, norm)),
            "PairData, into new arrays": lambda: timed(lambda: PairData(arrays, norm)),
            "PairData, in place (lowfc train)": in_place}
    best = {name: float("inf") for name in ways}
    for run in range(repeats + 1):  # taking turns; the first round warms up
        for name, fn in ways.items():
            t = fn()
            if run:
                best[name] = min(best[name], t)
    pairs = len(stored)
    return [{"method": name, "seconds": t, "seconds_per_100k_pairs": t * 1e5 / pairs} for name, t in best.items()]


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
    first = ways["read_shards"]()  # also the warm-up of the page cache, and the mapping's arrays
    result_bytes, pairs = sum(a.nbytes for a in first.values()), len(first["target_rad"])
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
    threads = set_torch_threads(None)
    mapping = _mapping_rows(first, repeats)
    doc = {"benchmark": "data", "directory": str(directory), "shards": len(paths), "pairs": pairs,
           "result_MB": result_bytes / 1e6, "repeats": repeats, "machine": machine_info(), "rows": rows,
           "input_mapping": {"soft_floor": SOFT_FLOOR, "difference_scale": DIFFERENCE_SCALE, "torch_threads": threads,
                             "rows": mapping}}
    console = Console()
    columns = {"s": ("seconds", "{:.2f}"), "MB/s": ("MB_per_s", "{:.0f}"),
               "s per 100k pairs": ("seconds_per_100k_pairs", "{:.1f}"), "peak MB": ("peak_MB", "{:.0f}")}
    for title, table_rows in ((f"lowfc bench data: {len(paths)} shards of {directory} ({pairs} pairs, "
                               f"{result_bytes / 1e6:.0f} MB of training arrays), best of {repeats}", rows),
                              (f"the frames' map to the network's inputs (soft floor {SOFT_FLOOR:g}, difference "
                               f"channel), {threads} torch threads, best of {repeats}", mapping)):
        table = Table(title=title)
        shown = {head: c for head, c in columns.items() if c[0] in table_rows[0]}
        table.add_column("method")
        for head in shown:
            table.add_column(head, justify="right")
        for r in table_rows:
            table.add_row(r["method"], *(fmt.format(r[key]) for key, fmt in shown.values()))
        console.print(table)
    write_json(doc, json_path, console)
    return doc
