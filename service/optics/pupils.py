"""Telescope pupils and Lyot stops, sampled on the pupil grid (units of D).

Every builder returns a float64 array of transmissions in [0, 1], flattened in C order
like hcipy fields. A user pupil arrives as an array (read from FITS or .npy by
``lowfc.files``; the optics layer does no file I/O) and is resampled to the grid.
"""

from __future__ import annotations

import numpy as np
from hcipy import (
    evaluate_supersampled,
    make_circular_aperture,
    make_keck_aperture,
    make_obstructed_circular_aperture,
    make_subaru_aperture,
)
from scipy.ndimage import map_coordinates, zoom

__all__ = ["make_pupil", "make_lyot_stop", "render_pupil", "resample_pupil_array", "KECK_DIAMETER_M",
           "SUBARU_DIAMETER_M"]

KECK_DIAMETER_M = 10.95  # circumscribed, hcipy make_keck_aperture
SUBARU_DIAMETER_M = 7.95  # hcipy make_subaru_aperture

_SUPERSAMPLING = 4


def _evaluate(generator, pupil_grid, supersampling: int = _SUPERSAMPLING) -> np.ndarray:
    return np.asarray(evaluate_supersampled(generator, pupil_grid, supersampling), dtype=np.float64)


def resample_pupil_array(array: np.ndarray, num_px: int) -> np.ndarray:
    """Resample a square transmission map (any size, spanning D) to ``num_px`` across."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"a user pupil must be a square 2-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("a user pupil contains NaN or infinite values")
    if a.min() < 0 or a.max() > 1:
        raise ValueError(f"a user pupil is a transmission in [0, 1], got [{a.min():.3g}, {a.max():.3g}]")
    if a.shape[0] != num_px:
        a = np.clip(zoom(a, num_px / a.shape[0], order=1), 0.0, 1.0)
        a = a[:num_px, :num_px]
    # Symmetrise exactly under the point reflection: F&F needs a real-even pupil.
    return (0.5 * (a + a[::-1, ::-1])).ravel()


def make_pupil(kind: str, pupil_grid, *, obstruction_ratio: float = 0.0, num_spiders: int = 0,
               spider_width: float = 0.0, keck_gap_padding: float = 1.0,
               user_array: np.ndarray | None = None, diameter: float = 1.0,
               supersampling: int = _SUPERSAMPLING) -> np.ndarray:
    """Pupil transmission of the given kind.

    Parameters
    ----------
    kind : {'circular', 'obstructed', 'keck', 'subaru', 'user'}
    obstruction_ratio : float
        Central obstruction diameter / D ('obstructed').
    num_spiders, spider_width : int, float
        Spider count and width in units of D ('obstructed').
    keck_gap_padding : float
        hcipy's widening factor of the 3 mm Keck segment gaps. 1 keeps them physical
        (sub-pixel, so they appear as grey levels); hcipy's default of 10 widens them tenfold.
    user_array : ndarray
        Square transmission map for 'user'.
    diameter : float
        'circular': its diameter / D (a cold stop's; 1: the pupil).
    supersampling : int
        Sub-pixels per pixel side over which an analytic aperture's transmission is averaged.
    """
    if kind == "circular":
        return _evaluate(make_circular_aperture(diameter), pupil_grid, supersampling)
    if kind == "obstructed":
        return _evaluate(make_obstructed_circular_aperture(1.0, obstruction_ratio, num_spiders, spider_width), pupil_grid,
                         supersampling)
    if kind == "keck":
        return _evaluate(make_keck_aperture(normalized=True, gap_padding=keck_gap_padding), pupil_grid, supersampling)
    if kind == "subaru":
        return _evaluate(make_subaru_aperture(normalized=True), pupil_grid, supersampling)
    if kind == "user":
        if user_array is None:
            raise ValueError("pupil kind 'user' needs the pupil array (read it with lowfc.files.read_pupil_file)")
        return resample_pupil_array(user_array, pupil_grid.shape[0])
    raise ValueError(f"unknown pupil kind {kind!r}; expected circular, obstructed, keck, subaru or user")


def render_pupil(config, num_px: int, supersampling: int, user_array: np.ndarray | None = None) -> np.ndarray:
    """The imaged pupil of a ``PupilConfig`` (the telescope's within its cold stop) on the symmetric grid of
    ``num_px`` across D, as its ``rendering`` says: point samples (``make_pupil``) or exact areas
    (``lowfc.optics.exact_pupils``); a user pupil's map as it is."""
    from .grids import make_symmetric_pupil_grid

    p = config
    if p.rendering == "exact" and p.kind != "user":  # a user pupil is a map: used as it is
        from .exact_pupils import exact_aperture, render_exact

        aperture = exact_aperture(p.kind, obstruction_ratio=p.obstruction_ratio, num_spiders=p.num_spiders,
                                  spider_width=p.spider_width, keck_gap_padding=p.keck_gap_padding,
                                  cold_stop_diameter=p.cold_stop_diameter_fraction)
        return render_exact(aperture, num_px, supersampling)
    grid = make_symmetric_pupil_grid(num_px)
    pupil = make_pupil(p.kind, grid, obstruction_ratio=p.obstruction_ratio, num_spiders=p.num_spiders,
                       spider_width=p.spider_width, keck_gap_padding=p.keck_gap_padding, user_array=user_array,
                       supersampling=supersampling)
    if p.cold_stop_diameter_fraction < 1.0:
        pupil = pupil * make_pupil("circular", grid, diameter=p.cold_stop_diameter_fraction,
                                   supersampling=supersampling)
    return pupil


def make_lyot_stop(kind: str, pupil_grid, pupil: np.ndarray, *, outer_diameter_fraction: float = 1.0,
                   inner_diameter_fraction: float = 0.0, shift_fraction: tuple[float, float] = (0.0, 0.0),
                   exact: bool = False) -> np.ndarray | None:
    """Lyot stop transmission, or None for no stop.

    'circular': an annulus of outer/inner diameter fractions of D.
    'pupil': the pupil itself, scaled about its centre by ``outer_diameter_fraction``
    (an undersized, pupil-shaped stop), times the circular annulus.
    ``shift_fraction`` (x, y): a misaligned stop, moved by these fractions of D (linear
    interpolation of the aligned one). ``exact``: the annulus by its exact areas (``lowfc.optics.exact_pupils``),
    else 4 x 4 point samples a pixel.
    """
    if kind == "none":
        return None
    stop = _aligned_lyot_stop(kind, pupil_grid, pupil, outer_diameter_fraction, inner_diameter_fraction, exact)
    dx, dy = shift_fraction
    if dx == 0 and dy == 0:
        return stop
    from scipy.ndimage import shift

    n = pupil_grid.shape[0]
    d = float(pupil_grid.delta[0])
    moved = shift(stop.reshape(n, n), (dy / d, dx / d), order=1, mode="constant", cval=0.0)
    return np.clip(moved, 0.0, 1.0).ravel()


def _aligned_lyot_stop(kind, pupil_grid, pupil, outer_diameter_fraction, inner_diameter_fraction,
                       exact: bool = False) -> np.ndarray:
    if exact:
        from .exact_pupils import ExactAperture, Shape, render_exact

        holes = (Shape(radius=inner_diameter_fraction / 2),) if inner_diameter_fraction > 0 else ()
        stop = render_exact(ExactAperture((Shape(radius=outer_diameter_fraction / 2),), holes),
                            pupil_grid.shape[0], 16)
    else:
        annulus = make_obstructed_circular_aperture(outer_diameter_fraction,
                                                    inner_diameter_fraction / max(outer_diameter_fraction, 1e-12))
        stop = _evaluate(annulus, pupil_grid)
    if kind == "circular":
        return stop
    if kind == "pupil":
        n = pupil_grid.shape[0]
        img = pupil.reshape(n, n)
        # Shrink the pupil image towards its centre: sample it at coordinates / fraction.
        coords = (np.arange(n) - (n - 1) / 2) / outer_diameter_fraction + (n - 1) / 2
        yy, xx = np.meshgrid(coords, coords, indexing="ij")
        shrunk = map_coordinates(img, [yy, xx], order=1, cval=0.0)
        shrunk = 0.5 * (shrunk + shrunk[::-1, ::-1])
        return np.clip(shrunk.ravel() * stop, 0.0, 1.0)
    raise ValueError(f"unknown Lyot stop kind {kind!r}; expected none, circular or pupil")
