"""The paper's campaigns: ``lowfc evaluate NAME`` writes a JSON table and a PNG plot.

* ``2f2f-vs-rms``: Keck/NIRC2 K band, corona100, initial rms 0.5 to 1.5 rad (paper: reliable
  below 1.1 rad).
* ``2f2f-vs-mask``: every NIRC2 mask in K at 0.5 rad (paper: good up to about 4 lambda/D).
  Frames are read 2x2-binned-equivalent at 2 px per lambda/D and sized to cover 1.5 spot
  radii (at least 64 px), so that light outside the largest spots still reaches the camera.
* ``2f2f-variants``: the literal (R_k = i F{X Z_k}) and exact linear responses side by side.
* ``ff-vs-rms``: F&F without coronagraph on the Keck pupil, with the public pripy
  FastAndFurious run from the same initial states on the same instrument beside it.
* ``first-step``: the two rules for the unresolved even signs of the first frame, for F&F
  and 2F2F, from 0.9 to 1.5 rad.
* ``td``: Tokyo Drift (the paper's section 3) on the instrument the model was trained for (its
  card's; the NIRC2 L' vortex for the default model): 1000 random initial states over 0.1-3.5
  rad, 16 iterations, gain 0.6, rows per 0.1 rad bin. ``algorithms=("td", "2f2f")`` adds 2F2F
  from the same initial states; it is not defined on a vortex (a phase mask), so it runs on the
  same pupil and modes behind the TD preset's classical Lyot sibling (``LINEAR_SIBLINGS``:
  NIRC2's corona100 in K for the L' vortex; labelled so).
* ``td-robust``: the same loop (0.1-3.0 rad) with what an instrument adds: ``higher_order``
  (static, rad rms, over the 24 Noll modes after the corrected ones: 22-45 for 20 modes),
  ``photons``, ``bandwidth`` (fraction, 5 wavelengths), ``lyot_shift`` (fraction of D along x);
  converged still means the corrected modes <= 0.1 rad.
* ``td-modes``: single loop steps, rows per corrected mode (x its Noll index): the slope of TD's
  estimate on the truth, their correlation and the sign accuracy (which modes a model sees).
* ``td-single-mode``: the loop from an error in one mode alone (x its Noll index), at a few amplitudes and
  both signs: the states a random draw over every mode never comes near (a pure drift of one mode).
* ``model-based``: the ``td`` campaign with the model-based fit (``model``) and the TD + model
  hybrid beside TD. In ``td`` and ``td-robust`` these run on the vortex too; their optical model is
  the nominal instrument (it is not told the bandwidth or the stop shift of the frames), and
  with ``higher_order`` it fits the higher orders' modes as extra modes. ``2f2f-vs-rms`` and
  ``ff-vs-rms`` take ``algorithms`` with ``model`` beside 2F2F or F&F.

Where a campaign runs several algorithms each row has an ``algorithm`` field.
Every campaign is seeded; a row is ``{"x", "trials", "converged_fraction", "final_rms_mean",
"final_rms_sem", "final_rms_median"}`` (x the initial rms in rad or the spot radius in
lambda/D); converged means a final residual <= 0.1 rad rms over the corrected modes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from ..estimators import make_estimator, registry
from ..files import apply_overrides
from ..optics.instrument import Instrument
from ..optics.presets import NIRC2_FOCAL_PLANE_MASKS_MAS, InstrumentConfig, get_preset
from .closed_loop import CONVERGED_RMS_RAD, LoopSettings, render_frames, run_trials, summarise


__all__ = ["CAMPAIGNS", "run_campaign"]

_NO_CORONAGRAPH = ["coronagraph.kind=none"]  # the preset's mask and Lyot stop are reset with it


def _rms_levels(lo=0.5, hi=1.5, step=0.1):
    return [round(v, 3) for v in np.arange(lo, hi + step / 2, step)]


def _initial_states(inst: Instrument, rms: float, trials: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([inst.random_aberration(rms, rng) for _ in range(trials)])


def _noise_overrides(photons: float | None) -> list[str]:
    return [] if photons is None else [f"detector.photons_per_frame={photons:g}"]


def _header(config: InstrumentConfig, settings: LoopSettings, algorithm: str, extra: dict) -> dict:
    d = config.detector
    return {
        "preset": config.name,
        "algorithm": algorithm,
        "iterations": settings.iterations,
        "gain": settings.gain,
        "first_step_gain": settings.first_step_gain,
        "leak": settings.leak,
        "noise": ({"photons_per_frame": d.photons_per_frame, "read_noise_e": d.read_noise_e,
                   "background_e_per_px": d.background_e_per_px, "full_well_e": d.full_well_e, "dtype": d.dtype}
                  if settings.noise else "noise-free (no photon, read or ADC noise)"),
        "band": config.band.name,
        "wavelength_um": config.wavelength_um,
        "bandwidth_fraction": config.bandwidth_fraction,
        "num_wavelengths": config.band.num_wavelengths,
        "modes": config.dm.num_modes,
        "frame_px": config.detector.num_px,
        "px_per_lod": config.px_per_lod,
        "converged_threshold_rad": CONVERGED_RMS_RAD,
        **extra,
    }


def _rms_sweep(config, algorithm, levels, trials, seed, settings, est_options, progress):
    inst = Instrument(config, seed=seed)
    est = make_estimator(algorithm, inst, **est_options)
    rows, times = [], []
    for k, rms in enumerate(levels):
        res = run_trials(inst, est, _initial_states(inst, rms, trials, seed + k), settings, progress)
        rows.append(summarise(rms, res))
        times.append(res.estimate_ms)
    return rows, np.concatenate(times)


def _estimator_options(algorithm: str, trials: int, **base) -> dict:
    """Campaign options of an estimator: the model-based ones remember one stream per trial."""
    return {**base, "streams": trials} if algorithm in registry.on_request() else base


def campaign_2f2f_vs_rms(trials=100, seed=0, photons=None, variant="exact", iterations=20, progress=None,
                         algorithms=("2f2f",)):
    config = apply_overrides(get_preset("keck-nirc2-k"), _noise_overrides(photons))
    settings = LoopSettings(iterations=iterations, noise=photons is not None)
    rows, times = [], {}
    for alg in algorithms:
        if alg not in ("2f2f", "model"):
            raise ValueError(f"2f2f-vs-rms runs 2f2f and model, not {alg!r}")
        opts = {"variant": variant} if alg == "2f2f" else _estimator_options(alg, trials)
        arows, t = _rms_sweep(config, alg, _rms_levels(), trials, seed, settings, opts, progress)
        label = f"2f2f ({variant})" if alg == "2f2f" else alg
        rows += [{"algorithm": label, **r} if len(algorithms) > 1 else r for r in arows]
        times[label] = float(np.median(t))
    name = f"2f2f ({variant})" if tuple(algorithms) == ("2f2f",) else "+".join(algorithms)
    return _header(config, settings, name, {"mask": "corona100", "x": "initial rms (rad)",
                                            "estimate_ms_median": times if len(times) > 1 else next(iter(times.values()))}), rows


VARIANTS, VARIANT_LEVELS = ("exact", "literal"), (0.1, 0.3, 0.5, 0.8, 1.1)  # 2f2f-variants: the variants and rms (rad)


def campaign_2f2f_variants(trials=50, seed=0, photons=None, iterations=20, progress=None):
    config = apply_overrides(get_preset("keck-nirc2-k"), _noise_overrides(photons))
    settings = LoopSettings(iterations=iterations, noise=photons is not None)
    rows = []
    for variant in VARIANTS:
        vrows, _ = _rms_sweep(config, "2f2f", VARIANT_LEVELS, trials, seed, settings, {"variant": variant}, progress)
        rows += [{**r, "variant": variant} for r in vrows]
    return _header(config, settings, "2f2f (exact and literal)", {"mask": "corona100", "x": "initial rms (rad)"}), rows


def mask_config(mask: str, photons=None) -> InstrumentConfig:
    base = get_preset("keck-nirc2-k")
    radius = NIRC2_FOCAL_PLANE_MASKS_MAS[mask] / 2 / base.lod_mas
    q = 2.0  # px per lambda/D
    num_px = int(max(64, 2 * np.ceil(1.5 * radius * q / 2) * 2))
    scale = base.lod_mas / q
    return apply_overrides(base, [f"coronagraph.fpm={mask}", f"detector.num_px={num_px}",
                                  f"detector.pixel_scale_mas={scale:.6f}"] + _noise_overrides(photons))


def campaign_2f2f_vs_mask(trials=100, seed=0, photons=None, rms=0.5, iterations=20, progress=None):
    settings = LoopSettings(iterations=iterations, noise=photons is not None)
    rows = []
    config = None
    for k, mask in enumerate(sorted(NIRC2_FOCAL_PLANE_MASKS_MAS, key=NIRC2_FOCAL_PLANE_MASKS_MAS.get)):
        config = mask_config(mask, photons)
        inst = Instrument(config, seed=seed)
        est = make_estimator("2f2f", inst)
        res = run_trials(inst, est, _initial_states(inst, rms, trials, seed + k), settings, progress)
        rows.append({**summarise(config.fpm_radius_lod, res), "mask": mask, "spot_diameter_mas":
                     NIRC2_FOCAL_PLANE_MASKS_MAS[mask], "frame_px": config.detector.num_px})
    return _header(config, settings, "2f2f (exact)", {"initial_rms_rad": rms, "x": "spot radius (lambda/D)",
                                                      "px_per_lod": 2.0, "frame_px": "per row"}), rows


def ff_config(photons=None) -> InstrumentConfig:
    # pripy works on FFT-sampled images: an integer number of px per lambda/D (here 4, with a
    # 4x zero-padded FFT of the 128 px pupil), centred on 2x2 pixels like lowfc's camera grid.
    base = get_preset("keck-nirc2-k")
    return apply_overrides(base, _NO_CORONAGRAPH + [f"detector.pixel_scale_mas={base.lod_mas / 4:.8f}"]
                           + _noise_overrides(photons))


def campaign_ff_vs_rms(trials=100, seed=0, photons=None, iterations=20, progress=None, peer=True, algorithms=("ff",)):
    from .pripy_peer import run_pripy_trials

    config = ff_config(photons)
    settings = LoopSettings(iterations=iterations, noise=photons is not None)
    inst = Instrument(config, seed=seed)
    levels = _rms_levels()
    initials = [_initial_states(inst, rms, trials, seed + k) for k, rms in enumerate(levels)]
    if "ff" not in algorithms or any(a not in ("ff", "model") for a in algorithms):
        raise ValueError(f"ff-vs-rms runs ff (always) and model, got {', '.join(algorithms)}")
    rows = []
    for alg in algorithms:
        inst.detector.rng = np.random.default_rng([seed, 1])  # the same noise draws for every algorithm
        est = make_estimator(alg, inst, **_estimator_options(alg, trials))
        arows = [summarise(rms, run_trials(inst, est, initial, settings, progress)) for rms, initial in zip(levels, initials)]
        rows += [{"algorithm": alg, **r} if len(algorithms) > 1 else r for r in arows]
    extra = {"x": "initial rms (rad)", "peer": None}
    if peer:
        try:
            ff_rows = [r for r in rows if r.get("algorithm", "ff") == "ff"]
            for row, res in zip(ff_rows, run_pripy_trials(config, initials, settings, seed=seed)):
                p = summarise(row["x"], res)
                row.update(pripy_converged_fraction=p["converged_fraction"], pripy_final_rms_median=p["final_rms_median"],
                           pripy_final_rms_mean=p["final_rms_mean"])
            extra["peer"] = "pripy 0.1.8 FastAndFurious, same initial states and instrument, its own process"
        except RuntimeError as e:  # pripy not installed: say so in the header, keep our rows
            extra["peer_error"] = str(e)
    return _header(config, settings, "+".join(algorithms), extra), rows


FIRST_STEP_RULES, FIRST_STEP_LEVELS = ("fit", "sign-of-x"), (0.9, 1.1, 1.3, 1.5)  # first-step: per F&F and 2F2F


def campaign_first_step(trials=60, seed=0, photons=None, iterations=20, progress=None):
    """Both first-step rules for the even signs ('fit' and 'sign-of-x'), F&F and 2F2F."""
    settings = LoopSettings(iterations=iterations, noise=photons is not None)
    rows = []
    for algorithm, config in (("ff", ff_config(photons)),
                              ("2f2f", apply_overrides(get_preset("keck-nirc2-k"), _noise_overrides(photons)))):
        for rule in FIRST_STEP_RULES:
            vrows, _ = _rms_sweep(config, algorithm, FIRST_STEP_LEVELS, trials, seed, settings,
                                     {"first_step": rule}, progress)
            rows += [{**r, "variant": f"{algorithm} first_step={rule}"} for r in vrows]
    return _header(config, settings, "ff and 2f2f, both first-step rules",
                   {"x": "initial rms (rad)", "presets": "ff: keck-nirc2-k without coronagraph; 2f2f: keck-nirc2-k"}), rows


DEFAULT_TD_MODEL = "models/nirc2-vortex-20"
# F&F and 2F2F are not defined on a vortex (a phase mask): beside TD they run on the same pupil,
# modes (the TD instrument's number), initial states and effects behind a classical Lyot mask,
# this one for each TD preset (the preset, its overrides, the label of its rows).
LINEAR_SIBLINGS = {
    "keck-nirc2-lp-vortex": ("keck-nirc2-k", (), "K, corona100"),
    "subaru-vampires-vvc-35": ("subaru-vampires-lyot", ("band.name=F750",), "F750, Lyot 3 lambda/D"),
}
HIGHER_ORDER_MODES = 24  # the static higher orders (--higher-order): this many Noll modes after the corrected ones


def _binned_rows(result, bins: np.ndarray, algorithm: str) -> list[dict]:
    """Rows per initial-rms bin (x its centre) of one run over random initial states."""
    from .closed_loop import TrialResult

    rows = []
    idx = np.digitize(result.initial_rms_rad, bins) - 1
    for b in range(len(bins) - 1):
        sel = idx == b
        if not sel.any():
            continue
        sub = TrialResult(result.initial_rms_rad[sel], result.final_rms_rad[sel], result.history_rms_rad[sel],
                          result.estimate_ms, 0, None if result.final_residual_rad is None else result.final_residual_rad[sel])
        row = summarise(round(0.5 * (bins[b] + bins[b + 1]), 3), sub)
        row.pop("final_mode_abs_median_rad", None)
        rows.append({"algorithm": algorithm, **row})
    return rows


def _effects(photons=None, bandwidth=None, lyot_shift=None, overrides=()) -> list[str]:
    """Overrides of what an instrument adds, the same for TD's instrument and the comparison one."""
    over = list(overrides) + _noise_overrides(photons)
    if bandwidth:
        over += [f"band.bandwidth_fraction={bandwidth:g}", "band.num_wavelengths=5"]
    if lyot_shift:
        over += [f"coronagraph.lyot_stop.shift_x_fraction={lyot_shift:g}"]
    return over


def td_config(photons=None, bandwidth=None, lyot_shift=None, overrides=(), model=DEFAULT_TD_MODEL) -> InstrumentConfig:
    """The instrument ``model`` was trained for (its card), with the effects of a campaign."""
    from ..learning.model_dir import load_card, td_model_list, trained_instrument

    first = td_model_list(model)[0]  # an ensemble's models share the instrument (load_td checks each)
    return apply_overrides(trained_instrument(load_card(first)), _effects(photons, bandwidth, lyot_shift, overrides))


def higher_order_noll(inst: Instrument) -> tuple[int, int]:
    """The Noll range of the campaigns' static higher orders: the 24 modes after the corrected
    ones (22-45 for 20)."""
    lo = inst.first_noll + inst.num_modes
    return lo, lo + HIGHER_ORDER_MODES - 1


def _higher_order_phases(inst: Instrument, rms: float, trials: int, seed: int, noll=None) -> np.ndarray:
    """Static phases over ``noll`` (default ``higher_order_noll``: orthonormal to the corrected
    modes), ``rms`` rad each trial."""
    from ..optics.zernike import make_zernike_modes

    noll = noll or higher_order_noll(inst)
    first = inst.first_noll
    modes = make_zernike_modes(noll[1] - first + 1, inst.system.pupil_grid, first)[noll[0] - first:]
    c = np.random.default_rng([seed, 22]).normal(size=(trials, modes.shape[0]))
    c *= rms / np.linalg.norm(c, axis=1, keepdims=True)
    return c @ modes


def campaign_td(trials=1000, seed=0, photons=None, iterations=16, progress=None, model=DEFAULT_TD_MODEL,
                algorithms=("td",), higher_order=None, bandwidth=None, lyot_shift=None, rms_range=(0.1, 3.5),
                overrides=(), td_precision="fp32", td_views="group", render_overrides=()):
    """The paper's TD campaign on the instrument ``model`` was trained for (the NIRC2 vortex by
    default): random initial states over 0.1-3.5 rad, 16 iterations, gain 0.6, rows per 0.1 rad
    bin of the initial rms; other algorithms on the same states. ``td_precision``: TD's graph
    (and the hybrid's TD), "fp32" or "int8" (``model_dir.load_td_estimator``); ``td_views``: its
    estimate averaged over the instrument's symmetries ("group") or of the pair alone ("single"). ``model``: a model
    directory, or several comma-separated, whose estimates TD averages (``model_dir.load_td``).
    ``render_overrides``: fields the frames are rendered with and the estimators do not know (another
    renderer: ``pupil_px=256``, ``pupil.supersampling=8``), the same initial states in the same modes."""
    from ..learning.model_dir import load_td

    config = td_config(photons, bandwidth, lyot_shift, overrides, model)
    settings = LoopSettings(iterations=iterations, gain=0.6, noise=photons is not None)
    inst = Instrument(config, seed=seed)
    rng = np.random.default_rng(seed)
    rms = rng.uniform(*rms_range, trials)
    initial = np.array([inst.random_aberration(r, rng) for r in rms])
    extra = None if not higher_order else _higher_order_phases(inst, higher_order, trials, seed)
    bins = np.round(np.arange(rms_range[0], rms_range[1] + 1e-9, 0.1), 3)
    linear = [a for a in algorithms if a != "td" and a not in registry.on_request()]
    if linear and config.name not in LINEAR_SIBLINGS:  # refused before any trial runs
        raise ValueError(f"{', '.join(linear)} beside TD needs a classical Lyot sibling of {config.name!r}; there is "
                         f"one for {', '.join(LINEAR_SIBLINGS)}")
    if render_overrides and higher_order:
        raise ValueError("--render-set renders on other pupil samples than the higher orders' phases: give one "
                         "or the other")
    rows, times, views_used = [], {}, td_views
    for alg in algorithms:
        run_inst, label = inst, alg
        if alg in linear:
            # F&F and 2F2F are not defined on the vortex (a phase mask): they run on the same pupil,
            # modes, initial states, noise, bandwidth, stop shift and higher orders behind the
            # TD preset's classical Lyot sibling (NIRC2's smallest mask, in K, for the L' vortex).
            preset, over, where = LINEAR_SIBLINGS[config.name]
            sibling = apply_overrides(get_preset(preset), [*over, f"dm.num_modes={config.dm.num_modes}",
                                                           *_effects(photons, bandwidth, lyot_shift, overrides)])
            run_inst, label = Instrument(sibling, seed=seed), f"{alg} ({where})"
        if alg == "td":
            est = load_td(model, run_inst, precision=td_precision, views=td_views)
            views_used = est.views_used  # what the model allows ("single" for a card without symmetries)
        elif alg in registry.on_request():
            # The estimator's model is the nominal instrument (what it is told, not the bandwidth or the
            # stop shift the frames have); with higher orders present it fits their modes as extra modes.
            opts = _estimator_options(alg, trials, config=td_config(photons, overrides=overrides, model=model),
                                      extra_noll=higher_order_noll(inst) if higher_order else None)
            td = load_td(model, run_inst, precision=td_precision, views=td_views) if alg == "hybrid" else None
            views_used = views_used if td is None else td.views_used
            est = make_estimator(alg, run_inst, td=td, **opts)
        else:
            est = make_estimator(alg, run_inst)
        frames_inst = (run_inst if not render_overrides else
                       Instrument(apply_overrides(run_inst.config, list(render_overrides)), seed=seed))
        frames_inst.detector.rng = np.random.default_rng([seed, 1])  # the same noise draws for every algorithm
        res = run_trials(frames_inst, est, initial, settings, progress, extra_phase_rad=extra)
        rows += _binned_rows(res, bins, label)
        times[label] = float(np.median(res.estimate_ms))
    extra_h = {"model": model, "x": "initial rms (rad), 0.1 rad bins", "estimate_ms_median": times,
               "higher_order_rms_rad": higher_order or 0.0, "lyot_shift_fraction_of_d": lyot_shift or 0.0,
               **({"higher_order_noll": list(higher_order_noll(inst))} if higher_order else {}),
               "algorithms": list(algorithms), "td_precision": td_precision, "td_views": views_used,
               **({"render_overrides": list(render_overrides)} if render_overrides else {})}
    return _header(config, settings, "+".join(algorithms), extra_h), rows


def campaign_td_robust(trials=500, seed=0, photons=None, iterations=16, progress=None, model=DEFAULT_TD_MODEL,
                       algorithms=("td",), higher_order=None, bandwidth=None, lyot_shift=None, overrides=(),
                       td_precision="fp32", td_views="group", render_overrides=()):
    """TD with what an instrument adds (higher orders, noise, bandwidth, Lyot-stop shift, another renderer), up
    to 3 rad."""
    if not (higher_order or photons or bandwidth or lyot_shift or render_overrides):
        raise ValueError("td-robust needs at least one of --higher-order, --photons, --bandwidth, --lyot-shift, "
                         "--render-set")
    return campaign_td(trials, seed, photons, iterations, progress, model, algorithms, higher_order, bandwidth,
                       lyot_shift, rms_range=(0.1, 3.0), overrides=overrides, td_precision=td_precision,
                       td_views=td_views, render_overrides=render_overrides)


def campaign_model_based(trials=1000, seed=0, photons=None, iterations=16, progress=None, model=DEFAULT_TD_MODEL,
                         algorithms=("td", "model", "hybrid"), higher_order=None, bandwidth=None, lyot_shift=None,
                         overrides=(), td_precision="fp32", td_views="group", render_overrides=()):
    """The TD campaign (the model's instrument) with the model-based fit and the hybrid beside TD."""
    return campaign_td(trials, seed, photons, iterations, progress, model, algorithms, higher_order, bandwidth,
                       lyot_shift, overrides=overrides, td_precision=td_precision, td_views=td_views,
                       render_overrides=render_overrides)


def mode_response(estimate: np.ndarray, truth: np.ndarray) -> list[dict]:
    """Per mode (columns of (pairs, modes) arrays): the least-squares ``slope`` of the estimate on
    the truth, their ``correlation`` and the ``sign_accuracy``."""
    out = []
    for e, t in zip(np.asarray(estimate, float).T, np.asarray(truth, float).T):
        out.append({"slope": float(e @ t / (t @ t)), "correlation": float(np.corrcoef(e, t)[0, 1]),
                    "sign_accuracy": float(np.mean(np.sign(e) == np.sign(t)))})
    return out


def campaign_td_modes(trials=300, seed=0, photons=None, progress=None, model=DEFAULT_TD_MODEL, higher_order=None,
                      bandwidth=None, lyot_shift=None, overrides=(), rms_levels=(0.3, 1.0), td_precision="fp32", td_views="group"):
    """Which modes a TD model sees: one estimate per pair, rows per corrected mode (x its Noll index).

    For each rms R of ``rms_levels``: the previous frame at a random error of rms R, the DM change
    -0.6 times that error plus an independent error of 0.3 R rms (a loop step at gain 0.6), the
    current frame after it. Per mode, over the pairs: the ``slope`` of the estimate on the true
    coefficient (1: unbiased; below: shrunk), their ``correlation``, and the ``sign_accuracy``
    (the fraction of pairs whose estimated sign is the true one). The frames go to the network
    as they are (with ``photons``, saturated pixels are not masked as the loop would).
    """
    from ..learning.model_dir import load_td

    config = td_config(photons, bandwidth, lyot_shift, overrides, model)
    inst = Instrument(config, seed=seed)
    est = load_td(model, inst, precision=td_precision, views=td_views)
    td_views = est.views_used
    inst.detector.rng = np.random.default_rng([seed, 1])
    rng = np.random.default_rng(seed)
    noll = np.arange(inst.first_noll, inst.first_noll + inst.num_modes)
    extra = None if not higher_order else _higher_order_phases(inst, higher_order, trials, seed)
    rows = []
    for level in rms_levels:
        before = np.array([inst.random_aberration(level, rng) for _ in range(trials)])
        change = -0.6 * before + np.array([inst.random_aberration(0.3 * level, rng) for _ in range(trials)])
        after = before + change
        frames = [render_frames(inst, c, photons is not None, extra)[0] for c in (before, after)]
        coeff, _ = est.predict(frames[1], frames[0], change)
        if progress is not None:
            progress()
        rows += [{"variant": f"rms {level:g} rad", "x": int(n), "trials": trials, **r}
                 for n, r in zip(noll, mode_response(coeff, after))]
    settings = LoopSettings(iterations=1, gain=0.6, noise=photons is not None)
    extra_h = {"model": model, "td_precision": td_precision, "td_views": td_views, "x": "Noll index of the corrected mode",
               "rms_levels_rad": list(rms_levels),
               "higher_order_rms_rad": higher_order or 0.0, "lyot_shift_fraction_of_d": lyot_shift or 0.0,
               **({"higher_order_noll": list(higher_order_noll(inst))} if higher_order else {})}
    return _header(config, settings, "td", extra_h), rows


SINGLE_MODE_LEVELS = (0.2, 0.3, 0.5, 0.8, 1.2)


def campaign_td_single_mode(trials=None, seed=0, photons=None, iterations=16, progress=None, model=DEFAULT_TD_MODEL,
                            overrides=(), levels=SINGLE_MODE_LEVELS, td_precision="fp32", td_views="group"):
    """TD's loop from a pure error in one corrected mode: for each mode, +a and -a for every a of ``levels``
    (rad), 16 iterations at gain 0.6; a row per mode (x its Noll index) over those 2 len(levels) trials.
    ``trials`` is not taken (the states are the grid); ``seed`` draws the noise."""
    from ..learning.model_dir import load_td

    if trials is not None:
        raise ValueError(f"td-single-mode runs {2 * len(levels)} states a mode (+-{', '.join(map(str, levels))} "
                         "rad): it takes no --trials")
    config = td_config(photons, None, None, overrides, model)
    settings = LoopSettings(iterations=iterations, gain=0.6, noise=photons is not None)
    inst = Instrument(config, seed=seed)
    n, amps = inst.num_modes, np.concatenate([np.asarray(levels, float), -np.asarray(levels, float)])
    initial = np.zeros((n * amps.size, n))
    for k in range(n):
        initial[k * amps.size:(k + 1) * amps.size, k] = amps
    est = load_td(model, inst, precision=td_precision, views=td_views)
    inst.detector.rng = np.random.default_rng([seed, 1])
    res = run_trials(inst, est, initial, settings, progress)
    rows = []
    for k in range(n):
        part = slice(k * amps.size, (k + 1) * amps.size)
        sub = dataclasses.replace(res, initial_rms_rad=res.initial_rms_rad[part], final_rms_rad=res.final_rms_rad[part],
                                  history_rms_rad=res.history_rms_rad[part],
                                  final_residual_rad=None if res.final_residual_rad is None else res.final_residual_rad[part])
        rows.append(summarise(inst.first_noll + k, sub))
    extra_h = {"model": model, "x": "Noll index of the mode in error", "levels_rad": list(map(float, levels)),
               "td_precision": td_precision, "td_views": est.views_used}
    return _header(config, settings, "td", extra_h), rows


CAMPAIGNS = {
    "td": campaign_td,
    "td-single-mode": campaign_td_single_mode,
    "td-modes": campaign_td_modes,
    "model-based": campaign_model_based,
    "td-robust": campaign_td_robust,
    "2f2f-vs-rms": campaign_2f2f_vs_rms,
    "2f2f-vs-mask": campaign_2f2f_vs_mask,
    "2f2f-variants": campaign_2f2f_variants,
    "ff-vs-rms": campaign_ff_vs_rms,
    "first-step": campaign_first_step,
}


def _plot(name: str, header: dict, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if name == "td-modes":
        return _plot_modes(header, rows, path, plt)
    fig, (ax, axc) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    groups = {}
    for r in rows:
        groups.setdefault(r.get("variant", r.get("algorithm", header["algorithm"])), []).append(r)
    for label, g in groups.items():
        x = np.array([r["x"] for r in g])
        ax.errorbar(x, [r["final_rms_mean"] for r in g], yerr=[r["final_rms_sem"] for r in g], marker="o",
                    capsize=3, label=f"{label}: mean +- s.e.")
        ax.plot(x, [r["final_rms_median"] for r in g], ls="--", marker=".", label=f"{label}: median")
        axc.plot(x, [r["converged_fraction"] for r in g], marker="o", label=label)
        if "pripy_final_rms_median" in g[0]:
            ax.plot(x, [r["pripy_final_rms_median"] for r in g], ls=":", marker="s", label="pripy F&F: median")
            axc.plot(x, [r["pripy_converged_fraction"] for r in g], ls=":", marker="s", label="pripy F&F")
    ax.axhline(CONVERGED_RMS_RAD, color="grey", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel(header["x"])
    ax.set_ylabel(f"final residual rms after {header['iterations']} iterations (rad)")
    axc.set_xlabel(header["x"])
    axc.set_ylabel(f"fraction converged (<= {CONVERGED_RMS_RAD} rad)")
    axc.set_ylim(-0.03, 1.03)
    for a in (ax, axc):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    noise = header["noise"] if isinstance(header["noise"], str) else f"{header['noise']['photons_per_frame']:.0e} photons"
    fig.suptitle(f"lowfc evaluate {name}: {header['preset']}, {header['band']} band, {noise}, "
                 f"{rows[0]['trials']} trials a point", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_modes(header: dict, rows: list[dict], path: Path, plt) -> None:
    fig, (ax, axs) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    groups = {}
    for r in rows:
        groups.setdefault(r["variant"], []).append(r)
    for label, g in groups.items():
        x = [r["x"] for r in g]
        ax.plot(x, [r["correlation"] for r in g], marker="o", label=f"{label}: correlation")
        ax.plot(x, [r["slope"] for r in g], ls="--", marker=".", label=f"{label}: slope")
        axs.plot(x, [r["sign_accuracy"] for r in g], marker="o", label=label)
    ax.set_ylabel("estimate against truth, per mode")
    axs.set_ylabel("sign accuracy")
    axs.set_ylim(0.4, 1.02)
    for a in (ax, axs):
        a.set_xlabel(header["x"])
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"lowfc evaluate td-modes: {header['model']} on {header['preset']}, {rows[0]['trials']} pairs a level",
                 fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def campaign_steps(name: str, **kwargs) -> int:
    """How many times the campaign ``name`` calls its ``progress`` with these arguments (its defaults
    for the others): loop iterations of each sweep point, or one per rms level for td-modes."""
    import inspect

    args = inspect.signature(CAMPAIGNS[name]).bind_partial(**kwargs)
    args.apply_defaults()
    a = args.arguments
    sweeps = {"td-modes": len(a.get("rms_levels", ())),
              "2f2f-vs-rms": len(a.get("algorithms", ())) * len(_rms_levels()),
              "ff-vs-rms": len(a.get("algorithms", ())) * len(_rms_levels()),
              "2f2f-vs-mask": len(NIRC2_FOCAL_PLANE_MASKS_MAS),
              "2f2f-variants": len(VARIANTS) * len(VARIANT_LEVELS),
              "first-step": 2 * len(FIRST_STEP_RULES) * len(FIRST_STEP_LEVELS)}
    if name == "td-modes":
        return sweeps[name]
    if name == "td-single-mode":
        return int(a["iterations"])
    runs = sweeps.get(name, len(a.get("algorithms", ())))  # td, td-robust, model-based: one run per algorithm
    return runs * int(a["iterations"])


# The console's columns (header, row key, format), labels first; the per-mode medians stay in the JSON and the report.
_CONSOLE_LABELS = (("algorithm", "algorithm"), ("variant", "variant"), ("mask", "mask"), ("frame px", "frame_px"))
_CONSOLE_NUMBERS = (("converged", "converged_fraction", "{:.2f}"), ("mean±sem (rad)", "final_rms_mean", None),
                    ("median (rad)", "final_rms_median", "{:.3f}"), ("pripy conv.", "pripy_converged_fraction", "{:.2f}"),
                    ("pripy median", "pripy_final_rms_median", "{:.3f}"), ("slope", "slope", "{:.2f}"),
                    ("correlation", "correlation", "{:.2f}"), ("sign accuracy", "sign_accuracy", "{:.2f}"))


def console_table(name: str, header: dict, rows: list[dict]):
    """A campaign's rows as a console table that fits 80 columns, one line a row: x (named by the
    header, e.g. the initial rms in rad), then the final residual rms (rad) over the trials (converged
    fraction, mean±standard error, median) or the per-mode response of td-modes."""
    from ..tables import fitted_table

    labels = [(h, k) for h, k in _CONSOLE_LABELS if any(k in r for r in rows)]
    numbers = [(h, k, f) for h, k, f in _CONSOLE_NUMBERS if any(k in r for r in rows)]
    cells = []
    for r in rows:
        line = [f"{r['x']:.3g}" if isinstance(r["x"], float) else str(r["x"])]
        line += [str(r.get(k, "")) for _, k in labels]
        line += ["" if k not in r else f"{r[k]:.3f}±{r['final_rms_sem']:.3f}" if f is None else f.format(r[k])
                 for _, k, f in numbers]
        cells.append(line)
    heads = [str(header.get("x", "x")).split(",")[0]] + [h for h, _ in labels] + [h for h, _, _ in numbers]
    return fitted_table(f"{name}: {header['algorithm']}, {rows[0]['trials']} trials a point", heads, cells,
                        left=tuple(range(1, 1 + len(labels))))


def run_campaign(name: str, out_dir: str | Path = "out/evaluation", trials: int | None = None, seed: int = 0,
                 photons: float | None = None, console=None, **options) -> dict:
    """Run a campaign, write ``<out>/<name>.json`` and ``.png``, and return the document."""
    from rich.console import Console

    from ..progress import ProgressReport

    if name not in CAMPAIGNS:
        raise ValueError(f"unknown campaign {name!r}; choose from {', '.join(CAMPAIGNS)}")
    console = console or Console()
    fn = CAMPAIGNS[name]
    kwargs = dict(seed=seed, photons=photons, **options)
    if trials is not None:
        if trials < 2:
            raise ValueError(f"--trials must be at least 2 (a standard error needs two), got {trials}")
        kwargs["trials"] = trials
    t0 = time.perf_counter()
    unit = "rms levels" if name == "td-modes" else "loop iterations"
    with ProgressReport(name, campaign_steps(name, **kwargs), unit=unit) as bar:
        header, rows = fn(progress=bar.advance, **kwargs)
    header = {"campaign": name, "seed": seed, "elapsed_s": round(time.perf_counter() - t0, 1), **header}
    doc = {"header": header, "rows": rows}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    suffix = "" if photons is None else f"-{photons:.0e}".replace("+", "")
    for opt, tag in (("higher_order", "ho"), ("bandwidth", "bw"), ("lyot_shift", "lyot")):
        if options.get(opt):
            suffix += f"-{tag}{options[opt]:g}"
    if options.get("td_precision", "fp32") != "fp32":
        suffix += f"-{options['td_precision']}"
    if options.get("td_views", "group") != "group":
        suffix += f"-{options['td_views']}"
    if options.get("render_overrides"):  # e.g. -render-pupil_px256-pupil.supersampling8
        suffix += "-render-" + "-".join(o.replace("=", "") for o in options["render_overrides"])
    json_path, png_path = out / f"{name}{suffix}.json", out / f"{name}{suffix}.png"
    json_path.write_text(json.dumps(doc, indent=2))
    _plot(name, header, rows, png_path)
    console.print(console_table(name, header, rows))
    console.print(f"wrote {json_path} and {png_path}")
    return {**doc, "json_path": str(json_path)}
