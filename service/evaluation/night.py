"""``lowfc evaluate night``: a long closed loop in a night's conditions, every perturbation at once.

The world (``lowfc.optics.night.NightWorld``) is the nominal instrument under its ``conditions``, its
AO residual screens replayed from a library (``lowfc.files.screen_library``).

Every algorithm runs the daemon's own loop (``lowfc.control.Pipeline``: frame checks, plausibility
gates, interlocks, frame averaging) on the same world, the same screens and the same noise draws as
two references: ``open`` (no low-order loop: the DM flat) and ``oracle`` (the true low-order NCPA
and drift removed exactly before every frame; the AO residuals, the higher orders, the jitter and the
noise stay). F&F and 2F2F are not defined on a phase mask: beside a vortex night they run on its
classical-Lyot sibling night (NIRC2 K, corona100, the same conditions; F&F without the coronagraph),
with their own open and oracle rows.

The true low-order residual is the rms over the corrected modes of NCPA + drift + DM: the AO
residual's own low-order part (zero mean, the AO loop's) is not in it. A loop that opens (an
interlock) is closed again on the next frame, as an operator would, and counted.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import time
from pathlib import Path

import numpy as np

from ..control.limits import LoopLimits
from ..control.pipeline import LoopState
from ..daemon.build import build_pipeline
from ..estimators import make_estimator, registry
from ..files import apply_overrides
from ..files.screen_library import ScreenLibrary, library_identity
from ..optics.instrument import Instrument
from ..optics.night import NightWorld
from ..optics.presets import InstrumentConfig, get_preset
from ..optics.zernike import modal_rms_rad
from .closed_loop import CONVERGED_RMS_RAD

__all__ = ["Night", "NightWorld", "NightSettings", "run_night", "night_groups", "NIGHT_SIBLINGS", "DIVERGED_RMS_RAD"]

DIVERGED_RMS_RAD = 0.5  # a converged loop whose true low-order residual passes this has diverged
CHECKPOINT = "night.checkpoint.pkl"
CHECKPOINT_FORMAT = 1
# the classical-Lyot night beside a phase-mask night, for F&F and 2F2F
NIGHT_SIBLINGS = {"keck-l-night": "keck-k-night"}
ANNULUS_LOD = (2.0, 6.0)


@dataclasses.dataclass(frozen=True)
class NightSettings:
    frames: int = 5000
    gain: float = 0.5
    first_step_gain: float = 0.2
    frames_per_estimate: int = 1
    checkpoint_every: int = 250
    seed: int = 0
    model_extra_modes: int = 0  # Zernike modes after the corrected ones that the model-based fit fits beside them


def night_groups(preset, algorithms) -> list[tuple[str, str, list[str], list[str]]]:
    """[(label, preset, instrument overrides, algorithms)] per instrument of a night (``preset`` a name or a
    configuration): the preset's own for the
    algorithms that apply to its coronagraph; for F&F and 2F2F beside a phase mask its Lyot sibling night
    (2F2F behind its mask, F&F without a coronagraph)."""
    cfg = get_preset(preset) if isinstance(preset, str) else preset
    kind = cfg.coronagraph.kind
    own, lyot, none = [], [], []
    for a in algorithms:
        spec = registry.spec(a)
        if a == "ff":
            (own if kind == "none" else none).append(a)
        elif a == "2f2f" and kind not in ("lyot",):
            lyot.append(a)
        elif not spec.applies_to(kind):
            raise ValueError(f"{a} does not apply to a {kind} coronagraph")
        else:
            own.append(a)
    groups = []
    if own:
        groups.append((cfg.name, cfg.name, [], own))
    if lyot or none:
        sibling = cfg.name if kind == "lyot" else NIGHT_SIBLINGS.get(cfg.name)
        if sibling is None:
            raise ValueError(f"F&F and 2F2F beside {cfg.name!r} ({kind}) need its classical-Lyot sibling night; "
                             f"there is one for {', '.join(NIGHT_SIBLINGS)}")
        if lyot:
            groups.append((sibling, sibling, [], lyot))
        if none:
            groups.append((f"{sibling} (no coronagraph)", sibling, ["coronagraph.kind=none"], none))
    return groups


def _identity(preset, frames, seed, photons, algorithms, average, library) -> dict:
    """What a checkpoint must match to be resumed."""
    lib = None if library is None else {
        **{k: library.manifest[k] for k in ("pupil_digest", "seed", "exposures", "shard_exposures")},
        "crc32": {name: rec["crc32"] for name, rec in library.manifest["shards"].items()}}
    return {"format": CHECKPOINT_FORMAT, "preset": preset, "frames": frames, "seed": seed, "photons": photons,
            "algorithms": list(algorithms), "frames_per_estimate": average, "library": lib}


class _Row:
    """One loop (an algorithm, or the open or oracle reference) through a night."""

    def __init__(self, name: str, pipeline=None):
        self.name, self.pipeline = name, pipeline
        self.command_rad: np.ndarray | None = None
        self.command_id: int | None = None
        self.residual: list[float] = []
        self.total: list[float] = []  # with the AO residual's and the jitter's low-order part
        self.contrast: list[float] = []
        self.peak: list[float] = []
        self.estimate_ms: list[float] = []
        self.trips = 0
        self.refused = 0
        self.mean_image: np.ndarray | None = None
        self.mean_images = 0


class _Group:
    """The rows of one instrument of a night, with its world."""

    def __init__(self, label: str, config: InstrumentConfig, algorithms, screens, settings: NightSettings, models):
        self.label, self.config, self.settings = label, config, settings
        self.world = w = NightWorld(config, screens, settings.seed)
        grid = w.truth.system.camera_grid
        r = np.hypot(np.asarray(grid.x), np.asarray(grid.y)).reshape(w.truth.frame_shape)
        self.annulus = (r >= ANNULUS_LOD[0]) & (r <= ANNULUS_LOD[1])
        self.radius = r
        if not self.annulus.any():
            raise ValueError(f"{label}: no pixel between {ANNULUS_LOD[0]} and {ANNULUS_LOD[1]} lambda/D")
        flat = np.zeros((1, w.truth.num_modes))
        self.peak = float(w.truth.images(flat, coronagraph=False, include_extra=False)[0].max())
        self.rows = [_Row("open"), _Row("oracle")]
        n = w.truth.num_modes
        self.rows[0].command_rad = np.zeros(n)
        for alg in algorithms:
            # the daemon's loop and limits, but for the watchdogs of the wall clock (a night runs faster than one)
            limits = LoopLimits(camera_timeout_s=None, dm_timeout_s=None, frame_time_window_s=None)
            p = build_pipeline(w.nominal, algorithm=alg, gain=settings.gain, first_step_gain=settings.first_step_gain,
                               estimators={alg: _estimator(alg, w.nominal, models, settings.model_extra_modes)},
                               limits=limits,
                               frames_per_estimate=settings.frames_per_estimate)
            p.set_state(LoopState.CLOSED)
            row = _Row(alg, p)
            row.command_rad = np.zeros(n)
            self.rows.append(row)

    def step(self, i: int, half: int) -> None:
        w = self.world
        w.advance_drift(i)
        lo = w.low_order_rad()
        self.rows[1].command_rad = -lo  # the oracle: the true low-order NCPA removed before the frame
        other = w.other_phase(i)
        seen = w.low_order_of(other)
        commands = np.stack([r.command_rad for r in self.rows])
        images = w.images(lo[None, :] + commands, other)
        for r, img, c in zip(self.rows, images, commands):
            r.residual.append(float(modal_rms_rad(lo + c)))
            r.total.append(float(modal_rms_rad(lo + c + seen)))
            r.contrast.append(float(img[self.annulus].mean() / self.peak))
            r.peak.append(float(img.max() / self.peak))
            if i >= half:
                r.mean_image = img.copy() if r.mean_image is None else r.mean_image + img
                r.mean_images += 1
            if r.pipeline is None:
                continue
            adu = w.read(img, i)
            t0 = time.perf_counter()
            res = r.pipeline.step(adu, i + 1, dm_command_id=r.command_id)
            dt = 1e3 * (time.perf_counter() - t0)
            if res.estimate is not None:
                r.estimate_ms.append(dt)
            if not res.accepted:
                r.refused += 1
            if res.command_rad is not None:
                r.command_rad, r.command_id = np.asarray(res.command_rad, dtype=np.float64), res.command_id
            if r.pipeline.state is not LoopState.CLOSED:  # an interlock opened it: closed again, as an operator would
                r.trips += 1
                r.pipeline.set_state(LoopState.CLOSED)

    # -- checkpoint ------------------------------------------------------------------------------
    def state(self) -> dict:
        rows = []
        for r in self.rows:
            d = {k: v for k, v in vars(r).items() if k != "pipeline"}
            if r.pipeline is not None:
                est = r.pipeline.estimators
                r.pipeline.estimators = {}
                try:
                    d["pipeline"] = pickle.dumps(r.pipeline)
                finally:
                    r.pipeline.estimators = est
                d["memory"] = {k: e.memory() for k, e in est.items()}
            rows.append(d)
        return {"drift_rad": self.world.drift_rad.copy(), "rows": rows}

    def restore(self, state: dict) -> None:
        self.world.drift_rad = np.asarray(state["drift_rad"])
        for r, d in zip(self.rows, state["rows"]):
            est = None if r.pipeline is None else r.pipeline.estimators
            for k, v in d.items():
                if k not in ("pipeline", "memory"):
                    setattr(r, k, v)
            if est is not None:
                r.pipeline = pickle.loads(d["pipeline"])
                r.pipeline.estimators = est
                for k, e in est.items():
                    e.restore_memory(d["memory"][k])


def _estimator(alg: str, inst: Instrument, models: dict, extra_modes: int = 0):
    """The estimator of a row; the model-based fit (alone and the hybrid's) fits ``extra_modes`` Zernike modes
    after the corrected ones beside them (as the campaigns do with higher orders), none for another basis."""
    from ..learning.model_dir import load_td

    extra = {}
    if alg in registry.on_request() and extra_modes > 0 and inst.config.dm.basis == "zernike":
        lo = inst.first_noll + inst.num_modes
        extra = {"extra_noll": (lo, lo + extra_modes - 1)}
    if alg == "td":
        return load_td(models["td"], inst)
    if alg == "hybrid":
        return make_estimator(alg, inst, td=load_td(models["td"], inst), **extra)
    return make_estimator(alg, inst, **extra)


def _summary(group: _Group, row: _Row, oracle: _Row, opened: _Row, frames: int) -> dict:
    res = np.asarray(row.residual)
    half = frames // 2
    below = np.nonzero(res <= CONVERGED_RMS_RAD)[0]
    converge = int(below[0]) if below.size and row.name != "open" else None
    window = slice(converge, None) if converge is not None else slice(half, None)
    after = res[window]
    total = np.asarray(row.total)[window]
    divergences = 0
    if converge is not None:
        up = after > DIVERGED_RMS_RAD
        divergences = int(np.count_nonzero(up[1:] & ~up[:-1]) + up[0])
    contrast = float(np.mean(row.contrast[half:]))
    out = {"algorithm": row.name, "instrument": group.label,
           "contrast_2_6_lod": contrast,
           "contrast_vs_oracle": contrast / float(np.mean(oracle.contrast[half:])),
           "contrast_vs_open": contrast / float(np.mean(opened.contrast[half:])),
           "lo_residual_median_rad": float(np.median(after)), "lo_residual_p95_rad": float(np.percentile(after, 95)),
           "lo_total_median_rad": float(np.median(total)),
           "frames_to_converge": converge, "divergences": divergences, "interlock_trips": row.trips,
           "refused_frames": row.refused,
           "estimate_ms_median": float(np.median(row.estimate_ms)) if row.estimate_ms else None}
    if group.world.truth.system.coronagraph == "none":  # F&F's figure: the Strehl ratio (peak over the perfect peak)
        strehl = float(np.mean(row.peak[half:]))
        out.update(strehl=strehl, strehl_vs_oracle=strehl / float(np.mean(oracle.peak[half:])))
    return out


class Night:
    """A night ready to run (or to resume from ``out_dir``'s checkpoint): its configuration checked, its screen
    library opened, its estimators built. ``run`` goes through its frames; ``start`` is the first of them."""

    def __init__(self, out_dir, preset: str = "keck-l-night", algorithms=("td", "model", "hybrid", "2f2f", "ff"),
                 frames: int = 5000, photons: float | None = None, seed: int = 0, screens: str | None = None,
                 frames_per_estimate: int = 1, model: str | None = None, overrides=(), gain: float = 0.5,
                 checkpoint_every: int = 250, screens_seed: int = 0, model_extra_modes: int = 0):
        from .campaigns import DEFAULT_TD_MODEL

        if frames < 10:
            raise ValueError(f"--frames must be at least 10, got {frames}")
        base = apply_overrides(get_preset(preset), list(overrides))
        if base.conditions is None:
            raise ValueError(f"instrument {preset!r} has no conditions: use a night preset (keck-l-night, "
                             "keck-k-night, scexao-night)")
        if photons is not None:
            base = base.model_copy(update={"conditions": base.conditions.model_copy(
                update={"photons_per_frame": photons})})
        self.base, self.photons = base, photons
        if not 0 <= model_extra_modes <= 100:
            raise ValueError(f"--model-extra-modes must be in 0-100, got {model_extra_modes}")
        self.settings = settings = NightSettings(frames=frames, gain=gain, frames_per_estimate=frames_per_estimate,
                                                 checkpoint_every=checkpoint_every, seed=seed,
                                                 model_extra_modes=model_extra_modes)
        self.library = library = None
        if base.conditions.ao is not None:
            if screens is None:
                raise ValueError(f"{preset} has AO residuals (conditions.ao): give --screens, a library made by lowfc "
                                 f"data screens --preset {preset}")
            probe = Instrument(base.observed())
            self.library = library = ScreenLibrary(screens, expect=library_identity(
                base.conditions.ao, base.telescope_diameter_m, probe.system.pupil, screens_seed))
        self.models = {"td": model or DEFAULT_TD_MODEL}
        self.out = Path(out_dir)
        self.checkpoint = self.out / CHECKPOINT
        self.identity = _identity(base.name, frames, seed, photons, algorithms, frames_per_estimate, library)
        self.identity.update(gain=gain, overrides=list(overrides), model=self.models["td"],
                             model_extra_modes=model_extra_modes)
        saved = None
        if self.checkpoint.exists():  # checked before the estimators are built
            try:
                with open(self.checkpoint, "rb") as f:
                    saved = pickle.load(f)
            except Exception as e:  # a truncated or foreign file: said, not a traceback
                raise ValueError(f"{self.checkpoint} cannot be read ({type(e).__name__}: {e}): delete it to start "
                                 "the night again") from None
            if saved.get("identity") != self.identity:
                diff = [k for k in self.identity if saved.get("identity", {}).get(k) != self.identity[k]]
                raise ValueError(f"{self.checkpoint} is the checkpoint of another night ({', '.join(diff)} differ): "
                                 "delete it or use another --out")
        self.groups = []
        for label, sibling, over, algs in night_groups(base, algorithms):  # the siblings share the conditions
            cfg = base if sibling == base.name else apply_overrides(get_preset(sibling), list(overrides))
            if sibling != base.name:
                cfg = cfg.model_copy(update={"conditions": base.conditions.model_copy(
                    update={"instrument": get_preset(sibling).conditions.instrument})})
            self.groups.append(_Group(label, apply_overrides(cfg, over), algs, library, settings, self.models))
        self.start = 0
        if saved is not None:
            for g, st in zip(self.groups, saved["groups"]):
                g.restore(st)
            self.start = int(saved["frame"])

    def run(self, progress=None, stop_after: int | None = None) -> dict:
        """Writes ``night.json`` and ``night.png`` in the output folder and returns the document. ``stop_after``:
        stop, checkpointed, after that many frames of this call (an interruption): returns ``{"stopped_at"}``."""
        frames, every = self.settings.frames, self.settings.checkpoint_every
        self.out.mkdir(parents=True, exist_ok=True)
        half = frames // 2
        t0 = time.perf_counter()
        done = 0
        for i in range(self.start, frames):
            for g in self.groups:
                g.step(i, half)
            done += 1
            if progress is not None:
                progress()
            last = i + 1 == frames
            if not last and ((i + 1) % every == 0 or (stop_after is not None and done >= stop_after)):
                _save(self.checkpoint, self.identity, i + 1, self.groups)
            if stop_after is not None and done >= stop_after and not last:
                return {"stopped_at": i + 1}
        doc = _document(self.groups, self.base, self.settings, self.library, self.photons, time.perf_counter() - t0,
                        self.start, self.models)
        (self.out / "night.json").write_text(json.dumps(doc, indent=2))
        _plot_night(self.groups, doc, self.out / "night.png")
        if self.checkpoint.exists():
            self.checkpoint.unlink()
        return doc


def run_night(out_dir, preset: str = "keck-l-night", algorithms=("td", "model", "hybrid", "2f2f", "ff"),
              progress=None, stop_after: int | None = None, **options) -> dict:
    """Run (or resume) a night (``Night``'s options); returns its document."""
    return Night(out_dir, preset, algorithms, **options).run(progress, stop_after)


def _save(path: Path, ident: dict, frame: int, groups) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump({"identity": ident, "frame": frame, "groups": [g.state() for g in groups]}, f)
    tmp.replace(path)


def _document(groups, base: InstrumentConfig, settings: NightSettings, library, photons, seconds, start, models):
    rows = []
    for g in groups:
        oracle, opened = g.rows[1], g.rows[0]
        rows += [_summary(g, r, oracle, opened, settings.frames) for r in g.rows]
    c = base.conditions
    header = {"campaign": "night", "preset": base.name, "frames": settings.frames, "seed": settings.seed,
              "photons_per_frame": photons or c.photons_per_frame, "gain": settings.gain,
              "first_step_gain": settings.first_step_gain, "frames_per_estimate": settings.frames_per_estimate,
              "model_extra_modes": settings.model_extra_modes,
              "td_model": models["td"], "conditions": c.model_dump(mode="json"),
              "instruments": {g.label: {"config_id": g.world.nominal.config.config_id,
                                        "wavelength_um": g.config.wavelength_um,
                                        "coronagraph": g.world.truth.system.coronagraph} for g in groups},
              "wall_time_min": round(settings.frames * c.frame_period_s / 60.0, 1),
              "annulus_lod": list(ANNULUS_LOD), "converged_threshold_rad": CONVERGED_RMS_RAD,
              "diverged_threshold_rad": DIVERGED_RMS_RAD,
              "contrast": "mean over the second half of the night of the noise-free frame's mean intensity in the "
                          "annulus over the unocculted, unaberrated peak",
              "lo_residual": "rms over the corrected modes of the true NCPA + drift + DM, from the frame the row "
                             "first reaches the converged threshold (the second half for open loop)",
              "lo_total": "the same with the exposure's AO residual and jitter projected on the corrected modes "
                          "(all the low-order phase of the frame)",
              "library": None if library is None else {"directory": str(library.directory),
                                                      "exposures": library.exposures,
                                                      "replays": library.wraps(settings.frames)},
              "elapsed_s": round(seconds, 1), "resumed_at_frame": start or None}
    return {"header": header, "rows": rows}


def _plot_night(groups, doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(groups), 3, figsize=(15, 4.0 * len(groups)), constrained_layout=True, squeeze=False)
    for g, (ax_r, ax_c, ax_p) in zip(groups, axes):
        for r in g.rows:
            ax_r.plot(r.residual, lw=0.7, label=r.name)
            ax_c.plot(r.contrast, lw=0.7, label=r.name)
            if r.mean_image is not None:
                img = r.mean_image / r.mean_images / g.peak
                edges = np.arange(0.0, g.radius.max() + 0.25, 0.25)
                idx = np.digitize(g.radius.ravel(), edges)
                prof = [img.ravel()[idx == k].mean() for k in range(1, len(edges)) if np.any(idx == k)]
                ax_p.semilogy(edges[1:len(prof) + 1] - 0.125, prof, label=r.name)
        ax_r.set_yscale("log")
        ax_r.axhline(CONVERGED_RMS_RAD, color="grey", lw=0.6)
        ax_r.set_ylabel("true low-order residual (rad rms)")
        ax_c.set_yscale("log")
        ax_c.set_ylabel(f"raw contrast {ANNULUS_LOD[0]:g}-{ANNULUS_LOD[1]:g} lambda/D")
        ax_p.set_xlabel("radius (lambda_0/D)")
        ax_p.set_ylabel("contrast, mean frame of the second half")
        for a in (ax_r, ax_c):
            a.set_xlabel("frame")
        for a in (ax_r, ax_c, ax_p):
            a.grid(alpha=0.3)
            a.legend(fontsize=7)
        ax_r.set_title(g.label, fontsize=9)
    h = doc["header"]
    fig.suptitle(f"lowfc evaluate night: {h['preset']}, {h['frames']} frames, {h['photons_per_frame']:.0e} photons, "
                 f"{h['frames_per_estimate']} frame(s) an estimate", fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def night_tables(doc: dict) -> list:
    """A night's rows as console tables of 80 columns, one an instrument."""
    from ..tables import fitted_table

    def f(v, fmt):
        return "-" if v is None else fmt.format(v)

    h = doc["header"]
    tables = []
    for label in dict.fromkeys(r["instrument"] for r in doc["rows"]):
        rows = [r for r in doc["rows"] if r["instrument"] == label]
        strehl = any("strehl" in r for r in rows)
        cells = []
        for r in rows:
            cells.append([r["algorithm"], f(r["contrast_2_6_lod"], "{:.1e}"), f(r["contrast_vs_oracle"], "{:.2f}"),
                          *([f(r.get("strehl_vs_oracle"), "{:.3f}")] if strehl else []),
                          f(r["lo_residual_median_rad"], "{:.3f}"), f(r["lo_residual_p95_rad"], "{:.3f}"),
                          f(r["lo_total_median_rad"], "{:.3f}"),
                          f(r["frames_to_converge"], "{}"), f"{r['divergences']}/{r['interlock_trips']}",
                          f(r["estimate_ms_median"], "{:.1f}")])
        heads = ["row", "C 2-6", "C/orc", *(["S/orc"] if strehl else []), "LO med", "LO p95", "tot",
                 "conv", "div/ trip", "ms"]
        tables.append(fitted_table(f"night {label}: {h['frames']} frames, {h['photons_per_frame']:.0e} photons, "
                                   f"{h['frames_per_estimate']} frame(s) an estimate. C: raw contrast 2-6 lambda/D, "
                                   "/orc: over the oracle's, S: Strehl, LO: true low-order residual (rad), conv: "
                                   "frames to converge, div/trip: divergences and interlock trips, tot: with the AO residual's low orders, ms: "
                                   "estimate", heads, cells, left=(0,)))
    return tables


def markdown_table(doc: dict) -> str:
    """A night's rows as a markdown table (``lowfc report``)."""
    h = doc["header"]
    c = h["conditions"]
    ao = c.get("ao") or {}

    def f(v, fmt):
        return "-" if v is None else fmt.format(v)

    lines = [f"`night` ({h['preset']}; {h['frames']} frames of {c['frame_period_s']:g} s; "
             f"{h['photons_per_frame']:.0e} photons a frame; {h['frames_per_estimate']} frame(s) an estimate; gain "
             f"{h['gain']}; AO {ao.get('simulator', 'none')} r0 {ao.get('r0_m', '-')} m, {ao.get('subapertures', '-')} "
             f"subapertures, {ao.get('samples_per_exposure', '-')} samples of {ao.get('exposure_steps', '-')} steps a "
             f"frame; seed {h['seed']}; {h['elapsed_s']} s)", "",
             "| instrument | row | contrast 2-6 l/D | / oracle | / open | Strehl / oracle | LO median (rad) | "
             "LO p95 (rad) | LO total median (rad) | frames to converge | divergences | interlock trips | estimate ms |",
             "|" + "---|" * 13]
    for r in doc["rows"]:
        lines.append("| " + " | ".join([
            r["instrument"], r["algorithm"], f(r["contrast_2_6_lod"], "{:.2e}"), f(r["contrast_vs_oracle"], "{:.2f}"),
            f(r["contrast_vs_open"], "{:.2f}"), f(r.get("strehl_vs_oracle"), "{:.3f}"),
            f(r["lo_residual_median_rad"], "{:.3f}"), f(r["lo_residual_p95_rad"], "{:.3f}"),
            f(r["lo_total_median_rad"], "{:.3f}"), f(r["frames_to_converge"], "{}"), str(r["divergences"]), str(r["interlock_trips"]),
            f(r["estimate_ms_median"], "{:.1f}")]) + " |")
    return "\n".join(lines)


def statistics_table(doc: dict) -> str:
    """``library_statistics`` as a markdown table (``lowfc report``)."""
    p, c = doc["psd_over_von_karman"], doc["low_order_correlation"]
    ao = doc["ao"]
    head = (f"AO residual screens of `{doc['preset']}` ({ao['simulator']}, {ao['subapertures']} subapertures at "
            f"{ao['loop_rate_hz']:g} Hz, r0 {ao['r0_m']} m; the first {doc['exposures']} exposures)")
    rows = [("residual rms", f"{doc['rms_nm']:.1f} nm = {doc['rms_rad']:.3f} rad at {doc['wavelength_um']} um"),
            ("low-order part a frame (corrected modes)", f"{doc['low_order_rms_rad']:.3f} rad rms"),
            ("its correlation 1, 2, 4, 8 frames apart", ", ".join(f"{c[k]:.2f}" for k in ("1", "2", "4", "8") if k in c)),
            ("PSD / von Karman below 0.5 f_c", f"{p['below_0.5_fc']:.3g}"),
            ("PSD / von Karman 0.5 to 1 f_c", f"{p['0.5_to_1_fc']:.3g}"),
            ("PSD / von Karman 1.5 to 4 f_c", f"{p['1.5_to_4_fc']:.3g}")]
    return "\n".join([head, "", "| quantity | value |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)])


def library_statistics(config: InstrumentConfig, library: ScreenLibrary, exposures: int = 1000) -> dict:
    """What a screen library holds for a night's instrument, over its first ``exposures``: the residual's rms
    (nm, and rad at lambda_0), its low-order part a frame (the exposure's mean projected on the corrected
    modes, rad), that part's correlation from frame to frame, and the spatial PSD over the von Karman PSD
    inside and beyond the control radius."""
    from ..optics.ao_residuals import residual_psd, von_karman_psd

    world = NightWorld(config, library, 0)
    ao = config.conditions.ao
    n = min(int(exposures), library.exposures)
    inside = world.truth.system.pupil > 0
    lo, sq, psd = [], 0.0, []
    for i in range(n):
        e = library.exposure(i).astype(np.float64)
        sq += float(np.mean(e[:, inside] ** 2))
        lo.append(world.low_order_of(e * world._to_rad))
        if i % max(1, n // 20) == 0:
            psd.append(e)
    lo = np.asarray(lo)
    f, p = residual_psd(np.concatenate(psd), world.truth.system.pupil, config.telescope_diameter_m)
    x = f / (ao.subapertures / (2 * config.telescope_diameter_m))
    ratio = p / von_karman_psd(f, ao.r0_m, ao.L0_m)
    rms_nm = float(np.sqrt(sq / n))
    power = float(np.mean(np.sum(lo ** 2, axis=1)))
    corr = {str(k): float(np.mean(np.sum(lo[:-k] * lo[k:], axis=1)) / power) for k in (1, 2, 4, 8) if k < n}
    return {"kind": "screen-statistics", "preset": config.name, "library": str(library.directory),
            "ao": ao.model_dump(mode="json"), "exposures": n, "rms_nm": rms_nm, "rms_rad": rms_nm * world._to_rad,
            "wavelength_um": config.wavelength_um, "low_order_rms_rad": float(np.sqrt(power)),
            "low_order_mode_rms_rad": np.sqrt(np.mean(lo ** 2, axis=0)).round(4).tolist(),
            "low_order_correlation": corr,
            "psd_over_von_karman": {"below_0.5_fc": float(np.median(ratio[x < 0.5])),
                                    "0.5_to_1_fc": float(np.median(ratio[(x >= 0.5) & (x < 1.0)])),
                                    "1.5_to_4_fc": float(np.median(ratio[(x > 1.5) & (x < 4.0)]))}}
