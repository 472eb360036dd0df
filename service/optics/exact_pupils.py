"""Pupils rendered by their exact area in x and a midpoint rule in y: a renderer that converges.

Point samples of a pupil (hcipy's ``evaluate_supersampled``) do not converge on Keck's physical 3 mm
segment gaps, 3.5 % of a 128-px pupil pixel: more sub-pixels move the frames by 0.3-0.4 % rms at every
step (docs/instruments.md). Here each pixel's transmission is the integral over y of the exact length of the
aperture within the pixel on the horizontal line at y: every shape the presets use (hexagonal segments,
circles, spiders) cuts a line in one interval, so the length is exact in x. That length is continuous in y
but at horizontal edges (the flats of Keck's hexagons, its horizontal spiders, the gaps between them), where
it jumps: each pixel row is split there, and each piece integrated by a midpoint rule of about
``sub_rows`` lines per pixel, whose error then falls as 1 / sub_rows**2 (as 1 / sub_rows**1.5 where a circle
is tangent to a line).

The shapes are hcipy's (the same sizes, positions and orientations as ``make_keck_aperture(gap_padding=1)``,
``make_subaru_aperture``, ``make_circular_aperture`` and ``make_obstructed_circular_aperture``, checked
against them in the tests): an aperture is a union of disjoint transmitting shapes (segments, or one circle)
within an optional stop circle, less the union of its obstructions (a central obscuration, spiders).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Shape", "ExactAperture", "exact_aperture", "render_exact"]

KECK_DIAMETER_M = 10.95
SUBARU_DIAMETER_M = 7.95


@dataclass(frozen=True)
class Shape:
    """A convex region: half-planes n . p <= d (rows of ``normals``, ``offsets``), or a circle (``radius``
    about ``centre``)."""

    normals: np.ndarray | None = None  # (k, 2)
    offsets: np.ndarray | None = None  # (k,)
    centre: tuple[float, float] = (0.0, 0.0)
    radius: float | None = None

    def horizontal_edges(self) -> list[float]:
        """The y of the region's horizontal edges: where the length it cuts from a line jumps."""
        if self.radius is not None:
            return []
        return [float(d / b) for (a, b), d in zip(self.normals, self.offsets) if abs(a) < 1e-12 and b != 0]

    def interval(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the region on each horizontal line y (lo >= hi: it misses the line)."""
        y = np.asarray(y, dtype=np.float64)
        if self.radius is not None:
            h2 = self.radius ** 2 - (y - self.centre[1]) ** 2
            h = np.sqrt(np.clip(h2, 0.0, None))
            lo, hi = self.centre[0] - h, self.centre[0] + h
            return np.where(h2 > 0, lo, 0.0), np.where(h2 > 0, hi, 0.0)
        lo = np.full(y.shape, -np.inf)
        hi = np.full(y.shape, np.inf)
        for (a, b), d in zip(self.normals, self.offsets):
            rhs = d - b * y  # a x <= rhs on the line
            if a > 0:
                hi = np.minimum(hi, rhs / a)
            elif a < 0:
                lo = np.maximum(lo, rhs / a)
            else:
                hi = np.where(rhs >= 0, hi, -np.inf)
        return lo, hi


def _hexagon(centre, circum_diameter: float, angle: float) -> Shape:
    """hcipy's ``make_hexagonal_aperture(circum_diameter, angle, centre)``: |n_k . (p - c)| <= apothem for the
    normals at angle, angle + 60 and angle + 120 degrees (angle in rad)."""
    apothem = np.cos(np.pi / 6) * circum_diameter / 2
    thetas = angle + np.arange(3) * np.pi / 3
    n = np.array([[np.cos(t), np.sin(t)] for t in thetas])
    c = np.asarray(centre, dtype=np.float64)
    return Shape(np.vstack([n, -n]), np.concatenate([apothem + n @ c, apothem - n @ c]))


def _spider(start, angle: float, width: float, length: float | None = None) -> Shape:
    """A strip of ``width`` from ``start`` along ``angle`` (rad), to infinity or over ``length``."""
    along = np.array([np.cos(angle), np.sin(angle)])
    across = np.array([-np.sin(angle), np.cos(angle)])
    s = np.asarray(start, dtype=np.float64)
    normals = [across, -across, -along]
    offsets = [width / 2 + across @ s, width / 2 - across @ s, -(along @ s)]
    if length is not None:
        normals.append(along)
        offsets.append(along @ s + length)
    return Shape(np.array(normals), np.array(offsets))


@dataclass(frozen=True)
class ExactAperture:
    """A union of disjoint transmitting shapes, within ``stop_radius`` (None: no stop), less the obstructions."""

    transmitting: tuple[Shape, ...]
    obstructions: tuple[Shape, ...] = ()
    stop_radius: float | None = None


def exact_aperture(kind: str, *, obstruction_ratio: float = 0.0, num_spiders: int = 0, spider_width: float = 0.0,
                   keck_gap_padding: float = 1.0, diameter: float = 1.0, cold_stop_diameter: float = 1.0
                   ) -> ExactAperture:
    """The exact-area description of a pupil kind of ``lowfc.optics.pupils.make_pupil`` (units of D)."""
    from hcipy import make_hexagonal_grid

    stop = None if cold_stop_diameter >= 1.0 else cold_stop_diameter / 2
    if kind == "circular":
        return ExactAperture((Shape(radius=diameter / 2),), stop_radius=stop)
    if kind == "obstructed":
        obstructions = [Shape(radius=obstruction_ratio / 2)] if obstruction_ratio > 0 else []
        for angle in np.linspace(0, 2 * np.pi, num_spiders, endpoint=False):  # from the centre to the edge
            obstructions.append(_spider((0.0, 0.0), angle, spider_width, length=1.0))
        return ExactAperture((Shape(radius=0.5),), tuple(obstructions), stop)
    if kind == "keck":  # hcipy's make_keck_aperture(normalized=True, gap_padding=keck_gap_padding)
        d = KECK_DIAMETER_M
        flat, gap = np.sqrt(3) / 2 * 1.8 / d, 0.003 / d
        positions = make_hexagonal_grid(flat + gap, 3)  # the pitch stays; a padded gap shrinks the segments
        size = 2 / np.sqrt(3) * (flat - (keck_gap_padding - 1) * gap)
        segments = tuple(_hexagon(p, size, np.pi / 2) for p in np.asarray(positions.points))
        ro = 2.6 / d / 2
        # the six spiders start at the centre; cut at the obscuration, inside which they add nothing and
        # where they would overlap each other
        spiders = tuple(_spider(ro * np.array([np.cos(a), np.sin(a)]), a, 2.6e-2 / d)
                        for a in np.radians(np.arange(0, 360, 60)))
        return ExactAperture(segments, (Shape(radius=ro), *spiders), stop)
    if kind == "subaru":  # hcipy's make_subaru_aperture(normalized=True)
        d = SUBARU_DIAMETER_M
        width, offset, angle = 0.184 / d, 0.659 / d, np.radians(51.75)
        # hcipy's make_spider_infinite(p, ...) starts at -p
        spiders = tuple(_spider(start, a, width) for start, a in (((offset, 0.0), angle), ((offset, 0.0), -angle),
                                                                  ((-offset, 0.0), angle + np.pi),
                                                                  ((-offset, 0.0), np.pi - angle)))
        return ExactAperture((Shape(radius=0.5),), (Shape(radius=0.307 / 2), *spiders), stop)
    raise ValueError(f"pupil kind {kind!r} has no exact rendering (circular, obstructed, keck, subaru)")


def _merge(lo: np.ndarray, hi: np.ndarray) -> list[tuple[float, float]]:
    """The union of intervals, as disjoint sorted intervals."""
    out: list[list[float]] = []
    for a, b in sorted(zip(lo.tolist(), hi.tolist())):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _subtract(a: float, b: float, holes: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """[a, b] less the disjoint sorted ``holes``."""
    out, x = [], a
    for h0, h1 in holes:
        if h1 <= x:
            continue
        if h0 >= b:
            break
        if h0 > x:
            out.append((x, h0))
        x = max(x, h1)
    if x < b:
        out.append((x, b))
    return out


def _lines(n: int, s: int, events: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lines' y, weights (their share of a pixel's height) and pixel rows: each row split at the ``events``
    inside it, each piece sampled by a midpoint rule of about s lines a pixel."""
    edges = -0.5 + np.arange(n + 1) / n
    ev = np.sort(np.asarray(events, dtype=np.float64))
    ys, ws, rows = [], [], []
    for j in range(n):
        inside = ev[(ev > edges[j]) & (ev < edges[j + 1])]
        cuts = np.concatenate([[edges[j]], inside, [edges[j + 1]]])
        for a, b in zip(cuts[:-1], cuts[1:]):
            m = max(1, int(np.ceil(s * (b - a) * n - 1e-9)))
            ys.append(a + (np.arange(m) + 0.5) * (b - a) / m)
            ws.append(np.full(m, (b - a) * n / m))
            rows.append(np.full(m, j))
    return np.concatenate(ys), np.concatenate(ws), np.concatenate(rows)


def render_exact(aperture: ExactAperture, num_px: int, sub_rows: int) -> np.ndarray:
    """Transmission (num_px**2,) of an aperture on the symmetric pupil grid of ``num_px`` across D (pixel
    edges at -1/2 + k / num_px), flattened in C order like hcipy fields."""
    n, s = int(num_px), int(sub_rows)
    if s < 1:
        raise ValueError(f"sub_rows must be at least 1, got {sub_rows}")
    edges = -0.5 + np.arange(n + 1) / n
    events = [e for sh in (*aperture.transmitting, *aperture.obstructions) for e in sh.horizontal_edges()]
    y, weight, row = _lines(n, s, events)
    ranges = [sh.interval(y) for sh in aperture.transmitting]
    holes = [sh.interval(y) for sh in aperture.obstructions]
    stop = None if aperture.stop_radius is None else Shape(radius=aperture.stop_radius).interval(y)
    starts, ends, lines = [], [], []
    for k in range(len(y)):
        hl = [(lo[k], hi[k]) for lo, hi in holes if hi[k] > lo[k]]
        merged = _merge(np.array([h[0] for h in hl]), np.array([h[1] for h in hl])) if hl else []
        for lo, hi in ranges:
            a, b = lo[k], hi[k]
            if stop is not None:
                a, b = max(a, stop[0][k]), min(b, stop[1][k])
            if b <= a:
                continue
            for p, q in _subtract(float(a), float(b), merged):
                starts.append(p)
                ends.append(q)
                lines.append(k)
    t = np.zeros((n, n))
    if starts:
        a, b, k = np.array(starts), np.array(ends), np.array(lines)
        covered = np.clip(edges[None, :] - a[:, None], 0.0, (b - a)[:, None])  # length left of each pixel edge
        np.add.at(t, row[k], np.diff(covered, axis=1) * (weight[k] * n)[:, None])
    return np.clip(t, 0.0, 1.0).ravel()
