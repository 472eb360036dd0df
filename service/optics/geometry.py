"""Geometry between the camera, the pupil and the DM: flips, rotations and the DM's actuation scale.

Coordinates. The *pupil frame* is the one in which a pupil preset's shape (the Keck hexagon, the Subaru
spiders) and the DM's nominal modes are defined. The *camera frame* is the camera's pixel axes (x along a
row, y along a column, as hcipy and the frame arrays have them). A camera that sees the image turned,
mirrored or transposed sees the pupil turned the same way: a Fourier transform commutes with an orthogonal
map. lowfc therefore models the optics in the camera frame, where the frames need no resampling:

* camera: c = T p with T = R(camera_rotation_deg) F, where F applies, in this order, camera_transpose
  (x <-> y), camera_flip_x (x -> -x) and camera_flip_y (y -> -y), and R turns counter-clockwise (from +x
  towards +y). The camera-frame pupil is P'(c) = P(T^-1 c);
* DM: mode k of the DM, as commanded, is s Z_k(R(dm_rotation_deg)^-1 p) in the pupil frame (its modes
  turned by dm_rotation_deg, its stroke s = dm_actuation_scale times the nominal one), so s Z_k(A^-1 c)
  with A = T R(dm_rotation_deg) in the camera frame.

The estimators estimate the residual in the basis of the camera frame (the basis's modes on the camera
frame's pupil grid); a DM command ``u`` moves those coefficients by ``G u``, with G the projection of the
DM's modes, as the camera sees them, onto that basis (``dm_response_matrix``). A loop therefore gives its
estimators the DM change ``G du`` and corrects ``G^-1 e``. With the identity geometry G is the identity and
nothing is resampled.

The point reflection r -> -r commutes with every such map: a real-even pupil stays real-even, and F&F's
odd/even split holds in any geometry.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

__all__ = ["camera_matrix", "dm_matrix", "is_identity", "signed_permutation", "transformed_grid",
           "transform_array", "transform_generated", "dm_response_matrix", "MAX_DM_RESPONSE_CONDITION"]

#: A DM response matrix worse conditioned than this is refused: the DM's turned modes are not in the span of
#: the basis's modes (a rotation splits a cos/sin pair at the end of the basis) and G^-1 would amplify noise.
MAX_DM_RESPONSE_CONDITION = 20.0


def _rotation(deg: float) -> np.ndarray:
    t = np.deg2rad(float(deg))
    c, s = np.cos(t), np.sin(t)
    # exact at multiples of 90 degrees, so that those stay signed permutations
    c, s = (round(c) if abs(c - round(c)) < 1e-12 else c), (round(s) if abs(s - round(s)) < 1e-12 else s)
    return np.array([[c, -s], [s, c]], dtype=np.float64)


def camera_matrix(geometry) -> np.ndarray:
    """T (2 x 2): pupil-frame coordinates (x, y) -> camera-frame coordinates, of a ``GeometryConfig``."""
    f = np.eye(2)
    if geometry.camera_transpose:
        f = np.array([[0.0, 1.0], [1.0, 0.0]]) @ f
    if geometry.camera_flip_x:
        f = np.diag([-1.0, 1.0]) @ f
    if geometry.camera_flip_y:
        f = np.diag([1.0, -1.0]) @ f
    return _rotation(geometry.camera_rotation_deg) @ f


def dm_matrix(geometry) -> np.ndarray:
    """A = T R(dm_rotation_deg): the DM's own coordinates -> camera-frame coordinates."""
    return camera_matrix(geometry) @ _rotation(geometry.dm_rotation_deg)


def is_identity(m: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(m), np.eye(2)))


def signed_permutation(m: np.ndarray) -> bool:
    """True for a flip, a transpose or a turn by a multiple of 90 degrees: a map of the grid onto itself."""
    m = np.asarray(m)
    return bool(np.all(np.isin(m, (-1.0, 0.0, 1.0))) and np.all(np.abs(m).sum(axis=0) == 1))


def transformed_grid(grid, m: np.ndarray):
    """The points m^-1 c of a grid's points c, as a grid (a function f sampled on it is f(m^-1 c) on ``grid``)."""
    from hcipy import CartesianGrid, UnstructuredCoords

    inv = np.linalg.inv(np.asarray(m, dtype=np.float64))
    x, y = np.asarray(grid.x, dtype=np.float64), np.asarray(grid.y, dtype=np.float64)
    return CartesianGrid(UnstructuredCoords([inv[0, 0] * x + inv[0, 1] * y, inv[1, 0] * x + inv[1, 1] * y]))


def _index_coords(n: int, m: np.ndarray, sub: int = 1) -> np.ndarray:
    """Array (row, col) indices of the points m^-1 c, for the ``n * sub`` sub-pixel centres c of an n x n
    grid spanning [-1/2, 1/2] (indices of that same n x n grid)."""
    k = (np.arange(n * sub) + 0.5) / sub - 0.5 - (n - 1) / 2  # sub-pixel centres, in pixels from the centre
    yy, xx = np.meshgrid(k, k, indexing="ij")
    inv = np.linalg.inv(np.asarray(m, dtype=np.float64))
    px, py = inv[0, 0] * xx + inv[0, 1] * yy, inv[1, 0] * xx + inv[1, 1] * yy
    return np.array([py + (n - 1) / 2, px + (n - 1) / 2])


def transform_array(a: np.ndarray, m: np.ndarray, order: int = 1) -> np.ndarray:
    """An n x n (or (k, n, n)) pupil-plane map f turned into f(m^-1 c): exact for a signed permutation, else
    interpolated (spline ``order``), zero outside the map."""
    a = np.asarray(a, dtype=np.float64)
    if is_identity(m):
        return a.copy()
    n = a.shape[-1]
    coords = _index_coords(n, m)
    if signed_permutation(m):
        rows, cols = np.rint(coords).astype(int)
        return a[..., rows, cols]
    if a.ndim == 2:
        return map_coordinates(a, coords, order=order, cval=0.0)
    return np.array([map_coordinates(x, coords, order=order, cval=0.0) for x in a])


def transform_generated(evaluate, num_px: int, supersampling: int, m: np.ndarray) -> np.ndarray:
    """A transmission generated on a pupil grid, turned by m, flattened like hcipy fields.

    ``evaluate(num_px, supersampling)`` returns the transmission (num_px**2,) on the grid of num_px across D
    averaged over supersampling**2 sub-pixels. A signed permutation maps that array exactly; another map
    samples a finer rendering (num_px * supersampling across, itself averaged over 2 x 2) bilinearly at the
    turned sub-pixel centres and averages them, which keeps the edges' grey levels.
    """
    if signed_permutation(m):
        base = np.asarray(evaluate(num_px, supersampling), dtype=np.float64).reshape(num_px, num_px)
        return transform_array(base, m).ravel()
    s = max(int(supersampling), 2)
    fine = np.asarray(evaluate(num_px * s, 2), dtype=np.float64).reshape(num_px * s, num_px * s)
    coords = _index_coords(num_px, m, sub=s) * s + (s - 1) / 2  # indices of the fine grid
    sampled = map_coordinates(fine, coords, order=1, cval=0.0)
    return np.clip(sampled.reshape(num_px, s, num_px, s).mean(axis=(1, 3)), 0.0, 1.0).ravel()


def dm_response_matrix(modes: np.ndarray, dm_modes: np.ndarray, inside: np.ndarray, scale: float = 1.0
                       ) -> np.ndarray:
    """G (modes x modes): the basis's coefficients that a unit command of each DM mode makes, the DM's modes
    ``dm_modes`` (as the camera sees them, on the same grid) projected on the basis ``modes`` over the pupil
    disk ``inside`` (where both are orthonormal), times the actuation ``scale``. A ValueError where G is too
    ill-conditioned to invert."""
    a = np.asarray(modes, dtype=np.float64)[:, inside]
    b = np.asarray(dm_modes, dtype=np.float64)[:, inside]
    g = np.linalg.lstsq(a.T, b.T, rcond=None)[0] * float(scale)
    cond = float(np.linalg.cond(g))
    if not np.isfinite(cond) or cond > MAX_DM_RESPONSE_CONDITION:
        raise ValueError(f"the DM's modes, turned by the geometry, are not spanned by the {len(a)} modes of the "
                         f"basis (the response matrix's condition number is {cond:.3g}, the limit "
                         f"{MAX_DM_RESPONSE_CONDITION:g}): correct a complete set of modes (Zernike radial orders, "
                         "disk-harmonic cos/sin pairs), or a geometry that keeps them")
    return g
