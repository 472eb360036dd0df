"""hcipy reference propagation, one wavefront at a time.

This is the optical reference the batched propagator is checked against, and the
one-at-a-time baseline of ``lowfc bench propagate``. It uses hcipy's own optical elements
(``LyotCoronagraph``, ``VortexCoronagraph``, ``VectorVortexCoronagraph``,
``FraunhoferPropagator``) and nothing of lowfc's propagator.
"""

from __future__ import annotations

import numpy as np
from hcipy import (
    Apodizer,
    Field,
    FraunhoferPropagator,
    LyotCoronagraph,
    VectorVortexCoronagraph,
    VortexCoronagraph,
    Wavefront,
    evaluate_supersampled,
    make_circular_aperture,
)

from .grids import make_mask_grid
from .system import OpticalSystem, bin_pixels

__all__ = ["HcipyReference", "make_lyot_mask_transmission", "vvc_retardance"]


def make_lyot_mask_transmission(fpm_radius_lod: float, px_per_lod: float):
    """Focal-plane mask transmission of a classical Lyot spot (0 on the spot, 1 elsewhere)."""
    grid = make_mask_grid(fpm_radius_lod, px_per_lod)
    spot = evaluate_supersampled(make_circular_aperture(2 * fpm_radius_lod), grid, 4)
    return Field(1.0 - np.asarray(spot), grid)


def vvc_retardance(leakage: float) -> float:
    """Retardance (rad) of a vector vortex plate that leaves ``leakage`` of the light unconverted."""
    return float(2 * np.arccos(np.sqrt(leakage)))


class HcipyReference:
    """Propagates pupil phases through an ``OpticalSystem`` with hcipy, one at a time."""

    def __init__(self, system: OpticalSystem):
        self.system = system
        grid = system.pupil_grid
        self._pupil_field = system.pupil_field
        self._lyot_stop = None if system.lyot_stop is None else Apodizer(Field(system.lyot_stop, grid))
        self._to_camera = FraunhoferPropagator(grid, system.detector_grid)  # native pixels, binned in image()
        kind = system.coronagraph
        if kind == "lyot":
            mask = make_lyot_mask_transmission(system.fpm_radius_lod, system.fpm_px_per_lod)
            self._coronagraph = LyotCoronagraph(grid, mask, focal_plane_mask_grid=mask.grid)
        elif kind == "vortex":
            self._coronagraph = VortexCoronagraph(grid, system.charge, q=system.vortex_q,
                                                  scaling_factor=system.vortex_scaling_factor,
                                                  window_size=system.vortex_window_size)
        elif kind == "vector-vortex":
            self._coronagraph = VectorVortexCoronagraph(system.charge, phase_retardation=vvc_retardance(system.vvc_leakage),
                                                        q=system.vortex_q, scaling_factor=system.vortex_scaling_factor,
                                                        window_size=system.vortex_window_size)
        else:
            self._coronagraph = None

    def image(self, phase_rad: np.ndarray, coronagraph: bool = True) -> np.ndarray:
        """Camera image (pixel power, fraction of the pupil power) for a pupil phase.

        Parameters
        ----------
        phase_rad : ndarray, (num_pupil_px**2,)
            Pupil phase in radians at lambda_0 (an achromatic path difference).
        coronagraph : bool
            False propagates without the focal-plane mask (the unocculted PSF), keeping
            the Lyot stop.
        """
        s = self.system
        out = np.zeros(s.detector_grid.size)
        grid = s.pupil_grid
        for wl, w in zip(s.wavelengths, s.weights):
            field = Field(self._pupil_field * np.exp(1j * np.asarray(phase_rad) / wl), grid)
            if self._coronagraph is not None and coronagraph and s.coronagraph == "vector-vortex":
                wf = Wavefront(field, wl, input_stokes_vector=[1, 0, 0, 0])
            else:
                wf = Wavefront(field, wl)
            if coronagraph and self._coronagraph is not None:
                wf = self._coronagraph.forward(wf)
            if self._lyot_stop is not None:
                wf = self._lyot_stop.forward(wf)
            focal = self._to_camera.forward(wf)
            out += w * np.asarray(focal.power)
        return bin_pixels(out.reshape(s.detector_shape), s.binning)
