"""What an observatory RTC embeds: publish camera frames, receive DM commands.

    from lowfc.clients.rtc import RtcClient

    with RtcClient("nirc2", connect=["tcp/rtc-host:7447"]) as rtc:
        rtc.on_command(lambda cmd: dm.set_low_order(cmd.coefficients_rad))   # or: for cmd in rtc.commands(): ...
        while True:
            rtc.publish_frame(camera.read())    # frame_id and the command in effect are filled in

The client speaks the wire format of docs/operators.md (``lowfc.daemon.codec``): frames as raw
little-endian bytes with a JSON attachment, commands as float64 coefficients (absolute
offsets: applying the latest one is always right, a lost one heals itself).

The basis: a command's coefficients are modes of the daemon's DM basis (its ``basis``:
"zernike-noll", "disk-harmonics" or "user"). The client is told its DM's (``basis``, default
"zernike-noll") and refuses a command in another: it is not applied, not handed to callbacks,
counted in ``bad_commands`` with the reason in ``last_refusal``, and logged (the first of each
reason) on the ``lowfc.clients.rtc`` logger.

Identity: the client names its own ``camera_epoch`` (a boot id, new at every ``open``: its
frame_id count restarts with it), and ``latest_command`` follows the daemon's
``daemon_epoch``: a restarted daemon counts its command_id from 1 again, and its commands
replace those of the run before (a late command of an older epoch is ignored).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import zenoh

from lowfc.daemon.codec import COMMAND_BASES, CommandMessage, WireError, check_command_basis, decode_command, encode_frame
from lowfc.daemon.zenoh_config import DEFAULT_ENDPOINT, close_session, declare_loop_publisher, key, make_config
from lowfc.schemas import Status

__all__ = ["RtcClient"]

_log = logging.getLogger(__name__)


def _newer(msg: CommandMessage, latest: CommandMessage | None) -> bool:
    """Does ``msg`` replace ``latest``: a later command of the same daemon run, or the first of a later run?"""
    if latest is None:
        return True
    if msg.daemon_epoch == latest.daemon_epoch:
        return msg.command_id > latest.command_id
    a, b = msg.daemon_epoch, latest.daemon_epoch
    if isinstance(a, int) and isinstance(b, int):
        return a > b  # epochs are boot times: an older one is a late message of a stopped daemon
    return True


class RtcClient:
    """A Zenoh client of the correction daemon for an RTC.

    Parameters
    ----------
    instrument : str
        ``<inst>`` of the key expressions.
    connect : list of str
        Zenoh endpoints of the daemon (or of a router).
    config_file : str, optional
        A json5 Zenoh configuration instead of the defaults.
    basis : str
        The modal basis of this DM's low-order channel ("zernike-noll", "disk-harmonics" or "user"):
        commands in another are refused.
    """

    def __init__(self, instrument: str = "sim", connect: list[str] | None = None, config_file: str | None = None,
                 basis: str = "zernike-noll"):
        if basis not in COMMAND_BASES:
            raise ValueError(f"basis must be one of {', '.join(COMMAND_BASES)}, got {basis!r}")
        self.instrument = instrument
        self.basis = basis
        # the endpoints given, else the session file's (its router and login), else the local daemon's
        self._config = make_config(listen=[], connect=connect or ([] if config_file else [DEFAULT_ENDPOINT]),
                                   config_file=config_file)
        self._session = None
        self._callbacks: list[Callable[[CommandMessage], None]] = []
        self._queue: queue.Queue = queue.Queue(maxsize=1024)
        self._lock = threading.Lock()
        self.latest_command: CommandMessage | None = None
        self.bad_commands = 0  # undecodable, or in another basis than ``basis``
        self.last_refusal: str | None = None  # why the last bad command was refused
        self._reasons_logged: set[str] = set()
        self.daemon_epochs = 0  # daemon runs followed (1 after the first command)
        self.camera_epoch: int | None = None
        self._next_frame_id = 1

    def open(self) -> "RtcClient":
        self.camera_epoch = time.time_ns()
        self._next_frame_id = 1
        s = zenoh.open(self._config)
        self._session = s
        self._pub = declare_loop_publisher(s, key(self.instrument, "camera/frame"), block=False)
        self._sub = s.declare_subscriber(key(self.instrument, "dm/command"), self._on_command)
        return self

    def close(self) -> None:
        if self._session is not None:
            close_session(self._session, (self._sub, self._pub))
            self._session = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # -- commands ------------------------------------------------------------------------
    def _on_command(self, sample) -> None:
        att = sample.attachment
        try:
            msg = decode_command(sample.payload.to_bytes(), None if att is None else att.to_bytes())
            check_command_basis(msg, self.basis)
        except WireError as e:
            self.bad_commands += 1
            self.last_refusal = str(e)
            if e.reason not in self._reasons_logged:  # once per reason: a stream of them must not flood the log
                self._reasons_logged.add(e.reason)
                _log.warning("lowfc/%s/dm/command refused: %s", self.instrument, e)
            return
        with self._lock:
            if _newer(msg, self.latest_command):
                if self.latest_command is None or msg.daemon_epoch != self.latest_command.daemon_epoch:
                    self.daemon_epochs += 1
                self.latest_command = msg
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(msg)
        for cb in list(self._callbacks):
            cb(msg)

    def on_command(self, callback: Callable[[CommandMessage], None]) -> None:
        """Call ``callback(CommandMessage)`` for every command (on Zenoh's thread: keep it short)."""
        self._callbacks.append(callback)

    def commands(self, timeout: float | None = None) -> Iterator[CommandMessage]:
        """Commands as they arrive; stops after ``timeout`` s without one (None: never)."""
        while True:
            try:
                yield self._queue.get(timeout=timeout)
            except queue.Empty:
                return

    # -- frames --------------------------------------------------------------------------
    def publish_frame(self, image: np.ndarray, frame_id: int | None = None, exposure_s: float = 0.0,
                      dm_command_id: int | None = None, t_acq_ns: int | None = None,
                      camera: str | None = None) -> int:
        """Publish one frame; returns its frame_id.

        ``dm_command_id`` defaults to the latest command received, which the RTC is assumed to
        have applied before this exposure; pass the right one when it knows better (the id of the
        command the DM actually holds: the daemon's DM watchdog relies on it).
        """
        if frame_id is None:
            frame_id = self._next_frame_id
        self._next_frame_id = frame_id + 1
        latest = self.latest_command
        epoch = None
        if dm_command_id is None and latest is not None:
            dm_command_id, epoch = latest.command_id, latest.daemon_epoch
        elif latest is not None and dm_command_id == latest.command_id:
            epoch = latest.daemon_epoch
        payload, att = encode_frame(image, frame_id, t_acq_ns or time.time_ns(), exposure_s, dm_command_id, camera,
                                    self.camera_epoch, epoch)
        self._pub.put(payload, attachment=att)
        return frame_id

    # -- daemon --------------------------------------------------------------------------
    def daemon_alive(self, timeout: float = 2.0) -> bool:
        replies = self._session.liveliness().get(key(self.instrument, "alive/daemon"), timeout=timeout)
        return any(r.ok is not None for r in replies)

    def status(self, timeout: float = 2.0) -> Status | None:
        """The daemon's status (the ``status`` queryable: the document of GET /status), None without an answer."""
        for r in self._session.get(key(self.instrument, "status"), timeout=timeout):
            if r.ok is not None:
                return Status.model_validate_json(r.ok.payload.to_bytes())
        return None
