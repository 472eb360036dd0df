"""The optical system: everything a propagator needs, as plain arrays.

``OpticalSystem`` is the one description that both propagators read: the hcipy reference
(``lowfc.optics.reference``, one wavefront at a time) and the batched torch propagator
(``lowfc.optics.propagator``). Build it from an instrument configuration with
``lowfc.optics.presets.build_optical_system``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["OpticalSystem", "CORONAGRAPH_KINDS", "PHASE_MASKS", "band_wavelengths", "default_vortex_q", "bin_pixels"]

CORONAGRAPH_KINDS = ("none", "lyot", "vortex", "vector-vortex")
PHASE_MASKS = ("vortex", "vector-vortex")  # not real-even: no F&F or 2F2F behind them


def band_wavelengths(bandwidth_fraction: float, num_wavelengths: int) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths lambda/lambda_0 spread evenly over a flat band, and their weights (sum 1)."""
    if num_wavelengths < 1:
        raise ValueError(f"num_wavelengths must be at least 1, got {num_wavelengths}")
    if not 0 <= bandwidth_fraction < 1:
        raise ValueError(f"bandwidth_fraction must be in [0, 1), got {bandwidth_fraction}")
    if num_wavelengths == 1 or bandwidth_fraction == 0:
        return np.ones(1), np.ones(1)
    s = 1 + bandwidth_fraction * (np.arange(num_wavelengths) / (num_wavelengths - 1) - 0.5)
    return s, np.full(num_wavelengths, 1.0 / num_wavelengths)


def bin_pixels(power, binning: int):
    """Sums ``binning`` x ``binning`` blocks of the last two axes (numpy or torch): the read-out pixels of a
    binned camera from its native pixels' power."""
    if binning == 1:
        return power
    *lead, ny, nx = power.shape
    return power.reshape(*lead, ny // binning, binning, nx // binning, binning).sum((-3, -1))


def default_vortex_q(charge: int, vector: bool = False) -> int:
    """Finest sampling (px per lambda/D) of hcipy's multi-scale vortex.

    Charges not divisible by four need far less sampling than those that are (hcipy's
    documentation); 32 and 256 null a flat wavefront to < 1e-6 of the unocculted peak
    (``tests/optics/test_coronagraphs.py``). hcipy's vector vortex also carries the leaked,
    unconverted light through its multi-scale levels, whose discretisation error at q = 32
    is about 1e-3 of the leaked light; q = 128 brings it below 1e-4.
    """
    if charge % 4 == 0:
        return 256
    return 128 if vector else 32


@dataclass(frozen=True, eq=False)
class OpticalSystem:
    """Arrays and grids of one instrument configuration.

    Attributes
    ----------
    pupil_grid : hcipy.Grid
        Pupil grid, units of D.
    pupil : ndarray, (num_pupil_px**2,)
        Pupil transmission.
    camera_grid : hcipy.Grid
        Science-camera (read-out) pixel centres, units of lambda_0/D.
    wavelengths : ndarray
        lambda / lambda_0 of each monochromatic component.
    weights : ndarray
        Spectral weight of each component (sum 1).
    coronagraph : str
        One of ``CORONAGRAPH_KINDS``.
    fpm_radius_lod : float or None
        Classical Lyot spot radius in lambda_0/D.
    charge : int
        Vortex charge (vortex and vector vortex).
    vvc_leakage : float
        Fraction of the light a vector vortex leaves unconverted (retardance error).
    lyot_stop : ndarray or None
        Lyot-stop transmission on the pupil grid.
    vortex_q, vortex_scaling_factor, vortex_window_size :
        hcipy multi-scale vortex parameters.
    fpm_px_per_lod : float
        Sampling of the Lyot focal-plane mask grid.
    binning : int
        Native detector pixels per side summed into one read-out pixel. The optics are propagated to the
        native pixels (``detector_grid``) and their power summed (``bin_pixels``), as a camera bins charge.
    """

    pupil_grid: object
    pupil: np.ndarray
    camera_grid: object
    wavelengths: np.ndarray
    weights: np.ndarray
    coronagraph: str = "none"
    fpm_radius_lod: float | None = None
    charge: int = 2
    vvc_leakage: float = 0.0
    lyot_stop: np.ndarray | None = None
    vortex_q: int | None = None
    vortex_scaling_factor: int = 4
    vortex_window_size: int = 32
    fpm_px_per_lod: float = 16.0
    binning: int = 1
    camera_shape: tuple[int, int] = field(init=False)
    detector_grid: object = field(init=False)

    def __post_init__(self):
        if self.coronagraph not in CORONAGRAPH_KINDS:
            raise ValueError(f"unknown coronagraph {self.coronagraph!r}; expected one of {CORONAGRAPH_KINDS}")
        if self.coronagraph == "lyot" and not (self.fpm_radius_lod and self.fpm_radius_lod > 0):
            raise ValueError("a classical Lyot coronagraph needs a positive fpm_radius_lod")
        if not 0 <= self.vvc_leakage < 1:
            raise ValueError(f"vvc_leakage must be in [0, 1), got {self.vvc_leakage}")
        object.__setattr__(self, "camera_shape", tuple(int(n) for n in self.camera_grid.shape))
        b = int(self.binning)
        if b < 1:
            raise ValueError(f"binning must be a positive integer, got {self.binning}")
        if b == 1:
            native = self.camera_grid
        else:  # the same field of view, b times finer: the native pixels, centred alike (flip-symmetric)
            from .grids import make_camera_grid
            ny, nx = self.camera_shape
            native = make_camera_grid(nx * b, b / float(self.camera_grid.delta[0]))
        object.__setattr__(self, "detector_grid", native)
        if self.vortex_q is None:
            object.__setattr__(self, "vortex_q", default_vortex_q(self.charge, self.coronagraph == "vector-vortex"))

    @property
    def detector_shape(self) -> tuple[int, int]:
        """The native pixels' frame shape (``camera_shape`` times ``binning``)."""
        return tuple(int(n) for n in self.detector_grid.shape)

    @property
    def num_pupil_px(self) -> int:
        return int(self.pupil_grid.shape[0])

    @property
    def pupil_field(self) -> np.ndarray:
        """Pupil amplitude normalised so that the pupil carries a power of 1."""
        dA = float(np.prod(self.pupil_grid.delta))
        return self.pupil / np.sqrt(np.sum(self.pupil**2) * dA)

