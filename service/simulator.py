"""The instrument simulator as a Zenoh client: DM commands in, camera frames out.

It subscribes to ``lowfc/<inst>/dm/command``, applies each absolute command to the
Instrument, and publishes frames on ``lowfc/<inst>/camera/frame`` at a set rate, with the id
of the command in effect during the exposure (``dm_command_id``, with that command's
``dm_command_epoch``), its own ``camera_epoch`` (a boot id: frame_id counts from 1 in each), a
slowly drifting aberration (random walk, rad rms per sqrt(s)) and the preset's detector noise.
A command it cannot apply (undecodable, in another modal basis than its instrument's DM, with
another number of modes) is refused: counted in ``bad_commands``, the reason in ``last_refusal``.

With a night (``lowfc.evaluation.night.NightWorld``: AO residuals, drifting NCPA, jitter, the band, a shifted
Lyot stop, the night's flux) the frames are the night's, frame after frame, and carry the nominal
instrument's config_id (what the daemon models).
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import zenoh

from .daemon.codec import WireError, check_command_basis, decode_command, encode_frame
from .daemon.zenoh_config import close_session, declare_loop_publisher, key
from .optics.instrument import Instrument
from .optics.modes import basis_name

__all__ = ["Simulator", "daemon_configuration"]


def daemon_configuration(zenoh_config, instrument_name: str, timeout_s: float = 5.0) -> dict | None:
    """The ``lowfc/<inst>/config`` document of the daemon (its instrument configuration, ``config_id``
    and preset), or None when no daemon answers within ``timeout_s``. zenoh.ZError: unreachable."""
    s = zenoh.open(zenoh_config)
    try:
        for reply in s.get(key(instrument_name, "config"), timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    finally:
        close_session(s, ())
    return None


class Simulator:
    """Publishes frames of an Instrument and applies the DM commands it receives.

    Parameters
    ----------
    instrument : Instrument
    instrument_name : str
        ``<inst>`` of the key expressions.
    zenoh_config : zenoh.Config
    rate_hz : float
        Frames per second.
    drift_rad_per_sqrt_s : float
        Random-walk rate of the aberration over the corrected modes.
    burst_rate_hz, burst_rms_rad : float
        Sudden aberration jumps (wind shake, a telescope bump): on average ``burst_rate_hz`` a
        second, each adding ``burst_rms_rad`` rms spread randomly over the corrected modes.
    seed : int
    """

    def __init__(self, instrument: Instrument | None, instrument_name: str, zenoh_config, rate_hz: float = 20.0,
                 drift_rad_per_sqrt_s: float = 0.0, seed: int = 0, burst_rate_hz: float = 0.0,
                 burst_rms_rad: float = 0.0, night=None):
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if burst_rate_hz < 0 or burst_rms_rad < 0 or drift_rad_per_sqrt_s < 0:
            raise ValueError("drift, burst rate and burst rms must be >= 0")
        self.burst_rate_hz = float(burst_rate_hz)
        self.burst_rms_rad = float(burst_rms_rad)
        self.bursts = 0
        self.night = night
        if night is not None:
            instrument = night.truth
        self.instrument = instrument
        # on every frame: the daemon refuses another instrument's
        self._config_id = (night.nominal if night is not None else instrument).config.config_id
        self.basis = basis_name(instrument.config.dm)  # a command in another basis is refused
        self.name = instrument_name
        self.rate_hz = float(rate_hz)
        self.drift = float(drift_rad_per_sqrt_s)
        self._rng = np.random.default_rng(seed)
        self._config = zenoh_config
        self._lock = threading.Lock()
        self._pending: tuple[int, object, np.ndarray] | None = None
        self.command_id: int | None = None
        self.command_epoch = None  # the daemon_epoch of the command in effect
        self.camera_epoch: int | None = None
        self.commands_received = 0
        self.bad_commands = 0  # refused: undecodable, another basis, another number of modes
        self.last_refusal: str | None = None  # why the last one was
        self.frame_id = 0
        self._stop = threading.Event()
        self._session = None
        self._thread = None

    def start(self) -> "Simulator":
        self.camera_epoch = time.time_ns()
        self._session = zenoh.open(self._config)
        self._sub = self._session.declare_subscriber(key(self.name, "dm/command"), self._on_command)
        self._pub = declare_loop_publisher(self._session, key(self.name, "camera/frame"), block=False)
        self._thread = threading.Thread(target=self._run, name="lowfc-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._session is not None:
            close_session(self._session, (self._sub, self._pub))
            self._session = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _on_command(self, sample) -> None:
        att = sample.attachment
        try:
            msg = decode_command(sample.payload.to_bytes(), None if att is None else att.to_bytes())
            check_command_basis(msg, self.basis)
            if msg.coefficients_rad.shape != (self.instrument.num_modes,):
                raise WireError("size", f"DM command {msg.command_id} has {msg.coefficients_rad.size} modes; this "
                                        f"instrument's DM has {self.instrument.num_modes}: refused")
        except WireError as e:
            self.bad_commands += 1
            self.last_refusal = str(e)
            return
        with self._lock:
            self._pending = (msg.command_id, msg.daemon_epoch, msg.coefficients_rad)
            self.commands_received += 1

    @property
    def residual_rms_rad(self) -> float:
        if self.night is not None:  # the night's true low-order residual: NCPA + drift + DM
            return float(np.linalg.norm(self.night.low_order_rad() + self.instrument.dm_command_rad))
        return self.instrument.residual_rms_rad

    def _night_frame(self) -> np.ndarray:
        n, i = self.night, self.frame_id  # frame_id counts the frames sent: this one is frame i of the night
        n.advance_drift(i)
        image = n.images((n.low_order_rad() + self.instrument.dm_command_rad)[None], n.other_phase(i))[0]
        return n.read(image, i)

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                pending, self._pending = self._pending, None
            if pending is not None:  # the DM moves between exposures
                self.command_id, self.command_epoch = pending[0], pending[1]
                self.instrument.apply_dm(pending[2])
            if self.night is not None:
                frame = self._night_frame()
                self._publish(frame, period)
                next_t = self._wait(next_t, period)
                continue
            ab = self.instrument.aberration_rad
            if self.drift:
                ab = ab + self._rng.normal(0, self.drift * np.sqrt(period), self.instrument.num_modes)
            if self.burst_rate_hz and self._rng.random() < self.burst_rate_hz * period:
                ab = ab + self.instrument.random_aberration(self.burst_rms_rad, self._rng)
                self.bursts += 1
            if self.drift or self.burst_rate_hz:
                self.instrument.set_aberration(ab, self.instrument.extra_phase_rad)
            self._publish(self.instrument.frame(), period)
            next_t = self._wait(next_t, period)

    def _publish(self, frame: np.ndarray, period: float) -> None:
        self.frame_id += 1
        payload, att = encode_frame(frame, self.frame_id, time.time_ns(), period, self.command_id, "simulator",
                                    self.camera_epoch, self.command_epoch, self._config_id)
        self._pub.put(payload, attachment=att)

    def _wait(self, next_t: float, period: float) -> float:
        next_t += period
        delay = next_t - time.perf_counter()
        if delay > 0:
            self._stop.wait(delay)
            return next_t
        return time.perf_counter()
