"""A camera calibration file: how the daemon makes a raw camera frame the estimators' frame.

YAML or JSON; paths relative to the file's folder; every field but ``frame_shape`` optional::

    frame_shape: [96, 96]       # the camera's raw frames (rows, columns)
    dark: 120.0                 # a level in ADU, or a FITS/.npy frame (default: the detector's background)
    flat: flat.fits             # FITS/.npy, divided
    bad_pixels: bad.fits        # FITS/.npy, non-zero where bad: interpolated, and masked for the estimators
    centre: reference           # reference (one offset: from `reference`, else the first frame), each, none
    reference: psf.fits         # a reference PSF (raw, like the frames)
    normalisation: photons      # photons (the instrument's detector: photons per frame over its gain), total,
                                # reference-peak (needs reference), peak
    noise_adu: 12.0             # one pixel's noise without light, for the no-PSF check (default: from the
                                # frame's edge)

Saturation is the instrument's detector's (``detector.full_well_e`` over ``detector.gain_e_per_adu``).

``load_camera_calibration(path, instrument)`` returns the ``CameraCalibration`` and the raw shape;
a ``CameraFileError`` names the file and the field that is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..estimators.calibration import CENTRING, NORMALISATIONS, CameraCalibration

__all__ = ["CameraFileError", "load_camera_calibration"]

_FIELDS = ("frame_shape", "dark", "flat", "bad_pixels", "centre", "reference", "normalisation", "noise_adu")


class CameraFileError(ValueError):
    """A camera calibration file that cannot be used: the message names the file and the field."""


def _array(p: Path, value, name: str, shape) -> np.ndarray:
    from .frame_files import FrameFileError, read_frames

    if not isinstance(value, str):
        raise CameraFileError(f"{p}: {name} must be the path of a FITS/.npy frame, got {value!r}")
    path = Path(value) if Path(value).is_absolute() else p.parent / value
    try:
        frames = read_frames(path)
    except FrameFileError as e:
        raise CameraFileError(f"{p}: {name}: {e}") from None
    if len(frames) != 1 or frames[0].image.shape != tuple(shape):
        raise CameraFileError(f"{p}: {name} {path} must be one frame of the frame_shape {list(shape)}, got "
                              f"{len(frames)} of shape {list(frames[0].image.shape)}")
    return frames[0].image


def load_camera_calibration(path, instrument) -> tuple[CameraCalibration, tuple[int, int]]:
    """The calibration of a raw camera for ``instrument``'s estimators (see the module docstring)."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise CameraFileError(f"camera calibration file {p} does not exist")
    try:
        doc = json.loads(p.read_text()) if p.suffix.lower() == ".json" else yaml.safe_load(p.read_text())
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise CameraFileError(f"{p}: not valid YAML or JSON: {e}") from None
    if not isinstance(doc, dict):
        raise CameraFileError(f"{p}: a mapping of {', '.join(_FIELDS)} is needed")
    unknown = sorted(set(doc) - set(_FIELDS))
    if unknown:
        raise CameraFileError(f"{p}: unknown field(s) {', '.join(unknown)}; the fields are {', '.join(_FIELDS)}")
    shape = doc.get("frame_shape")
    n = instrument.frame_shape[0]
    if (not isinstance(shape, list) or len(shape) != 2 or not all(type(v) is int for v in shape)
            or (shape != [n, n] and min(shape) < n + 2)):
        raise CameraFileError(f"{p}: frame_shape must be [rows, columns], the estimators' {n} px or at least "
                              f"{n + 2} px each (room to centre the crop), got {shape!r}")
    det = instrument.config.detector
    dark = doc.get("dark", det.background_e_per_px / det.gain_e_per_adu)  # default: the detector's background
    if isinstance(dark, str):
        dark = _array(p, dark, "dark", shape)
    elif dark is not None and (isinstance(dark, bool) or not isinstance(dark, (int, float))):
        raise CameraFileError(f"{p}: dark must be a level (ADU) or a frame file, got {dark!r}")
    arrays = {k: None if doc.get(k) is None else _array(p, doc[k], k, shape) for k in ("flat", "bad_pixels",
                                                                                         "reference")}
    noise = doc.get("noise_adu")
    if noise is not None and (isinstance(noise, bool) or not isinstance(noise, (int, float)) or not noise > 0):
        raise CameraFileError(f"{p}: noise_adu must be a positive number (ADU), got {noise!r}")
    centre, norm = doc.get("centre", "reference"), doc.get("normalisation", "photons")
    for name, value, allowed in (("centre", centre, CENTRING), ("normalisation", norm, NORMALISATIONS)):
        if value not in allowed:
            raise CameraFileError(f"{p}: {name} must be one of {', '.join(allowed)}, got {value!r}")
    flat_frame = instrument.images(np.zeros(instrument.num_modes))[0]
    try:
        cal = CameraCalibration(n, float(instrument.unocculted_peak), float(flat_frame.sum()), dark=dark,
                                flat=arrays["flat"], bad_pixels=None if arrays["bad_pixels"] is None else
                                arrays["bad_pixels"] != 0, centre=centre, normalisation=norm,
                                reference=arrays["reference"],
                                photons_per_frame=det.photons_per_frame / det.gain_e_per_adu,
                                noise_adu=None if noise is None else float(noise))
    except ValueError as e:  # a reference PSF with no PSF in it, a normalisation without what it needs
        raise CameraFileError(f"{p}: {e}") from None
    return cal, (int(shape[0]), int(shape[1]))
