"""The Zenoh wire format of ../shared/design/interfaces.md: frames in, DM commands out.

A frame is the raw image bytes (C order, little-endian) with a UTF-8 JSON attachment:
``frame_id`` (int, increasing within a camera epoch), ``shape`` [ny, nx], ``dtype`` ("uint16",
"int32", "float32", "float64"), ``t_acq_ns`` (int, ns since the Unix epoch), ``exposure_s``,
optional ``dm_command_id`` (the command in effect during the exposure) with ``dm_command_epoch``
(the ``daemon_epoch`` of that command), ``camera_epoch`` (the camera's boot id: a new one is a
restart, frame_id may count from 1 again), ``camera`` and ``instrument_config`` (a simulator's: the
``config_id`` of the instrument configuration it renders; the daemon refuses another).

A DM command is float64 little-endian modal coefficients with the attachment ``command_id``
(increasing within a daemon epoch), ``daemon_epoch`` (the daemon's boot id), ``frame_id`` (the
frame it answers), ``basis`` (the DM's modal basis: "zernike-noll", "disk-harmonics" or "user",
``COMMAND_BASES``), ``first_noll`` (the Noll index of the first mode: meaningful for "zernike-noll"
only, 2 for the others), ``units`` ("rad"), ``kind`` ("absolute": the whole low-order offset, so a
lost message heals itself), ``algorithm``, ``gain``, ``t_pub_ns``. Decoding accepts any of the
bases; a receiver checks that a command's basis is its DM's (``check_command_basis``).

Decoding never trusts its input: every defect, whatever the bytes, raises ``WireError`` (and
nothing else) with a short ``reason`` code (counted by the daemon) and a message that says what
is wrong. Integers are signed 64-bit and ids, times and epochs not negative; an attachment is at
most ``MAX_ATTACHMENT_BYTES``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

__all__ = ["WireError", "FrameMessage", "CommandMessage", "COMMAND_BASES", "FRAME_DTYPES", "MAX_ATTACHMENT_BYTES",
           "check_command_basis", "encode_frame", "decode_frame", "encode_command", "decode_command"]

FRAME_DTYPES = {"uint16": "<u2", "int32": "<i4", "float32": "<f4", "float64": "<f8"}
#: The modal bases of a DM command on the wire (``lowfc.optics.modes.basis_name`` of a DM configuration).
COMMAND_BASES = ("zernike-noll", "disk-harmonics", "user")
MAX_ATTACHMENT_BYTES = 65536
_MAX_SIDE = 4096
_INT64_MAX = 2**63 - 1
_MAX_TEXT = 256


class WireError(ValueError):
    """A message that cannot be used; ``reason`` is a short code, the message says why."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _attachment(raw: bytes | None, what: str) -> dict:
    if raw is None or len(raw) == 0:
        raise WireError("attachment-missing", f"{what} has no attachment (UTF-8 JSON metadata expected)")
    if len(raw) > MAX_ATTACHMENT_BYTES:
        raise WireError("attachment-too-large", f"{what} attachment has {len(raw)} bytes; at most "
                                                f"{MAX_ATTACHMENT_BYTES} are read")
    try:
        meta = json.loads(bytes(raw).decode("utf-8"))
    except Exception as e:  # UnicodeDecodeError, JSONDecodeError, RecursionError (deep nesting), int digit limits
        raise WireError("attachment-malformed", f"{what} attachment is not UTF-8 JSON: "
                                                f"{type(e).__name__}: {_short(e)}") from None
    if not isinstance(meta, dict):
        raise WireError("attachment-malformed", f"{what} attachment must be a JSON object, got {type(meta).__name__}")
    return meta


def _short(value, limit: int = 80) -> str:
    """A value for an error message, cut to ``limit`` characters."""
    text = repr(value) if not isinstance(value, BaseException) else str(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


def _field(meta: dict, key: str, what: str, required: bool):
    v = meta.get(key)
    if v is None and required:
        raise WireError("attachment-malformed", f"{what} attachment lacks {key!r}")
    return v


def _int(meta: dict, key: str, what: str, required: bool = True) -> int | None:
    """A required or optional integer in 0 .. 2^63-1."""
    v = _field(meta, key, what, required)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= _INT64_MAX:
        raise WireError("attachment-malformed", f"{what} attachment field {key!r} must be an integer in 0 .. 2^63-1, "
                                                f"got {_short(v)}")
    return v


def _float(meta: dict, key: str, what: str, required: bool = True) -> float | None:
    """A required or optional finite number >= 0."""
    v = _field(meta, key, what, required)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(float(v)) or v < 0:
        raise WireError("attachment-malformed", f"{what} attachment field {key!r} must be a finite number >= 0, "
                                                f"got {_short(v)}")
    return float(v)


def _text(meta: dict, key: str, what: str) -> str | None:
    v = meta.get(key)
    if v is None:
        return None
    if not isinstance(v, str) or len(v) > _MAX_TEXT:
        raise WireError("attachment-malformed", f"{what} attachment field {key!r} must be a string of at most "
                                                f"{_MAX_TEXT} characters, got {_short(v)}")
    return v


def _epoch(meta: dict, key: str, what: str) -> int | str | None:
    """An optional epoch (a boot id): an integer in 0 .. 2^63-1 or a short string."""
    v = meta.get(key)
    return _text(meta, key, what) if isinstance(v, str) else _int(meta, key, what, required=False)


@dataclass(frozen=True)
class FrameMessage:
    frame_id: int
    image: np.ndarray  # native-endian copy in the camera dtype
    t_acq_ns: int
    exposure_s: float
    dm_command_id: int | None = None
    camera: str | None = None
    camera_epoch: int | str | None = None
    dm_command_epoch: int | str | None = None
    instrument_config: str | None = None


def encode_frame(image: np.ndarray, frame_id: int, t_acq_ns: int, exposure_s: float,
                 dm_command_id: int | None = None, camera: str | None = None, camera_epoch: int | str | None = None,
                 dm_command_epoch: int | str | None = None, instrument_config: str | None = None
                 ) -> tuple[bytes, bytes]:
    """(payload, attachment) of a camera frame."""
    a = np.asarray(image)
    name = next((k for k, v in FRAME_DTYPES.items() if np.dtype(v) == a.dtype.newbyteorder("<")), None)
    if name is None or a.ndim != 2:
        raise WireError("dtype", f"a frame is a 2-D array of {', '.join(FRAME_DTYPES)}; got {a.dtype} {a.shape}")
    meta = {"frame_id": int(frame_id), "shape": [int(a.shape[0]), int(a.shape[1])], "dtype": name,
            "t_acq_ns": int(t_acq_ns), "exposure_s": float(exposure_s)}
    if dm_command_id is not None:
        meta["dm_command_id"] = int(dm_command_id)
    for k, v in (("camera", camera), ("instrument_config", instrument_config)):
        if v is not None:
            meta[k] = str(v)
    for k, v in (("camera_epoch", camera_epoch), ("dm_command_epoch", dm_command_epoch)):
        if v is not None:
            meta[k] = v
    return np.ascontiguousarray(a, dtype=FRAME_DTYPES[name]).tobytes(), json.dumps(meta).encode()


def decode_frame(payload: bytes, attachment: bytes | None) -> FrameMessage:
    """A FrameMessage, or WireError (missing/malformed attachment, dtype, shape, size)."""
    what = "frame"
    meta = _attachment(attachment, what)
    frame_id = _int(meta, "frame_id", what)
    dtype = meta.get("dtype")
    if not isinstance(dtype, str) or dtype not in FRAME_DTYPES:
        raise WireError("dtype", f"frame dtype {_short(dtype)} is not one of {', '.join(FRAME_DTYPES)}")
    shape = meta.get("shape")
    if (not isinstance(shape, list) or len(shape) != 2 or not all(isinstance(n, int) and not isinstance(n, bool)
                                                                   for n in shape)
            or not all(0 < n <= _MAX_SIDE for n in shape)):
        raise WireError("shape", f"frame shape must be [ny, nx] with 1..{_MAX_SIDE} pixels a side, got {_short(shape)}")
    expected = shape[0] * shape[1] * np.dtype(FRAME_DTYPES[dtype]).itemsize
    if len(payload) != expected:
        raise WireError("size", f"frame payload has {len(payload)} bytes; shape {shape} of {dtype} needs {expected}")
    t_acq_ns, exposure_s = _int(meta, "t_acq_ns", what), _float(meta, "exposure_s", what)
    dm_command_id = _int(meta, "dm_command_id", what, required=False)
    camera, camera_epoch = _text(meta, "camera", what), _epoch(meta, "camera_epoch", what)
    dm_command_epoch = _epoch(meta, "dm_command_epoch", what)
    instrument_config = _text(meta, "instrument_config", what)
    image = np.frombuffer(payload, dtype=FRAME_DTYPES[dtype]).reshape(shape).astype(np.dtype(dtype))
    return FrameMessage(frame_id, image, t_acq_ns, exposure_s, dm_command_id, camera, camera_epoch, dm_command_epoch,
                        instrument_config)


@dataclass(frozen=True)
class CommandMessage:
    command_id: int
    frame_id: int | None
    coefficients_rad: np.ndarray
    first_noll: int
    algorithm: str
    gain: float
    t_pub_ns: int
    daemon_epoch: int | str | None = None
    basis: str = "zernike-noll"  # one of COMMAND_BASES: the sending daemon's DM basis
    units: str = "rad"
    kind: str = "absolute"


def encode_command(msg: CommandMessage) -> tuple[bytes, bytes]:
    c = np.ascontiguousarray(msg.coefficients_rad, dtype="<f8")
    meta = {"command_id": int(msg.command_id), "daemon_epoch": msg.daemon_epoch,
            "frame_id": None if msg.frame_id is None else int(msg.frame_id),
            "basis": msg.basis, "first_noll": int(msg.first_noll), "units": msg.units, "kind": msg.kind,
            "algorithm": msg.algorithm, "gain": float(msg.gain), "t_pub_ns": int(msg.t_pub_ns),
            "num_modes": int(c.size)}
    return c.tobytes(), json.dumps(meta).encode()


def decode_command(payload: bytes, attachment: bytes | None) -> CommandMessage:
    what = "DM command"
    meta = _attachment(attachment, what)
    if len(payload) % 8:
        raise WireError("size", f"a DM command is float64 coefficients; {len(payload)} bytes is not a multiple of 8")
    c = np.frombuffer(payload, dtype="<f8").astype(np.float64)
    if not np.all(np.isfinite(c)):
        raise WireError("non-finite", "a DM command has NaN or infinite coefficients")
    basis = meta.get("basis")
    if not isinstance(basis, str) or basis not in COMMAND_BASES:
        raise WireError("attachment-malformed", f"DM command 'basis' must be one of {', '.join(map(repr, COMMAND_BASES))}, "
                                                f"got {_short(basis)}")
    for key, want in (("units", "rad"), ("kind", "absolute")):
        if meta.get(key) != want:
            raise WireError("attachment-malformed", f"DM command {key!r} must be {want!r}, got {_short(meta.get(key))}")
    return CommandMessage(_int(meta, "command_id", what), _int(meta, "frame_id", what, required=False), c,
                          _int(meta, "first_noll", what), _text(meta, "algorithm", what) or "",
                          _float(meta, "gain", what), _int(meta, "t_pub_ns", what), _epoch(meta, "daemon_epoch", what),
                          basis=basis)


def check_command_basis(msg: CommandMessage, basis: str) -> None:
    """WireError (reason 'basis') unless ``msg`` is in ``basis``, the receiver's DM basis: coefficients of
    another basis applied to this DM would be another wavefront."""
    if msg.basis != basis:
        raise WireError("basis", f"DM command {msg.command_id} is in the {msg.basis} basis; this DM's modes are "
                                 f"{basis}: refused (is the daemon serving another instrument?)")
