"""A library of AO residual screens on disk: made once (``lowfc data screens``), replayed by nights.

Layout of a library directory::

    library.json        what made it: the AO set-up, the telescope and pupil, the seed, the shards
    shard-00000.npy     (exposures, samples, pupil pixels) float16 OPD in nm, the pupil's pixels only

Shard k is its own AO run (seed ``seed + 1000 k``, warmed up before its first exposure), so shards are
made in parallel and a library is resumable: a shard listed in ``library.json`` with a matching CRC-32 is
kept. On reading, every shard's CRC-32 is checked; a truncated or altered shard is named. A library made
for another pupil (size, shape), telescope, AO set-up or seed is refused with the field that differs.
The OPD is achromatic: one library serves every band of its telescope.
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..optics.presets import AOResidualConfig

__all__ = ["ScreenLibrary", "LibraryMismatch", "make_library", "library_identity", "SHARD_SEED_STRIDE"]

FORMAT = 1
MANIFEST = "library.json"
SHARD_SEED_STRIDE = 1000
_MAX_RMS_NM = 5000.0  # a residual screen above this is an AO loop that ran away, not a residual


class LibraryMismatch(ValueError):
    """A library that does not match the instrument or the night asking for it; ``field`` names what differs."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def _pupil_digest(pupil: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(np.asarray(pupil, dtype=np.float64)).tobytes()).hexdigest()[:16]


def library_identity(ao: AOResidualConfig, telescope_diameter_m: float, pupil: np.ndarray, seed: int) -> dict:
    """What a library must match: its AO set-up, telescope, pupil (size and digest) and seed."""
    n = int(round(np.sqrt(np.asarray(pupil).size)))
    return {"ao": ao.model_dump(mode="json"), "telescope_diameter_m": float(telescope_diameter_m), "pupil_px": n,
            "pupil_digest": _pupil_digest(pupil), "seed": int(seed)}


def _shard_name(k: int) -> str:
    return f"shard-{k:05d}.npy"


def _crc(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            crc = zlib.crc32(block, crc)
    return crc


def _make_shard(args) -> tuple[int, int, int, float]:
    """One shard (an AO run): (k, exposures, crc32, seconds). Runs in a worker process."""
    directory, k, ao_doc, diameter, pupil, seed, count = args
    from threadpoolctl import threadpool_limits

    from ..optics.ao_residuals import make_residuals

    t0 = time.perf_counter()
    with threadpool_limits(1):
        gen = make_residuals(AOResidualConfig.model_validate(ao_doc), diameter, pupil, seed + SHARD_SEED_STRIDE * k)
        inside = np.asarray(pupil) > 0
        data = np.stack([e[:, inside] for e in gen.exposures(count)])
    rms = np.sqrt(np.mean(np.square(data, dtype=np.float64), axis=2))
    if not np.all(np.isfinite(rms)) or rms.max() > _MAX_RMS_NM:
        bad = int(np.argmax(~np.isfinite(rms.max(1)) | (rms.max(1) > _MAX_RMS_NM)))
        raise RuntimeError(f"screen shard {k}: the AO loop ran away (exposure {bad}: {rms[bad].max():.0f} nm rms, "
                           f"more than {_MAX_RMS_NM:.0f}); check conditions.ao (gain, seeing, subapertures)")
    data = data.astype(np.float16)
    path = Path(directory) / _shard_name(k)
    tmp = path.with_suffix(".tmp.npy")
    np.save(tmp, data)
    tmp.replace(path)
    return k, count, _crc(path), time.perf_counter() - t0


def make_library(directory, ao: AOResidualConfig, telescope_diameter_m: float, pupil: np.ndarray, *, exposures: int,
                 shard_exposures: int = 250, seed: int = 0, workers: int = 1, progress=None) -> dict:
    """Make (or complete) a library of ``exposures`` exposures; returns its manifest. ``progress(k)`` after each
    shard. A directory holding another library is refused (``LibraryMismatch``)."""
    if exposures < 1 or shard_exposures < 1:
        raise ValueError("exposures and shard_exposures must be positive")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ident = library_identity(ao, telescope_diameter_m, pupil, seed)
    counts = [min(shard_exposures, exposures - s) for s in range(0, exposures, shard_exposures)]
    manifest = {"format": FORMAT, **ident, "exposures": exposures, "shard_exposures": shard_exposures,
                "samples_per_exposure": ao.samples_per_exposure, "pupil_pixels": int(np.count_nonzero(pupil)),
                "shards": {}}
    if (d / MANIFEST).exists():
        old = json.loads((d / MANIFEST).read_text())
        _check_identity(old, ident, d)
        if (old.get("exposures"), old.get("shard_exposures")) != (exposures, shard_exposures):
            raise LibraryMismatch("exposures", f"{d} holds {old.get('exposures')} exposures in shards of "
                                               f"{old.get('shard_exposures')}; asked for {exposures} in shards of "
                                               f"{shard_exposures}: use another directory")
        for name, rec in old.get("shards", {}).items():  # kept when intact
            if (d / name).exists() and _crc(d / name) == rec["crc32"]:
                manifest["shards"][name] = rec
    todo = [k for k in range(len(counts)) if _shard_name(k) not in manifest["shards"]]
    jobs = [(str(d), k, ao.model_dump(mode="json"), float(telescope_diameter_m), np.asarray(pupil), int(seed),
             counts[k]) for k in todo]

    def record(result):
        k, count, crc, seconds = result
        manifest["shards"][_shard_name(k)] = {"exposures": count, "crc32": crc, "seed": seed + SHARD_SEED_STRIDE * k,
                                              "seconds": round(seconds, 1)}
        _write_manifest(d, manifest)
        if progress is not None:
            progress(k)

    _write_manifest(d, manifest)
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(min(workers, len(jobs))) as pool:
            for result in pool.map(_make_shard, jobs):
                record(result)
    else:
        for job in jobs:
            record(_make_shard(job))
    return manifest


def _write_manifest(d: Path, manifest: dict) -> None:
    doc = {**manifest, "shards": dict(sorted(manifest["shards"].items()))}
    tmp = d / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    tmp.replace(d / MANIFEST)


def _check_identity(doc: dict, want: dict, where) -> None:
    """LibraryMismatch naming the first field of ``want`` that the library ``doc`` does not match."""
    if doc.get("format") != FORMAT:
        raise LibraryMismatch("format", f"{where} is a screen library of format {doc.get('format')}; this lowfc "
                                        f"reads format {FORMAT}: make it again")
    for field in ("pupil_px", "telescope_diameter_m", "pupil_digest", "seed"):
        if doc.get(field) != want[field]:
            what = {"pupil_digest": "the pupil's shape (its digest)"}.get(field, field)
            raise LibraryMismatch(field, f"screen library {where} was made for {what} {doc.get(field)!r}; this night "
                                         f"needs {want[field]!r}: make a library for it (lowfc data screens)")
    have, need = doc.get("ao", {}), want["ao"]
    for field in need:
        if have.get(field) != need[field]:
            raise LibraryMismatch(f"ao.{field}", f"screen library {where} was made with ao.{field} = "
                                                 f"{have.get(field)!r}; this night has {need[field]!r}: make a "
                                                 "library for it (lowfc data screens)")


class ScreenLibrary:
    """A library opened for a night: ``exposure(i)`` (samples, pupil_px**2) float32 OPD in nm.

    Exposure i is the library's i modulo its size (a night longer than the library replays it from the
    start; ``wraps`` says how often). ``expect``: the ``library_identity`` the night needs.
    """

    def __init__(self, directory, expect: dict | None = None):
        self.directory = d = Path(directory)
        if not (d / MANIFEST).exists():
            raise FileNotFoundError(f"{d} is not a screen library (no {MANIFEST}); make one with lowfc data screens")
        try:
            self.manifest = json.loads((d / MANIFEST).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{d / MANIFEST} is not valid JSON ({e})") from None
        if expect is not None:
            _check_identity(self.manifest, expect, d)
        m = self.manifest
        self.exposures = int(m["exposures"])
        self.shard_exposures = int(m["shard_exposures"])
        missing = [_shard_name(k) for k in range(-(-self.exposures // self.shard_exposures))
                   if _shard_name(k) not in m["shards"]]
        if missing:
            raise ValueError(f"screen library {d} is incomplete: {len(missing)} shard(s) not made ({missing[0]} "
                             "first); run lowfc data screens again to finish it")
        self._inside: np.ndarray | None = None
        self._cache: tuple[int, np.ndarray] | None = None
        self._checked: set[int] = set()

    def bind(self, pupil: np.ndarray) -> "ScreenLibrary":
        """Attach the pupil the screens were cut from (checked against the library's digest)."""
        if _pupil_digest(pupil) != self.manifest["pupil_digest"]:
            raise LibraryMismatch("pupil_digest", f"screen library {self.directory} was made for another pupil")
        self._inside = np.asarray(pupil).ravel() > 0
        return self

    def _shard(self, k: int) -> np.ndarray:
        if self._cache is not None and self._cache[0] == k:
            return self._cache[1]
        name = _shard_name(k)
        path = self.directory / name
        rec = self.manifest["shards"][name]
        if k not in self._checked:
            if not path.exists():
                raise ValueError(f"screen library {self.directory}: {name} is missing")
            if _crc(path) != rec["crc32"]:
                raise ValueError(f"screen library {self.directory}: {name} is truncated or altered (CRC-32 "
                                 f"{_crc(path):08x}, the manifest says {rec['crc32']:08x}); delete it and run lowfc "
                                 "data screens again")
            self._checked.add(k)
        try:
            data = np.load(path)
        except (ValueError, OSError) as e:
            raise ValueError(f"screen library {self.directory}: {name} cannot be read ({e})") from None
        if data.shape[0] != rec["exposures"] or data.shape[2] != self.manifest["pupil_pixels"]:
            raise ValueError(f"screen library {self.directory}: {name} has shape {data.shape}, not the manifest's")
        self._cache = (k, data)
        return data

    def wraps(self, frames: int) -> int:
        return (int(frames) - 1) // self.exposures

    def exposure(self, i: int) -> np.ndarray:
        if self._inside is None:
            raise RuntimeError("bind the library to its pupil first")
        i = int(i) % self.exposures
        data = self._shard(i // self.shard_exposures)[i % self.shard_exposures]
        out = np.zeros((data.shape[0], self._inside.size), dtype=np.float32)
        out[:, self._inside] = data
        return out
