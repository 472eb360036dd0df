"""``lowfc replay``: estimators run offline over a recorded sequence of camera frames.

A sequence is a list of steps: a raw camera frame, the DM command in effect during it (absolute,
in the instrument's modes, None where unknown) and, where the record holds one, another system's
estimate of that frame's residual (the *reference*) and its Strehl. Sources:

* a ``lowfc record`` FITS file: the commands in effect from the frames' ``dm_command_id``, the
  daemon's own estimates as the reference;
* a run written one folder per iteration (``lowfc.files.read_iteration_run``), as the Keck
  focal-plane wavefront-sensing runs of mb2448/FPWFSC: see ``sequence_from_iteration_run``;
* FITS/.npy frames, a cube or a folder (``lowfc.files.read_frames``): no command known, so each
  frame is estimated alone (F&F's even signs are then unresolved, and say so);

Every frame goes through one ``CameraCalibration`` (the daemon's steps), then each estimator, paired
as the daemon pairs frames (``lowfc.control.FramePairing``), with the frame before it or, where the
record's estimates were made so (``pair_with='next'``), with the frame after it. Per frame and
estimator a row: the estimate, its rms, the agreement with the reference (correlation over all
modes, odd and even modes, and the rms ratio) and the Strehl (instruments without a coronagraph:
``lowfc.estimators.calibration.strehl_ratio`` of the calibrated frame against the source's
reference PSF or the model's unaberrated one). Correlation here is the uncentred one, the cosine
between the two coefficient vectors: modal coefficients have no meaningful mean.

``replay_sequence`` returns the document; ``write_replay`` writes ``replay.json`` and
``replay.png`` into a folder, whole or not at all.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..control import FramePairing
from ..estimators import FrameError
from ..estimators.calibration import CameraCalibration, strehl_ratio
from ..optics.modes import basis_name, make_modes
from ..optics.zernike import modal_rms_rad

__all__ = ["KECK_FPWFSC_MAP_EXTENT_D", "ReplayStep", "ReplaySequence", "agreement", "calibration_for",
           "markdown_table", "replay_sequence", "sequence_from_frames", "sequence_from_iteration_run",
           "sequence_from_record",
           "write_replay"]

# The pupil maps of the Keck FPWFSC runs span 11.3 m (their pupil grid) for the 10.9 m aperture.
KECK_FPWFSC_MAP_EXTENT_D = 11.3 / 10.9
# Default (centring, normalisation) by source: a lowfc record is the instrument's own camera (centred,
# ADU over the detector's background); the Keck runs' frames are registered already and their software
# scales each to its peak; other frames are registered on the first and normalised to the model's light.
CALIBRATION_DEFAULTS = {"lowfc-record": ("none", "photons"), "iteration-run": ("none", "peak"),
                        "frames": ("reference", "total")}

EVEN_NOISE_FLOOR_RAD = 0.3  # the reference rms under which even-mode agreement is reported apart


@dataclass
class ReplayStep:
    iteration: int
    image: np.ndarray  # the raw camera frame
    source: str  # the file (and frame of a cube) it came from
    command_rad: np.ndarray | None = None  # the DM command in effect during it (absolute), None: unknown
    reference_rad: np.ndarray | None = None  # another system's estimate of this frame's residual
    reference_strehl: float | None = None


@dataclass
class ReplaySequence:
    source: str
    kind: str  # a key of CALIBRATION_DEFAULTS
    steps: list[ReplayStep]
    reference_name: str | None = None  # whose estimates the references are
    preset: str | None = None  # the instrument preset the source names, if any
    pair_with: str = "previous"  # or "next": the frame each is estimated with
    reference_psf: np.ndarray | None = None  # the source's unaberrated PSF (raw), for the Strehl
    basis: str | None = None  # the basis of its commands and estimates, where the source says (a record's BASIS)
    camera_digest: str | None = None  # a raw camera's record: the digest of the daemon's calibration (CAMCALSH)


def sequence_from_record(path) -> ReplaySequence:
    """A ``lowfc record`` file as a sequence (see the module docstring)."""
    from ..files import FrameFileError, read_loop_record

    rec = read_loop_record(path)
    steps = []
    for k, f in enumerate(rec.frames):
        cmd = rec.commands.get(f.dm_command_id) if f.dm_command_id is not None else None
        if f.dm_command_id is not None and cmd is None:
            raise FrameFileError(f"{rec.path}: frame {f.frame_id} names DM command {f.dm_command_id}, which the "
                                 "record does not hold")
        steps.append(ReplayStep(k, f.image, f.source, cmd, rec.estimates.get(f.frame_id)))
    return ReplaySequence(str(rec.path), "lowfc-record", steps, "the daemon's estimates (TELEMTAB)",
                          rec.header.get("PRESET") or None, basis=rec.header.get("BASIS") or None,
                          camera_digest=rec.header.get("CAMCALSH") or None)


def sequence_from_iteration_run(path, inst, map_extent_d: float = KECK_FPWFSC_MAP_EXTENT_D,
                                estimate_file: str = "phase_estimate", frame_file: str = "processed.fits",
                                reference_file: str = "reference PSF") -> ReplaySequence:
    """A run written one folder per iteration by a loop that integrates its estimates, as the Keck runs.

    Each ``iter_k`` holds the frame taken in iteration k (``frame_file``) and the loop's integrator after
    it, a pupil phase map (``estimate_file``, rad, ``map_extent_d`` D across, the instrument's
    orientation); ``config.json`` the loop's gain and leak (LOOP_SETTINGS ``gain``, ``leak factor``).
    The integrator I_k = leak I_(k-1) + gain e_k holds e_k, the estimate of the frame of iteration
    k - 1 (its even sign from the pair of that frame and the next); the DM applies -I: the command
    in effect during the frame of iteration j is -I_(j-1). That is the DM change as the loop's
    software assumed it in its own estimates (the Keck runs sent -3 I to their DM, in its units):
    the agreement is with those estimates. Maps are projected on the instrument's
    modes (least squares over the pupil). ``metadata.json``'s ``strehl_ratio`` of iteration k is
    the frame of k - 1's. Frames are estimated with the next frame (``pair_with='next'``)."""
    import hcipy

    from ..files import FrameFileError, read_iteration_run

    run = read_iteration_run(path, frame_file)
    loop = run.config.get("LOOP_SETTINGS", {})
    try:
        gain, leak = float(loop["gain"]), float(loop["leak factor"])
    except (KeyError, TypeError, ValueError):
        raise FrameFileError(f"{run.path}/config.json: no LOOP_SETTINGS gain and leak factor (the loop law that "
                             "turns the integrator back into estimates)") from None
    if not 0 < gain <= 1 or not 0 < leak <= 1:
        raise FrameFileError(f"{run.path}/config.json: gain {gain} and leak factor {leak} must be in (0, 1]")
    maps = []
    for k, products in zip(run.iterations, run.products):
        m = products.get(estimate_file)
        if m is None or m.ndim != 2 or m.shape[0] != m.shape[1]:
            raise FrameFileError(f"{run.path}/iter_{k:03d}: no square {estimate_file} map"
                                 + ("" if m is None else f" (shape {m.shape})"))
        if maps and m.shape != maps[0].shape:
            raise FrameFileError(f"{run.path}/iter_{k:03d}/{estimate_file}: shape {m.shape}, the run's {maps[0].shape}")
        maps.append(m)
    n = maps[0].shape[0]
    grid = hcipy.make_pupil_grid(n, map_extent_d)
    pupil = np.asarray(hcipy.evaluate_supersampled(hcipy.make_circular_aperture(1.0), grid, 8)) > 0.5
    for k, m in zip(run.iterations, maps):
        if not np.isfinite(m.ravel()[pupil]).all():
            raise FrameFileError(f"{run.path}/iter_{k:03d}/{estimate_file}: NaN or infinite phase in the pupil")
    modes = make_modes(inst.config.dm, inst.system.pupil_grid, evaluate_on=grid)
    modes = np.concatenate([np.ones((1, modes.shape[1])), modes])  # piston, not among the modes: fitted apart
    fit = np.linalg.pinv(modes[:, pupil].T)
    integ = {k: (fit @ m.ravel()[pupil])[1:] for k, m in zip(run.iterations, maps)}
    integ[-1] = np.zeros(inst.num_modes)  # the integrator before the first iteration
    meta = dict(zip(run.iterations, run.metadata))
    steps = []
    for k, frame in zip(run.iterations, run.frames):
        # the command during this frame needs the integrator of iteration k - 1, its estimate (held by
        # iteration k + 1) the integrators of k and k + 1: unknown (None) across a gap or at a first
        # iteration that is not 0
        command = -integ[k - 1] if k - 1 in integ else None
        estimate = (integ[k + 1] - leak * integ[k]) / gain if k + 1 in integ else None
        strehl = meta[k + 1].get("strehl_ratio") if k + 1 in meta else None
        steps.append(ReplayStep(k, frame.image, frame.source, command, estimate,
                                None if strehl is None else float(strehl)))
    ref = run.products[0].get(reference_file)
    return ReplaySequence(str(run.path), "iteration-run", steps,
                          f"the run's own estimates ({estimate_file}, de-integrated at gain {gain:g}, leak {leak:g})",
                          pair_with="next", reference_psf=ref)


def sequence_from_frames(path) -> ReplaySequence:
    """Frames without commands (see the module docstring)."""
    from ..files import read_frames

    return ReplaySequence(str(path), "frames", [ReplayStep(k, f.image, f.source)
                                                for k, f in enumerate(read_frames(path))])


def calibration_for(inst, *, centre: str | None = None, normalisation: str | None = None,
                    kind: str = "frames", dark=None, flat=None, bad_pixels=None, reference=None) -> CameraCalibration:
    """The calibration of a source's frames for ``inst``'s estimators: the source kind's defaults
    (``CALIBRATION_DEFAULTS``) where centring or normalisation are not given."""
    det = inst.config.detector
    centre = centre or CALIBRATION_DEFAULTS[kind][0]
    normalisation = normalisation or CALIBRATION_DEFAULTS[kind][1]
    if dark is None and kind == "lowfc-record":
        dark = det.background_e_per_px / det.gain_e_per_adu
    flat_frame = inst.images(np.zeros(inst.num_modes))[0]
    return CameraCalibration(int(flat_frame.shape[0]), float(inst.unocculted_peak), float(flat_frame.sum()),
                             dark=dark, flat=flat, bad_pixels=bad_pixels, centre=centre, normalisation=normalisation,
                             reference=reference, photons_per_frame=det.photons_per_frame / det.gain_e_per_adu)


def _cosine(a: np.ndarray, b: np.ndarray) -> float | None:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return None if na == 0 or nb == 0 else float(a @ b / (na * nb))


def agreement(estimate: np.ndarray, reference: np.ndarray, parity: np.ndarray) -> dict:
    """Correlation (uncentred) overall, over the odd and over the even modes, and the rms ratio."""
    e, r = np.asarray(estimate, float), np.asarray(reference, float)
    odd = parity == "odd"
    rr = float(np.sqrt(np.mean(r**2)))
    return {"correlation": _cosine(e, r), "correlation_odd": _cosine(e[odd], r[odd]),
            "correlation_even": _cosine(e[~odd], r[~odd]),
            "rms_ratio": None if rr == 0 else float(np.sqrt(np.mean(e**2)) / rr)}


def _rms(c) -> float | None:
    return None if c is None else float(modal_rms_rad(c))


def _median(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def replay_sequence(seq: ReplaySequence, inst, algorithms, calibration: CameraCalibration, progress=None) -> dict:
    """Every step of ``seq`` through ``calibration`` and each estimator; the document of ``write_replay``."""
    from ..estimators import make_estimator

    if not seq.steps:
        raise ValueError(f"{seq.source}: no frame to replay")
    if seq.basis is not None and seq.basis != basis_name(inst.config.dm):
        raise ValueError(f"{seq.source}: its commands and estimates are in the {seq.basis} basis, the instrument's "
                         f"modes {basis_name(inst.config.dm)}: replay it in its own basis (a record's are not "
                         "projected)")
    g = inst.dm_response  # a geometry (lowfc.optics.geometry): G du to the estimators, G^-1 e reported, as the loop
    if g is not None and seq.kind == "iteration-run":
        raise ValueError(f"{seq.source}: a run of iter_NNN/ folders holds pupil maps of its own frame; replay it "
                         "without a geometry")
    g_inv = None if g is None else np.linalg.inv(g)
    parity = np.asarray(inst.mode_parity)
    for s in seq.steps:
        for name, c in (("DM command", s.command_rad), ("reference estimate", s.reference_rad)):
            if c is not None and np.shape(c) != (inst.num_modes,):
                raise ValueError(f"{s.source}: its {name} has {np.size(c)} modes, the instrument {inst.num_modes}")
    strehl_applies = inst.config.coronagraph.kind == "none"
    calibrated = []
    for s in seq.steps:  # the calibration is the estimators' common input
        try:
            calibrated.append(calibration.apply(s.image, s.source))
        except FrameError as e:
            calibrated.append(e)
    reference_psf = _reference_psf(seq, inst, calibration) if strehl_applies else None
    order = list(range(len(seq.steps)))
    if seq.pair_with == "next":  # the pairing's "latest frame" is then the next one
        order.reverse()
    rows: list[dict | None] = [None] * (len(seq.steps) * len(algorithms))
    done = 0
    for a, name in enumerate(algorithms):
        est = make_estimator(name, inst)
        pairing = FramePairing()
        for i in order:
            s, cal = seq.steps[i], calibrated[i]
            row = {"iteration": s.iteration, "algorithm": name, "frame": s.source, "refused": None, "message": None,
                   "rms_rad": None, "sign_resolved": None, "quality": None, "paired": False, "offset_px": None,
                   "strehl": None, "estimate_rad": None, "correlation": None, "correlation_odd": None,
                   "correlation_even": None, "rms_ratio": None,
                   "reference_rad": None if s.reference_rad is None else np.asarray(s.reference_rad).tolist(),
                   "reference_rms_rad": _rms(s.reference_rad), "reference_strehl": s.reference_strehl}
            rows[a * len(seq.steps) + i] = row
            done += 1
            if progress is not None:
                progress.update(done)
            if isinstance(cal, FrameError):
                row.update(refused=cal.reason, message=str(cal))
                pairing.forget()
                continue
            previous, change, prev_mask = pairing.pair(s.command_rad)
            mask = cal.mask if prev_mask is None else (prev_mask if cal.mask is None else cal.mask | prev_mask)
            try:
                e = est.estimate(cal.power, previous, change if g is None or change is None else g @ change,
                                 mask=mask)
            except FrameError as err:
                row.update(refused=err.reason, message=str(err))
                pairing.forget()
                continue
            pairing.remember(cal.power, s.command_rad, cal.mask)
            c = np.asarray(e.coefficients_rad, float) if g_inv is None else g_inv @ e.coefficients_rad
            row.update(rms_rad=_rms(c), sign_resolved=bool(e.sign_resolved), quality=float(e.quality),
                       paired=previous is not None, offset_px=list(cal.offset_px),
                       strehl=None if reference_psf is None else _strehl(cal.power, reference_psf),
                       estimate_rad=c.tolist())
            if s.reference_rad is not None:
                row.update(agreement(c, s.reference_rad, parity))
    header = {"command": "replay", "source": seq.source, "kind": seq.kind, "reference": seq.reference_name,
              "instrument": inst.config.name, "config_id": inst.config.config_id,
              "modes": {"basis": basis_name(inst.config.dm), "first_noll": inst.first_noll, "count": inst.num_modes,
                        "odd": [k for k, p in enumerate(parity) if p == "odd"]},
              "algorithms": list(algorithms), "frames": len(seq.steps),
              "calibration": {"centre": calibration.centre, "normalisation": calibration.normalisation,
                              "dark": None if calibration.dark is None else
                              ("frame" if np.ndim(calibration.dark) else float(calibration.dark)),
                              "flat": calibration.flat is not None, "bad_pixels": calibration.bad_pixels is not None},
              "correlation": "uncentred (the cosine between the coefficient vectors)",
              "pair_with": seq.pair_with,
              "strehl": None if reference_psf is None else
              "(subpixel peak / light within 20 px) of the calibrated frame over the same of the "
              + ("source's reference PSF" if seq.reference_psf is not None else "model's unaberrated frame"),
              "summary": {name: _summary([r for r in rows if r["algorithm"] == name]) for name in algorithms}}
    return {"header": header, "rows": rows}


def _strehl(power: np.ndarray, reference: np.ndarray) -> float | None:
    try:
        return strehl_ratio(power, reference)
    except FrameError:  # no light near the peak
        return None


def _reference_psf(seq: ReplaySequence, inst, calibration: CameraCalibration) -> np.ndarray:
    """The source's reference PSF through the calibration (its background gone), else the model's."""
    if seq.reference_psf is not None:
        try:
            return calibration.apply(seq.reference_psf, f"{seq.source}: the reference PSF").power
        except FrameError as e:
            raise ValueError(str(e)) from None
    return inst.images(np.zeros(inst.num_modes))[0]


def _summary(rows: list[dict]) -> dict:
    used = [r for r in rows if r.get("refused") is None]
    strong = [r for r in used if (r["reference_rms_rad"] or 0) > EVEN_NOISE_FLOOR_RAD]
    return {"frames": len(rows), "refused": len(rows) - len(used),
            "median_correlation": _median(r["correlation"] for r in used),
            "median_correlation_odd": _median(r["correlation_odd"] for r in used),
            "median_correlation_even": _median(r["correlation_even"] for r in used),
            f"median_correlation_even_reference_above_{EVEN_NOISE_FLOOR_RAD:g}_rad":
                _median(r["correlation_even"] for r in strong),
            "median_rms_ratio": _median(r["rms_ratio"] for r in used),
            "median_rms_rad": _median(r["rms_rad"] for r in used),
            "median_strehl": _median(r["strehl"] for r in used),
            "median_strehl_relative_difference": _median(
                abs(r["strehl"] / r["reference_strehl"] - 1) for r in used
                if r["strehl"] is not None and r["reference_strehl"])}


def markdown_table(doc: dict) -> str:
    """The summary of a replay as markdown (``lowfc report`` of a folder holding its JSON)."""
    h = doc["header"]
    above = f"median_correlation_even_reference_above_{EVEN_NOISE_FLOOR_RAD:g}_rad"
    cal = h["calibration"]
    lines = [f"`lowfc replay {Path(h['source']).name}` ({h['instrument']}, {h['modes']['count']} {h['modes']['basis']} "
             f"modes; {h['frames']} frames; centring {cal['centre']}, normalisation {cal['normalisation']}; paired "
             f"with the {h['pair_with']} frame; reference: {h['reference'] or 'none'})", "",
             "| algorithm | frames (refused) | correlation, odd modes | even modes | even, reference > "
             f"{EVEN_NOISE_FLOOR_RAD:g} rad | rms ratio | Strehl | Strehl vs the record's |",
             "|---|---|---|---|---|---|---|---|"]
    f = lambda v, spec=".3f": "n/a" if v is None else format(v, spec)  # noqa: E731
    for name, s in h["summary"].items():
        lines.append(f"| {name} | {s['frames']} ({s['refused']}) | {f(s['median_correlation_odd'])} | "
                     f"{f(s['median_correlation_even'])} | {f(s[above])} | {f(s['median_rms_ratio'], '.2f')} | "
                     f"{f(s['median_strehl'])} | {f(s['median_strehl_relative_difference'], '.1%')} |")
    lines += ["", "Medians over the frames; correlation: the cosine between the coefficient vectors."]
    return "\n".join(lines)


def write_replay(doc: dict, out) -> tuple[Path, Path]:
    """``replay.json`` and ``replay.png`` into ``out``: both written to a temporary folder beside it,
    then moved in, so that a failure leaves no half-written file."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out, prefix=".replay-") as tmp:
        t = Path(tmp)
        (t / "replay.json").write_text(json.dumps(doc, indent=1))
        _plot(doc, t / "replay.png")
        for name in ("replay.png", "replay.json"):
            os.replace(t / name, out / name)
    return out / "replay.json", out / "replay.png"


def _plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_c, ax_r) = plt.subplots(1, 2, figsize=(11, 4))
    for name in doc["header"]["algorithms"]:
        rows = [r for r in doc["rows"] if r["algorithm"] == name and r.get("refused") is None]
        it = [r["iteration"] for r in rows]
        for key, style in (("correlation_odd", "-"), ("correlation_even", "--")):
            if any(r[key] is not None for r in rows):
                ax_c.plot(it, [np.nan if r[key] is None else r[key] for r in rows], style, label=f"{name} {key[12:]}")
        ax_r.plot(it, [r["rms_rad"] for r in rows], label=f"{name} estimate")
    ref = [r for r in doc["rows"] if r["algorithm"] == doc["header"]["algorithms"][0] and r["reference_rms_rad"]]
    if ref:
        ax_r.plot([r["iteration"] for r in ref], [r["reference_rms_rad"] for r in ref], "k:", label="reference")
    ax_c.set(xlabel="iteration", ylabel="correlation with the reference", ylim=(-1.05, 1.05))
    ax_r.set(xlabel="iteration", ylabel="residual estimate, rad rms")
    for ax in (ax_c, ax_r):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"lowfc replay: {Path(doc['header']['source']).name}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
