"""A night at the telescope, frame by frame: the nominal instrument under its ``conditions``.

AO residual screens (replayed from a library: ``lowfc.files.screen_library``, given as an object with
``bind(pupil)`` and ``exposure(i)``), a static NCPA over the corrected modes and beyond them, a
random-walk drift of the NCPA in the corrected modes on the wall clock (``frame_period_s`` a frame),
pointing jitter drawn per rendered AO sample, the band at several wavelengths, a Lyot stop shifted in a
way the estimators are not told, and photon and read noise at the night's flux. A frame is the mean of
the images of its exposure's rendered AO samples, then read by the detector. Pure computation: the
campaign (``lowfc evaluate night``) and the simulator (``lowfc sim``) both use it.
"""

from __future__ import annotations

import numpy as np
import torch

from .instrument import Instrument
from .presets import InstrumentConfig
from .zernike import make_zernike_modes

__all__ = ["NightWorld"]


class NightWorld:
    """A nominal instrument under its conditions, frame by frame (pure computation; the screens are given).

    ``phases(i)``: (true low-order coefficients over the corrected modes, the rest of the pupil phase of each
    rendered AO sample (samples, pupil samples), rad at lambda_0). Frame i is a function of (seed, i) and the
    drift so far: a night resumes from (i, drift).
    """

    def __init__(self, config: InstrumentConfig, screens=None, seed: int = 0):
        if config.conditions is None:
            raise ValueError(f"instrument {config.name!r} has no conditions: use a night preset (keck-l-night, "
                             "keck-k-night, scexao-night) or give conditions")
        g = config.geometry
        if g.dm_rotation_deg != 0 or g.dm_actuation_scale != 1:
            raise ValueError("a night commands the DM's modes directly: geometry.dm_rotation_deg and "
                             "geometry.dm_actuation_scale do not apply to it; leave them out (the camera's geometry "
                             "applies)")
        self.config, self.conditions, self.seed = config, config.conditions, int(seed)
        self.nominal = Instrument(config.nominal(), seed=seed)  # what the estimators model
        self.truth = Instrument(config.observed(), seed=seed)  # what renders the frames
        c, t = self.conditions, self.truth
        if c.ao is not None and screens is None:
            raise ValueError("conditions.ao is set: give the night a screen library (lowfc data screens)")
        if c.ao is None and screens is not None:
            raise ValueError("this night has no AO residuals (conditions.ao is None): it takes no screens")
        self.screens = None if screens is None else screens.bind(t.system.pupil)
        n = t.num_modes
        rng = np.random.default_rng([self.seed, 5])
        self.static_rad = t.random_aberration(c.ncpa_rms_rad, rng) if c.ncpa_rms_rad > 0 else np.zeros(n)
        self.beyond_phase = np.zeros(t.system.pupil_grid.size)
        if c.ncpa_beyond_rms_rad > 0 and c.ncpa_beyond_modes > 0:
            first = t.first_noll + n
            modes = make_zernike_modes(c.ncpa_beyond_modes, t.system.pupil_grid, first)
            b = np.random.default_rng([self.seed, 6]).normal(size=len(modes))
            self.beyond_phase = (b * c.ncpa_beyond_rms_rad / np.linalg.norm(b)) @ modes
        self.drift_step_rad = c.drift_rad_per_min * np.sqrt(c.frame_period_s / 60.0) / np.sqrt(n)  # per mode
        grid = t.system.pupil_grid
        self._x, self._y = np.asarray(grid.x), np.asarray(grid.y)
        self._to_rad = 2 * np.pi / (1e3 * config.wavelength_um)  # nm of OPD -> rad at lambda_0
        self.samples = 1 if c.ao is None else c.ao.samples_per_exposure
        # the least-squares projection of a pupil phase on the corrected modes, over the pupil's transmission
        m, p = t.modes, np.asarray(t.system.pupil, dtype=np.float64)
        self._projector = np.linalg.solve((m * p) @ m.T, m * p)
        self.drift_rad = np.zeros(n)

    def advance_drift(self, i: int) -> None:
        """The drift's step into frame i (frame 0 starts at zero)."""
        if i > 0 and self.drift_step_rad > 0:
            self.drift_rad = self.drift_rad + np.random.default_rng([self.seed, 7, i]).normal(
                0.0, self.drift_step_rad, self.truth.num_modes)

    def low_order_rad(self) -> np.ndarray:
        """The true low-order NCPA of the current frame: static + drift, over the corrected modes."""
        return self.static_rad + self.drift_rad

    def other_phase(self, i: int) -> np.ndarray:
        """(samples, pupil samples) rad: the higher-order NCPA, the AO residual and the jitter of frame i."""
        k = self.samples
        out = np.repeat(self.beyond_phase[None, :], k, axis=0)
        if self.screens is not None:
            out = out + self._to_rad * self.screens.exposure(i).astype(np.float64)
        if self.conditions.jitter_lod_rms > 0:  # a tilt of j lambda_0/D: phase 2 pi j x / D
            j = np.random.default_rng([self.seed, 8, i]).normal(0.0, self.conditions.jitter_lod_rms, (k, 2))
            out = out + 2 * np.pi * (j[:, :1] * self._x[None, :] + j[:, 1:] * self._y[None, :])
        return out

    def low_order_of(self, other: np.ndarray) -> np.ndarray:
        """The corrected-mode coefficients of the exposure's mean other phase (the AO residual's and the jitter's
        low-order part: what a loop sees beside the NCPA and cannot tell from it)."""
        return self._projector @ np.asarray(other, dtype=np.float64).mean(axis=0)

    def images(self, low_order_rad: np.ndarray, other: np.ndarray) -> np.ndarray:
        """Noise-free frames (rows, ny, nx) of rows of corrected-mode coefficients (rows, modes) seen through the
        other phase (samples, pupil samples): the mean over the samples."""
        t = self.truth
        r, k = len(low_order_rad), len(other)
        ph = (torch.as_tensor(np.asarray(low_order_rad), dtype=torch.float32) @ t._modes_t)[:, None, :]
        ph = (ph + torch.as_tensor(other, dtype=torch.float32)[None]).reshape(r * k, -1)
        img = t.propagator.images(ph).numpy().astype(np.float64)
        return img.reshape(r, k, *t.frame_shape).mean(axis=1)

    def read(self, image: np.ndarray, i: int) -> np.ndarray:
        """Frame i's detector read (camera ADU) of a noise-free image: the same noise draws for every row."""
        det = self.truth.detector
        det.rng = np.random.default_rng([self.seed, 9, i])
        return det.expose(image)
