"""The Instrument: optics, true aberration and DM state, returning camera frames.

This is the object the simulator client, the evaluation campaigns and the training-data
generator all use. It is pure computation: no clock, no network, no file I/O (a user pupil
arrives as an array, see ``lowfc.files.read_pupil_file``).

Sign convention: the residual phase is ``aberration + dm_command`` (both modal
coefficients in rad rms at lambda_0), so the perfect correction is ``-aberration``. With a geometry
(``lowfc.optics.geometry``) the optics are modelled in the camera frame and the residual is
``aberration + G dm_command``.
"""

from __future__ import annotations

import numpy as np
import torch

from .detector import Detector
from .dm import ModalDM, StrokeReport
from .grids import make_camera_grid, make_symmetric_pupil_grid
from .presets import InstrumentConfig
from .propagator import BatchedPropagator
from .pupils import make_lyot_stop, render_pupil
from .system import OpticalSystem, band_wavelengths
from .geometry import camera_matrix, dm_matrix, dm_response_matrix, is_identity, transform_array, \
    transform_generated, transformed_grid
from .modes import make_modes, mode_parity
from .zernike import modal_rms_rad

__all__ = ["Instrument", "build_optical_system"]


def build_optical_system(config: InstrumentConfig, user_pupil: np.ndarray | None = None) -> OpticalSystem:
    """Arrays and grids of an instrument configuration."""
    pg = make_symmetric_pupil_grid(config.pupil_px)
    p = config.pupil
    if p.kind == "user" and user_pupil is None:
        raise ValueError(f"instrument {config.name!r} has a user pupil ({p.path}); pass its array as user_pupil")
    t = camera_matrix(config.geometry)  # the pupil as the camera sees it (lowfc.optics.geometry)

    def evaluate(num_px: int, supersampling: int) -> np.ndarray:
        return render_pupil(p, num_px, supersampling, user_pupil)

    if is_identity(t):
        pupil = evaluate(config.pupil_px, p.supersampling)
    elif p.kind == "user":
        pupil = np.clip(transform_array(evaluate(config.pupil_px, p.supersampling).reshape(pg.shape), t), 0.0,
                        1.0).ravel()
    else:
        pupil = transform_generated(evaluate, config.pupil_px, p.supersampling, t)
    c = config.coronagraph
    # the stop's shift is the instrument's, in the pupil frame: turned into the camera's
    shift = t @ np.array([c.lyot_stop.shift_x_fraction, c.lyot_stop.shift_y_fraction])
    stop = make_lyot_stop(c.lyot_stop.kind, pg, pupil, outer_diameter_fraction=c.lyot_stop.outer_diameter_fraction,
                          inner_diameter_fraction=c.lyot_stop.inner_diameter_fraction,
                          shift_fraction=(float(shift[0]), float(shift[1])), exact=p.rendering == "exact")
    # a mirrored camera sees a scalar vortex of the opposite charge (a vector vortex has both)
    charge = -c.charge if c.kind == "vortex" and np.linalg.det(t) < 0 else c.charge
    wavelengths, weights = band_wavelengths(config.bandwidth_fraction, config.band.num_wavelengths)
    camera = make_camera_grid(config.detector.num_px, config.px_per_lod)
    return OpticalSystem(pupil_grid=pg, pupil=pupil, camera_grid=camera, wavelengths=wavelengths, weights=weights,
                         coronagraph=c.kind, fpm_radius_lod=config.fpm_radius_lod, charge=charge,
                         vvc_leakage=c.vvc_leakage, lyot_stop=stop, vortex_q=c.vortex_q,
                         binning=config.detector.binning if config.detector.binning_model == "sum" else 1)


def _dm_response(config: InstrumentConfig, pupil_grid, modes: np.ndarray) -> np.ndarray | None:
    """G of ``lowfc.optics.geometry`` for a configuration: the DM's modes turned by A = T R(dm_rotation)
    (sampled on the turned grid, or a user cube resampled) projected on the basis, times the actuation scale;
    None for the identity geometry."""
    g = config.geometry
    a = dm_matrix(g)
    if is_identity(a) and g.dm_actuation_scale == 1.0:
        return None
    if is_identity(a):
        return np.eye(len(modes)) * g.dm_actuation_scale
    if config.dm.basis == "user":  # sampled on the grid only: its modes resampled
        n = pupil_grid.shape[0]
        turned = transform_array(modes.reshape(len(modes), n, n), a, order=3).reshape(len(modes), -1)
    else:
        turned = make_modes(config.dm, pupil_grid, evaluate_on=transformed_grid(pupil_grid, a))
    inside = np.hypot(np.asarray(pupil_grid.x), np.asarray(pupil_grid.y)) <= 0.5
    return dm_response_matrix(modes, turned, inside, g.dm_actuation_scale)


class Instrument:
    """A simulated instrument that returns a science-camera frame for a DM command.

    Parameters
    ----------
    config : InstrumentConfig
    seed : int or None
        Seed of the detector noise.
    user_pupil : ndarray, optional
        Transmission map for a pupil of kind 'user'.
    user_modes : ndarray, optional
        The cube (modes, pupil_px, pupil_px) of a DM basis 'user'.
    chunk_fields : int
        Passed to the batched propagator.
    """

    def __init__(self, config: InstrumentConfig, *, seed: int | None = None, user_pupil: np.ndarray | None = None,
                 chunk_fields: int | None = None, user_modes: np.ndarray | None = None):
        self.config = config
        self.system = build_optical_system(config, user_pupil)
        self.modes = make_modes(config.dm, self.system.pupil_grid, user_modes=user_modes)
        self.mode_parity = mode_parity(self.modes, tuple(self.system.pupil_grid.shape))  # 'odd'/'even' per mode
        # G: the basis's coefficients (camera frame) a DM command makes; None for the identity geometry
        self.dm_response = _dm_response(config, self.system.pupil_grid, self.modes)
        self._modes_t = torch.as_tensor(self.modes, dtype=torch.float32)
        self.propagator = BatchedPropagator(self.system, chunk_fields=chunk_fields)
        self.dm = ModalDM(config.dm.num_modes, config.dm.stroke_limit_rad, config.dm.total_stroke_rad)
        self.detector = Detector.from_config(config.detector, rng=np.random.default_rng(seed))
        self.aberration_rad = np.zeros(self.num_modes)
        self.extra_phase_rad: np.ndarray | None = None
        self.dm_command_rad = np.zeros(self.num_modes)
        self.last_stroke_report = StrokeReport((), False)
        flat = np.zeros((1, self.num_modes))
        self.unocculted_peak = float(self.images(flat, coronagraph=False, include_extra=False)[0].max())

    # -- description ---------------------------------------------------------------------
    @property
    def num_modes(self) -> int:
        return int(self.config.dm.num_modes)

    @property
    def first_noll(self) -> int:
        return int(self.config.dm.first_noll)

    @property
    def frame_shape(self) -> tuple[int, int]:
        return self.system.camera_shape

    # -- state ---------------------------------------------------------------------------
    def set_aberration(self, coefficients_rad, extra_phase_rad: np.ndarray | None = None) -> None:
        """Set the true aberration: modal coefficients, plus an optional pupil phase outside them."""
        c = np.asarray(coefficients_rad, dtype=np.float64)
        if c.shape != (self.num_modes,):
            raise ValueError(f"an aberration has {self.num_modes} coefficients, got shape {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError(f"an aberration's coefficients must be finite, got {np.count_nonzero(~np.isfinite(c))} "
                             "NaN or infinite")
        if extra_phase_rad is not None:
            extra_phase_rad = np.asarray(extra_phase_rad, dtype=np.float64).ravel()
            if extra_phase_rad.size != self.system.pupil_grid.size:
                raise ValueError(f"extra_phase_rad must have {self.system.pupil_grid.size} pupil samples")
        self.aberration_rad = c
        self.extra_phase_rad = extra_phase_rad

    def apply_dm(self, command_rad) -> StrokeReport:
        """Set the DM to a command (clipped to its strokes); returns what the limits did."""
        self.dm_command_rad, self.last_stroke_report = self.dm.clip(command_rad)
        return self.last_stroke_report

    def dm_phase_rad(self, command_rad) -> np.ndarray:
        """The basis's coefficients that a DM command makes: the command itself, or G u with a geometry."""
        c = np.asarray(command_rad, dtype=np.float64)
        return c if self.dm_response is None else self.dm_response @ c

    @property
    def residual_rad(self) -> np.ndarray:
        """Residual modal coefficients (aberration + DM), rad rms."""
        return self.aberration_rad + self.dm_phase_rad(self.dm_command_rad)

    @property
    def residual_rms_rad(self) -> float:
        """rms of the residual over the corrected modes (rad)."""
        return float(modal_rms_rad(self.residual_rad))

    # -- images --------------------------------------------------------------------------
    def phases(self, residual_rad, include_extra: bool = True) -> torch.Tensor:
        """Pupil phases (B, n_pupil**2) of a batch of residual coefficients (B, num_modes)."""
        c = torch.as_tensor(np.atleast_2d(residual_rad), dtype=torch.float32)
        ph = c @ self._modes_t
        if include_extra and self.extra_phase_rad is not None:
            ph = ph + torch.as_tensor(self.extra_phase_rad, dtype=torch.float32)
        return ph

    def images(self, residual_rad, coronagraph: bool = True, include_extra: bool = True) -> np.ndarray:
        """Noise-free images (pixel power) of a batch of residuals (B, num_modes)."""
        return self.propagator.images(self.phases(residual_rad, include_extra), coronagraph=coronagraph).numpy()

    def image(self, dm_command_rad=None, coronagraph: bool = True) -> np.ndarray:
        """Noise-free image for a DM command (default: the current one); does not move the DM."""
        cmd = self.dm_command_rad if dm_command_rad is None else self.dm.clip(dm_command_rad)[0]
        return self.images(self.aberration_rad + self.dm_phase_rad(cmd), coronagraph=coronagraph)[0]

    def frame(self, dm_command_rad=None) -> np.ndarray:
        """Apply a DM command (if given) and read one noisy camera frame in the camera dtype."""
        if dm_command_rad is not None:
            self.apply_dm(dm_command_rad)
        return self.detector.expose(self.image())

    # -- figures of merit ----------------------------------------------------------------
    def strehl(self, dm_command_rad=None) -> float:
        """The on-axis Strehl ratio for a DM command (default: the current one): the on-axis intensity of
        the unocculted image over the unaberrated one, |sum A exp(i phi lambda_0/lambda)|^2 / (sum A)^2
        over the pupil through the Lyot stop (A), weighted over the band. Never above 1; exp(-sigma^2)
        at small phase (Marechal); a tip or tilt lowers it (the peak leaves the axis)."""
        cmd = self.dm_command_rad if dm_command_rad is None else self.dm.clip(dm_command_rad)[0]
        phase = self.phases(self.aberration_rad + self.dm_phase_rad(cmd))[0].numpy().astype(np.float64)
        a = np.asarray(self.system.pupil, dtype=np.float64)
        if self.system.lyot_stop is not None:
            a = a * np.asarray(self.system.lyot_stop, dtype=np.float64)
        on_axis = sum(w * abs(np.sum(a * np.exp(1j * phase / lam))) ** 2
                      for lam, w in zip(self.system.wavelengths, self.system.weights))
        return float(min(on_axis / np.sum(a) ** 2, 1.0))  # |sum a e^(i phi)| <= sum a; min: the last bit

    def raw_contrast(self, dm_command_rad=None, r_in_lod: float = 3.0, r_out_lod: float = 8.0) -> float:
        """Mean coronagraphic intensity in an annulus, over the unocculted unaberrated peak.

        Radii in lambda_0/D; the annulus is clipped to the frame.
        """
        img = self.image(dm_command_rad, coronagraph=True)
        grid = self.system.camera_grid
        r = np.hypot(np.asarray(grid.x), np.asarray(grid.y)).reshape(self.frame_shape)
        sel = (r >= r_in_lod) & (r <= r_out_lod)
        if not sel.any():
            raise ValueError(f"no camera pixel between {r_in_lod} and {r_out_lod} lambda/D")
        return float(img[sel].mean() / self.unocculted_peak)

    def random_aberration(self, rms_rad: float, rng: np.random.Generator) -> np.ndarray:
        """Random coefficients over the corrected modes with a total rms of ``rms_rad``."""
        c = rng.normal(size=self.num_modes)
        return c * (rms_rad / np.sqrt(np.sum(c * c)))
