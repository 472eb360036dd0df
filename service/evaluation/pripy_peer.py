"""The public pripy FastAndFurious (PyPI pripy 0.1.8) as the F&F peer, in its own process.

pripy's ``algos`` module imports ``segment_phasing_fp_env.psf``, a package that was never
published and that FastAndFurious does not use. The worker process provides that name as an
empty module before importing pripy, in that process only; nothing of it reaches lowfc's own
process. pripy is installed without its heavy, unused dependencies:
``pip install --no-deps pripy==0.1.8`` (it needs only numpy here).

pripy works on FFT-sampled images (an integer number of pixels per lambda/D, centred on 2x2
pixels, as lowfc's camera grid is) and returns a pupil-plane phase; the worker projects it on
the same Zernike modes and runs the same integrator (gain, first-step gain, leak, stroke
limits) from the same initial states on the same Instrument.
"""

from __future__ import annotations

import importlib.util
import multiprocessing as mp
import sys
import types

import numpy as np

from .closed_loop import LoopSettings, TrialResult

__all__ = ["run_pripy_trials", "PRIPY_VERSION"]

PRIPY_VERSION = "0.1.8"


def _import_pripy_fast_and_furious():
    if "segment_phasing_fp_env" not in sys.modules:
        pkg = types.ModuleType("segment_phasing_fp_env")
        psf = types.ModuleType("segment_phasing_fp_env.psf")
        psf.PSF = None  # the name pripy imports; FastAndFurious never uses it
        pkg.psf = psf
        sys.modules["segment_phasing_fp_env"] = pkg
        sys.modules["segment_phasing_fp_env.psf"] = psf
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):  # pripy prints its centring assumption
        from pripy.algos import FastAndFurious
    return FastAndFurious


def _worker(config_json: str, initials: list, settings: LoopSettings, seed: int, fft_oversampling: int):
    return [_loop(config_json, initial, settings, seed + k, fft_oversampling) for k, initial in enumerate(initials)]


def _loop(config_json: str, initial: np.ndarray, settings: LoopSettings, seed: int, fft_oversampling: int):
    import contextlib
    import io

    from ..control import IntegratorController
    from ..estimators import FrameCalibration, ModalEstimate
    from ..optics.instrument import Instrument
    from ..optics.presets import InstrumentConfig

    FastAndFurious = _import_pripy_fast_and_furious()
    inst = Instrument(InstrumentConfig.model_validate_json(config_json), seed=seed)
    n = inst.system.num_pupil_px
    pupil = inst.system.pupil.reshape(n, n)
    inside = inst.system.pupil > 0.5
    projector = np.linalg.pinv(inst.modes[:, inside].T)
    calib = FrameCalibration.from_detector_config(inst.config.detector)
    T, nm = initial.shape
    with contextlib.redirect_stdout(io.StringIO()):
        sensors = [FastAndFurious(pupil, inst.frame_shape[0], fft_oversampling * n) for _ in range(T)]
    ctrls = [IntegratorController(inst.dm, settings.gain, settings.leak, settings.first_step_gain) for _ in range(T)]
    commands = np.zeros((T, nm))
    prev_commands: list = [None] * T
    history = np.zeros((T, settings.iterations + 1))
    for it in range(settings.iterations):
        history[:, it] = np.linalg.norm(initial + commands, axis=1)
        images = inst.images(initial + commands)
        frames = calib.to_power(inst.detector.expose(images)) if settings.noise else images.astype(np.float64)
        new = commands.copy()
        for t in range(T):
            if prev_commands[t] is not None:
                # pripy's diversity: the most recent phase minus the phase at the previous image
                dphi = (inst.modes.T @ (commands[t] - prev_commands[t])).reshape(n, n)
                sensors[t].set_diversity_phase(dphi)
            phi = sensors[t].compute_phase(np.clip(frames[t], 0, None))
            # pripy returns the aberration's phase itself (a 0.05 rad tip reads +0.033): the
            # estimate of the residual, which the integrator subtracts
            coeffs = projector @ phi.ravel()[inside]
            est = ModalEstimate(coeffs, 1.0, prev_commands[t] is not None, "pripy-ff")
            prev_commands[t] = commands[t].copy()
            new[t] = ctrls[t].update(est).command_rad
        commands = new
    history[:, -1] = np.linalg.norm(initial + commands, axis=1)
    return history


def run_pripy_trials(config, initials: list, settings: LoopSettings, seed: int = 0,
                     fft_oversampling: int | None = None) -> list[TrialResult]:
    """pripy's F&F closed loop from each set of initial states, in one spawned process.

    ``initials`` is a list of (trials, modes) arrays (one per campaign point); the detector
    noise of point k is seeded ``seed + k``.
    """
    if importlib.util.find_spec("pripy") is None:
        raise RuntimeError(f"pripy is not installed: pip install --no-deps pripy=={PRIPY_VERSION}")
    if config.detector.binning > 1 and config.detector.binning_model == "sum":
        raise ValueError("pripy models a pixel by its centre's field: it has no binned camera (detector.binning "
                         f"{config.detector.binning}); run it on an unbinned one")
    q = config.px_per_lod if fft_oversampling is None else fft_oversampling
    if abs(q - round(q)) > 1e-6:
        raise ValueError(f"pripy needs an integer number of px per lambda/D, this camera has {q:.4f}")
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        histories = pool.apply(_worker, (config.model_dump_json(), [np.asarray(i, float) for i in initials],
                                         settings, seed, int(round(q))))
    return [TrialResult(h[:, 0].copy(), h[:, -1].copy(), h, np.zeros(0), 0) for h in histories]
