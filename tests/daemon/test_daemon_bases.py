"""The daemon in another modal basis than Zernike's, over real Zenoh on loopback: a disk-harmonics
instrument (keck-osiris-k, 35 modes) closes its loop and says its basis on the wire; clients of a
Zernike DM refuse its commands."""

import json
import logging
import time

import numpy as np
import pytest
import zenoh
from lowfc.clients.rtc import RtcClient
from lowfc.control.pipeline import LoopState
from lowfc.daemon.build import build_daemon
from lowfc.daemon.codec import CommandMessage, encode_command
from lowfc.daemon.zenoh_config import make_config
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from lowfc.simulator import Simulator

from tests.net import free_endpoint, wait_for

OSIRIS = apply_overrides(get_preset("keck-osiris-k"), ["detector.photons_per_frame=1e8"])


def test_a_disk_harmonics_daemon_closes_its_loop_and_zernike_clients_refuse_its_commands(caplog):
    assert OSIRIS.dm.basis == "disk-harmonics" and OSIRIS.dm.num_modes == 35
    ep = free_endpoint()
    daemon = build_daemon("dh", Instrument(OSIRIS), make_config(listen=[ep], connect=[]))
    sim_inst = Instrument(OSIRIS, seed=3)
    sim_inst.set_aberration(sim_inst.random_aberration(0.4, np.random.default_rng(4)))
    sim = Simulator(sim_inst, "dh", make_config(listen=[], connect=[ep]), rate_hz=40)
    wire, applied = [], []
    with daemon, sim, RtcClient("dh", connect=[ep]) as zernike_rtc, \
            RtcClient("dh", connect=[ep], basis="disk-harmonics") as dh_rtc, \
            caplog.at_level(logging.WARNING, logger="lowfc.clients.rtc"):
        s = zenoh.open(make_config(listen=[], connect=[ep]))
        try:
            s.declare_subscriber("lowfc/dh/dm/command", lambda smp: wire.append(
                (smp.payload.to_bytes(), json.loads(smp.attachment.to_bytes()))))
            zernike_rtc.on_command(applied.append)
            assert wait_for(lambda: daemon.pipeline.frames_in >= 3)
            with daemon.lock:
                daemon.pipeline.set_state(LoopState.CLOSED)
            assert wait_for(lambda: sim.residual_rms_rad < 0.02, timeout=25), sim.residual_rms_rad
            time.sleep(1.0)  # and stays there
            assert sim.residual_rms_rad < 0.02, sim.residual_rms_rad
            assert wait_for(lambda: len(wire) >= 5 and dh_rtc.latest_command is not None)
        finally:
            s.close()
        st = daemon.status()
    # the loop ran in disk harmonics: the simulator took every command, the daemon refused no frame
    assert st["modes"] == {"basis": "disk-harmonics", "first_noll": 2, "count": 35}
    assert st["algorithm"] == "ff" and st["rejected"] == {} and st["commands_out"] >= 5
    assert sim.commands_received >= 5 and sim.bad_commands == 0
    payload, meta = wire[-1]
    assert meta["basis"] == "disk-harmonics" and meta["first_noll"] == 2 and meta["num_modes"] == 35
    assert len(payload) == 35 * 8 and all(m["basis"] == "disk-harmonics" for _, m in wire)
    # the client of a disk-harmonics DM takes them; the one of a Zernike DM refuses every one, saying why
    assert dh_rtc.bad_commands == 0 and dh_rtc.latest_command.basis == "disk-harmonics"
    assert zernike_rtc.basis == "zernike-noll" and zernike_rtc.latest_command is None and applied == []
    assert zernike_rtc.bad_commands >= 5 and list(zernike_rtc.commands(timeout=0.1)) == []
    assert "in the disk-harmonics basis; this DM's modes are zernike-noll: refused" in zernike_rtc.last_refusal
    refusals = [r.getMessage() for r in caplog.records if r.name == "lowfc.clients.rtc"]
    assert len(refusals) == 1 and "lowfc/dh/dm/command refused" in refusals[0]  # logged once, not per command


def test_a_zernike_simulator_refuses_a_disk_harmonics_command():
    """Commands of a foreign publisher on raw Zenoh: one in Zernike modes moves the simulated DM, one in disk
    harmonics (the same length) does not."""
    ep = free_endpoint()
    inst = Instrument(get_preset("keck-nirc2-k"))
    n = inst.num_modes
    with pytest.raises(ValueError, match="basis must be one of"):
        RtcClient("z", connect=[ep], basis="zernike")
    s = zenoh.open(make_config(listen=[ep], connect=[]))
    try:
        with Simulator(inst, "z", make_config(listen=[], connect=[ep]), rate_hz=20) as sim:
            pub = s.declare_publisher("lowfc/z/dm/command")
            zern = np.full(n, 0.01)
            payload, att = encode_command(CommandMessage(1, None, zern, 2, "ff", 0.5, time.time_ns(), 7))

            def delivered():  # sent again until the simulator's subscription has it (a slow machine's start)
                pub.put(payload, attachment=att)
                return sim.command_id == 1

            assert wait_for(delivered, timeout=20, step=0.2)
            dh = CommandMessage(2, None, np.full(n, -0.02), 2, "ff", 0.5, time.time_ns(), 7, basis="disk-harmonics")
            payload, att = encode_command(dh)
            pub.put(payload, attachment=att)
            assert wait_for(lambda: sim.bad_commands == 1, timeout=10)
            time.sleep(0.2)  # a frame or more later: the DM still holds the Zernike command
            assert sim.command_id == 1 and sim.bad_commands == 1
            np.testing.assert_array_equal(inst.dm_command_rad, zern)
            assert sim.last_refusal == ("DM command 2 is in the disk-harmonics basis; this DM's modes are "
                                        "zernike-noll: refused (is the daemon serving another instrument?)")
    finally:
        s.close()
