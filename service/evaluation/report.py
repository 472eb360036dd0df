"""Markdown tables of campaign results (``lowfc report DIR``), for docs/results.md."""

from __future__ import annotations

import json
from pathlib import Path

import re

__all__ = ["markdown_table", "report", "update_markdown"]

_LABELS = {
    "x": "x", "variant": "variant", "mask": "mask", "spot_diameter_mas": "spot diameter (mas)",
    "frame_px": "frame px", "trials": "trials", "converged_fraction": "converged",
    "final_rms_mean": "final rms mean (rad)", "final_rms_sem": "s.e.", "final_rms_median": "final rms median (rad)",
    "pripy_converged_fraction": "pripy converged", "pripy_final_rms_median": "pripy median (rad)",
    "pripy_final_rms_mean": "pripy mean (rad)",
}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _pivot(rows: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Rows of several algorithms side by side: x, then trials, converged, median per algorithm."""
    algs = list(dict.fromkeys(r["algorithm"] for r in rows))
    by = {(r["algorithm"], r["x"]): r for r in rows}
    xs = sorted({r["x"] for r in rows})
    head = ["x"]
    for a in algs:
        head += [f"{a}: trials", f"{a}: converged", f"{a}: final rms median (rad)"]
    body = []
    for x in xs:
        line = [_fmt(x)]
        for a in algs:
            r = by.get((a, x))
            line += ["" if r is None else _fmt(r[k]) for k in ("trials", "converged_fraction", "final_rms_median")]
        body.append(line)
    return head, body


def markdown_table(doc: dict) -> str:
    rows = doc["rows"]
    cols = [c for c in _LABELS if c in rows[0]]
    h = doc["header"]
    noise = h["noise"] if isinstance(h["noise"], str) else f"{h['noise']['photons_per_frame']:.0e} photons per frame"
    lines = [f"`{h['campaign']}` ({h['algorithm']}; {h['preset']}; {h['band']} band, {h['num_wavelengths']} "
             f"wavelength(s); {noise}; {h['iterations']} iterations, gain {h['gain']}, first step "
             f"{h['first_step_gain']}; seed {h['seed']}; x = {h['x']}; {h['elapsed_s']} s)", "",
             ]
    if "algorithm" in rows[0]:
        head, body = _pivot(rows)
    else:
        head, body = [_LABELS[c] for c in cols], [[_fmt(r[c]) for c in cols] for r in rows]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)


def report(directory: str | Path) -> str:
    docs = sorted(Path(directory).glob("*.json"))
    if not docs:
        raise ValueError(f"no campaign JSON in {directory}")
    return "\n\n".join(markdown_table(json.loads(p.read_text())) for p in docs)


_BLOCK = re.compile(r"(<!-- table:(?P<name>[\w.-]+) -->\n).*?(\n<!-- /table -->)", re.S)


def update_markdown(markdown_path: str | Path, directory: str | Path) -> int:
    """Refresh every ``<!-- table:NAME -->...<!-- /table -->`` block from ``directory/NAME.json``."""
    path = Path(markdown_path)
    text = path.read_text()
    count = 0

    def fill(m):
        nonlocal count
        src = Path(directory) / f"{m.group('name')}.json"
        if not src.is_file():
            raise ValueError(f"{path}: no {src} for the table block {m.group('name')!r}")
        count += 1
        return m.group(1) + markdown_table(json.loads(src.read_text())) + m.group(3)

    path.write_text(_BLOCK.sub(fill, text))
    return count
