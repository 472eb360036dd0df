"""``lowfc replay``: estimators over a recorded sequence of frames, offline."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from .common import SetOpt, _choose, _fail


def replay(
    source: Annotated[str, typer.Argument(help="a lowfc record (.fits); a run of iter_NNN/ folders (the Keck "
                                               "FPWFSC layout); or FITS/.npy frames: a file, a cube or a folder")],
    preset: Annotated[Optional[str], typer.Option(
        "--preset", "-p", help="preset or instrument file of the frames (default: the record's PRESET)")] = None,
    set_: SetOpt = None,
    algorithm: Annotated[Optional[str], typer.Option(
        help="comma-separated estimators of the registry that need no trained model (default: the first of ff, "
             "2f2f and model that the instrument takes)")] = None,
    centre: Annotated[Optional[str], typer.Option(
        help="centring: reference (one offset, from --reference or the first frame), each (every frame "
             "registered; tip/tilt lost) or none (default: none for a lowfc record or an iter_NNN/ run, else "
             "reference)")] = None,
    normalisation: Annotated[Optional[str], typer.Option(
        help="total (the crop's light made the model's), reference-peak (needs --reference), photons (the "
             "preset's photons per frame; default for a lowfc record) or peak (each frame's own peak made the "
             "model's; default for an iter_NNN/ run); else total")] = None,
    dark: Annotated[Optional[str], typer.Option(help="dark/background: a level in ADU or a FITS/.npy frame")] = None,
    flat: Annotated[Optional[str], typer.Option(help="a flat field, FITS/.npy")] = None,
    bad_pixels: Annotated[Optional[str], typer.Option(help="a bad-pixel map, FITS/.npy, non-zero where bad")] = None,
    reference: Annotated[Optional[str], typer.Option(
        help="a reference PSF, FITS/.npy (centring, reference-peak)")] = None,
    camera_calibration: Annotated[Optional[str], typer.Option(
        help="the daemon's camera calibration file (LOWFC_CAMERA_CALIBRATION): a record of a raw camera is "
             "calibrated as the daemon did; replaces --centre, --normalisation, --dark, --flat, --bad-pixels, "
             "--reference")] = None,
    basis: Annotated[Optional[str], typer.Option(
        help="the modes the estimators run in and the comparison is made in: zernike or disk-harmonics (default: "
             "the instrument's; the same as --set dm.basis=...)")] = None,
    map_extent: Annotated[float, typer.Option(
        help="a run of iter_NNN/ folders: the width of its pupil maps, units of D (the Keck runs': 11.3 m over "
             "10.9 m)")] = 11.3 / 10.9,
    out: Annotated[str, typer.Option(help="folder for replay.json and replay.png")] = "out/replay",
):
    """Run estimators offline over recorded frames: per-frame estimates, Strehl, and the agreement with
    the record's own estimates (replay.json, replay.png)."""
    from threadpoolctl import threadpool_limits

    from ..estimators.calibration import CENTRING, NORMALISATIONS
    from ..estimators.registry import names, spec
    from ..evaluation.replay import (calibration_for, replay_sequence, sequence_from_frames,
                                     sequence_from_iteration_run, sequence_from_record, write_replay)
    from ..files import FrameFileError, instrument_from_spec
    from ..progress import ProgressReport

    if basis is not None:
        if basis not in ("zernike", "disk-harmonics"):
            _fail(f"--basis must be zernike or disk-harmonics (a user basis: --set dm.basis=user --set "
                  f"dm.basis_path=...), got {basis!r}")
        set_ = [f"dm.basis={basis}", *(set_ or [])]
    for flag, value, allowed in (("--centre", centre, CENTRING), ("--normalisation", normalisation, NORMALISATIONS)):
        if value is not None and value not in allowed:
            _fail(f"{flag} must be one of {', '.join(allowed)}, got {value!r}")
    try:
        if not map_extent >= 1.0:
            _fail(f"--map-extent must be at least 1 (the maps hold the pupil), got {map_extent}")
        run = _is_iteration_run(source)
        seq = None if run else (sequence_from_record(source) if _is_record(source) else sequence_from_frames(source))
        spec_name = preset or (seq.preset if seq is not None else None)
        if spec_name is None:
            _fail(f"{source} names no instrument: give --preset (keck-osiris-k for the Keck FPWFSC runs)")
        inst = instrument_from_spec(spec_name, set_)
        if run:
            seq = sequence_from_iteration_run(source, inst, map_extent)
        runnable = tuple(n for n in names() if not spec(n).needs_td_model and spec(n).applies_to(
            inst.config.coronagraph.kind) and (n != "model" or inst.config.dm.basis != "user"))
        default = [a for a in ("ff", "2f2f", "model") if a in runnable][:1]
        algs = _choose(algorithm, runnable) or tuple(default)
        if not algs:
            _fail(f"no estimator without a trained model runs on {inst.config.name} in its {inst.config.dm.basis} "
                  "modes")
        if camera_calibration is not None:
            if any(v is not None for v in (centre, normalisation, dark, flat, bad_pixels, reference)):
                _fail("--camera-calibration holds the calibration: give it without --centre, --normalisation, "
                      "--dark, --flat, --bad-pixels or --reference")
            from ..files.camera_files import load_camera_calibration

            cal, raw_shape = load_camera_calibration(camera_calibration, inst)
            if seq.camera_digest is not None and cal.digest != seq.camera_digest:
                _fail(f"{camera_calibration} is not the calibration the daemon ran for {source} (digest {cal.digest}, "
                      f"the record's {seq.camera_digest}): give that one")
            if seq.steps[0].image.shape != raw_shape:
                _fail(f"{source}: frames of shape {list(seq.steps[0].image.shape)}, the camera calibration's "
                      f"frame_shape {list(raw_shape)}")
        else:
            if seq.camera_digest is not None:
                _fail(f"{source} holds a raw camera's frames, calibrated by the daemon's camera calibration (digest "
                      f"{seq.camera_digest}): give that file with --camera-calibration")
            cal = calibration_for(inst, centre=centre, normalisation=normalisation,
                                  kind=seq.kind, dark=_array_or_level(dark, "--dark"),
                                  flat=_array_or_level(flat, "--flat"), bad_pixels=_bool_map(bad_pixels),
                                  reference=_array_or_level(reference, "--reference"))
        with threadpool_limits(limits=1, user_api="blas"), \
                ProgressReport("replay", len(seq.steps) * len(algs), unit="frames") as bar:
            doc = replay_sequence(seq, inst, algs, cal, progress=bar)
        json_path, png_path = write_replay(doc, out)
    except (ValueError, FrameFileError, OSError) as e:  # CameraFileError is a ValueError
        _fail(str(e))
    for name, s in doc["header"]["summary"].items():
        typer.echo(f"{name}: {s['frames']} frames ({s['refused']} refused), median correlation "
                   f"{_fmt(s['median_correlation'])} (odd {_fmt(s['median_correlation_odd'])}, even "
                   f"{_fmt(s['median_correlation_even'])}), median rms {_fmt(s['median_rms_rad'])} rad, "
                   f"median Strehl {_fmt(s['median_strehl'])}")
    typer.echo(f"wrote {json_path} and {png_path}")


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _is_iteration_run(source: str) -> bool:
    from pathlib import Path

    from ..files.frame_files import _ITER

    p = Path(source)
    return p.is_dir() and any(d.is_dir() and _ITER.match(d.name) for d in p.iterdir())


def _is_record(source: str) -> bool:
    """A FITS file with the extensions of ``lowfc record``."""
    from pathlib import Path

    p = Path(source)
    if not p.is_file() or not p.name.lower().endswith((".fits", ".fit", ".fts", ".fits.gz")):
        return False
    from astropy.io import fits

    try:
        with fits.open(p, memmap=False) as h:
            return {"FRAMES", "COMMANDS", "TELEMTAB"} <= {hdu.name for hdu in h}
    except (OSError, ValueError):
        return False


def _array_or_level(value: str | None, flag: str):
    """None, a number (a level), or the single frame of a FITS/.npy file."""
    if value is None:
        return None
    try:
        return float(value)
    except ValueError:
        pass
    from ..files import read_frames

    frames = read_frames(value)
    if len(frames) != 1:
        raise ValueError(f"{flag} {value}: {len(frames)} frames, one is needed")
    return frames[0].image


def _bool_map(value: str | None):
    a = _array_or_level(value, "--bad-pixels")
    if a is None:
        return None
    if not hasattr(a, "shape"):
        raise ValueError(f"--bad-pixels must be a FITS/.npy map, got {value!r}")
    return a != 0
