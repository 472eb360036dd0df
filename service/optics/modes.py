"""The DM's modal bases: Zernike modes (Noll order), disk harmonics, and a user's.

Both are orthonormalised on the sampled unit disk of the pupil grid (rms phase over the pupil,
rad, equals the norm of the coefficients), in their order, without piston (which no focal-plane
sensor sees: Zernike modes start at tip, disk harmonics have their mean over the pupil removed).
Disk harmonics (hcipy's, Dirichlet, in the order of their eigenvalues, the first the piston-like
J0 mode) may be defined over a disk larger than the pupil (``diameter``, in units of D): the Keck focal-plane wavefront-sensing runs
(mb2448/FPWFSC) use 35 of them over the 11.3 m of their pupil grid for a 10.9 m aperture.

A user basis is a cube of pupil maps on the instrument's pupil grid (``lowfc.files`` reads it), each
mode with its piston removed and orthonormalised in the cube's order like the others; it exists on
that grid only (no ``evaluate_on``).

``mode_parity`` says which modes are odd and which even under the point reflection r -> -r (what
F&F's odd/even split needs), from the modes themselves, for any basis.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .zernike import make_zernike_modes

__all__ = ["BASES", "basis_name", "make_modes", "mode_parity"]

BASES = ("zernike", "disk-harmonics", "user")


def basis_name(dm) -> str:
    """The basis's name on the wire, in files and in documents: 'zernike-noll' or 'disk-harmonics'."""
    return "zernike-noll" if dm.basis == "zernike" else dm.basis


def _disk_harmonics(grid, num_modes: int, diameter: float) -> np.ndarray:
    """hcipy's disk harmonics (its orders and angles, Dirichlet) as functions, without hcipy's per-grid
    normalisation (a sum over that grid's pixels), so that two grids sample the same functions."""
    from scipy.special import jv

    x, y = np.asarray(grid.x, dtype=np.float64), np.asarray(grid.y, dtype=np.float64)
    r, theta = 2 * np.hypot(x, y) / diameter, np.arctan2(y, x)
    out = []
    for m, zero in _disk_harmonic_orders(num_modes):
        z = jv(abs(m), zero * r) * (np.sin(abs(m) * theta) if m < 0 else np.cos(m * theta))
        out.append(np.where(r <= 1.0, z, 0.0))
    return np.array(out)


@lru_cache(maxsize=8)
def _disk_harmonic_orders(num_modes: int) -> tuple[tuple[int, float], ...]:
    """(azimuthal order m, the Bessel zero of its radial order) of hcipy's first disk harmonics."""
    from hcipy.mode_basis.disk_harmonic import get_disk_harmonic_orders_sorted
    from scipy.special import jn_zeros

    return tuple((int(m), float(jn_zeros(abs(m), n)[-1]))
                 for n, m in get_disk_harmonic_orders_sorted(num_modes, "dirichlet"))


def make_modes(dm, pupil_grid, evaluate_on=None, user_modes: np.ndarray | None = None) -> np.ndarray:
    """The modes of a ``DMConfig`` (basis, num_modes, first_noll, basis_diameter) on ``pupil_grid``
    (units of D), shape (num_modes, pixels); ``evaluate_on``: the same modes (this grid's
    normalisation) on another grid; ``user_modes``: a user basis's cube (modes, n, n) on the grid."""
    if dm.basis == "zernike":
        return make_zernike_modes(dm.num_modes, pupil_grid, dm.first_noll, evaluate_on=evaluate_on)
    inside = np.hypot(np.asarray(pupil_grid.x), np.asarray(pupil_grid.y)) <= 0.5
    if dm.basis == "user":
        if user_modes is None:
            raise ValueError(f"a user basis ({dm.basis_path}): pass its cube as user_modes "
                             "(lowfc.files.read_basis_file reads it)")
        if evaluate_on is not None:
            raise ValueError("a user basis is sampled on the pupil grid only: it cannot be evaluated on another")
        cube = np.asarray(user_modes, dtype=np.float64)
        shape = tuple(pupil_grid.shape)
        if cube.ndim != 3 or cube.shape[1:] != shape or len(cube) < dm.num_modes:
            raise ValueError(f"a user basis must be a cube of at least dm.num_modes = {dm.num_modes} maps of the "
                             f"pupil grid's {shape[0]} x {shape[1]} px, got shape {cube.shape}")
        modes = cube[:dm.num_modes].reshape(dm.num_modes, -1)
        modes = modes - modes[:, inside].mean(axis=1, keepdims=True)
        sampled = modes[:, inside]
        gram = sampled @ sampled.T / inside.sum()
        try:
            return np.linalg.solve(np.linalg.cholesky(gram), modes)
        except np.linalg.LinAlgError:
            raise ValueError("a user basis's maps are not independent over the pupil (piston removed)") from None
    if dm.basis != "disk-harmonics":
        raise ValueError(f"unknown modal basis {dm.basis!r}; choose from {', '.join(BASES)}")
    modes = _disk_harmonics(pupil_grid, dm.num_modes, dm.basis_diameter)
    piston = modes[:, inside].mean(axis=1, keepdims=True)  # unseen by any focal-plane sensor: taken out
    sampled = modes[:, inside] - piston
    chol = np.linalg.cholesky(sampled @ sampled.T / inside.sum())
    if evaluate_on is None:
        return np.linalg.solve(chol, modes - piston)
    return np.linalg.solve(chol, _disk_harmonics(evaluate_on, dm.num_modes, dm.basis_diameter) - piston)


def mode_parity(modes: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """'odd' or 'even' per mode under r -> -r on an even, centred grid of ``shape``; a mode that is
    neither (a user basis that mixes them) is a ValueError."""
    m = np.asarray(modes, dtype=np.float64).reshape(len(modes), *shape)
    turned = m[:, ::-1, ::-1]
    out = []
    for k, (a, b) in enumerate(zip(m, turned)):
        norm = float(np.sum(a * a))
        c = float(np.sum(a * b)) / norm if norm > 0 else 1.0
        if abs(abs(c) - 1.0) > 1e-6:
            raise ValueError(f"mode {k} is neither odd nor even under a half turn (overlap {c:+.3f}): F&F's "
                             "odd/even split needs modes of one parity each")
        out.append("even" if c > 0 else "odd")
    return np.array(out)
