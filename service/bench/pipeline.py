"""``lowfc bench pipeline``: what the loop's plausibility limits and watchdogs, and a raw camera's
calibration, cost per frame.

``Pipeline.step`` (validation, estimate, control) on closed loops of the Instrument, timed with
the service's default ``LoopLimits``, with every limit off (``LoopLimits.off()``: the pipeline
of before they existed), and with the default limits on a raw camera (``RawCamera``: frames 1.5
times larger, a dark, a hot pixel, the PSF off the grid, through a ``CameraCalibration`` centred on
a reference PSF), in one run, taking turns a block of frames at a time (each first every
other round: the first block of a round runs slower) so that a shared machine's slow spell is not
one row's. One BLAS thread. Frames are rendered outside the timer;
each loop starts from 0.3 rad rms and the DM follows every command.
"""

from __future__ import annotations

import time

import numpy as np

from .common import machine_info, write_json

__all__ = ["RawCamera", "default_algorithms", "run"]


class RawCamera:
    """An instrument's frames as a raw camera writes them: ``scale`` times larger, float32 ADU, the PSF
    moved by ``shift`` px, a dark level, photon noise and a hot pixel; ``calibration()`` is the daemon's
    ``CameraCalibration`` of them (a reference PSF, the hot pixel mapped)."""

    def __init__(self, inst, shift=(3.3, -5.6), scale: float = 1.5, dark_adu: float = 120.0, seed: int = 0):
        n = inst.frame_shape[0]
        self.inst, self.shift, self.dark_adu = inst, shift, float(dark_adu)
        self.size = 2 * int(round(n * scale / 2))
        self.hot = (self.size // 2 + 2, self.size // 2 - 8)
        self.rng = np.random.default_rng(seed)
        det = inst.config.detector
        self.adu_per_power = det.photons_per_frame / det.gain_e_per_adu

    def raw(self, power: np.ndarray) -> np.ndarray:
        from ..estimators.calibration import _fourier_shift

        n, big = power.shape[0], np.zeros((self.size, self.size))
        y0 = (self.size - n) // 2
        big[y0:y0 + n, y0:y0 + n] = power
        frame = self.rng.poisson(np.clip(_fourier_shift(big, *self.shift), 0, None) * self.adu_per_power) + self.dark_adu
        frame[self.hot] = 6e4
        return frame.astype(np.float32)

    def frame(self, command_rad=None) -> np.ndarray:
        if command_rad is not None:
            self.inst.apply_dm(command_rad)
        return self.raw(self.inst.image())

    def bad_pixels(self) -> np.ndarray:
        bad = np.zeros((self.size, self.size), bool)
        bad[self.hot] = True
        return bad

    def calibration(self):
        from ..estimators.calibration import CameraCalibration

        inst, det = self.inst, self.inst.config.detector
        flat = inst.images(np.zeros(inst.num_modes))[0]
        return CameraCalibration(flat.shape[0], float(inst.unocculted_peak), float(flat.sum()), dark=self.dark_adu,
                                 bad_pixels=self.bad_pixels(), centre="reference", normalisation="photons",
                                 reference=self.raw(flat), photons_per_frame=det.photons_per_frame / det.gain_e_per_adu)


def default_algorithms() -> tuple[str, ...]:
    """The registry's estimators a loop starts with (no model, not built on request)."""
    from ..estimators import registry

    return tuple(n for n in registry.names() if (s := registry.spec(n)).build and not (s.needs_td_model or s.on_request))


def _pipeline(algorithm: str, frame_px: int, limits, raw: bool = False):
    from ..control.pipeline import LoopState
    from ..daemon.build import build_pipeline
    from ..files import apply_overrides
    from ..optics.instrument import Instrument
    from .common import bench_config

    inst = Instrument(apply_overrides(bench_config(algorithm), [f"detector.num_px={frame_px}",
                                                                "detector.photons_per_frame=1e8"]), seed=0)
    inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(0)))
    camera = RawCamera(inst) if raw else None
    options = {} if camera is None else {"camera": camera.calibration(), "raw_shape": (camera.size, camera.size)}
    pipe = build_pipeline(inst, algorithm=algorithm, limits=limits, **options)
    pipe.set_state(LoopState.CLOSED)
    return (camera or inst), pipe


def _block(inst, pipe, state: dict, frames: int) -> list[float]:
    """``frames`` more frames of the closed loop; the step times in microseconds."""
    times = []
    for _ in range(frames):
        state["k"] += 1
        frame = inst.frame(pipe.command_rad)
        now = time.time_ns()
        t0 = time.perf_counter()
        res = pipe.step(frame, state["k"], state["cid"], now, camera_epoch=1, exposure_s=0.001, wall_ns=now,
                        mono_ns=time.monotonic_ns())
        times.append((time.perf_counter() - t0) * 1e6)
        if res.command_id is not None:
            state["cid"] = res.command_id
        state["refused"] += not res.accepted
    return times


def run_case(algorithm: str, frame_px: int, frames: int = 600, block: int = 50) -> list[dict]:
    from ..control.limits import LoopLimits

    cases = {"limits on (default)": (LoopLimits(), False), "limits off": (LoopLimits.off(), False),
             "limits on, raw camera": (LoopLimits(), True)}
    loops = {name: _pipeline(algorithm, frame_px, *case) for name, case in cases.items()}
    state = {name: {"k": 0, "cid": None, "refused": 0} for name in cases}
    times: dict[str, list[float]] = {name: [] for name in cases}
    order = list(loops)
    while min(len(t) for t in times.values()) < frames:
        for name in order:  # the first block of a round runs a little slower: each goes first every other round
            times[name] += _block(*loops[name], state[name], block)
        order.reverse()
    rows = []
    for name, (source, pipe) in loops.items():
        inst = getattr(source, "inst", source)
        t = np.asarray(times[name][block:])  # the first block warms up
        rows.append({"algorithm": algorithm, "frame_px": frame_px, "limits": name, "frames": int(t.size),
                     "median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                     "refused": state[name]["refused"], "residual_rms_rad": inst.residual_rms_rad})
    return rows


def run(json_path: str | None = None, *, algorithms=None, frames=(64,), repeats: int = 600, console=None) -> dict:
    from rich.console import Console
    from threadpoolctl import threadpool_limits

    from ..progress import ProgressReport
    from ..tables import fitted_table

    console = console or Console()
    rows = []
    todo = [(alg, n) for alg in algorithms or default_algorithms() for n in frames]
    bar = ProgressReport("bench pipeline", len(todo), unit="cases", announce=False)
    with threadpool_limits(limits=1, user_api="blas"), bar:
        for alg, n in bar.each(todo, lambda c: f"{c[0]}, {c[1]}x{c[1]} px"):
            rows.extend(run_case(alg, n, repeats))
    result = {"benchmark": "pipeline", "machine": machine_info(),
              "settings": {"frames_per_case": repeats, "blas_threads": 1, "start_rms_rad": 0.3}, "rows": rows}
    heads = ["algorithm", "frame px", "limits", "median us", "p99 us", "refused", "residual rad"]
    cells = [[r["algorithm"], str(r["frame_px"]), r["limits"], f"{r['median_us']:.0f}", f"{r['p99_us']:.0f}",
              str(r["refused"]), f"{r['residual_rms_rad']:.4f}"] for r in rows]
    console.print(fitted_table("lowfc bench pipeline: Pipeline.step per frame, closed loop", heads, cells,
                               left=(0, 2), fold=(1,)))
    write_json(result, json_path, console)
    return result
