"""`lowfc replay`: estimators over a recorded sequence, the agreement with a reference, the Strehl."""

import json
import subprocess

import numpy as np
import pytest

from lowfc.estimators import FrameError
from lowfc.estimators.calibration import strehl_ratio
from lowfc.evaluation.replay import (KECK_FPWFSC_MAP_EXTENT_D, ReplaySequence, ReplayStep, agreement,
                                     calibration_for, replay_sequence, sequence_from_iteration_run,
                                     sequence_from_record, write_replay)
from lowfc.files import FrameFileError, instrument_from_spec
from tests.test_service_processes import exe

VAMPIRES = ["detector.photons_per_frame=4e5"]  # no coronagraph: F&F and a Strehl apply; a peak under full well


@pytest.fixture(scope="module")
def vampires():
    return instrument_from_spec("subaru-vampires", VAMPIRES, seed=0)


def loop_sequence(inst, steps=6, rms=0.25, seed=3):
    """Frames of an F&F loop at gain 0.5, the commands in effect and the true residual of each as the reference."""
    from lowfc.estimators import make_estimator

    rng = np.random.default_rng(seed)
    inst.set_aberration(inst.random_aberration(rms, rng))
    est = make_estimator("ff", inst)
    cal = calibration_for(inst, kind="lowfc-record")
    cmd, prev, prev_cmd, out = np.zeros(inst.num_modes), None, None, []
    for k in range(steps):
        frame = inst.frame(cmd)
        out.append(ReplayStep(k, frame.astype(np.float64), f"step {k}", cmd.copy(), inst.residual_rad.copy()))
        power = cal.apply(frame).power
        e = est.estimate(power, prev, None if prev is None else cmd - prev_cmd)
        prev, prev_cmd = power, cmd.copy()
        cmd = cmd - 0.5 * e.coefficients_rad
    return ReplaySequence("a simulated loop", "lowfc-record", out, "the true residual")


def test_replay_of_a_loop_agrees_with_the_true_residual(vampires):
    seq = loop_sequence(vampires)
    doc = replay_sequence(seq, vampires, ["ff"], calibration_for(vampires, kind="lowfc-record"))
    rows = doc["rows"]
    assert [r["iteration"] for r in rows] == list(range(6)) and all(r["refused"] is None for r in rows)
    assert not rows[0]["paired"] and all(r["paired"] and r["sign_resolved"] for r in rows[1:])
    # once paired, F&F's estimate is the residual (odd and even modes): the DM change went in with its sign
    first = rows[1]  # the first pair: the DM change of the first step is its diversity
    assert first["correlation_odd"] > 0.95 and first["correlation_even"] > 0.9, first
    assert 0.7 < first["rms_ratio"] < 1.3
    # later the loop's own small steps are the only even diversity: the odd modes stay right
    assert all(r["correlation_odd"] > 0.9 for r in rows[1:4]), [r["correlation_odd"] for r in rows]
    # the Strehl of the replay, from the noisy ADU frame, is the noise-free rendered frame's
    flat = vampires.images(np.zeros(vampires.num_modes))[0]
    for r, s in zip(rows, seq.steps):
        vampires.apply_dm(s.command_rad)
        assert r["strehl"] == pytest.approx(strehl_ratio(vampires.image(), flat), rel=0.01)
    s = doc["header"]["summary"]["ff"]
    assert s["frames"] == 6 and s["refused"] == 0 and s["median_correlation_odd"] > 0.9
    assert doc["header"]["modes"]["odd"] == [0, 1, 5, 6, 7, 8]  # Noll 2, 3, 7-10 of the 10 modes from tip
    assert doc["header"]["calibration"]["normalisation"] == "photons"


def test_the_agreement_figures():
    parity = np.array(["odd", "odd", "even"])
    a = agreement(np.array([1.0, 0.0, 2.0]), np.array([2.0, 0.0, -2.0]), parity)
    assert a["correlation_odd"] == pytest.approx(1.0) and a["correlation_even"] == pytest.approx(-1.0)
    assert a["correlation"] == pytest.approx((2 - 4) / (np.sqrt(5) * np.sqrt(8)))
    assert a["rms_ratio"] == pytest.approx(np.sqrt(5 / 8))
    assert agreement(np.zeros(3), np.ones(3), parity)["correlation"] is None  # no direction to compare


def test_frames_without_commands_and_a_refused_frame_are_rows(vampires, tmp_path):
    seq = loop_sequence(vampires, steps=3)
    steps = [ReplayStep(s.iteration, s.image, s.source) for s in seq.steps]
    steps[1] = ReplayStep(1, np.zeros_like(steps[1].image), "dark frame")  # no PSF in it
    doc = replay_sequence(ReplaySequence("frames", "frames", steps), vampires, ["ff"], calibration_for(vampires))
    rows = doc["rows"]
    assert rows[1]["refused"] == "no-psf" and "no PSF" in rows[1]["message"]
    assert rows[0]["refused"] is None and not rows[0]["paired"] and not rows[2]["paired"]
    assert rows[0]["correlation"] is None and rows[0]["strehl"] > 0.5
    assert set(rows[1]) == set(rows[0]) and rows[1]["rms_rad"] is None  # a refused row has every column
    json_path, png_path = write_replay(doc, tmp_path / "out")
    assert json.loads(json_path.read_text())["rows"][1]["refused"] == "no-psf" and png_path.stat().st_size > 1000
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["replay.json", "replay.png"]  # nothing else
    with pytest.raises(ValueError, match="has 3 modes, the instrument 10"):
        replay_sequence(ReplaySequence("x", "frames", [ReplayStep(0, steps[0].image, "f0", np.zeros(3))]), vampires,
                        ["ff"], calibration_for(vampires))


def test_a_record_keeps_its_refused_frames_and_the_replay_refuses_them(tmp_path, vampires):
    from lowfc.daemon.codec import FrameMessage
    from lowfc.files.telemetry_files import LoopRecord, write_fits

    rec = LoopRecord("x", {"frame_shape": [64, 64], "modes": {"count": 10}, "preset": "subaru-vampires"})
    good = vampires.frame(np.zeros(10)).astype(np.float32)
    bad = good.copy()
    bad[3, 3] = np.nan  # a frame the daemon refused (non-finite), recorded as it came
    for k, f in enumerate((good, bad, good)):
        rec.frames.append(FrameMessage(k + 1, f, 0, 0.001))
    seq = sequence_from_record(write_fits(rec, tmp_path / "r.fits"))
    assert seq.preset == "subaru-vampires" and len(seq.steps) == 3
    rows = replay_sequence(seq, vampires, ["ff"], calibration_for(vampires, kind="lowfc-record"))["rows"]
    assert [r["refused"] for r in rows] == [None, "non-finite", None]
    assert seq.basis == "zernike-noll"  # the record's BASIS: its commands are not taken as another basis's
    disk = instrument_from_spec("subaru-vampires", [*VAMPIRES, "dm.basis=disk-harmonics"])
    with pytest.raises(ValueError, match="in the zernike-noll basis, the instrument's modes disk-harmonics"):
        replay_sequence(seq, disk, ["ff"], calibration_for(disk, kind="lowfc-record"))


def test_a_record_naming_a_command_it_lacks_is_refused_with_the_file(tmp_path):
    from lowfc.daemon.codec import CommandMessage, FrameMessage
    from lowfc.files.telemetry_files import LoopRecord, write_fits

    rec = LoopRecord("x", {"frame_shape": [8, 8], "modes": {"count": 3}, "preset": "subaru-vampires"})
    rec.frames.append(FrameMessage(1, np.ones((8, 8), np.uint16), 0, 0.001, dm_command_id=7))
    rec.commands.append(CommandMessage(6, 1, np.zeros(3), 2, "ff", 0.5, 0))
    path = write_fits(rec, tmp_path / "r.fits")
    with pytest.raises(FrameFileError, match=r"r.fits: frame 1 names DM command 7, which the record does not hold"):
        sequence_from_record(path)


def test_lowfc_replay_on_frame_files_and_its_errors(vampires, tmp_path):
    seq = loop_sequence(vampires, steps=3)
    np.save(tmp_path / "cube.npy", np.stack([s.image for s in seq.steps]))
    res = subprocess.run([exe(), "replay", str(tmp_path / "cube.npy"), "--preset", "subaru-vampires",
                          "--set", VAMPIRES[0], "--algorithm", "ff", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "ff: 3 frames (0 refused)" in res.stdout and "median Strehl 0." in res.stdout
    doc = json.loads((tmp_path / "o" / "replay.json").read_text())
    assert doc["header"]["kind"] == "frames" and doc["header"]["calibration"]["centre"] == "reference"
    for args, message in ((["nothing.fits", "--preset", "subaru-vampires"], "nothing.fits"),
                          ([str(tmp_path / "cube.npy")], "names no instrument: give --preset"),
                          ([str(tmp_path / "cube.npy"), "-p", "subaru-vampires", "--centre", "middle"],
                           "--centre must be one of reference, each, none"),
                          ([str(tmp_path / "cube.npy"), "-p", "subaru-vampires", "--algorithm", "td"],
                           "unknown algorithm(s) td")):
        res = subprocess.run([exe(), "replay", *args, "--out", str(tmp_path / "bad")], capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()  # nothing written on an error


def test_the_calibration_of_a_record_is_the_daemons(vampires):
    """A lowfc record's frames are ADU over the detector's background: the replay's power is the daemon's."""
    from lowfc.estimators import FrameCalibration

    frame = vampires.frame(np.zeros(vampires.num_modes)).astype(np.float64)
    daemon = FrameCalibration.from_detector_config(vampires.config.detector).to_power(frame)
    np.testing.assert_allclose(calibration_for(vampires, kind="lowfc-record").apply(frame).power, daemon, rtol=1e-12,
                               atol=1e-15)
    with pytest.raises(FrameError, match="no PSF"):
        calibration_for(vampires, kind="lowfc-record").apply(np.full_like(frame, 3.0))


KECK_RUN = "tests/data/keck_fpwfsc_run3"  # five iterations of a real Keck run (mb2448/FPWFSC, MIT)


def test_lowfc_replay_of_a_real_keck_run_agrees_with_its_own_estimates(tmp_path):
    res = subprocess.run([exe(), "replay", KECK_RUN, "--preset", "keck-osiris-k", "--algorithm", "ff",
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "replay.json").read_text())
    h, rows = doc["header"], doc["rows"]
    assert h["kind"] == "iteration-run" and h["pair_with"] == "next" and h["modes"]["basis"] == "disk-harmonics"
    assert h["calibration"] == {"centre": "none", "normalisation": "peak", "dark": None, "flat": False,
                                "bad_pixels": False}
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3, 4] and rows[-1]["reference_rms_rad"] is None
    compared = rows[:4]  # the last frame's estimate is in an iteration the fixture does not hold
    assert all(r["refused"] is None and r["paired"] for r in compared)
    assert min(r["correlation_odd"] for r in compared) > 0.99  # the odd modes: the same estimate
    assert np.median([r["correlation_even"] for r in compared]) > 0.7  # the even: their sign rule differs a bit
    ratios = [r["rms_ratio"] for r in compared]  # 1.0 to 1.7 here: the even modes' size differs most
    assert 0.8 < np.median(ratios) < 1.5 and max(ratios) < 2.0, ratios
    # the Strehl of the run's metadata (its definition: peak over the light within 20 px, against the reference)
    assert all(abs(r["strehl"] / r["reference_strehl"] - 1) < 0.05 for r in compared), [
        (r["strehl"], r["reference_strehl"]) for r in compared]
    assert (tmp_path / "replay.png").stat().st_size > 1000
    # the same frames compared in Zernike modes: the recorded maps projected on them, F&F run in them
    res = subprocess.run([exe(), "replay", KECK_RUN, "--preset", "keck-osiris-k", "--basis", "zernike",
                          "--out", str(tmp_path / "z")], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    zdoc = json.loads((tmp_path / "z" / "replay.json").read_text())
    assert zdoc["header"]["modes"]["basis"] == "zernike-noll" and zdoc["header"]["modes"]["count"] == 35
    assert 0.6 < min(r["correlation_odd"] for r in zdoc["rows"][:4]) < 0.95  # another basis, another answer
    res = subprocess.run([exe(), "replay", KECK_RUN, "--preset", "keck-osiris-k", "--basis", "pixels"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--basis must be zernike or disk-harmonics" in res.stderr


def _write_run(tmp_path, inst, gain=0.3, leak=0.99, iterations=4, seed=0):
    """A synthetic run in the Keck layout: known estimates, integrated at (gain, leak), written as maps."""
    import hcipy
    from astropy.io import fits

    from lowfc.optics.modes import make_modes

    rng = np.random.default_rng(seed)
    grid = hcipy.make_pupil_grid(64, KECK_FPWFSC_MAP_EXTENT_D)
    modes = make_modes(inst.config.dm, inst.system.pupil_grid, evaluate_on=grid)
    est = rng.normal(0, 0.1, (iterations, inst.num_modes))
    integ, acc = [], np.zeros(inst.num_modes)
    for e in est:
        acc = leak * acc + gain * e
        integ.append(acc.copy())
    (tmp_path / "config.json").write_text(json.dumps({"LOOP_SETTINGS": {"gain": gain, "leak factor": leak}}))
    psf = inst.images(np.zeros(inst.num_modes))[0]
    for k in range(iterations):
        d = tmp_path / f"iter_{k:03d}"
        d.mkdir()
        fits.writeto(d / "processed.fits", psf)
        fits.writeto(d / "phase_estimate.fits", (integ[k] @ modes).reshape(64, 64))
        (d / "metadata.json").write_text(json.dumps({"strehl_ratio": 0.5 + k / 100}))
    return est, np.array(integ)


def test_an_iteration_run_is_de_integrated_with_its_loop_law(tmp_path):
    inst = instrument_from_spec("keck-osiris-k")
    est, integ = _write_run(tmp_path, inst)
    seq = sequence_from_iteration_run(tmp_path, inst)
    assert [s.iteration for s in seq.steps] == [0, 1, 2, 3] and seq.pair_with == "next"
    for j, s in enumerate(seq.steps):
        # the frame of iteration j: the DM applies minus the integrator before it; iteration j + 1 holds its estimate
        np.testing.assert_allclose(s.command_rad, -(integ[j - 1] if j else 0 * integ[0]), atol=1e-9)
        if j < 3:
            np.testing.assert_allclose(s.reference_rad, est[j + 1], atol=1e-9)
            assert s.reference_strehl == pytest.approx(0.5 + (j + 1) / 100)
    assert seq.steps[3].reference_rad is None and seq.reference_psf is None
    # in Zernike modes the maps are fitted with piston apart, and the fit of disk harmonics is not exact
    zern = instrument_from_spec("keck-osiris-k", ["dm.basis=zernike", "dm.basis_diameter=1"])
    assert sequence_from_iteration_run(tmp_path, zern).steps[1].reference_rad.shape == (35,)


def test_a_gap_in_an_iteration_run_leaves_what_it_needs_unknown(tmp_path):
    import shutil

    inst = instrument_from_spec("keck-osiris-k")
    est, integ = _write_run(tmp_path, inst, iterations=5)
    shutil.rmtree(tmp_path / "iter_002")
    steps = {s.iteration: s for s in sequence_from_iteration_run(tmp_path, inst).steps}
    assert sorted(steps) == [0, 1, 3, 4]
    assert steps[1].reference_rad is None and steps[3].command_rad is None  # both need iteration 2
    np.testing.assert_allclose(steps[3].reference_rad, est[4], atol=1e-9)
    np.testing.assert_allclose(steps[4].command_rad, -integ[3], atol=1e-9)
    shutil.rmtree(tmp_path / "iter_000")  # a run copied from a later iteration: its first DM state unknown
    assert sequence_from_iteration_run(tmp_path, inst).steps[0].command_rad is None


def test_a_broken_iteration_run_names_the_file_and_the_field(tmp_path):
    inst = instrument_from_spec("keck-osiris-k")
    _write_run(tmp_path, inst, iterations=2)
    (tmp_path / "config.json").write_text(json.dumps({"LOOP_SETTINGS": {"gain": 0.3}}))
    with pytest.raises(FrameFileError, match=r"config.json: no LOOP_SETTINGS gain and leak factor"):
        sequence_from_iteration_run(tmp_path, inst)
    (tmp_path / "config.json").write_text(json.dumps({"LOOP_SETTINGS": {"gain": 0.3, "leak factor": 0.99}}))
    from astropy.io import fits

    nan = fits.getdata(tmp_path / "iter_001" / "phase_estimate.fits").copy()
    nan[32, 32] = np.nan
    fits.writeto(tmp_path / "iter_001" / "phase_estimate.fits", nan, overwrite=True)
    with pytest.raises(FrameFileError, match=r"iter_001/phase_estimate: NaN or infinite phase in the pupil"):
        sequence_from_iteration_run(tmp_path, inst)
    (tmp_path / "iter_001" / "phase_estimate.fits").unlink()
    with pytest.raises(FrameFileError, match=r"iter_001: no square phase_estimate map"):
        sequence_from_iteration_run(tmp_path, inst)


def test_a_record_of_a_turned_instrument_is_replayed_in_its_commands():
    """A loop of a mirrored, turned camera and a turned, scaled DM records commands and estimates in the DM's
    commands (G^-1 e): the replay gives its estimators G du and compares G^-1 e, as the loop did."""
    from lowfc.estimators import make_estimator

    inst = instrument_from_spec("subaru-vampires", [*VAMPIRES, "geometry.camera_flip_x=true",
                                                    "geometry.camera_rotation_deg=235", "geometry.dm_rotation_deg=6",
                                                    "geometry.dm_actuation_scale=1.3"], seed=0)
    g, g_inv = inst.dm_response, np.linalg.inv(inst.dm_response)
    inst.set_aberration(inst.random_aberration(0.25, np.random.default_rng(3)))
    est, cal = make_estimator("ff", inst), calibration_for(inst, kind="lowfc-record")
    cmd, prev, prev_cmd, steps = np.zeros(inst.num_modes), None, None, []
    for k in range(6):
        frame = inst.frame(cmd)
        steps.append(ReplayStep(k, frame.astype(np.float64), f"step {k}", cmd.copy(), g_inv @ inst.residual_rad))
        power = cal.apply(frame).power
        e = est.estimate(power, prev, None if prev is None else g @ (cmd - prev_cmd))
        prev, prev_cmd = power, cmd.copy()
        cmd = cmd - 0.5 * (g_inv @ e.coefficients_rad)
    doc = replay_sequence(ReplaySequence("a turned loop", "lowfc-record", steps, "the true residual"), inst, ["ff"],
                          cal)
    rows = doc["rows"]
    assert all(r["correlation_odd"] > 0.9 for r in rows[1:4]), [r["correlation_odd"] for r in rows]
    assert rows[1]["correlation_even"] > 0.9 and 0.7 < rows[1]["rms_ratio"] < 1.3
