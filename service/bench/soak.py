"""``lowfc bench soak``: a closed loop under a hostile camera, for minutes, against a real ``lowfc serve``.

A ``lowfc serve`` process (its own ports, state file and models directory) runs the loop on an
instrument; this process is its camera. A render thread applies the latest DM command to an
Instrument and renders a frame ``render_hz`` times a second; the camera publishes the latest
render at ``rate_hz`` with a new frame_id each time (a fast camera over a slowly changing scene),
naming the command its render applied (it holds its frames between the first command and the
first render under one, as a camera that names commands must), and mixes in a fraction ``malformed`` of messages that are not frames (deep nesting, a list for a
dtype, a 5000-digit frame_id, broken JSON, a wrong size...) and a fraction ``implausible`` of
frames with a valid header over bad content (byte-swapped pixels, structureless noise, -1e30
pixels, NaN, a far-future or a stale timestamp). Frames go out with congestion control BLOCK, so
none is lost on the way and every one must be accounted for.

Every second it reads ``/status``, ``/health`` and the daemon process's resident memory. At the
end it checks: the loop thread never died (``/health`` 200 and no fault), every frame accounted
for (the daemon received what was sent, and ``frames_received = frames_in + dropped``), no
command answered a refused frame, the resident memory of the last tenth of the run within 5 % of
the first tenth's (after a warm-up), and the loop still closed. A table and, with ``--json``, a
document.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .common import machine_info, write_json

__all__ = ["MALFORMED", "IMPLAUSIBLE", "markdown_table", "run"]


def _meta(frame_id, shape=(64, 64), dtype="uint16", t_acq_ns=None, **extra) -> dict:
    return {"frame_id": frame_id, "shape": list(shape), "dtype": dtype,
            "t_acq_ns": time.time_ns() if t_acq_ns is None else t_acq_ns, "exposure_s": 0.001, **extra}


def _json(doc) -> bytes:
    return json.dumps(doc).encode()


# Messages that are not frames: name -> (payload, attachment) from (frame, frame_id). The first three
# ended the loop thread before the loop was hardened.
MALFORMED = {
    "deep-nesting": lambda f, k: (f.tobytes(), b"[" * 100_000),
    "dtype-list": lambda f, k: (f.tobytes(), _json(_meta(k, f.shape, ["uint16"]))),
    "frame-id-5000-digits": lambda f, k: (f.tobytes(), b'{"frame_id": ' + b"9" * 5000 + b"}"),
    "nesting-under-the-size-limit": lambda f, k: (f.tobytes(), b"[" * 30_000 + b"]" * 30_000),
    "not-json": lambda f, k: (f.tobytes(), b"{frame_id: 1,"),
    "not-utf8": lambda f, k: (f.tobytes(), b"\xff\xfe\x00"),
    "no-attachment": lambda f, k: (f.tobytes(), None),
    "wrong-size": lambda f, k: (f.tobytes()[:-2], _json(_meta(k, f.shape))),
    "shape-strings": lambda f, k: (f.tobytes(), _json(_meta(k, ("64", "64")))),
    "frame-id-2^64": lambda f, k: (f.tobytes(), _json(_meta(2**64, f.shape))),
    "negative-exposure": lambda f, k: (f.tobytes(), _json({**_meta(k, f.shape), "exposure_s": -1})),
    "array-attachment": lambda f, k: (f.tobytes(), b"[1, 2, 3]"),
}

# Frames with a valid header and implausible content: name -> (image, t_acq_ns) from the frame.
IMPLAUSIBLE = {
    "byte-swapped": lambda f, rng: (f.byteswap(), None),
    "uniform-noise": lambda f, rng: (rng.integers(0, 65535, f.shape).astype(f.dtype), None),
    "noise-at-the-frame-mean": lambda f, rng: (rng.uniform(0, 2 * f.mean(), f.shape).astype(f.dtype), None),
    "minus-1e30": lambda f, rng: (np.where(rng.random(f.shape) < 0.5, -1e30, f).astype("<f4"), None),
    "nan": lambda f, rng: (np.where(rng.random(f.shape) < 0.01, np.nan, f).astype("<f4"), None),
    "future-timestamp": lambda f, rng: (f, 2**63 - 1),
    "stale-timestamp": lambda f, rng: (f, time.time_ns() - 3600 * 10**9),
}


def _exe() -> str:
    return shutil.which("lowfc") or str(Path(sys.executable).with_name("lowfc"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class _Camera:
    """The hostile camera: renders the instrument under the latest command, publishes fast, records."""

    def __init__(self, session, instrument_name: str, inst, render_hz: float, seed: int):
        import zenoh

        from ..daemon.codec import decode_command
        from ..daemon.zenoh_config import key

        self.inst = inst
        self.render_hz = float(render_hz)
        self.rng = np.random.default_rng(seed)
        self._decode = decode_command
        self._lock = threading.Lock()
        self._latest = None  # the latest command received
        self.applied = None  # (command_id, daemon_epoch) in effect in the latest render
        self.answered: list[int] = []  # frame_id of every command received
        self.frame = inst.frame()
        self.epoch = time.time_ns()
        self._stop = threading.Event()
        self.pub = session.declare_publisher(key(instrument_name, "camera/frame"), express=True,
                                             congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
        self.sub = session.declare_subscriber(key(instrument_name, "dm/command"), self._on_command)
        self.events: list[dict] = []  # the daemon's events but refusals (loop changes, watchdogs, faults)
        self.ev_sub = session.declare_subscriber(key(instrument_name, "events"), self._on_event)
        self._thread = threading.Thread(target=self._render, daemon=True)
        self._thread.start()

    def _on_command(self, sample) -> None:
        msg = self._decode(sample.payload.to_bytes(), sample.attachment.to_bytes())
        with self._lock:
            self._latest = msg
            self.answered.append(msg.frame_id)

    def _on_event(self, sample) -> None:
        doc = json.loads(sample.payload.to_bytes())
        if doc.get("kind") != "reject":
            with self._lock:
                self.events.append({"kind": doc.get("kind"), "message": doc.get("message")})

    def _render(self) -> None:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1):
            while not self._stop.wait(1.0 / self.render_hz):
                with self._lock:
                    msg = self._latest
                if msg is not None:
                    self.inst.apply_dm(msg.coefficients_rad)
                frame = self.inst.frame()
                with self._lock:
                    self.frame, self.applied = frame, (None if msg is None else (msg.command_id, msg.daemon_epoch))

    def put(self, payload: bytes, attachment: bytes | None) -> None:
        self.pub.put(payload, attachment=attachment) if attachment is not None else self.pub.put(payload)

    def good(self, frame_id: int) -> bool:
        """Publish the latest render as frame ``frame_id``; False where it was held."""
        from ..daemon.codec import encode_frame

        with self._lock:
            frame, applied, commanded = self.frame, self.applied, self._latest is not None
        if applied is None and commanded:
            # the render predates the first command: a frame without a command id would be taken as
            # under the latest command (a camera that names none), so a camera that names them holds it
            return False
        cid, epoch = (None, None) if applied is None else applied
        self.put(*encode_frame(frame, frame_id, time.time_ns(), 0.001, cid, "soak", self.epoch, epoch))
        return True

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        for entity in (self.ev_sub, self.sub, self.pub):
            entity.undeclare()


def _serve(preset: str, overrides: list[str], tmp: Path, instrument_name: str) -> tuple[subprocess.Popen, str, str]:
    zport, aport = _free_port(), _free_port()
    env = {**os.environ, "LOWFC_INSTRUMENT": instrument_name, "LOWFC_PRESET": preset,
           "LOWFC_OVERRIDES": ",".join(overrides), "LOWFC_ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
           "LOWFC_API_HOST": "127.0.0.1", "LOWFC_API_PORT": str(aport), "LOWFC_STATE_FILE": str(tmp / "state.json"),
           "LOWFC_MODELS_DIR": str(tmp / "models"), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    for k in ("LOWFC_API_TOKEN", "LOWFC_MODEL", "LOWFC_ALGORITHM", "LOWFC_ZENOH_CONNECT", "LOWFC_ZENOH_CONFIG"):
        env.pop(k, None)
    proc = subprocess.Popen([_exe(), "serve"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return proc, f"http://127.0.0.1:{aport}", f"tcp/127.0.0.1:{zport}"


def _wait_up(http, base: str, proc, timeout: float = 120.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"lowfc serve exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
        try:
            if http.get(base + "/health", timeout=1).status_code == 200:
                return
        except Exception:
            pass
        time.sleep(0.2)
    raise RuntimeError("lowfc serve did not answer /health in time")


def run(json_path: str | None = None, *, seconds: float = 600.0, rate_hz: float = 1000.0, malformed: float = 0.01,
        implausible: float = 0.01, preset: str = "keck-nirc2-k", overrides=("detector.photons_per_frame=1e8",),
        render_hz: float = 50.0, rms_rad: float = 0.3, warmup_s: float = 5.0, seed: int = 0, console=None) -> dict:
    import httpx
    import zenoh
    from rich.console import Console
    from rich.table import Table

    from ..daemon.codec import encode_frame
    from ..daemon.zenoh_config import make_config
    from ..files import instrument_from_spec
    from ..progress import ProgressReport

    if seconds <= 0 or rate_hz <= 0 or render_hz <= 0 or not (0 <= malformed <= 1 and 0 <= implausible <= 1):
        raise ValueError("seconds, rate and render rate must be positive, the fractions in [0, 1]")
    console = console or Console()
    rng = np.random.default_rng(seed)
    inst = instrument_from_spec(preset, list(overrides), seed=seed)
    inst.set_aberration(inst.random_aberration(rms_rad, rng))
    name = "soak"
    with tempfile.TemporaryDirectory(prefix="lowfc-soak-") as tmpdir:
        proc, base, endpoint = _serve(preset, list(overrides), Path(tmpdir), name)
        http = httpx.Client(timeout=5)
        session = camera = None
        samples, bad_ids, kinds = [], set(), {}
        sent = 0
        try:
            _wait_up(http, base, proc)
            session = zenoh.open(make_config(listen=[], connect=[endpoint]))
            camera = _Camera(session, name, inst, render_hz, seed)
            time.sleep(1.0)
            if http.put(base + "/loop", json={"state": "closed"}).status_code != 200:
                raise RuntimeError("the loop did not close")
            t0 = time.perf_counter()
            next_sample, frame_id = t0, 0
            with ProgressReport("bench soak", seconds, unit="s of camera") as bar:
                while (now := time.perf_counter()) - t0 < seconds:
                    frame_id += 1
                    draw = rng.random()
                    if draw < malformed:
                        kind = list(MALFORMED)[rng.integers(len(MALFORMED))]
                        camera.put(*MALFORMED[kind](camera.frame, frame_id))
                        bad_ids.add(frame_id)
                    elif draw < malformed + implausible:
                        kind = list(IMPLAUSIBLE)[rng.integers(len(IMPLAUSIBLE))]
                        image, t_acq = IMPLAUSIBLE[kind](camera.frame, rng)
                        camera.put(*encode_frame(image, frame_id, time.time_ns() if t_acq is None else t_acq, 0.001,
                                                 None, "soak", camera.epoch))
                        bad_ids.add(frame_id)
                    else:
                        kind = "good" if camera.good(frame_id) else "held"
                    kinds[kind] = kinds.get(kind, 0) + 1
                    sent += kind != "held"
                    if now >= next_sample:
                        next_sample += 1.0
                        samples.append(_sample(http, base, proc.pid, now - t0, inst))
                        bar.update(now - t0)
                    time.sleep(max(0.0, t0 + frame_id / rate_hz - time.perf_counter()))
            elapsed = time.perf_counter() - t0
            deadline = time.time() + 10
            while time.time() < deadline:  # the last frames through the mailbox
                final = http.get(base + "/status").json()
                if final["frames_received"] == sent and final["frames_pending"] == 0:
                    break
                time.sleep(0.1)
            final = http.get(base + "/status").json()
            health = http.get(base + "/health").status_code
        finally:
            if camera is not None:
                camera.close()
            if session is not None:
                session.close()
            http.close()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        stderr = proc.stderr.read()
    result = _verdict(samples, final, health, sent, elapsed, kinds, bad_ids, camera.answered, inst, warmup_s,
                      proc.returncode, stderr)
    result["events"] = camera.events[:200]
    result.update(benchmark="soak", machine=machine_info(),
                  settings={"seconds": seconds, "rate_hz": rate_hz, "render_hz": render_hz, "malformed": malformed,
                            "implausible": implausible, "preset": preset, "overrides": list(overrides),
                            "rms_rad": rms_rad, "seed": seed, "warmup_s": warmup_s, "blas_threads_loop": 1})
    _table(result, console, Table)
    write_json(result, json_path, console)
    return result


def _sample(http, base: str, pid: int, t_s: float, inst) -> dict:
    st = http.get(base + "/status").json()
    return {"t_s": t_s, "rss_mib": _rss_mib(pid), "health": http.get(base + "/health").status_code,
            "state": st["state"], "frames_received": st["frames_received"], "frames_in": st["frames_in"],
            "dropped": st["dropped"], "commands_out": st["commands_out"], "faults": st["loop"]["faults"],
            "residual_rms_rad": inst.residual_rms_rad}


def _verdict(samples, final, health, sent, elapsed, kinds, bad_ids, answered, inst, warmup_s, returncode,
             stderr) -> dict:
    rss = [(s["t_s"], s["rss_mib"]) for s in samples if s["t_s"] >= warmup_s]
    tenth = max(1, len(rss) // 10)
    rss_first = float(np.median([r for _, r in rss[:tenth]])) if rss else float("nan")
    rss_last = float(np.median([r for _, r in rss[-tenth:]])) if rss else float("nan")
    refused_answered = sorted(set(answered) & bad_ids)
    rejected = final["rejected"]
    accounted = final["frames_in"] + final["dropped"] + final["frames_pending"]
    checks = {
        "loop thread alive throughout (health 200, no fault)": all(s["health"] == 200 and s["faults"] == 0
                                                                    for s in samples) and health == 200
                                                                and final["loop"]["faults"] == 0,
        "every frame accounted for": final["frames_received"] == sent and accounted == sent,
        "no command from a refused frame": not refused_answered,
        "memory flat within 5 %": bool(rss) and abs(rss_last - rss_first) <= 0.05 * rss_first,
        "loop closed at the end": final["state"] == "closed",
        "clean exit": returncode in (0, -signal.SIGTERM) and "Traceback" not in stderr,
    }
    return {"passed": all(checks.values()), "checks": checks, "sent": sent, "seconds": elapsed,
            "sent_per_s": sent / elapsed, "kinds": kinds, "frames_received": final["frames_received"],
            "frames_in": final["frames_in"], "frames_accepted": final["frames_accepted"], "dropped": final["dropped"],
            "frames_pending": final["frames_pending"], "rejected": rejected, "refused_total": sum(rejected.values()),
            "sent_bad": len(bad_ids), "commands_out": final["commands_out"], "commands_received": len(answered),
            "commands_answering_refused_frames": refused_answered[:20], "rss_mib_first": rss_first,
            "rss_mib_last": rss_last, "rss_change": (rss_last - rss_first) / rss_first if rss else None,
            "residual_rms_rad_end": inst.residual_rms_rad,
            "residual_rms_rad_max_after_warmup": max((s["residual_rms_rad"] for s in samples
                                                      if s["t_s"] >= warmup_s), default=None),
            "samples": samples, "exit_code": returncode,
            "stderr_tail": "" if checks["clean exit"] else stderr[-3000:]}


def _table(result: dict, console, Table) -> None:
    t = Table(title=f"lowfc bench soak: {result['sent']} messages in {result['seconds']:.0f} s "
                    f"({result['sent_per_s']:.0f}/s), {result['sent_bad']} bad")
    t.add_column("check")
    t.add_column("result", justify="right")
    for name, ok in result["checks"].items():
        t.add_row(name, "pass" if ok else "FAIL")
    t.add_row("received / in / dropped / pending", f"{result['frames_received']} / {result['frames_in']} / "
                                                   f"{result['dropped']} / {result['frames_pending']}")
    t.add_row("refused (by reason)", ", ".join(f"{k} {v}" for k, v in sorted(result["rejected"].items())))
    t.add_row("commands out / received", f"{result['commands_out']} / {result['commands_received']}")
    t.add_row("RSS MiB first / last tenth", f"{result['rss_mib_first']:.1f} / {result['rss_mib_last']:.1f} "
                                            f"({100 * (result['rss_change'] or 0):+.2f} %)")
    t.add_row("residual rad rms: max after warm-up / end", f"{result['residual_rms_rad_max_after_warmup']:.4f} / "
                                                           f"{result['residual_rms_rad_end']:.4f}")
    console.print(t)


def markdown_table(doc: dict) -> str:
    """The soak's result as markdown (``lowfc report`` of a folder holding its JSON)."""
    st = doc["settings"]
    lines = [f"`lowfc bench soak` ({st['preset']}, {', '.join(st['overrides']) or 'no overrides'}; "
             f"{doc['sent']} messages in {doc['seconds']:.0f} s, {doc['sent_per_s']:.0f}/s; {st['malformed']:.0%} "
             f"malformed and {st['implausible']:.0%} implausible, {doc['sent_bad']} in all; a scene rendered "
             f"{st['render_hz']:g} times a second; seed {st['seed']})", "",
             "| check | result |", "|---|---|"]
    lines += [f"| {name} | {'pass' if ok else 'FAIL'} |" for name, ok in doc["checks"].items()]
    lines += ["", "| figure | value |", "|---|---|",
              f"| received / in (accepted + refused) / dropped / pending | {doc['frames_received']} / "
              f"{doc['frames_in']} ({doc['frames_accepted']} + {doc['refused_total']}) / {doc['dropped']} / "
              f"{doc['frames_pending']} |",
              "| refused, by reason | " + ", ".join(f"{k} {v}" for k, v in sorted(doc["rejected"].items())) + " |",
              f"| commands out / received by the camera | {doc['commands_out']} / {doc['commands_received']} |",
              f"| daemon RSS, first / last tenth (after {st['warmup_s']:g} s) | {doc['rss_mib_first']:.1f} / "
              f"{doc['rss_mib_last']:.1f} MiB ({100 * doc['rss_change']:+.2f} %) |",
              f"| residual, worst after the warm-up / at the end | {doc['residual_rms_rad_max_after_warmup']:.4f} / "
              f"{doc['residual_rms_rad_end']:.4f} rad rms |"]
    return "\n".join(lines)
