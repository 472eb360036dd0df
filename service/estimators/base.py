"""The estimator interface, its result, and frame validation.

An estimator receives the current frame, the previous frame and the DM change between them
(the Fast and Furious diversity) and returns the modal coefficients of the residual
aberration present in the current frame: radians rms at lambda_0, Zernike modes in Noll order
from ``first_noll``. The DM convention is the Instrument's: residual = aberration + command, so
the correction is to *subtract* the estimate (times a gain) from the command.

Frames given to ``estimate`` are in pixel power (fraction of the pupil power, as the
propagators return it); ``FrameCalibration`` converts camera ADU to that.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Estimator", "FrameCalibration", "FrameError", "ModalEstimate", "check_power", "diversity_probe",
           "validate_frame"]


class FrameError(ValueError):
    """A frame that cannot be used; ``reason`` is a short code, the message says why."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def validate_frame(frame, shape: tuple[int, int], what: str = "frame") -> np.ndarray:
    """The frame as float64, or a FrameError naming what is wrong (shape, NaN, empty)."""
    try:
        a = np.asarray(frame, dtype=np.float64)
    except (TypeError, ValueError):
        raise FrameError("not-numeric", f"{what} is not a numeric array") from None
    if a.shape != tuple(shape):
        raise FrameError("shape", f"{what} has shape {a.shape}, the estimator expects {tuple(shape)}")
    bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
    if bad:
        raise FrameError("non-finite", f"{what} contains {bad} NaN or infinite pixel(s)")
    if not np.any(a > 0):
        raise FrameError("empty", f"{what} has no positive pixel (no light)")
    return a


#: The most pixel power a frame can sum to: the power entering the pupil is 1, and noise and a
#: background left in it add a little; camera ADU or photon counts sum to thousands and more.
MAX_FRAME_POWER = 4.0


def check_power(a: np.ndarray, what: str = "frame") -> np.ndarray:
    """``a`` when it can be pixel power; a FrameError ('units') when it sums to far more than the power
    entering the pupil (raw ADU or photons handed to an estimator)."""
    total = float(np.sum(a))
    if total > MAX_FRAME_POWER:
        raise FrameError("units", f"{what} sums to {total:.4g} times the power entering the pupil (at most about "
                                  "1): an estimator takes pixel power, and this looks like camera ADU or photon "
                                  "counts; convert it with FrameCalibration.to_power, (ADU x gain - background) / "
                                  "photons_per_frame")
    return a


def diversity_probe(num_modes: int, rms_rad: float, seed: int = 0) -> np.ndarray:
    """A fixed random DM move of ``rms_rad`` over the modes: the diversity of a loop's first step."""
    d = np.random.default_rng(seed).normal(size=int(num_modes))
    return d * (float(rms_rad) / np.linalg.norm(d))


@dataclass(frozen=True)
class FrameCalibration:
    """Camera ADU -> pixel power: (ADU * gain - background) / photons per frame.

    ``saturation_adu``: pixels at or above it are flagged as saturated (None: never).
    ``read_noise_e``: the camera's read noise (electrons rms), for the noise floor of the loop's
    plausibility checks.
    """

    photons_per_frame: float
    gain_e_per_adu: float = 1.0
    background_e_per_px: float = 0.0
    saturation_adu: float | None = None
    read_noise_e: float = 0.0

    @classmethod
    def from_detector_config(cls, det) -> "FrameCalibration":
        sat = None
        if det.full_well_e is not None:
            sat = det.full_well_e / det.gain_e_per_adu
        if det.dtype == "uint16":
            sat = min(sat, 65535.0) if sat is not None else 65535.0
        return cls(det.photons_per_frame, det.gain_e_per_adu, det.background_e_per_px,
                   None if sat is None else 0.999 * sat, det.read_noise_e)

    @property
    def pixel_noise(self) -> float:
        """One pixel's noise without signal, in pixel power: read noise, background and one electron of
        quantisation, over the photons per frame."""
        return float(np.sqrt(self.read_noise_e**2 + self.background_e_per_px + 1.0) / self.photons_per_frame)

    def to_power(self, frame_adu: np.ndarray) -> np.ndarray:
        a = np.asarray(frame_adu, dtype=np.float64)
        return (a * self.gain_e_per_adu - self.background_e_per_px) / self.photons_per_frame

    def saturated(self, frame_adu: np.ndarray) -> np.ndarray:
        if self.saturation_adu is None:
            return np.zeros(np.shape(frame_adu), dtype=bool)
        return np.asarray(frame_adu) >= self.saturation_adu


@dataclass(frozen=True)
class ModalEstimate:
    """What an estimator measured in one frame.

    Attributes
    ----------
    coefficients_rad : ndarray
        Residual aberration in the current frame, rad rms per mode (Noll from first_noll).
    quality : float
        In [0, 1]: for F&F and 2F2F the fraction of the frame's signal their model explains; for
        Tokyo Drift the sign head's confidence (0 for a probe).
    sign_resolved : bool
        False when the even-mode signs could not be resolved (first frame, no even
        diversity): the even part then carries an arbitrary global sign.
    algorithm : str
    info : dict
        Estimator-specific diagnostics (iterations, pixels used, ...).
    probe_rad : ndarray or None
        A DM move the estimator asks for, added to the next command as it is (not scaled by a
        gain): the diversity of a first step when the estimator cannot measure from one frame
        (Tokyo Drift).
    """

    coefficients_rad: np.ndarray
    quality: float
    sign_resolved: bool
    algorithm: str
    info: dict = field(default_factory=dict)
    probe_rad: np.ndarray | None = None

    @property
    def residual_rms_rad(self) -> float:
        """Estimated residual rms over the corrected modes (rad)."""
        return float(np.sqrt(np.sum(self.coefficients_rad**2)))


class Estimator(ABC):
    """Common interface of the sequential wavefront estimators."""

    name: str = "estimator"
    #: True where ``ModalEstimate.quality`` is the fraction of the frame the estimator's model explains
    #: (the loop refuses estimates below its ``min_fit_quality``); False where it is a confidence.
    quality_is_fit: bool = False

    def __init__(self, frame_shape: tuple[int, int], num_modes: int, first_noll: int = 2):
        self.frame_shape = tuple(int(n) for n in frame_shape)
        self.num_modes = int(num_modes)
        self.first_noll = int(first_noll)

    def check_inputs(self, frame, previous, dm_change_rad):
        """Validate the three inputs; returns them as float64 arrays (previous/change may be None)."""
        p = check_power(validate_frame(frame, self.frame_shape, "frame"), "frame")
        prev = None if previous is None else check_power(validate_frame(previous, self.frame_shape, "previous frame"),
                                                         "previous frame")
        d = None if dm_change_rad is None else self.check_change(dm_change_rad)
        if (prev is None) != (d is None):
            raise FrameError("pairing", "a previous frame and the DM change since it come together, or neither")
        return p, prev, d

    def check_change(self, dm_change_rad) -> np.ndarray:
        """The DM change as float64 (num_modes,), or a FrameError."""
        if dm_change_rad is None:
            raise FrameError("pairing", "a previous frame and the DM change since it come together, or neither")
        d = np.asarray(dm_change_rad, dtype=np.float64)
        if d.shape != (self.num_modes,):
            raise FrameError("dm-change", f"the DM change has shape {d.shape}, expected ({self.num_modes},)")
        if not np.all(np.isfinite(d)):
            raise FrameError("dm-change", "the DM change contains NaN or infinite coefficients")
        return d

    def memory(self):
        """What the estimator remembers from frame to frame (picklable, for a checkpoint), None when nothing."""
        return None

    def restore_memory(self, memory) -> None:
        """Take back what ``memory`` returned (a run resumed from its checkpoint)."""

    @abstractmethod
    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None) -> ModalEstimate:
        """Estimate the residual in ``frame`` (pixel power).

        Parameters
        ----------
        frame : ndarray (ny, nx)
        previous : ndarray (ny, nx) or None
            The frame before it.
        dm_change_rad : ndarray (num_modes,) or None
            DM command during ``frame`` minus the command during ``previous`` (rad).
        mask : ndarray of bool or None
            Pixels to ignore (saturated, bad) in either frame.
        """
