"""Science-camera detector model: photon noise, read noise, background, saturation, ADC.

The input is the noise-free image in pixel power (fraction of the power entering the
pupil, as the propagators return it). The expected signal in electrons is
``photons_per_frame * pixel_power + background_e_per_px``; photon noise is Poisson on it,
read noise Gaussian (electrons rms), saturation clips at the full well, and the output is in
ADU (electrons / gain): rounded and clipped to [0, 65535] for a uint16 camera, as is for a
float32 one.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Detector"]

_UINT16_MAX = 65535


class Detector:
    """Turns noise-free images into camera frames.

    Parameters
    ----------
    photons_per_frame : float
        Photons entering the pupil during one exposure.
    photon_noise : bool
    read_noise_e, background_e_per_px : float
    full_well_e : float or None
    gain_e_per_adu : float
    dtype : {'uint16', 'float32'}
    rng : numpy.random.Generator
    """

    def __init__(self, photons_per_frame: float, *, photon_noise: bool = True, read_noise_e: float = 0.0,
                 background_e_per_px: float = 0.0, full_well_e: float | None = None, gain_e_per_adu: float = 1.0,
                 dtype: str = "float32", rng: np.random.Generator | None = None):
        if dtype not in ("uint16", "float32"):
            raise ValueError(f"camera dtype must be 'uint16' or 'float32', got {dtype!r}")
        self.photons_per_frame = float(photons_per_frame)
        self.photon_noise = bool(photon_noise)
        self.read_noise_e = float(read_noise_e)
        self.background_e_per_px = float(background_e_per_px)
        self.full_well_e = None if full_well_e is None else float(full_well_e)
        self.gain_e_per_adu = float(gain_e_per_adu)
        self.dtype = np.dtype(dtype)
        self.rng = rng if rng is not None else np.random.default_rng()

    @classmethod
    def from_config(cls, config, rng: np.random.Generator | None = None) -> "Detector":
        return cls(config.photons_per_frame, photon_noise=config.photon_noise, read_noise_e=config.read_noise_e,
                   background_e_per_px=config.background_e_per_px, full_well_e=config.full_well_e,
                   gain_e_per_adu=config.gain_e_per_adu, dtype=config.dtype, rng=rng)

    def expected_electrons(self, pixel_power: np.ndarray) -> np.ndarray:
        """Mean signal per pixel in electrons (no noise, no saturation)."""
        return self.photons_per_frame * np.asarray(pixel_power, dtype=np.float64) + self.background_e_per_px

    def expose(self, pixel_power: np.ndarray) -> np.ndarray:
        """One frame (ADU, in the camera dtype) from a noise-free image or a batch of them."""
        mean = self.expected_electrons(np.clip(pixel_power, 0.0, None))
        e = self.rng.poisson(mean).astype(np.float64) if self.photon_noise else mean
        if self.read_noise_e > 0:
            e = e + self.rng.normal(0.0, self.read_noise_e, size=e.shape)
        if self.full_well_e is not None:
            e = np.minimum(e, self.full_well_e)
        adu = e / self.gain_e_per_adu
        if self.dtype == np.uint16:
            return np.clip(np.rint(adu), 0, _UINT16_MAX).astype(np.uint16)
        return adu.astype(np.float32)

    def to_pixel_power(self, frame: np.ndarray) -> np.ndarray:
        """Invert the mean response: ADU frame -> estimated pixel power (background removed)."""
        e = np.asarray(frame, dtype=np.float64) * self.gain_e_per_adu
        return (e - self.background_e_per_px) / self.photons_per_frame
