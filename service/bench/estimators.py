"""``lowfc bench estimators``: per-frame estimate time of each algorithm, one BLAS thread.

Frames are rendered by the Instrument (0.5 rad rms over the corrected modes, a previous frame
0.1 rad rms of DM change before, so that the sign equation runs as in a closed loop); each
estimate is timed on its own and the median and 99th percentile reported.

``model`` and ``hybrid`` rows run on the instrument of the TD model ``--model`` (the NIRC2 vortex,
64 x 64, 20 modes, for the default model) two ways: in a closed
loop (the frames of converging loops from 0.5 rad, where the estimator carries its estimate and
the previous frame's Jacobian from frame to frame, as in the service), and on independent pairs
(0.5 rad, 0.1 rad of DM change: a cold start every frame, both Jacobians). The hybrid uses the
TD model ``--model``.

``td`` rows time a trained model (``--model``, default ``models/nirc2-vortex-20``) on its own
instrument at batch 1 (frames of 1.0 rad rms, 0.3 rad of DM change): the estimator the loop runs
(ONNX Runtime, one thread, its estimate averaged over the instrument's symmetry views, the
views of a pair in one batch), the same with its dense layers in int8 (``--td-precision int8``;
the row gives how far its estimates are from the float32 graph's on the timed pairs), both again
with the pair and its half turn (``--td-views half-turn``) and on the pair alone (``--td-views
single``), and the same network in torch (one thread), with the weights' size. They take turns, a half of the repeats at a time, so that a shared machine's slow
spell is not one row's.
"""

from __future__ import annotations

import time

import numpy as np

from ..estimators import make_estimator, registry
from ..files import apply_overrides
from ..optics.instrument import Instrument
from .common import bench_config, machine_info, write_json

__all__ = ["default_algorithms", "run"]

DEFAULT_MODEL = "models/nirc2-vortex-20"


def default_algorithms() -> tuple[str, ...]:
    """Every estimator of the registry."""
    return registry.names()


def _config(algorithm: str, frame_px: int, modes: int):
    return apply_overrides(bench_config(algorithm), [f"detector.num_px={frame_px}", f"dm.num_modes={modes}"])


def _pairs(inst, seed: int, rms_rad: float, change_rms_rad: float):
    """Eight (frame, previous frame, DM change) triples at a given error and DM change."""
    rng = np.random.default_rng(seed)
    modes = inst.num_modes
    pairs = []
    for _ in range(8):
        inst.set_aberration(inst.random_aberration(rms_rad, rng))
        change = rng.normal(size=modes)
        change *= change_rms_rad / np.linalg.norm(change)
        pairs.append((inst.image(np.zeros(modes)), inst.image(-change), change))
    return pairs


def _timed(fn, pairs, repeats: int) -> np.ndarray:
    """Milliseconds of each of ``repeats`` calls fn(frame, previous, change), after one untimed call."""
    fn(*pairs[0])
    times = []
    for k in range(repeats):
        p, prev, change = pairs[k % len(pairs)]
        t0 = time.perf_counter()
        fn(p, prev, change)
        times.append(time.perf_counter() - t0)
    return 1e3 * np.asarray(times)


def time_algorithm(algorithm: str, frame_px: int, modes: int = 20, repeats: int = 200, seed: int = 0) -> dict:
    inst = Instrument(_config(algorithm, frame_px, modes), seed=seed)
    t = _timed(make_estimator(algorithm, inst).estimate, _pairs(inst, seed, 0.5, 0.1), repeats)
    return {"algorithm": algorithm, "frame_px": frame_px, "modes": modes, "median_ms": float(np.median(t)),
            "p99_ms": float(np.percentile(t, 99))}


def time_model_based(algorithm: str, model_dir: str, repeats: int = 200, seed: int = 0,
                     shared: dict | None = None) -> list[dict]:
    """The model-based fit (or the hybrid) in a closed loop and on independent pairs, on the instrument
    ``model_dir`` was trained for (the NIRC2 vortex for the default model).

    ``shared`` keeps the built 'model' estimator for the hybrid's rows (one build, seconds).
    """
    from ..estimators import Hybrid
    from ..evaluation.closed_loop import LoopSettings, run_trials
    from ..learning.model_dir import load_card, load_td_estimator, trained_instrument

    shared = {} if shared is None else shared
    inst = Instrument(trained_instrument(load_card(model_dir)), seed=seed)
    iterations = 20
    trials = max(1, int(np.ceil(repeats / iterations)))
    if "model" not in shared:
        t0 = time.perf_counter()
        shared["model"] = make_estimator("model", inst, streams=max(trials, 16))
        shared["build_s"] = time.perf_counter() - t0
    est = shared["model"]
    td = None
    if algorithm == "hybrid":
        td = load_td_estimator(model_dir, inst)
        est = Hybrid(td, est)
    rng = np.random.default_rng(seed)
    initial = np.array([inst.random_aberration(0.5, rng) for _ in range(trials)])
    t_loop = run_trials(inst, est, initial, LoopSettings(iterations=iterations, gain=0.6)).estimate_ms
    t_cold = _timed(est.estimate, _pairs(inst, seed, 0.5, 0.1), repeats)
    base = {"algorithm": algorithm, "frame_px": inst.frame_shape[0], "modes": inst.num_modes, "preset": inst.config.name,
            "model_build_s": round(shared["build_s"], 1)}
    if td is not None:
        base["model"], base["td_views"] = td.model_name, td.views.size
    return [{**base, "case": case, "median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99))}
            for case, t in (("closed loop", t_loop), ("independent pairs", t_cold))]


def time_td_ensemble(dirs: list[str], repeats: int = 200, seed: int = 0) -> list[dict]:
    """An ensemble of TD models (the mean of their estimates), ONNX Runtime fp32 and int8, batch 1."""
    from ..estimators.tokyo_drift import PRECISIONS
    from ..learning.model_dir import WEIGHTS, load_card, load_td, trained_instrument

    cards = [load_card(d) for d in dirs]
    inst = Instrument(trained_instrument(cards[0]), seed=seed)
    ests = {p: load_td(dirs, inst, precision=p) for p in PRECISIONS}
    pairs = _pairs(inst, seed, 1.0, 0.3)
    base = {"algorithm": "td", "model": ests["fp32"].model_name, "members": len(dirs),
            "views": [m.views.size for m in ests["fp32"].members], "frame_px": inst.frame_shape[0],
            "modes": inst.num_modes, "parameters": sum(c.parameters for c in cards),
            "weights_mb": sum(c.files[WEIGHTS].bytes for c in cards) / 1e6}
    timed = {p: [] for p in PRECISIONS}
    for _ in range(2):  # in turns
        for p in PRECISIONS:
            timed[p].append(_timed(ests[p].estimate, pairs, max(1, repeats // 2)))
    return [{**base, "runtime": "onnxruntime", "precision": p, "case": f"{p}, ensemble of {len(dirs)}",
             "median_ms": float(np.median(np.concatenate(timed[p]))),
             "p99_ms": float(np.percentile(np.concatenate(timed[p]), 99))} for p in PRECISIONS]


def time_td(model_dir: str, repeats: int = 200, seed: int = 0) -> list[dict]:
    """ONNX Runtime (the loop's path) and torch, batch 1, one thread each: the estimate averaged over
    the instrument's symmetry views (the default, ``network.SymmetryViews``: one batch of the views
    a pair), over the pair and its half turn, and of the pair alone, each in fp32 and int8; torch
    with the default views. A model with a
    sign flip group runs its reversed pair too, in all. Several directories, comma-separated: their
    ensemble (``time_td_ensemble``)."""
    import torch

    from ..learning.model_dir import (WEIGHTS, load_network, load_td_estimator, quantize_dense_int8, read_model,
                                      td_model_list, trained_instrument)
    from ..estimators.td_inference import pair_estimate

    dirs = td_model_list(model_dir)
    if len(dirs) > 1:
        return time_td_ensemble(dirs, repeats, seed)
    card, net = load_network(model_dir)
    inst = Instrument(trained_instrument(card), seed=seed)
    ests = {(p, v): load_td_estimator(model_dir, inst, precision=p, views=v)
            for v in ("group", "half-turn", "single") for p in ("fp32", "int8")}
    est = ests["fp32", "group"]
    pairs = _pairs(inst, seed, 1.0, 0.3)
    base = {"algorithm": "td", "model": card.name, "frame_px": inst.frame_shape[0], "modes": inst.num_modes,
            "parameters": card.parameters, "weights_mb": card.files[WEIGHTS].bytes / 1e6}
    # one pair at a time, as the loop runs (int8's activations are quantised per call, a batch at once)
    coeff = {k: np.array([e.estimate(*x).coefficients_rad for x in pairs]) for k, e in ests.items()}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        @torch.no_grad()
        def run(x, a):
            return tuple(t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(a)))

        def torch_estimate(p, prev, change):  # as the estimator: its views, its reversed pair with a flip group
            x = est.norm.inputs(p[None], prev[None])
            return pair_estimate(run, x, change[None], est.norm.actuation_scale_rad, est.flip_group, est.views)[0][0]

        timers = {**{k: e.estimate for k, e in ests.items()}, ("torch", "group"): torch_estimate}
        timed = {k: [] for k in timers}
        for _ in range(2):  # in turns
            for key, fn in timers.items():
                timed[key].append(_timed(fn, pairs, max(1, repeats // 2)))
    finally:
        torch.set_num_threads(threads)
    onnx_bytes = read_model(model_dir)[1]
    graph_mb = {"fp32": len(onnx_bytes) / 1e6, "int8": len(quantize_dense_int8(onnx_bytes)) / 1e6}
    rows = []
    for (key, views), t in timed.items():
        runtime, precision = ("torch", "fp32") if key == "torch" else ("onnxruntime", key)
        n_views = ests["fp32", views].views.size
        row = {**base, "runtime": runtime, "precision": precision, "views": n_views,
               "case": f"{precision}, {'1 view' if n_views == 1 else f'{n_views} views'}",
               **({"graph_mb": graph_mb[key]} if runtime == "onnxruntime" else {}),
               "median_ms": float(np.median(np.concatenate(t))), "p99_ms": float(np.percentile(np.concatenate(t), 99))}
        if key == "int8":  # how far the int8 graph's estimates are from the float32 graph's, the same views
            dev = np.abs(coeff["int8", views] - coeff["fp32", views])
            row.update({"max_abs_dev_from_fp32_rad": float(dev.max()), "median_abs_dev_from_fp32_rad": float(np.median(dev)),
                        "sign_flips_from_fp32": int(np.sum(np.sign(coeff["int8", views]) != np.sign(coeff["fp32", views]))),
                        "coefficients_compared": int(dev.size)})
        rows.append(row)
    return rows


def run(json_path: str | None = None, *, algorithms=None, frames=(64, 128), modes: int = 20,
        repeats: int = 200, model: str = DEFAULT_MODEL, console=None) -> dict:
    from rich.console import Console
    from threadpoolctl import threadpool_limits

    from ..progress import ProgressReport
    from ..tables import fitted_table

    console = console or Console()
    rows, shared = [], {}
    todo = []  # (algorithm, frame size or None: one case on the model's instrument)
    for alg in algorithms or default_algorithms():
        spec = registry.spec(alg)
        todo += [(alg, None)] if spec.build is None or spec.on_request else [(alg, n) for n in frames]
    def label(case):
        alg, n = case
        return f"{alg}, {n}x{n} px" if n else f"{alg}, the instrument of {model}"

    bar = ProgressReport("bench estimators", len(todo), unit="cases", announce=False)
    with threadpool_limits(limits=1, user_api="blas"), bar:
        for alg, n in bar.each(todo, label):
            spec = registry.spec(alg)
            if spec.build is None:  # Tokyo Drift itself: the model directory's network
                rows += time_td(model, repeats)
            elif spec.on_request:  # the model-based fit and the hybrid, on the TD model's instrument
                rows += time_model_based(alg, model, repeats, shared=shared)
            else:
                rows.append(time_algorithm(alg, n, modes, repeats))
    result = {"benchmark": "estimators", "settings": {"blas_threads": 1, "repeats": repeats, "rms_rad": 0.5,
                                                      "dm_change_rms_rad": 0.1},
              "machine": machine_info(), "rows": rows}
    heads = ["algorithm", "frame px", "modes", "median ms", "p99 ms", "runtime", "case", "weights MB"]
    cells = [[r["algorithm"], str(r["frame_px"]), str(r["modes"]), f"{r['median_ms']:.2f}", f"{r['p99_ms']:.2f}",
              r.get("runtime", "numpy"), r.get("case", ""), f"{r['weights_mb']:.1f}" if "weights_mb" in r else ""]
             for r in rows]
    console.print(fitted_table("lowfc bench estimators: one BLAS thread, one frame at a time", heads, cells,
                               left=(0, 5, 6), fold=(1, 2, 5)))
    for r in rows:
        if "max_abs_dev_from_fp32_rad" in r:
            console.print(f"td {r['case']}: estimates within {r['max_abs_dev_from_fp32_rad']:.2g} rad of the float32 graph's "
                          f"(median {r['median_abs_dev_from_fp32_rad']:.2g} rad, {r['sign_flips_from_fp32']} sign(s) "
                          f"flipped of {r['coefficients_compared']})")
    write_json(result, json_path, console)
    return result
