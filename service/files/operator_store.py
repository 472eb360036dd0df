"""The on-disk cache of the model-based fit's field operators (``lowfc.estimators.model_based``).

Building the operator of an instrument takes tens of seconds (a propagation per pupil sample and
a low-rank factorisation); it depends only on the instrument configuration and the build's
parameters, so it is kept under ``<cache>/model-based/<key>.npz`` (``<cache>``: the service's
``LOWFC_CACHE_DIR``, else ``$XDG_CACHE_HOME/lowfc``, else ``~/.cache/lowfc``), the key being
``operator_key``'s hash of both. Arrays only (``allow_pickle=False``), written atomically, its
content hash checked on read: a damaged or foreign file is rebuilt, never trusted.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..estimators.model_based import FieldChannel, FieldOperator

__all__ = ["OperatorStore", "cache_root", "operator_digest"]

_FORMAT = 3  # the file layout below; a change makes every older file a miss (2: the modes' basis and parity;
#              3: the camera's binning)


def cache_root(root=None) -> Path:
    """lowfc's cache: ``root`` if given (the ``LOWFC_CACHE_DIR`` setting), else ``LOWFC_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/lowfc``, else ``~/.cache/lowfc``."""
    root = root or os.environ.get("LOWFC_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "lowfc")
    return Path(root)


def _arrays(op: FieldOperator) -> dict[str, np.ndarray]:
    out = {"format": np.array(_FORMAT), "shape": np.array(op.shape), "Z": op.Z, "noll": np.array(op.noll),
           "num_corrected": np.array(op.num_corrected), "peak": np.array(op.peak), "pupil_px": np.array(op.pupil_px),
           "basis": np.array(op.basis), "parity": np.array(op.parity), "binning": np.array(op.binning),
           "channels": np.array([[c.weight, c.phase_scale] for c in op.channels], dtype=np.float64)}
    for i, c in enumerate(op.channels):
        out[f"U{i}"], out[f"Wh{i}"] = c.U, c.Wh
    return out


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def operator_digest(op: FieldOperator) -> str:
    """The sha256 of an operator's arrays (what a cached file is checked against)."""
    return _digest(_arrays(op))


class OperatorStore:
    """``get(key)`` and ``put(key, operator)`` of field operators in a cache directory."""

    def __init__(self, root=None):
        self.directory = cache_root(root) / "model-based"

    def path(self, key: str) -> Path:
        if not key.isalnum():
            raise ValueError(f"an operator key is a hex digest, got {key!r}")
        return self.directory / f"{key}.npz"

    def get(self, key: str) -> FieldOperator | None:
        """The operator kept under ``key``, or None (absent, unreadable, damaged, another format)."""
        try:
            with np.load(self.path(key), allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except Exception:  # absent, truncated (BadZipFile), not an npz, an object array: rebuilt, never trusted
            return None
        want = arrays.pop("sha256", None)
        if want is None or str(want) != _digest(arrays) or int(arrays.get("format", -1)) != _FORMAT:
            return None
        try:
            channels = tuple(FieldChannel(float(w), float(s), arrays[f"U{i}"], arrays[f"Wh{i}"])
                             for i, (w, s) in enumerate(arrays["channels"]))
            return FieldOperator(shape=tuple(int(n) for n in arrays["shape"]), Z=arrays["Z"], channels=channels,
                                 num_corrected=int(arrays["num_corrected"]),
                                 noll=tuple(int(j) for j in arrays["noll"]), peak=float(arrays["peak"]),
                                 pupil_px=int(arrays["pupil_px"]), basis=str(arrays["basis"]),
                                 parity=tuple(str(p) for p in arrays["parity"]), binning=int(arrays["binning"]))
        except (KeyError, TypeError, ValueError):  # a file of another layout
            return None

    def put(self, key: str, op: FieldOperator) -> Path | None:
        """Keep ``op`` (a cache that cannot be written is skipped: the next start builds again)."""
        arrays = _arrays(op)
        arrays["sha256"] = np.array(_digest(arrays))
        p = self.path(key)
        tmp = p.with_name(f"{p.stem}.{os.getpid()}.part.npz")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, **arrays)
            os.replace(tmp, p)
        except OSError:
            tmp.unlink(missing_ok=True)
            return None
        return p
