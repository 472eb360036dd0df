"""``lowfc demo``: daemon, control plane and simulator embedded, closing the loop.

Everything runs in this process on loopback: the correction daemon with its REST control
plane (uvicorn), and the instrument simulator as a Zenoh client. The demo closes the loop
through the REST API, as an operator would, and prints the true residual of the simulated
instrument at every frame as it converges.
"""

from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["run_demo"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CONVERGED_RAD = 0.1  # "converged": a residual <= 0.1 rad rms, as the campaigns count it (README, docs/results.md)


def _converged_at(history) -> int | None:
    """The first frame from which the residual stayed <= CONVERGED_RAD to the end, or None."""
    at = None
    for frame, r, _ in history:
        if r > CONVERGED_RAD:
            at = None
        elif at is None:
            at = frame
    return at


def _verdict(result: dict, history, status: dict, t0: float) -> str:
    """One line: converged (where, how fast, to what), or not and what the loop said."""
    at = result["converged_at_frame"]
    if at is not None:
        t = next(t for frame, _, t in history if frame == at) - t0
        return (f"converged: <= {CONVERGED_RAD} rad rms from frame {at} ({t:.1f} s after closing) to the end, "
                f"final {result['final_rms_rad']:.4f} rad rms")
    why = ([f"the loop is {status['state']}"] if status["state"] != "closed" else [])
    if status.get("last_opened"):
        why.append(f"it opened: {status['last_opened']['message']}")
    if status["rejected"]:
        why.append("refused frames: " + ", ".join(f"{k} {v}" for k, v in status["rejected"].items()))
    return (f"not converged: final {result['final_rms_rad']:.4f} rad rms > {CONVERGED_RAD} rad"
            + (f" ({'; '.join(why)})" if why else " (run longer, --seconds, or inject less, --rms)"))


def run_demo(preset: str = "keck-nirc2-k", overrides: list[str] | None = None, rms_rad: float = 0.5,
             seconds: float = 15.0, rate_hz: float = 20.0, seed: int = 1, api_port: int | None = None,
             zenoh_port: int | None = None, console=None, stop: threading.Event | None = None) -> dict:
    import httpx
    import uvicorn
    from rich.console import Console

    from .simulator import Simulator

    from .api import create_app
    from .config import Settings
    from .daemon.zenoh_config import make_config
    from .files import instrument_from_spec

    console = console or Console()
    stop = stop or threading.Event()
    zport = zenoh_port or _free_port()
    port = api_port or _free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    state_dir = tempfile.TemporaryDirectory(prefix="lowfc-demo-")  # the demo leaves no state behind
    settings = Settings(instrument="demo", preset=preset, overrides=list(overrides or []), zenoh_listen=[endpoint],
                        api_port=port, state_file=Path(state_dir.name) / "state.json")
    sim_inst = instrument_from_spec(preset, overrides, seed=seed)
    ab = sim_inst.random_aberration(rms_rad, np.random.default_rng(seed))
    sim_inst.set_aberration(ab)
    strehl0, contrast0 = sim_inst.strehl(), sim_inst.raw_contrast()

    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning",
                                           timeout_graceful_shutdown=2))
    thread = threading.Thread(target=server.run, name="lowfc-api", daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{port}"
    history = []
    try:
        for _ in range(200):
            if server.started:
                break
            time.sleep(0.05)
        else:
            raise RuntimeError("the control plane did not start")
        console.print(f"[bold]lowfc demo[/]: {sim_inst.config.name}, {rms_rad:.2f} rad rms injected, "
                      f"{rate_hz:g} frames/s")
        console.print(f"  dashboard  {base}/\n  API docs   {base}/docs\n  status     {base}/status\n"
                      f"  Zenoh      {endpoint} (keys lowfc/demo/...)")
        with Simulator(sim_inst, "demo", make_config(listen=[], connect=[endpoint]), rate_hz, seed=seed) as sim, \
                httpx.Client(base_url=base, timeout=5.0) as http:
            time.sleep(0.5)
            http.put("/loop", json={"state": "closed"}).raise_for_status()
            console.print("  loop closed through PUT /loop; residual of the simulated instrument (a line as it "
                          "converges, then every 2 s):")
            t0, last, shown = time.time(), -1, None
            while time.time() - t0 < seconds and not stop.is_set():
                if sim.frame_id != last:
                    last = sim.frame_id
                    r = sim.residual_rms_rad
                    history.append((last, r, time.time()))
                    # a line as it converges (10 % below the best shown), for a move above CONVERGED_RAD,
                    # and every 2 s
                    if (shown is None or r < 0.9 * shown[0] or (r > CONVERGED_RAD and abs(r - shown[2]) > 0.1 * shown[2])
                            or time.time() - shown[1] >= 2.0):
                        shown = (r if shown is None else min(r, shown[0]), time.time(), r)
                        width = max(0, min(30, console.width - 62))
                        bar = "#" * int(max(0, min(width, width / 4 * (np.log10(max(r, 1e-4)) + 4))))
                        console.print(f"  frame {last:4d}  command {sim.command_id or 0:4d}  residual {r:8.4f} "
                                      f"rad rms  {bar}")
                time.sleep(0.5 / rate_hz)
            status = http.get("/status").json()
        sim_inst.apply_dm(sim_inst.dm_command_rad)
        result = {"initial_rms_rad": float(np.linalg.norm(ab)), "final_rms_rad": sim_inst.residual_rms_rad,
                  "strehl_initial": strehl0, "strehl_final": sim_inst.strehl(), "raw_contrast_initial": contrast0,
                  "raw_contrast_final": sim_inst.raw_contrast(), "frames": len(history),
                  "commands_out": status["commands_out"], "rejected": status["rejected"],
                  "converged_at_frame": _converged_at(history)}
        console.print(f"  residual {result['initial_rms_rad']:.3f} -> {result['final_rms_rad']:.4f} rad rms, "
                      f"Strehl {strehl0:.3f} -> {result['strehl_final']:.3f}, raw contrast (3-8 lambda/D) "
                      f"{contrast0:.2e} -> {result['raw_contrast_final']:.2e}; {status['commands_out']} commands")
        console.print("  " + _verdict(result, history, status, t0))
        return result
    finally:
        server.should_exit = True
        thread.join(timeout=5.0)
        state_dir.cleanup()
