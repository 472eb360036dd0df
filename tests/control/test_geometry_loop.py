"""A loop on an instrument whose camera and DM are turned: the pipeline gives its estimators G du and
corrects G^-1 e (lowfc.optics.geometry), and converges; without the geometry it cannot."""

import numpy as np
import pytest

from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_pipeline
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset

VAMPIRES_LIKE = ["geometry.camera_flip_x=true", "geometry.camera_rotation_deg=235", "geometry.dm_rotation_deg=6",
                 "geometry.dm_actuation_scale=1.3", "detector.photons_per_frame=1e8"]


def _run(preset: str, algorithm: str, use_geometry: bool, frames: int = 30) -> tuple[list[float], object]:
    inst = Instrument(apply_overrides(get_preset(preset), VAMPIRES_LIKE), seed=1)
    inst.set_aberration(inst.random_aberration(0.4, np.random.default_rng(3)))
    pipe = build_pipeline(inst, algorithm=algorithm)
    assert pipe.algorithm == algorithm
    if not use_geometry:  # the loop of an instrument file that leaves the geometry out
        pipe.dm_response = pipe._dm_response_inv = None
    pipe.set_state(LoopState.CLOSED)
    cid, rms = None, []
    for k in range(1, frames + 1):
        res = pipe.step(inst.frame(pipe.command_rad), k, cid)
        cid = res.command_id if res.command_id is not None else cid
        rms.append(inst.residual_rms_rad)
    return rms, pipe


@pytest.mark.parametrize("preset, algorithm", [("subaru-vampires", "ff"), ("keck-nirc2-k", "2f2f")])
def test_a_turned_camera_and_dm_converge_with_the_geometry_and_not_without(preset, algorithm):
    rms, pipe = _run(preset, algorithm, True)
    assert pipe.state is LoopState.CLOSED and max(rms[-5:]) < 0.06, rms
    assert "basis_residual_rms_rad" in pipe.last_estimate.info  # the estimate is reported in command coordinates
    wrong, pipe = _run(preset, algorithm, False, frames=15)
    assert min(wrong[3:]) > 0.2, wrong  # the corrections go the wrong way: it grows or the interlock opens


def test_the_daemon_and_its_simulator_of_a_turned_instrument_close_the_loop_over_zenoh():
    """The daemon (its pipeline given the instrument's G) and a simulator of the same configuration (its DM
    applying G), over real Zenoh on loopback."""
    from lowfc.daemon.build import build_daemon
    from lowfc.daemon.zenoh_config import make_config
    from lowfc.simulator import Simulator

    from tests.net import free_endpoint, wait_for

    config = apply_overrides(get_preset("subaru-vampires"), VAMPIRES_LIKE)
    ep = free_endpoint()
    daemon = build_daemon("turned", Instrument(config), make_config(listen=[ep], connect=[]))
    assert daemon.pipeline.dm_response is not None
    sim_inst = Instrument(config, seed=5)
    sim_inst.set_aberration(sim_inst.random_aberration(0.4, np.random.default_rng(6)))
    with daemon, Simulator(sim_inst, "turned", make_config(listen=[], connect=[ep]), rate_hz=40) as sim:
        assert wait_for(lambda: daemon.pipeline.frames_in >= 3)
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        assert wait_for(lambda: sim.residual_rms_rad < 0.05, timeout=25), sim.residual_rms_rad
        st = daemon.status()
    assert st["state"] == "closed" and st["rejected"] == {} and sim.bad_commands == 0
