"""Sampling grids shared by the pupil, the focal-plane masks and the science camera.

Conventions (used everywhere in lowfc):

* Pupil coordinates are in units of the telescope diameter D (the pupil spans [-1/2, 1/2]).
* Focal-plane coordinates are in units of lambda_0 / D, with lambda_0 the reference
  wavelength of the band (the wavelength at which phases are quoted in radians).
* Every grid is centred on the optical axis *between* pixels for an even size and *on*
  a pixel for an odd size; either way it maps onto itself under (x, y) -> (-x, -y). This
  flip symmetry is what the even/odd image split of Fast and Furious needs. (hcipy's
  ``make_focal_grid`` with an even size puts a pixel on the origin and is therefore *not*
  flip-symmetric; lowfc never uses it for a camera.)
"""

from __future__ import annotations

import numpy as np
from hcipy import make_pupil_grid, make_uniform_grid

__all__ = ["make_symmetric_pupil_grid", "make_camera_grid", "make_mask_grid", "flip_index"]


def make_symmetric_pupil_grid(num_pupil_px: int):
    """Pupil grid of ``num_pupil_px`` x ``num_pupil_px`` pixels spanning one diameter.

    Parameters
    ----------
    num_pupil_px : int
        Pixels across the pupil diameter D.
    """
    if num_pupil_px < 16:
        raise ValueError(f"num_pupil_px must be at least 16, got {num_pupil_px}")
    return make_pupil_grid(num_pupil_px, 1.0)


def make_camera_grid(num_px: int, px_per_lod: float):
    """Science-camera grid: ``num_px`` square pixels of ``1/px_per_lod`` lambda_0/D each."""
    if num_px < 8:
        raise ValueError(f"camera frame must be at least 8 pixels across, got {num_px}")
    if px_per_lod <= 0:
        raise ValueError(f"px_per_lod must be positive, got {px_per_lod}")
    extent = num_px / px_per_lod
    return make_uniform_grid([num_px, num_px], [extent, extent])


def make_mask_grid(radius_lod: float, px_per_lod: float = 16.0, margin: float = 1.15):
    """Small focal grid that covers a focal-plane spot of ``radius_lod`` lambda_0/D."""
    half = radius_lod * margin
    num = int(np.ceil(2 * half * px_per_lod / 2)) * 2  # even, so the grid is flip-symmetric
    num = max(num, 8)
    extent = num / px_per_lod
    return make_uniform_grid([num, num], [extent, extent])


def flip_index(shape: tuple[int, int]) -> np.ndarray:
    """Indices that map a flattened image onto its point reflection (x, y) -> (-x, -y)."""
    idx = np.arange(int(np.prod(shape))).reshape(shape)
    return idx[::-1, ::-1].ravel()
