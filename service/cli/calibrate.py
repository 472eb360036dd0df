"""``lowfc calibrate``: fit the instrument's geometry from frames of known DM pokes."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from .common import PresetOpt, SetOpt, _fail

calibrate_app = typer.Typer(help="Calibrate the instrument from frames: the geometry between camera, pupil and DM.",
                            no_args_is_help=True)

_GEOMETRY_KEYS = ("camera_flip_x", "camera_rotation_deg", "dm_rotation_deg", "dm_actuation_scale")


def _truth(text: str) -> dict:
    """'camera_flip_x=true,camera_rotation_deg=235,...' -> GeometryConfig fields."""
    from ..optics.presets import GeometryConfig

    doc = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        key, sep, value = item.partition("=")
        key = key.strip().removeprefix("geometry.")
        if not sep or key not in GeometryConfig.model_fields:
            _fail(f"--simulate takes geometry fields as key=value, comma-separated "
                  f"({', '.join(GeometryConfig.model_fields)}); got {item!r}")
        doc[key] = value.strip()
    try:
        return GeometryConfig.model_validate(doc).model_dump()
    except ValueError as e:
        _fail(f"--simulate: {' '.join(str(e).split())}")


@calibrate_app.command("geometry")
def geometry(
    preset: PresetOpt = "keck-nirc2-k",
    set_: SetOpt = None,
    frames: Annotated[Optional[str], typer.Option(
        help="the poke frames, unocculted: a FITS/.npy cube or a folder, one frame per command")] = None,
    commands: Annotated[Optional[str], typer.Option(
        help="their DM commands, one row of the instrument's modes per frame (rad; .npy, FITS or a text "
             "table)")] = None,
    units: Annotated[str, typer.Option(help="the frames' units: adu (converted with the instrument's detector: "
                                            "gain, background, photons per frame) or power")] = "adu",
    simulate: Annotated[Optional[str], typer.Option(
        help="render the pokes instead, for this true geometry, e.g. camera_flip_x=true,camera_rotation_deg=235,"
             "dm_rotation_deg=6,dm_actuation_scale=1.3 (on twice the instrument's pupil samples)")] = None,
    plan: Annotated[Optional[str], typer.Option(
        help="write the 2N+1 poke commands (none, then +p and -p of each mode) to this .npy or .txt file and "
             "stop")] = None,
    poke_rad: Annotated[float, typer.Option(help="poke amplitude, rad rms")] = 0.5,
    aberration_rms_rad: Annotated[float, typer.Option(help="--simulate: the static aberration's rms, rad")] = 0.05,
    seed: Annotated[int, typer.Option(help="--simulate: seed of the aberration and the noise")] = 0,
    out: Annotated[str, typer.Option(help="folder for geometry.json")] = "out/geometry",
):
    """Fit the camera's flip and rotation and the DM's rotation and actuation scale (the instrument's geometry
    fields) to unocculted frames of known DM pokes; --plan writes the pokes to take."""
    import json
    import os
    import sys
    import tempfile
    import time
    from pathlib import Path

    import numpy as np
    from threadpoolctl import threadpool_limits

    from ..estimators import FrameCalibration
    from ..evaluation.geometry_fit import GeometryFitError, fit_geometry, poke_plan, simulate_pokes
    from ..files import FrameFileError, read_command_table, read_frames, resolve_instrument_config
    from ..files.instrument_files import read_basis_file, read_pupil_file

    if units not in ("adu", "power"):
        _fail(f"--units must be adu or power, got {units!r}")
    if plan is None and (simulate is None) == (frames is None):
        _fail("give the frames (--frames and --commands), or --simulate, or --plan")
    if frames is not None and commands is None:
        _fail("--frames needs --commands: the DM command of each frame")
    try:
        config = resolve_instrument_config(preset, set_)
        user_pupil = read_pupil_file(config.pupil.path) if config.pupil.kind == "user" else None
        user_modes = read_basis_file(config.dm.basis_path) if config.dm.basis == "user" else None
        n = config.dm.num_modes
        if plan is not None:
            path = Path(plan)
            if path.suffix.lower() not in (".npy", ".txt"):
                _fail(f"--plan writes a .npy or .txt file, got {plan}")
            table = poke_plan(n, poke_rad)
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, table) if path.suffix.lower() == ".npy" else np.savetxt(path, table, fmt="%.6g")
            typer.echo(f"wrote {len(table)} commands of {n} modes ({poke_rad:g} rad pokes) to {path}")
            return
        truth, saturated = None, None
        if simulate is not None:
            truth = _truth(simulate)
            cube, table, saturated = simulate_pokes(config, truth, poke_rad, aberration_rms_rad, seed,
                                                    user_pupil=user_pupil, user_modes=user_modes)
        else:
            got = read_frames(frames)
            cube = np.array([f.image for f in got], dtype=np.float64)
            table = read_command_table(commands, n)
            if len(table) != len(cube):
                _fail(f"{frames} holds {len(cube)} frames and {commands} {len(table)} commands: one command per "
                      "frame")
            if units == "adu":
                calib = FrameCalibration.from_detector_config(config.detector)
                saturated = calib.saturated(cube)
                cube = calib.to_power(cube)
        t0 = time.perf_counter()
        with threadpool_limits(limits=1, user_api="blas"):
            fit = fit_geometry(config, cube, table, user_pupil=user_pupil, user_modes=user_modes,
                               saturated=saturated)
        seconds = time.perf_counter() - t0
    except (ValueError, FrameFileError, GeometryFitError, OSError) as e:
        _fail(" ".join(str(e).split()))
    compared = None if truth is None else _canonical_truth(truth, fit.camera_rotation_determined)
    errors = None if truth is None else _errors(fit, compared)
    doc = {"header": {"kind": "geometry-fit", "instrument": config.name, "preset": preset, "set": set_ or [],
                      "frames": fit.frames, "modes": n, "poke_rad": poke_rad if simulate else None,
                      "source": {"frames": frames, "commands": commands, "units": units} if simulate is None else
                      {"simulated": truth, "aberration_rms_rad": aberration_rms_rad, "seed": seed},
                      "command": " ".join(["lowfc", *sys.argv[1:]]), "seconds": round(seconds, 1),
                      "model_evaluations": fit.evaluations},
           "geometry": fit.geometry, "misfit": fit.misfit, "reduced_chi2": fit.reduced_chi2,
           "camera_rotation_determined": fit.camera_rotation_determined, "equivalent": fit.equivalent,
           "compared_truth": compared, "errors": errors}
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=outdir, prefix=".geometry-", suffix=".json", delete=False) as tmp:
        json.dump(doc, tmp, indent=1)
    os.replace(tmp.name, outdir / "geometry.json")
    typer.echo(f"{'field':<22} {'fitted':>10}" + (f" {'true':>10} {'error':>9}" if truth else ""))
    for k in _GEOMETRY_KEYS:
        line = f"{k:<22} {str(fit.geometry[k]):>10}"
        if truth:
            line += f" {str(compared[k]):>10} {'' if errors[k] is None else f'{errors[k]:.3g}':>9}"
        typer.echo(line)
    typer.echo(f"{fit.frames} frames, misfit {fit.misfit:.2%} of the frames, reduced chi2 {fit.reduced_chi2:.2f}, "
               f"{seconds:.0f} s")
    if not fit.camera_rotation_determined:
        typer.echo("the pupil fixes no camera rotation (a circular pupil): only the DM's orientation as the camera "
                   "sees it is measured, reported with the DM aligned (dm_rotation_deg 0)")
    elif fit.equivalent:
        typer.echo(f"{len(fit.equivalent)} equivalent solution(s) by the pupil's symmetry (in geometry.json); "
                   "reported: the one with the smallest DM rotation")
    typer.echo("set: " + " ".join(f"--set {s}" for s in fit.as_set()))
    typer.echo(f"wrote {outdir / 'geometry.json'}")


def _canonical_truth(truth: dict, determined: bool) -> dict:
    """The simulated geometry as the fit reports one: the camera's map as R(theta) F_x (a flip_y or a transpose
    folded in), the DM's rotation from A = T R(alpha); where the pupil fixes no camera rotation, the DM's
    orientation as the camera sees it, with the DM aligned."""
    from ..evaluation.geometry_fit import _canonical, _dm_rotation
    from ..optics.geometry import camera_matrix, dm_matrix
    from ..optics.presets import GeometryConfig

    g = GeometryConfig.model_validate(truth)
    (flip, theta), (_, phi) = _canonical(camera_matrix(g)), _canonical(dm_matrix(g))
    if not determined:
        theta = phi
    return {"camera_flip_x": flip, "camera_rotation_deg": round(theta % 360.0, 6),
            "dm_rotation_deg": round(_dm_rotation(flip, theta, phi), 6) + 0.0,
            "dm_actuation_scale": g.dm_actuation_scale}


def _errors(fit, truth: dict) -> dict:
    """Fitted minus true per field, against the equivalent solution nearest the truth: angles wrapped to
    (-180, 180] deg, the scale as a fraction, the flip 0/1; the DM's rotation not measured where the pupil
    fixes no camera rotation."""
    def diff(a, b):
        return float((a - b + 180.0) % 360.0 - 180.0)

    def err(g):
        return {"camera_flip_x": float(g["camera_flip_x"] != truth["camera_flip_x"]),
                "camera_rotation_deg": round(diff(g["camera_rotation_deg"], truth["camera_rotation_deg"]), 4),
                "dm_rotation_deg": (round(diff(g["dm_rotation_deg"], truth["dm_rotation_deg"]), 4)
                                    if fit.camera_rotation_determined else None),
                "dm_actuation_scale": round(g["dm_actuation_scale"] / truth["dm_actuation_scale"] - 1.0, 5)}

    return min((err(g) for g in [fit.geometry, *fit.equivalent]),
               key=lambda e: (abs(e["camera_rotation_deg"]) + abs(e["dm_rotation_deg"] or 0.0)
                              + 360 * e["camera_flip_x"]))
