"""Optics: pupils, coronagraphs, Zernike modes, DM, detector, propagators, presets, Instrument.

Pure computation (numpy, torch, hcipy): no file, network or thread I/O. The import-linter
contract in pyproject.toml enforces it.
"""

from .detector import Detector
from .dm import ModalDM, StrokeReport
from .instrument import Instrument, build_optical_system
from .presets import InstrumentConfig, get_preset, list_presets
from .propagator import BatchedPropagator
from .reference import HcipyReference
from .system import OpticalSystem, band_wavelengths
from .zernike import make_zernike_modes, modal_rms_rad, noll_parity, noll_to_nm

__all__ = [
    "BatchedPropagator", "Detector", "HcipyReference", "Instrument", "InstrumentConfig", "ModalDM",
    "OpticalSystem", "StrokeReport", "band_wavelengths", "build_optical_system", "get_preset", "list_presets",
    "make_zernike_modes", "modal_rms_rad", "noll_parity", "noll_to_nm",
]
