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

__all__ = ["NightWorld", "NightSettings", "run_night", "night_groups", "NIGHT_SIBLINGS", "DIVERGED_RMS_RAD"]

DIVERGED_RMS_RAD = 0.5  # a converged loop whose true low-order residual passes this has diverged
CHECKPOINT = "night.checkpoint.pkl"
CHECKPOINT_FORMAT = 1
# the classical-Lyot night beside a phase-mask night, for F&F and 2F2F
NIGHT_SIBLINGS = {"keck-l-night": "keck-k-night"}
LINEAR = ("ff", "2f2f")
ANNULUS_LOD = (2.0, 6.0)


@dataclasses.dataclass(frozen=True)
class NightSettings:
    frames: int = 5000
    gain: float = 0.5
    first_step_gain: float = 0.2
    frames_per_estimate: int = 1
    checkpoint_every: int = 250
    seed: int = 0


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
    lib = None if library is None else {k: library.manifest[k] for k in ("pupil_digest", "seed", "exposures")}
    return {"format": CHECKPOINT_FORMAT, "preset": preset, "frames": frames, "seed": seed, "photons": photons,
            "algorithms": list(algorithms), "frames_per_estimate": average, "library": lib}


class _Row:
    """One loop (an algorithm, or the open or oracle reference) through a night."""

    def __init__(self, name: str, pipeline=None):
        self.name, self.pipeline = name, pipeline
        self.command_rad: np.ndarray | None = None
        self.command_id: int | None = None
        self.residual: list[float] = []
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
                               estimators={alg: _estimator(alg, w.nominal, models)}, limits=limits,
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
        commands = np.stack([r.command_rad for r in self.rows])
        images = w.images(lo[None, :] + commands, other)
        for r, img, c in zip(self.rows, images, commands):
            r.residual.append(float(modal_rms_rad(lo + c)))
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


def _estimator(alg: str, inst: Instrument, models: dict):
    from ..learning.model_dir import load_td

    if alg == "td":
        return load_td(models["td"], inst)
    if alg == "hybrid":
        return make_estimator(alg, inst, td=load_td(models["td"], inst))
    return make_estimator(alg, inst)


def _summary(group: _Group, row: _Row, oracle: _Row, opened: _Row, frames: int) -> dict:
    res = np.asarray(row.residual)
    half = frames // 2
    below = np.nonzero(res <= CONVERGED_RMS_RAD)[0]
    converge = int(below[0]) if below.size and row.name != "open" else None
    after = res[converge:] if converge is not None else res[half:]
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
           "frames_to_converge": converge, "divergences": divergences, "interlock_trips": row.trips,
           "refused_frames": row.refused,
           "estimate_ms_median": float(np.median(row.estimate_ms)) if row.estimate_ms else None}
    if group.world.truth.system.coronagraph == "none":  # F&F's figure: the Strehl ratio (peak over the perfect peak)
        strehl = float(np.mean(row.peak[half:]))
        out.update(strehl=strehl, strehl_vs_oracle=strehl / float(np.mean(oracle.peak[half:])))
    return out


def run_night(out_dir, preset: str = "keck-l-night", algorithms=("td", "model", "hybrid", "2f2f", "ff"),
              frames: int = 5000, photons: float | None = None, seed: int = 0, screens: str | None = None,
              frames_per_estimate: int = 1, model: str | None = None, overrides=(), gain: float = 0.5,
              progress=None, stop_after: int | None = None, checkpoint_every: int = 250, screens_seed: int = 0) -> dict:
    """Run (or resume from ``out_dir``'s checkpoint) a night; writes ``night.json`` and ``night.png`` in
    ``out_dir`` and returns the document. ``screens``: the library of the AO residuals, made with
    ``screens_seed``. ``stop_after``: stop, checkpointed, after that many frames of this call (an interruption)."""
    from .campaigns import DEFAULT_TD_MODEL

    if frames < 10:
        raise ValueError(f"--frames must be at least 10, got {frames}")
    base = apply_overrides(get_preset(preset), list(overrides))
    if photons is not None:
        if base.conditions is None:
            raise ValueError(f"{preset!r} has no conditions")
        base = base.model_copy(update={"conditions": base.conditions.model_copy(update={"photons_per_frame": photons})})
    if base.conditions is None:
        raise ValueError(f"instrument {preset!r} has no conditions: use a night preset (keck-l-night, keck-k-night, "
                         "scexao-night)")
    settings = NightSettings(frames=frames, gain=gain, frames_per_estimate=frames_per_estimate,
                             checkpoint_every=checkpoint_every, seed=seed)
    library = None
    if base.conditions.ao is not None:
        if screens is None:
            raise ValueError(f"{preset} has AO residuals (conditions.ao): give --screens, a library made by lowfc data "
                             f"screens --preset {preset}")
        probe = Instrument(base.observed())
        library = ScreenLibrary(screens, expect=library_identity(base.conditions.ao, base.telescope_diameter_m,
                                                                 probe.system.pupil, screens_seed))
    models = {"td": model or DEFAULT_TD_MODEL}
    groups = []
    for label, sibling, over, algs in night_groups(base, algorithms):  # the siblings share the conditions
        cfg = base if sibling == base.name else apply_overrides(get_preset(sibling), list(overrides))
        if sibling != base.name:
            cfg = cfg.model_copy(update={"conditions": base.conditions.model_copy(
                update={"instrument": get_preset(sibling).conditions.instrument})})
        cfg = apply_overrides(cfg, over)
        groups.append(_Group(label, cfg, algs, library, settings, models))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ident = _identity(base.name, frames, seed, photons, algorithms, frames_per_estimate, library)
    ident.update(gain=gain, overrides=list(overrides), model=models["td"])
    start = 0
    ck = out / CHECKPOINT
    if ck.exists():
        with open(ck, "rb") as f:
            saved = pickle.load(f)
        if saved.get("identity") != ident:
            diff = [k for k in ident if saved.get("identity", {}).get(k) != ident[k]]
            raise ValueError(f"{ck} is the checkpoint of another night ({', '.join(diff)} differ): delete it or "
                             "use another --out")
        for g, st in zip(groups, saved["groups"]):
            g.restore(st)
        start = int(saved["frame"])
    half = frames // 2
    t0 = time.perf_counter()
    done = 0
    for i in range(start, frames):
        for g in groups:
            g.step(i, half)
        done += 1
        if progress is not None:
            progress()
        last = i + 1 == frames
        if not last and ((i + 1) % checkpoint_every == 0 or (stop_after is not None and done >= stop_after)):
            _save(ck, ident, i + 1, groups)
        if stop_after is not None and done >= stop_after and not last:
            return {"stopped_at": i + 1}
    doc = _document(groups, base, settings, library, photons, time.perf_counter() - t0, start, models)
    (out / "night.json").write_text(json.dumps(doc, indent=2))
    _plot_night(groups, doc, out / "night.png")
    if ck.exists():
        ck.unlink()
    return doc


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
                          f(r["frames_to_converge"], "{}"), str(r["divergences"]), str(r["interlock_trips"]),
                          f(r["estimate_ms_median"], "{:.1f}")])
        heads = ["row", "C 2-6", "C/orc", *(["S/orc"] if strehl else []), "LO med", "LO p95", "conv", "div",
                 "trips", "ms"]
        tables.append(fitted_table(f"night {label}: {h['frames']} frames, {h['photons_per_frame']:.0e} photons, "
                                   f"{h['frames_per_estimate']} frame(s) an estimate. C: raw contrast 2-6 lambda/D, "
                                   "/orc: over the oracle's, S: Strehl, LO: true low-order residual (rad), conv: "
                                   "frames to converge, ms: estimate", heads, cells, left=(0,)))
    return tables
