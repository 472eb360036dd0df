"""Linear field models of the instrument, precomputed once for the sequential estimators.

Around a flat wavefront the camera field is E(c) = x + R c to first order in the modal
coefficients c (rad). For a real-even pupil, mask and stop on a flip-symmetric grid, x is
real-even and R has a structure the estimators exploit: an odd mode's response is real-odd
(y_k), an even mode's imaginary-even (i v_k). Two ways to get R for a coronagraph:

* ``exact``: R_k = d E / d c_k, the field of the pupil field i A Z_k through the focal-plane
  mask, the Lyot stop and the camera; the true linearisation of the coronagraph.
* ``literal``: the paper's substitution A -> X = M F^-1{C F{A}}: R_k = i F{X Z_k}, the field of
  the *coronagraphic* pupil-plane field modulated by the mode. It is what the 2F2F equations
  say, and only an approximation of the coronagraph's response.

Without a coronagraph both are the F&F model (X = A, R_k = i F{A Z_k}).

A binned camera sums the power of b x b native pixels, which no single field per read-out pixel
describes exactly. The model keeps one (the estimators' algebra is per pixel) chosen so that the
binned image is right to first order: x_b^2 = sum_s x_s^2 and x_b R_b = sum_s x_s R_s over the
native pixels s of each read-out pixel (x_b takes the sign of sum_s x_s), which leaves only the
quadratic term |R c|^2 approximate (Cauchy-Schwarz: never above the true sum_s |R_s c|^2).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import registry
from ..optics.grids import flip_index
from ..optics.propagator import BatchedPropagator
from ..optics.system import PHASE_MASKS, bin_pixels

__all__ = ["LinearFieldModel", "build_linear_model", "MODEL_VARIANTS"]

MODEL_VARIANTS = ("exact", "literal")


@dataclass(frozen=True, eq=False)
class LinearFieldModel:
    """x, R and their even/odd structure on the camera pixels (flattened, C order).

    Attributes
    ----------
    shape : (ny, nx)
    x : (n_pix,) real reference field (its square is the unaberrated image, pixel power)
    R : (n_pix, n_modes) complex field responses per rad
    odd : (n_modes,) bool, True for modes odd under r -> -r
    flip : (n_pix,) index of each pixel's point reflection
    variant : 'exact' or 'literal'
    first_noll : Noll index of the first mode
    """

    shape: tuple[int, int]
    x: np.ndarray
    R: np.ndarray
    odd: np.ndarray
    flip: np.ndarray
    variant: str
    first_noll: int = 2

    @property
    def num_modes(self) -> int:
        return int(self.R.shape[1])

    @property
    def y(self) -> np.ndarray:
        """Real parts of the responses (the odd modes' y_k)."""
        return self.R.real

    @property
    def v(self) -> np.ndarray:
        """Imaginary parts of the responses (the even modes' v_k)."""
        return self.R.imag


def build_linear_model(instrument, variant: str = "exact") -> LinearFieldModel:
    """Linear field model of an Instrument at lambda_0 (monochromatic)."""
    if variant not in MODEL_VARIANTS:
        raise ValueError(f"unknown model variant {variant!r}; expected one of {MODEL_VARIANTS}")
    system = instrument.system
    if system.coronagraph in PHASE_MASKS:
        raise ValueError(f"F&F and 2F2F need a real-even (amplitude) coronagraph; {system.coronagraph!r} is a phase "
                         f"mask: use {registry.suggest(system.coronagraph)}")
    mono = replace(system, wavelengths=np.ones(1), weights=np.ones(1))
    prop = BatchedPropagator(mono)
    a = mono.pupil_field.astype(np.complex128)
    modes = instrument.modes
    if variant == "exact" or system.coronagraph == "none":
        x = prop.fields(a[None]).numpy()[0]
        resp = prop.fields(1j * a[None] * modes).numpy()
    else:
        lyot = prop.lyot_fields(a[None]).numpy()[0].ravel()  # X before the stop (fields() applies it)
        x = prop.fields(lyot[None], coronagraph=False).numpy()[0]
        resp = prop.fields(1j * lyot[None] * modes, coronagraph=False).numpy()
    shape = system.camera_shape
    odd = np.asarray(instrument.mode_parity) == "odd"
    xr, sym = _symmetric(x, resp.reshape(len(modes), -1).T, odd, flip_index(system.detector_shape))
    if system.binning > 1:  # symmetric on the native pixels first: a read-out pixel and its flip agree exactly
        nat = system.detector_shape
        xb, rb = _binned_fields(xr.reshape(nat), sym.T.reshape(len(modes), *nat), system.binning)
        xr, sym = _symmetric(xb, rb.reshape(len(modes), -1).T, odd, flip_index(shape))
    return LinearFieldModel(shape=shape, x=xr, R=sym, odd=odd, flip=flip_index(shape), variant=variant,
                            first_noll=instrument.first_noll)


def _symmetric(x: np.ndarray, R: np.ndarray, odd: np.ndarray, flip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x real-even and R's odd modes real-odd, its even ones imaginary-even, exactly: the symmetry that float32
    propagation leaves at the 1e-7 level imposed. x (pixels,) or an image, R (pixels, modes)."""
    xr = np.asarray(x).ravel().real.astype(np.float64)
    xr = 0.5 * (xr + xr[flip])
    R = np.asarray(R, dtype=np.complex128)
    sym = np.where(odd[None, :], 0.5 * (R.real - R.real[flip]), 0.0) + 1j * np.where(
        odd[None, :], 0.0, 0.5 * (R.imag + R.imag[flip]))
    return xr, sym


def _binned_fields(x: np.ndarray, resp: np.ndarray, binning: int) -> tuple[np.ndarray, np.ndarray]:
    """One field per read-out pixel from the native pixels' (module docstring): x (ny b, nx b) real, resp (modes,
    ny b, nx b) -> x_b (ny, nx), R_b (modes, ny, nx), first-order exact. The even modes enter an image through the
    quadratic term only, which this is not exact for: their responses on a binned camera are approximate."""
    xr = np.asarray(x).real
    power = bin_pixels(xr * xr, binning)
    sign = np.where(bin_pixels(xr, binning) < 0, -1.0, 1.0)
    xb = sign * np.sqrt(power)
    lin = bin_pixels(xr[None] * resp, binning)  # sum_s x_s R_s
    dark = power <= 1e-12 * power.max()  # no light to first order: what a uniform x gives, sum_s R_s / b
    safe = np.where(dark, 1.0, xb)
    rb = np.where(dark[None], bin_pixels(resp, binning) / binning, lin / safe[None])
    return xb, rb
