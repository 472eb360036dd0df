"""lowfc calibrate geometry: the camera's flip and rotation, the DM's rotation and scale, fitted to frames of
known pokes (rendered on twice the fit's pupil samples, with photon and read noise and a static aberration)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lowfc.cli import app
from lowfc.evaluation.geometry_fit import GeometryFitError, fit_geometry, poke_plan, simulate_pokes
from lowfc.files import apply_overrides
from lowfc.optics.presets import get_preset

# a measured VAMPIRES misalignment (issue 33), with the camera's image mirrored too
TRUTH = {"camera_flip_x": True, "camera_rotation_deg": 235.0, "dm_rotation_deg": 6.0, "dm_actuation_scale": 1.3}


def _angle_error(a, b):
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("preset", ["keck-nirc2-k", "subaru-vampires"])
def test_a_flip_235_deg_a_6_deg_dm_and_a_1_3_scale_are_recovered_from_2n_plus_1_frames(preset):
    config = get_preset(preset)
    frames, commands, saturated = simulate_pokes(config, TRUTH, 0.5, aberration_rms_rad=0.05, seed=0)
    assert len(frames) == 2 * config.dm.num_modes + 1
    if preset == "keck-nirc2-k":
        assert saturated.any()  # the cores of these frames saturate: those pixels are left out
    fit = fit_geometry(config, frames, commands, saturated=saturated)
    g = fit.geometry
    assert g["camera_flip_x"] is True and fit.camera_rotation_determined
    assert _angle_error(g["camera_rotation_deg"], 235.0) < 0.5 and _angle_error(g["dm_rotation_deg"], 6.0) < 0.5
    assert g["dm_actuation_scale"] == pytest.approx(1.3, rel=0.02)
    assert fit.misfit < 0.06
    if preset == "keck-nirc2-k":  # the hexagon's six-fold symmetry: five more solutions, each 60 degrees on
        turns = sorted(round((e["camera_rotation_deg"] - 235.0) % 360.0) for e in fit.equivalent)
        assert turns == [60, 120, 180, 240, 300]


def test_a_circular_pupil_fixes_only_the_dms_orientation_as_the_camera_sees_it():
    config = apply_overrides(get_preset("subaru-vampires"), ["pupil.kind=circular"])
    frames, commands, saturated = simulate_pokes(config, TRUTH, 0.5, aberration_rms_rad=0.05, seed=1)
    fit = fit_geometry(config, frames, commands, saturated=saturated)
    g = fit.geometry
    assert not fit.camera_rotation_determined and g["dm_rotation_deg"] == 0.0 and not fit.equivalent
    # flipped: A = R(theta - alpha) F, 235 - 6 = 229 degrees
    assert g["camera_flip_x"] is True and _angle_error(g["camera_rotation_deg"], 229.0) < 0.5
    assert g["dm_actuation_scale"] == pytest.approx(1.3, rel=0.02)


def test_frames_the_model_cannot_explain_and_bad_inputs_are_refused():
    config = get_preset("subaru-vampires")
    plan = poke_plan(10, 0.5)
    noise = np.random.default_rng(0).random((21, 64, 64)) * 1e-3
    with pytest.raises(GeometryFitError, match="did not converge"):
        fit_geometry(config, noise, plan)
    frames, commands, _ = simulate_pokes(config, TRUTH, 0.5, noise=False)
    for f, c, match in ((frames[:-1], commands, "20 frames for 21 commands"),
                        (frames, commands[:, :9], r"\(frames, 10\)"),
                        (frames[:, :32], commands, "64 x 64"),
                        (frames, commands + 0.1, "zero command"),
                        (np.where(np.arange(64) == 3, np.nan, frames), commands, "NaN")):
        with pytest.raises(GeometryFitError, match=match):
            fit_geometry(config, f, c)
    with pytest.raises(GeometryFitError, match="positive"):
        poke_plan(10, 0.0)


def test_the_command_plans_fits_and_writes_geometry_json(tmp_path):
    runner = CliRunner()
    plan = tmp_path / "pokes.txt"
    res = runner.invoke(app, ["calibrate", "geometry", "-p", "subaru-vampires", "--plan", str(plan), "--poke-rad",
                              "0.4"])
    assert res.exit_code == 0, res.output
    table = np.loadtxt(plan)
    np.testing.assert_allclose(table, poke_plan(10, 0.4))
    # the bench's files: frames in pixel power, a FITS-free .npy cube and a text table of commands
    config = get_preset("subaru-vampires")
    frames, commands, _ = simulate_pokes(config, TRUTH, 0.4, aberration_rms_rad=0.05, seed=2)
    np.save(tmp_path / "frames.npy", frames)
    out = tmp_path / "fit"
    res = runner.invoke(app, ["calibrate", "geometry", "-p", "subaru-vampires", "--frames",
                              str(tmp_path / "frames.npy"), "--commands", str(plan), "--units", "power",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "geometry.json").read_text())
    assert doc["header"]["frames"] == 21 and doc["geometry"]["camera_flip_x"] is True
    assert _angle_error(doc["geometry"]["camera_rotation_deg"], 235.0) < 0.5
    assert "--set geometry.camera_rotation_deg=" in res.output
    # a frame count that disagrees with the commands: one line, nothing written
    np.save(tmp_path / "short.npy", frames[:-2])
    res = runner.invoke(app, ["calibrate", "geometry", "-p", "subaru-vampires", "--frames", str(tmp_path / "short.npy"),
                              "--commands", str(plan), "--units", "power", "--out", str(tmp_path / "none")])
    assert res.exit_code == 2 and "19 frames" in res.output and "21 commands" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "none" / "geometry.json").exists()
    res = runner.invoke(app, ["calibrate", "geometry", "-p", "subaru-vampires", "--simulate", "camera_spin=3"])
    assert res.exit_code == 2 and "camera_spin" in res.output


def test_frames_of_the_instrument_itself_with_its_lyot_stop_are_fitted():
    """Frames made by the Instrument (not by the fit's own model): keck-nirc2-k's undersized pupil-shaped Lyot
    stop, turned with the camera, stays in the beam when the focal-plane mask is out."""
    from lowfc.optics.instrument import Instrument

    config = get_preset("keck-nirc2-k")
    assert config.coronagraph.lyot_stop.kind == "pupil"
    inst = Instrument(apply_overrides(config, [f"geometry.{k}={str(v).lower()}" for k, v in TRUTH.items()]))
    commands = poke_plan(inst.num_modes, 0.5)
    frames = np.array([inst.image(u, coronagraph=False) for u in commands])
    fit = fit_geometry(config, frames, commands)
    g = fit.geometry
    assert _angle_error(g["camera_rotation_deg"], 235.0) < 0.5 and _angle_error(g["dm_rotation_deg"], 6.0) < 0.5
    assert g["dm_actuation_scale"] == pytest.approx(1.3, rel=0.02) and fit.misfit < 0.02


def test_a_simulated_geometry_is_compared_in_the_form_the_fit_reports():
    """A mirror in y is a mirror in x turned by 180 degrees; an equivalent solution of the pupil's symmetry is
    no error."""
    from lowfc.cli.calibrate import _canonical_truth, _errors
    from lowfc.evaluation.geometry_fit import GeometryFit

    truth = _canonical_truth({"camera_flip_y": True, "camera_rotation_deg": 30.0, "dm_rotation_deg": 40.0}, True)
    assert truth["camera_flip_x"] is True and truth["camera_rotation_deg"] == pytest.approx(210.0)
    assert truth["dm_rotation_deg"] == pytest.approx(40.0)
    fitted = {"camera_flip_x": True, "camera_rotation_deg": 150.0, "dm_rotation_deg": -20.0, "dm_actuation_scale": 1.0}
    other = {**fitted, "camera_rotation_deg": 210.1, "dm_rotation_deg": 40.1}  # 60 degrees on: Keck's hexagon
    errors = _errors(GeometryFit(fitted, 0.01, 1.0, True, [other]), truth)
    assert errors["camera_rotation_deg"] == pytest.approx(0.1) and errors["dm_rotation_deg"] == pytest.approx(0.1)
    assert errors["camera_flip_x"] == 0.0
