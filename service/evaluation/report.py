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
    "slope": "slope", "correlation": "correlation", "sign_accuracy": "sign accuracy",
}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _pivot(rows: list[dict], key: str = "algorithm",
           columns: tuple[str, ...] = ("trials", "converged_fraction", "final_rms_median")) -> tuple[list[str], list[list[str]]]:
    """Rows of several algorithms (or variants: ``key``) side by side: x, then ``columns`` of each."""
    algs = list(dict.fromkeys(r[key] for r in rows))
    by = {(r[key], r["x"]): r for r in rows}
    xs = sorted({r["x"] for r in rows})
    head = ["x"]
    for a in algs:
        head += [f"{a}: {_LABELS[k]}" for k in columns]
    body = []
    for x in xs:
        line = [_fmt(x)]
        for a in algs:
            r = by.get((a, x))
            line += ["" if r is None else _fmt(r[k]) for k in columns]
        body.append(line)
    return head, body


def markdown_table(doc: dict) -> str:
    """A campaign's or a known benchmark's JSON as a markdown table; a KeyError or TypeError where the document
    is neither (``report`` names the file)."""
    if doc.get("benchmark") == "renderer":
        from ..bench.renderer import markdown_table as renderer_table

        return renderer_table(doc)
    if doc.get("benchmark") == "soak":
        from ..bench.soak import markdown_table as soak_table

        return soak_table(doc)
    if doc.get("header", {}).get("command") == "replay":
        from .replay import markdown_table as replay_table

        return replay_table(doc)
    if doc.get("kind") == "screen-statistics":
        from .night import statistics_table

        return statistics_table(doc)
    if doc.get("header", {}).get("campaign") == "night":
        from .night import markdown_table as night_table

        return night_table(doc)
    if doc.get("header", {}).get("kind") == "geometry-fit":
        from .geometry_fit import markdown_table as geometry_table

        return geometry_table(doc)
    rows = doc["rows"]
    cols = [c for c in _LABELS if c in rows[0]]
    h = doc["header"]
    noise = h["noise"] if isinstance(h["noise"], str) else f"{h['noise']['photons_per_frame']:.0e} photons per frame"
    loop = (f"one loop step, gain {h['gain']}" if "sign_accuracy" in rows[0]  # td-modes
            else f"{h['iterations']} iterations, gain {h['gain']}, first step {h['first_step_gain']}")
    lines = [f"`{h['campaign']}` ({h['algorithm']}; {h['preset']}; {h['band']} band, {h['num_wavelengths']} "
             f"wavelength(s); {noise}; {loop}; seed {h['seed']}; x = {h['x']}; {h['elapsed_s']} s)", "",
             ]
    if "algorithm" in rows[0]:
        head, body = _pivot(rows)
    elif "sign_accuracy" in rows[0]:  # td-modes: per mode, the rms levels side by side
        head, body = _pivot(rows, "variant", ("slope", "correlation", "sign_accuracy"))
    else:
        head, body = [_LABELS[c] for c in cols], [[_fmt(r[c]) for c in cols] for r in rows]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(b) + " |" for b in body]
    return "\n".join(lines)


def report(directory: str | Path) -> str:
    docs = sorted(Path(directory).glob("*.json"))
    if not docs:
        raise ValueError(f"no campaign JSON in {directory}")
    return "\n\n".join(_table_of(p) for p in docs)


def _table_of(path: Path) -> str:
    """The table of one JSON file; a ValueError naming the file where it holds no table lowfc knows."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    try:
        return markdown_table(doc)
    except (KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a campaign or benchmark table lowfc report knows (missing or malformed "
                         f"{e})") from None


# NAME may name a sub-folder (``vampires-vvc-35/td``: another model's campaigns beside the default's).
# A block's opening line, what it holds (nothing, in a new block), its closing line.
_BLOCK = re.compile(r"(<!-- table:(?P<name>[\w-][\w./-]*) -->\n)(?:.*?\n)??(<!-- /table -->)", re.S)


def update_markdown(markdown_path: str | Path, directory: str | Path) -> int:
    """Refresh every ``<!-- table:NAME -->...<!-- /table -->`` block from ``directory/NAME.json``."""
    path = Path(markdown_path)
    text = path.read_text()
    count = 0

    def fill(m):
        nonlocal count
        if ".." in Path(m.group("name")).parts:
            raise ValueError(f"{path}: the table block {m.group('name')!r} points outside {directory}")
        src = Path(directory) / f"{m.group('name')}.json"
        if not src.is_file():
            raise ValueError(f"{path}: no {src} for the table block {m.group('name')!r}")
        count += 1
        return m.group(1) + _table_of(src).rstrip("\n") + "\n" + m.group(3)

    path.write_text(_BLOCK.sub(fill, text))
    return count
