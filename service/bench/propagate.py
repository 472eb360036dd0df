"""``lowfc bench propagate``: batched torch propagator against hcipy's one-at-a-time loop.

For every case (coronagraph x pupil size x number of wavelengths) it times the batched
propagator on ``batch`` random phase screens (best of ``repeats``) and hcipy's own
propagation of ``hcipy_screens`` of them one at a time (best of ``repeats`` loops, BLAS at one
thread, hcipy's fastest setting on small grids), in the same run on the same machine, and
reports the largest difference of the two images.

``max_err_rel_peak`` is max |I_torch - I_hcipy| over the peak of the unocculted,
unaberrated image (the unit of raw contrast); ``max_err_rel_own_peak`` divides by the peak of
the hcipy image itself, a stricter figure for the dim coronagraphic images.
"""

from __future__ import annotations


import numpy as np

from ..optics.instrument import build_optical_system
from ..optics.presets import InstrumentConfig, get_preset
from ..optics.propagator import BatchedPropagator
from ..optics.reference import HcipyReference
from ..optics.zernike import make_zernike_modes
from .common import best_time_s, machine_info, set_torch_threads, write_json

__all__ = ["bench_config", "run_case", "run"]

CORONAGRAPHS = ("none", "lyot", "vortex")
_CORONAGRAPH_SECTIONS = {
    "none": {"kind": "none", "lyot_stop": {"kind": "none"}},
    "lyot": {"kind": "lyot", "fpm": "corona100", "lyot_stop": {"kind": "pupil", "outer_diameter_fraction": 0.9}},
    "vortex": {"kind": "vortex", "charge": 2,
               "lyot_stop": {"kind": "circular", "outer_diameter_fraction": 0.8, "inner_diameter_fraction": 0.3}},
}


def bench_config(coronagraph: str, pupil_px: int, wavelengths: int) -> InstrumentConfig:
    """keck-nirc2-k (Keck pupil, K band 15 %, 64x64 frames at 4.2 px per lambda/D) for one case."""
    base = get_preset("keck-nirc2-k").model_dump()
    base.update(pupil_px=pupil_px, coronagraph=_CORONAGRAPH_SECTIONS[coronagraph],
                band={**base["band"], "num_wavelengths": wavelengths})
    return InstrumentConfig.model_validate(base)


def run_case(coronagraph: str, pupil_px: int, wavelengths: int, *, batch: int = 64, hcipy_screens: int = 16,
             repeats: int = 5, rms_rad: float = 0.5, seed: int = 0) -> dict:
    from threadpoolctl import threadpool_limits

    config = bench_config(coronagraph, pupil_px, wavelengths)
    system = build_optical_system(config)
    modes = make_zernike_modes(config.dm.num_modes, system.pupil_grid)
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(batch, modes.shape[0]))
    c *= rms_rad / np.linalg.norm(c, axis=1, keepdims=True)
    phases = (c @ modes).astype(np.float32)

    prop = BatchedPropagator(system)
    t_torch = best_time_s(lambda: prop.images(phases), repeats)
    torch_images = prop.images(phases[:hcipy_screens]).numpy()

    ref = HcipyReference(system)
    ref_phases = phases[:hcipy_screens].astype(np.float64)
    with threadpool_limits(limits=1):
        t_hcipy = best_time_s(lambda: [ref.image(p) for p in ref_phases], repeats)
        hcipy_images = np.array([ref.image(p) for p in ref_phases])
        unocculted_peak = ref.image(np.zeros(system.pupil_grid.size), coronagraph=False).max()
    err = np.abs(torch_images - hcipy_images).max(axis=(1, 2))
    return {
        "coronagraph": coronagraph, "pupil_px": pupil_px, "wavelengths": wavelengths, "batch": batch,
        "psf_per_s": batch / t_torch, "hcipy_psf_per_s": hcipy_screens / t_hcipy,
        "speedup": (batch / t_torch) / (hcipy_screens / t_hcipy),
        "max_err_rel_peak": float(err.max() / unocculted_peak),
        "max_err_rel_own_peak": float((err / hcipy_images.max(axis=(1, 2))).max()),
    }


def run(json_path: str | None = None, *, pupils=(128, 256), wavelengths=(1, 5), coronagraphs=CORONAGRAPHS,
        batch: int = 64, repeats: int = 5, torch_threads: int | None = None, console=None) -> dict:
    from rich.console import Console

    from ..progress import ProgressReport
    from ..tables import fitted_table

    console = console or Console()
    threads = set_torch_threads(torch_threads)
    cases = []
    todo = [(cg, n, w) for cg in coronagraphs for n in pupils for w in wavelengths]
    with ProgressReport("bench propagate", len(todo), unit="cases", announce=False) as bar:
        for cg, n, w in bar.each(todo, lambda c: f"{c[0]}, pupil {c[1]} px, {c[2]} wavelength(s)"):
            screens = 16 if n <= 128 else 8
            cases.append(run_case(cg, n, w, batch=batch, hcipy_screens=min(screens, batch), repeats=repeats))
    result = {
        "benchmark": "propagate",
        "settings": {"preset": "keck-nirc2-k", "frame_px": 64, "modes": 20, "rms_rad": 0.5, "dtype": "complex64",
                     "torch_threads": threads, "hcipy_blas_threads": 1, "repeats": repeats,
                     "timing": "best of repeats"},
        "machine": machine_info(),
        "cases": cases,
    }
    heads = ["coronagraph", "pupil px", "wavelengths", "batch", "torch PSF/s", "hcipy PSF/s", "speed-up", "max err / peak"]
    cells = [[r["coronagraph"], str(r["pupil_px"]), str(r["wavelengths"]), str(r["batch"]), f"{r['psf_per_s']:.0f}",
              f"{r['hcipy_psf_per_s']:.1f}", f"{r['speedup']:.1f}x", f"{r['max_err_rel_peak']:.1e}"] for r in cases]
    console.print(fitted_table(f"lowfc bench propagate: torch {threads} thread(s); hcipy one at a time, BLAS 1 thread",
                               heads, cells, left=(0,), fold=(1, 2, 3)))
    write_json(result, json_path, console)
    return result
