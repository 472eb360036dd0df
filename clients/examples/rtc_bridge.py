"""Example RTC bridge: feed camera frames to the daemon and apply its DM commands.

Run against a running daemon (``lowfc serve``)::

    python -m lowfc.clients.examples.rtc_bridge --connect tcp/127.0.0.1:7447 --frames-dir ./frames

A real bridge replaces ``read_camera`` with the camera SDK and ``write_dm`` with the RTC's
low-order offset channel; everything else stays (the client library alone: ``pip install lowfc``).
Without ``--frames-dir`` it renders frames of the keck-nirc2-k Instrument, applying the commands,
so it runs anywhere: that stand-in camera needs the service's optics (``lowfc[service]``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lowfc.clients.rtc import RtcClient


def main(connect: list[str], instrument: str, frames_dir: str | None, rate_hz: float, count: int) -> int:
    if frames_dir:
        files = sorted(Path(frames_dir).glob("*.npy"))
        if not files:
            raise SystemExit(f"no .npy frames in {frames_dir}")

        def read_camera(k: int) -> np.ndarray:
            return np.load(files[k % len(files)])
    else:
        from lowfc.optics import Instrument, get_preset

        inst = Instrument(get_preset("keck-nirc2-k"), seed=0)
        inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(0)))

        def read_camera(k: int) -> np.ndarray:
            return inst.frame()

    def write_dm(cmd) -> None:  # replace with the RTC's low-order offset channel
        print(f"command {cmd.command_id} (frame {cmd.frame_id}, {cmd.algorithm}, gain {cmd.gain}): "
              f"rms {np.linalg.norm(cmd.coefficients_rad):.4f} rad")
        if not frames_dir:
            inst.apply_dm(cmd.coefficients_rad)

    with RtcClient(instrument, connect=connect) as rtc:
        rtc.on_command(write_dm)
        for k in range(count):
            rtc.publish_frame(read_camera(k), exposure_s=1.0 / rate_hz)
            time.sleep(1.0 / rate_hz)
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="daemon endpoint(s), comma-separated")
    p.add_argument("--instrument", default="sim")
    p.add_argument("--frames-dir", default=None, help="a folder of .npy frames to replay")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second")
    p.add_argument("--count", type=int, default=100, help="frames to send")
    a = p.parse_args()
    raise SystemExit(main(a.connect.split(","), a.instrument, a.frames_dir, a.rate, a.count))
