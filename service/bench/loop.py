"""``lowfc bench loop``: the daemon's end-to-end latency and throughput through real Zenoh.

The daemon runs in this process with the loop closed; a second process plays the camera:
it renders frames of its own Instrument (applying every command it receives, so the loop is
physically closed), publishes them, and times the command that answers each frame. In the
same run, on the same two processes, it times the raw Zenoh echo of the same payload (this
process republishes it): that round trip is the floor. F&F runs on the Keck pupil without a
coronagraph, 2F2F behind NIRC2's corona100 in K, TD with the shipped model
(``models/nirc2-vortex-20``) on the L' vortex, at 64 x 64 only (the model's frame size).

* latency: one frame at a time, waiting for its command: p50 and p99 of frame -> command;
* throughput: frames offered at ``offer_hz`` (default 1000 Hz, twice the bar; 0: as fast as the
  camera process can send) for ``seconds``. So that the camera's own rendering (about 1 ms a frame,
  on the same two cores) does not cap what is measured, this phase replays a ring of
  ``RING_FRAMES`` frames rendered at its start, each tagged with the latest command id: the
  daemon does the same work per frame (decode, validate, estimate, control, publish), though
  the estimates no longer describe the replayed frames (so the two watchdogs that a replay defeats, the
  DM-response and DM-lag checks, and the innovation ceiling are off; every other plausibility check runs and
  is timed). ``frames_per_s`` is commands out per second, ``dropped`` the frames the latest-wins mailbox
  replaced, and the daemon process's resident memory at the start and the end of this phase
  (after the warm-up of the latency phase) says whether it stayed flat.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import socket
import time

import numpy as np

from .common import machine_info, write_json

__all__ = ["run"]

TD_MODEL = "models/nirc2-vortex-20"
RING_FRAMES = 32
OFFER_HZ = 1000.0


def default_algorithms() -> tuple[str, ...]:
    """The registry's estimators a loop starts with, and Tokyo Drift (the shipped model)."""
    from ..estimators import registry

    return tuple(n for n in registry.names() if not registry.spec(n).on_request)


def _loaded(algorithm: str) -> bool:
    """Tokyo Drift itself: loaded from the shipped model's directory, not built."""
    from ..estimators import registry

    return registry.spec(algorithm).build is None


def _config(algorithm: str, frame_px: int):
    from ..files import apply_overrides
    from .common import bench_config

    return apply_overrides(bench_config(algorithm), [f"detector.num_px={frame_px}", "detector.photons_per_frame=1e8"])


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _camera(endpoint: str, config_json: str, latency_frames: int, seconds: float, echo_n: int, offer_hz: float,
            conn) -> None:
    """The camera process: echo floor, latency, then throughput; results through ``conn``."""
    import threading

    import zenoh

    from ..daemon.codec import decode_command, encode_frame
    from ..daemon.zenoh_config import declare_loop_publisher, make_config
    from ..optics.instrument import Instrument
    from ..optics.presets import InstrumentConfig

    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)  # the camera's BLAS threads must not spin on the daemon's core
    inst = Instrument(InstrumentConfig.model_validate_json(config_json), seed=0)
    inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(0)))
    s = zenoh.open(make_config(listen=[], connect=[endpoint]))
    got = {}
    cv = threading.Condition()
    latest = {"cmd": None, "id": None, "n": 0}

    def on_cmd(sample):
        msg = decode_command(sample.payload.to_bytes(), sample.attachment.to_bytes())
        with cv:
            latest.update(cmd=msg.coefficients_rad, id=msg.command_id, n=latest["n"] + 1)
            got[msg.frame_id] = time.perf_counter()
            cv.notify_all()

    pongs = {}

    def on_pong(sample):
        with cv:
            pongs[int(json.loads(sample.attachment.to_bytes())["frame_id"])] = time.perf_counter()
            cv.notify_all()

    s.declare_subscriber("lowfc/bench/dm/command", on_cmd)
    s.declare_subscriber("lowfc/bench/echo/pong", on_pong)
    frames = declare_loop_publisher(s, "lowfc/bench/camera/frame")
    ping = declare_loop_publisher(s, "lowfc/bench/echo/ping")
    time.sleep(1.0)

    def frame_bytes(fid):
        with cv:
            cmd, cid = latest["cmd"], latest["id"]
        if cmd is not None:
            inst.apply_dm(cmd)
        return encode_frame(inst.frame(), fid, time.time_ns(), 0.001, cid)

    def timed(pub, store, fid, payload, att, timeout=2.0):
        t0 = time.perf_counter()
        pub.put(payload, attachment=att)
        with cv:
            cv.wait_for(lambda: fid in store, timeout)
        return (store[fid] - t0) * 1e3 if fid in store else None

    payload, att = frame_bytes(0)
    echo = [timed(ping, pongs, k, payload, encode_frame(inst.frame(), k, 0, 0.0)[1]) for k in range(1, echo_n + 1)]
    fid = 1
    lat = []
    for _ in range(latency_frames):
        p, a = frame_bytes(fid)
        lat.append(timed(frames, got, fid, p, a))
        fid += 1
    with cv:
        n0 = latest["n"]
    first = fid
    ring = [inst.frame() for _ in range(RING_FRAMES)]  # the camera's rendering stays out of the throughput
    conn.send({"phase": "throughput"})
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        with cv:
            cid = latest["id"]
        p, a = encode_frame(ring[fid % RING_FRAMES], fid, time.time_ns(), 0.001, cid)
        frames.put(p, attachment=a)
        fid += 1
        if offer_hz:
            time.sleep(max(0.0, t0 + (fid - first) / offer_hz - time.perf_counter()))
    elapsed = time.perf_counter() - t0
    time.sleep(0.5)
    with cv:
        n1 = latest["n"]
    s.close()
    conn.send({"echo_ms": [e for e in echo if e is not None], "latency_ms": [x for x in lat if x is not None],
               "latency_lost": sum(x is None for x in lat), "commands": n1 - n0, "offered": fid - 1 - latency_frames,
               "seconds": elapsed})


def _rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return float("nan")


def run_case(algorithm: str, frame_px: int, seconds: float = 60.0, latency_frames: int = 300, echo_n: int = 300,
             offer_hz: float = OFFER_HZ) -> dict:
    from ..control.limits import LoopLimits
    from ..control.pipeline import LoopState
    from ..daemon.build import build_daemon
    from ..daemon.zenoh_config import declare_loop_publisher, make_config
    from ..optics.instrument import Instrument
    from .estimators import time_algorithm

    config = _config(algorithm, frame_px)
    endpoint = _free_endpoint()
    inst = Instrument(config)
    extra = {}
    if _loaded(algorithm):  # the shipped model, on its own instrument (its frame size only)
        from ..learning.model_dir import load_td_estimator

        extra["td"] = load_td_estimator(TD_MODEL, inst)
    # a replayed ring of frames does not follow the DM: the checks that need it to are off, the others run
    limits = LoopLimits(max_windup_ratio=None, dm_timeout_s=None, max_estimate_jump_rad=None)
    daemon = build_daemon("bench", inst, make_config(listen=[endpoint], connect=[]), algorithm=algorithm,
                          extra_estimators=extra, limits=limits)
    daemon.pipeline.controller.monitor.frames = 10**9  # a benchmark measures; it never trips the interlock
    daemon.start()
    echo_pub = declare_loop_publisher(daemon.session, "lowfc/bench/echo/pong")
    echo_sub = daemon.session.declare_subscriber(
        "lowfc/bench/echo/ping", lambda smp: echo_pub.put(smp.payload.to_bytes(), attachment=smp.attachment.to_bytes()))
    with daemon.lock:
        daemon.pipeline.set_state(LoopState.CLOSED)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_camera, args=(endpoint, config.model_dump_json(), latency_frames, seconds, echo_n,
                                                  offer_hz, child))
    try:
        proc.start()
        parent.recv()  # the throughput phase starts: the daemon is warm
        rss0 = _rss_mb()
        dropped0 = daemon.dropped
        res = parent.recv()
        rss1 = _rss_mb()
        dropped = daemon.dropped - dropped0
        proc.join(timeout=30)
    finally:
        echo_sub.undeclare()
        echo_pub.undeclare()
        daemon.stop()
        if proc.is_alive():
            proc.kill()
    if _loaded(algorithm):
        from .estimators import time_td

        est_ms = time_td(TD_MODEL, repeats=100)[0]["median_ms"]  # fp32 with the default views, as the daemon runs
    else:
        est_ms = time_algorithm(algorithm, frame_px, repeats=100)["median_ms"]
    lat = np.asarray(res["latency_ms"])
    return {"algorithm": algorithm, "frame_px": frame_px, "p50_ms": float(np.percentile(lat, 50)),
            "p99_ms": float(np.percentile(lat, 99)), "frames_per_s": res["commands"] / res["seconds"],
            "offered_per_s": res["offered"] / res["seconds"], "dropped": int(dropped),
            "estimator_median_ms": est_ms, "echo_p50_ms": float(np.median(res["echo_ms"])),
            "latency_lost": res["latency_lost"], "rss_mb_before": rss0, "rss_mb_after": rss1,
            "throughput_seconds": res["seconds"]}


def run(json_path: str | None = None, *, algorithms=None, frames=(64, 128), seconds: float = 60.0,
        latency_frames: int = 300, offer_hz: float = OFFER_HZ, console=None) -> dict:
    from rich.console import Console

    from ..progress import ProgressReport
    from ..tables import fitted_table

    console = console or Console()
    rows = []
    # the shipped model reads 64 x 64 frames: a loaded model runs at that size only
    todo = [(alg, n) for alg in algorithms or default_algorithms() for n in frames if not (_loaded(alg) and n != 64)]
    with ProgressReport("bench loop", len(todo), unit="cases", announce=False) as bar:
        for alg, n in bar.each(todo, lambda c: f"{c[0]}, {c[1]}x{c[1]} px, {seconds:g} s of throughput"):
            rows.append(run_case(alg, n, seconds, latency_frames, offer_hz=offer_hz))
    floor = float(np.median([r["echo_p50_ms"] for r in rows]))
    result = {"benchmark": "loop", "zenoh_echo_p50_ms": floor, "machine": machine_info(),
              "settings": {"throughput_seconds": seconds, "latency_frames": latency_frames, "blas_threads_loop": 1,
                           "offer_hz": offer_hz, "ring_frames": RING_FRAMES},
              "rows": rows}
    heads = ["algorithm", "frame px", "p50/p99 ms", "frames per s", "dropped", "estimate ms", "RSS MB, start and end"]
    cells = [[r["algorithm"], str(r["frame_px"]), f"{r['p50_ms']:.2f}/{r['p99_ms']:.2f}", f"{r['frames_per_s']:.0f}",
              str(r["dropped"]), f"{r['estimator_median_ms']:.2f}", f"{r['rss_mb_before']:.0f}/{r['rss_mb_after']:.0f}"]
             for r in rows]
    offered = "as fast as possible" if not offer_hz else f"{offer_hz:g} frames/s offered"
    console.print(fitted_table(f"lowfc bench loop: {offered}, Zenoh echo floor p50 {floor:.3f} ms", heads, cells,
                               left=(0,), fold=(1,)))
    write_json(result, json_path, console)
    return result
