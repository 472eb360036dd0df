"""Camera frames from files: single frames, cubes and folders of FITS or .npy, lowfc's own records,
and runs written one folder per loop iteration.

``read_frames(path)``:

* a FITS file (.fits, .fit, .fts, optionally .gz): a lowfc record (``lowfc record``: its FRAMES
  cube with FRAMETAB's frame ids, exposures and DM command ids), else the first HDU holding an
  image: 2-D one frame, 3-D a cube of frames (first axis); EXPTIME (else EXPOSURE, ITIME) gives
  the exposure in s, DATE-OBS the time;
* a .npy file: a 2-D frame or a 3-D cube;
* a folder: every such file in it, in name order (not its subfolders), all of one frame shape.

``read_iteration_run(path)``: a folder of ``iter_NNN/`` folders (NNN the iteration), each holding
the frame (``processed.fits`` by default) and the loop's other products (FITS images, a
``metadata.json``), with an optional ``config.json`` beside them: the layout of the Keck
focal-plane wavefront-sensing runs (mb2448/FPWFSC). Every FITS file of an iteration is read, by
its name without suffix.

``read_loop_record(path)``: a ``lowfc record`` file whole: its frames, its DM commands by id and
the daemon's estimates by frame id (what ``lowfc replay`` replays).

``read_command_table(path, num_modes)``: DM commands, one row per frame (.npy, FITS or a text table), such
as the pokes of ``lowfc calibrate geometry``.

A file without image data, a frame that is not 2-D, non-finite pixels, frames of different shapes
in one folder: a ``FrameFileError`` naming the file (and the frame of a cube).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["CameraFrame", "FrameFileError", "IterationRun", "LoopFile", "read_command_table", "read_frames",
           "read_iteration_run", "read_loop_record"]

FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz", ".fts.gz")
_EXPOSURE_KEYS = ("EXPTIME", "EXPOSURE", "ITIME")


class FrameFileError(ValueError):
    """A frame file that cannot be used; the message names the file and says why."""


@dataclass(frozen=True)
class CameraFrame:
    image: np.ndarray  # (ny, nx) float64, as the camera wrote it (ADU or processed)
    source: str  # the file, with [k] for the k-th frame of a cube
    exposure_s: float | None = None
    date_obs: str | None = None
    frame_id: int | None = None
    dm_command_id: int | None = None


@dataclass
class IterationRun:
    """A loop run written one folder per iteration: the frames, each iteration's other images (by file
    name without suffix), its metadata, and the run's configuration (``config.json``, or {})."""

    path: Path
    iterations: list[int]
    frames: list[CameraFrame]
    products: list[dict[str, np.ndarray]] = field(default_factory=list)
    metadata: list[dict] = field(default_factory=list)
    config: dict = field(default_factory=dict)


@dataclass
class LoopFile:
    """A ``lowfc record`` FITS file read back: its frames, the commands by command_id (absolute, rad rms
    per mode), the daemon's estimates by frame_id (accepted frames only) and the primary header."""

    path: Path
    frames: list[CameraFrame]
    commands: dict[int, np.ndarray]
    estimates: dict[int, np.ndarray]
    header: dict


def read_loop_record(path) -> LoopFile:
    """A ``lowfc record`` file (``lowfc.files.telemetry_files.write_fits``); a FrameFileError naming the
    file where it is not one, holds no frame, or its tables disagree with its images."""
    from astropy.io import fits

    p = Path(path)
    frames = read_frames(p)
    try:
        with fits.open(p, memmap=False) as h:
            names = {hdu.name for hdu in h}
            missing = sorted({"FRAMES", "FRAMETAB", "COMMANDS", "CMDTAB", "ESTIMATE", "TELEMTAB"} - names)
            if missing:
                raise FrameFileError(f"{p}: not a lowfc record (no {', '.join(missing)} extension)")
            header = {k: h[0].header[k] for k in h[0].header if k}
            cmds, cmdtab = h["COMMANDS"].data, h["CMDTAB"].data
            est, tel = h["ESTIMATE"].data, h["TELEMTAB"].data
            n_cmd, n_est = (0 if a is None else len(a) for a in (cmds, est))
            if n_cmd != len(cmdtab) or n_est != len(tel):
                raise FrameFileError(f"{p}: {n_cmd} commands for {len(cmdtab)} CMDTAB rows, {n_est} estimates "
                                     f"for {len(tel)} TELEMTAB rows")
            commands = {int(cid): np.asarray(cmds[k], dtype=np.float64) for k, cid in enumerate(cmdtab["command_id"])}
            estimates = {int(fid): np.asarray(est[k], dtype=np.float64) for k, fid in enumerate(tel["frame_id"])
                         if tel["accepted"][k] and np.isfinite(est[k]).all()}
    except FrameFileError:
        raise
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise FrameFileError(f"{p}: not a readable lowfc record ({e})") from None
    return LoopFile(p, frames, commands, estimates, header)


def _is_fits(p: Path) -> bool:
    return p.name.lower().endswith(FITS_SUFFIXES)


def _checked(image, where: str, finite: bool = True) -> np.ndarray:
    a = np.asarray(image, dtype=np.float64)
    if a.ndim != 2 or min(a.shape) < 2:
        raise FrameFileError(f"{where}: a frame is a 2-D image, got shape {a.shape}")
    bad = int(np.count_nonzero(~np.isfinite(a)))
    if bad and finite:
        raise FrameFileError(f"{where}: {bad} non-finite pixel(s) (NaN or inf); give them as a bad-pixel map instead")
    return a


def _frames_of(data, where: str, **meta) -> list[CameraFrame]:
    a = np.asarray(data)
    if a.ndim == 2:
        return [CameraFrame(_checked(a, where), where, **meta)]
    if a.ndim == 3:
        if a.shape[0] == 0:
            raise FrameFileError(f"{where}: an empty cube (0 frames)")
        return [CameraFrame(_checked(a[k], f"{where}[{k}]"), f"{where}[{k}]", **meta) for k in range(a.shape[0])]
    raise FrameFileError(f"{where}: expected a 2-D frame or a 3-D cube of frames, got shape {a.shape}")


def _header_meta(header) -> dict:
    exposure = next((float(header[k]) for k in _EXPOSURE_KEYS if isinstance(header.get(k), (int, float))), None)
    date = header.get("DATE-OBS")
    return {"exposure_s": exposure, "date_obs": str(date) if date else None}


def _read_record(hdul, where: str) -> list[CameraFrame]:
    """A ``lowfc record`` FITS file's frames with their ids, exposures and DM command ids."""
    cube = hdul["FRAMES"].data
    if cube is None or len(cube) == 0:
        raise FrameFileError(f"{where}: the record holds no frame")
    tab = hdul["FRAMETAB"].data
    date = hdul[0].header.get("DATE-OBS")
    out = []
    for k in range(len(cube)):
        cmd = int(tab["dm_command_id"][k])
        # a record keeps what the camera sent, the frames the daemon refused too (NaN pixels, say):
        # kept as they are, for a replay to refuse them as the daemon did
        out.append(CameraFrame(_checked(cube[k], f"{where}[{k}]", finite=False), f"{where}[{k}]",
                               float(tab["exposure_s"][k]),
                               str(date) if date else None, int(tab["frame_id"][k]), None if cmd < 0 else cmd))
    return out


def _read_fits(p: Path) -> list[CameraFrame]:
    from astropy.io import fits
    from astropy.io.fits.verify import VerifyError

    try:
        with fits.open(p, memmap=False) as hdul:
            names = {h.name for h in hdul}
            if {"FRAMES", "FRAMETAB"} <= names:
                return _read_record(hdul, str(p))
            for hdu in hdul:
                if hdu.is_image and hdu.data is not None and np.asarray(hdu.data).size:
                    return _frames_of(hdu.data, str(p), **_header_meta(hdu.header))
    except FrameFileError:
        raise
    except (OSError, ValueError, TypeError, EOFError, VerifyError) as e:  # not FITS, truncated (.gz too), a bad header
        raise FrameFileError(f"{p}: not a readable FITS file ({e})") from None
    raise FrameFileError(f"{p}: no image data in any HDU")


def _read_npy(p: Path) -> list[CameraFrame]:
    try:
        a = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise FrameFileError(f"{p}: not a readable .npy array ({e})") from None
    if not np.issubdtype(a.dtype, np.number):
        raise FrameFileError(f"{p}: expected numbers, got dtype {a.dtype}")
    return _frames_of(a, str(p))


def _read_file(p: Path) -> list[CameraFrame]:
    if _is_fits(p):
        return _read_fits(p)
    if p.suffix.lower() == ".npy":
        return _read_npy(p)
    raise FrameFileError(f"{p}: expected a FITS (.fits, .fit, .fts) or .npy file")


def read_frames(path) -> list[CameraFrame]:
    """The frames of a file or a folder of files (see the module docstring), in order."""
    p = Path(path)
    if p.is_file():
        return _read_file(p)
    if not p.is_dir():
        raise FrameFileError(f"{p}: no such file or folder")
    files = sorted(f for f in p.iterdir() if f.is_file() and (_is_fits(f) or f.suffix.lower() == ".npy"))
    if not files:
        raise FrameFileError(f"{p}: no FITS or .npy file in the folder")
    frames: list[CameraFrame] = []
    for f in files:
        got = _read_file(f)
        if frames and got[0].image.shape != frames[0].image.shape:
            raise FrameFileError(f"{f}: frames of shape {got[0].image.shape}, the folder's first "
                                 f"({frames[0].source}) {frames[0].image.shape}")
        frames += got
    return frames


_ITER = re.compile(r"^iter[_-]?(\d+)$")


def read_iteration_run(path, frame_file: str = "processed.fits") -> IterationRun:
    """A folder of ``iter_NNN/`` folders, each with ``frame_file`` (see the module docstring)."""
    p = Path(path)
    if not p.is_dir():
        raise FrameFileError(f"{p}: no such folder")
    found = sorted((int(m.group(1)), d) for d in p.iterdir() if d.is_dir() and (m := _ITER.match(d.name)))
    if not found:
        raise FrameFileError(f"{p}: no iter_NNN folder in it")
    config = _read_json(p / "config.json") if (p / "config.json").is_file() else {}
    run = IterationRun(p, [], [], config=config)
    for k, d in found:
        frame_path = d / frame_file
        if not frame_path.is_file():
            raise FrameFileError(f"{d}: no {frame_file}")
        (frame,) = _single(read_frames(frame_path), frame_path)
        if run.frames and frame.image.shape != run.frames[0].image.shape:
            raise FrameFileError(f"{frame_path}: a frame of shape {frame.image.shape}, the run's first "
                                 f"{run.frames[0].image.shape}")
        products = {}
        for f in sorted(d.iterdir()):
            if f.is_file() and _is_fits(f) and f.name != frame_file:
                products[f.name.split(".")[0]] = _fits_array(f)
        run.iterations.append(k)
        run.frames.append(frame)
        run.products.append(products)
        run.metadata.append(_read_json(d / "metadata.json") if (d / "metadata.json").is_file() else {})
    return run


def read_command_table(path, num_modes: int) -> np.ndarray:
    """DM commands, one row per frame (frames, num_modes, rad), from a .npy, FITS or text (whitespace or comma
    separated) file."""
    p = Path(path)
    if not p.is_file():
        raise FrameFileError(f"{p}: no such file")
    if _is_fits(p):
        a = _fits_array(p)
    elif p.suffix.lower() == ".npy":
        try:
            a = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise FrameFileError(f"{p}: not a readable .npy array ({e})") from None
    else:
        try:
            a = np.loadtxt(p, delimiter="," if "," in p.read_text()[:4096] else None, ndmin=2)
        except (OSError, ValueError) as e:
            raise FrameFileError(f"{p}: not a readable table of numbers ({e})") from None
    if not np.issubdtype(np.asarray(a).dtype, np.number):
        raise FrameFileError(f"{p}: expected numbers, got dtype {np.asarray(a).dtype}")
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != num_modes:
        raise FrameFileError(f"{p}: commands must be a table of (frames, {num_modes}) coefficients, got shape "
                             f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise FrameFileError(f"{p}: {int(np.sum(~np.isfinite(a)))} NaN or infinite command coefficient(s)")
    return a


def _single(frames: list[CameraFrame], where: Path) -> list[CameraFrame]:
    if len(frames) != 1:
        raise FrameFileError(f"{where}: an iteration's frame file holds one frame, got {len(frames)}")
    return frames


def _fits_array(p: Path) -> np.ndarray:
    from astropy.io import fits
    from astropy.io.fits.verify import VerifyError

    try:
        data = fits.getdata(p)
    except (OSError, ValueError, IndexError, TypeError, EOFError, VerifyError) as e:
        raise FrameFileError(f"{p}: not a readable FITS image ({e})") from None
    return np.asarray(data, dtype=np.float64)


def _read_json(p: Path) -> dict:
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise FrameFileError(f"{p}: not readable JSON ({e})") from None
    if not isinstance(doc, dict):
        raise FrameFileError(f"{p}: expected a JSON object, got {type(doc).__name__}")
    return doc
