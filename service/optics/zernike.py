"""Zernike modes in Noll order, orthonormal (1 rad rms each) on the circular pupil of diameter D.

Coefficients everywhere in lowfc are radians rms of wavefront phase at the reference
wavelength lambda_0, one per mode, starting at Noll index ``first_noll`` (2, tip, by
default). Because the modes are orthonormal on the circle, the rms of a modal phase over
the circle is the Euclidean norm of its coefficient vector: ``modal_rms_rad``.
"""

from __future__ import annotations

import numpy as np
from hcipy import make_zernike_basis

__all__ = ["MIN_MODES", "MAX_MODES", "make_zernike_modes", "noll_to_nm", "modal_rms_rad", "noll_parity"]

MIN_MODES = 10
MAX_MODES = 35


def noll_to_nm(noll_index: int) -> tuple[int, int]:
    """Radial order n and signed azimuthal order m of a Noll index (Noll 1976)."""
    if noll_index < 1:
        raise ValueError(f"Noll indices start at 1, got {noll_index}")
    n = 0
    j = noll_index
    while j > n + 1:
        n += 1
        j -= n
    # j is now the position within radial order n (1-based)
    ms = [m for m in range(-n, n + 1, 2)]
    abs_ms = sorted({abs(m) for m in ms})
    # Noll ordering: within order n, |m| increases; for m != 0 even j -> cos (m>0), odd j -> sin (m<0)
    candidates = []
    for am in abs_ms:
        if am == 0:
            candidates.append(0)
        else:
            candidates.extend([am, -am])
    m_abs = abs(candidates[j - 1])
    if m_abs == 0:
        return n, 0
    return n, (m_abs if noll_index % 2 == 0 else -m_abs)


def noll_parity(noll_index: int) -> str:
    """'even' or 'odd' under the point reflection r -> -r (parity of the radial order)."""
    n, _ = noll_to_nm(noll_index)
    return "even" if n % 2 == 0 else "odd"


def make_zernike_modes(num_modes: int, pupil_grid, first_noll: int = 2, evaluate_on=None) -> np.ndarray:
    """Zernike modes as an array of shape (num_modes, num_pupil_px**2).

    Parameters
    ----------
    num_modes : int
        Number of modes, 10 to 35 for a corrected set (any positive count is accepted here,
        the instrument configuration enforces the range).
    pupil_grid : hcipy.Grid
        Pupil grid in units of D.
    first_noll : int
        Noll index of the first mode (2: tip; piston is never corrected).
    evaluate_on : hcipy.Grid, optional
        Evaluate the modes, as normalised on ``pupil_grid``, on this grid instead, without the
        cut at the disk's edge (a coarser model grid that interpolates onto ``pupil_grid``).
    """
    if num_modes < 1:
        raise ValueError(f"num_modes must be positive, got {num_modes}")
    basis = make_zernike_basis(num_modes, 1.0, pupil_grid, starting_mode=first_noll)
    modes = np.array(basis.transformation_matrix.T, dtype=np.float64)
    # The analytic normalisation is exact on the continuous disk only; on a sampled disk the
    # norms are off by up to ~1 % at 256 px. Re-orthonormalise on the sampled disk in Noll
    # order (Gram-Schmidt via Cholesky), so that rms phase == norm of the coefficients exactly.
    inside = np.hypot(np.asarray(pupil_grid.x), np.asarray(pupil_grid.y)) <= 0.5
    sampled = modes[:, inside]
    gram = sampled @ sampled.T / inside.sum()
    chol = np.linalg.cholesky(gram)
    if evaluate_on is None:
        return np.linalg.solve(chol, modes)
    # The same modes (this grid's normalisation) on another grid, not cut at the disk's edge.
    other = make_zernike_basis(num_modes, 1.0, evaluate_on, starting_mode=first_noll, radial_cutoff=False)
    return np.linalg.solve(chol, np.array(other.transformation_matrix.T, dtype=np.float64))


def modal_rms_rad(coefficients) -> np.ndarray:
    """rms phase (rad) over the circular pupil of modal coefficients, along the last axis."""
    c = np.asarray(coefficients, dtype=np.float64)
    return np.sqrt(np.sum(c * c, axis=-1))
