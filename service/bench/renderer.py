"""``lowfc bench renderer``: how far apart the frames of two renderer settings are.

For each pair of settings (pupil samples, supersampling, point-sampled or exact rendering), the frame of the
same aberration (0.3 rad rms over the preset's modes, a fixed seed) rendered both ways, noise-free; the
difference is the rms of the pixel differences over the rms of the second frame. A renderer has converged
where twice its supersampling changes the frames by far less than what a model's floor can see (0.1 %).
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["DEFAULT_PAIRS", "run"]

_SAMPLED = "pupil.rendering=sampled"
_EXACT = "pupil.rendering=exact"

#: (label, settings A, settings B): A against B
DEFAULT_PAIRS = (
    ("sampled: 4 against 8 sub-pixels", (_SAMPLED, "pupil.supersampling=4"), (_SAMPLED, "pupil.supersampling=8")),
    ("sampled: 8 against 16", (_SAMPLED, "pupil.supersampling=8"), (_SAMPLED, "pupil.supersampling=16")),
    ("sampled: 16 against 32", (_SAMPLED, "pupil.supersampling=16"), (_SAMPLED, "pupil.supersampling=32")),
    ("exact: 4 against 8 lines", (_EXACT, "pupil.supersampling=4"), (_EXACT, "pupil.supersampling=8")),
    ("exact: 8 against 16", (_EXACT, "pupil.supersampling=8"), (_EXACT, "pupil.supersampling=16")),
    ("sampled 4 against exact 16", (_SAMPLED, "pupil.supersampling=4"), (_EXACT, "pupil.supersampling=16")),
    ("exact 16: 128 against 256 pupil px", (_EXACT, "pupil.supersampling=16"),
     (_EXACT, "pupil.supersampling=16", "pupil_px=256")),
    ("exact 8: 256 against 512 pupil px", (_EXACT, "pupil.supersampling=8", "pupil_px=256"),
     (_EXACT, "pupil.supersampling=8", "pupil_px=512")),
    ("256 px sampled 8 against 128 px exact 16", ("pupil_px=256", _SAMPLED, "pupil.supersampling=8"),
     (_EXACT, "pupil.supersampling=16")),
)


def _frame(preset: str, settings, rms: float, seed: int) -> np.ndarray:
    from ..files import instrument_from_spec

    inst = instrument_from_spec(preset, list(settings), seed=seed)
    return inst.images(inst.random_aberration(rms, np.random.default_rng(seed)))[0].astype(np.float64)


def run(json_path: str | None, preset: str = "keck-nirc2-lp-vortex", rms: float = 0.3, seed: int = 1,
        pairs=DEFAULT_PAIRS) -> dict:
    from rich.console import Console
    from rich.table import Table

    from .common import machine_info, write_json

    console = Console()
    cache: dict[tuple, np.ndarray] = {}
    rows = []
    for label, a, b in pairs:
        t0 = time.perf_counter()
        for s in (a, b):
            if s not in cache:
                cache[s] = _frame(preset, s, rms, seed)
        fa, fb = cache[a], cache[b]
        rows.append({"pair": label, "a": list(a), "b": list(b),
                     "frame_rms_difference": float(np.sqrt(np.mean((fa - fb) ** 2)) / np.sqrt(np.mean(fb ** 2))),
                     "seconds": round(time.perf_counter() - t0, 2)})
    table = Table(title=f"renderer: {preset}, {rms} rad rms, seed {seed}, noise-free")
    for col in ("settings", "frame rms difference"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["pair"], f"{100 * r['frame_rms_difference']:.3f} %")
    console.print(table)
    result = {"benchmark": "renderer", "preset": preset, "rms_rad": rms, "seed": seed, "rows": rows,
              "machine": machine_info()}
    write_json(result, json_path, console)
    return result


def markdown_table(doc: dict) -> str:
    """The benchmark's JSON as a markdown table (``lowfc report``)."""
    lines = [f"`bench renderer` ({doc['preset']}; {doc['rms_rad']} rad rms, seed {doc['seed']}; noise-free; the frames' "
             "rms difference over the rms of the second)", "", "| settings | frame rms difference |", "|---|---|"]
    lines += [f"| {r['pair']} | {100 * r['frame_rms_difference']:.3f} % |" for r in doc["rows"]]
    return "\n".join(lines)
