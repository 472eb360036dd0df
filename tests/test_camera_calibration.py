"""A raw camera on the daemon: larger frames in ADU over a background, a hot pixel, the PSF off the grid,
made the estimators' frames by LOWFC_CAMERA_CALIBRATION, over real Zenoh; the loop converges."""

import json
import re
import threading
import time

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient

from lowfc.api import create_app
from lowfc.config import Settings
from lowfc.daemon.codec import encode_frame
from lowfc.daemon.zenoh_config import make_config
from lowfc.bench.pipeline import RawCamera
from lowfc.files import instrument_from_spec
from lowfc.files.camera_files import CameraFileError, load_camera_calibration
from tests.net import free_endpoint, wait_for

AUTH = {"Authorization": "Bearer tok"}
RAW, SHIFT, DARK = 96, (3.3, -5.6), 120.0


def _calibration_file(tmp_path, inst):
    cam = RawCamera(inst, SHIFT, dark_adu=DARK, seed=9)  # 96 x 96 raw frames of the 64 x 64 instrument
    assert cam.size == RAW
    np.save(tmp_path / "bad.npy", cam.bad_pixels().astype(np.float64))
    np.save(tmp_path / "psf.npy", cam.raw(inst.images(np.zeros(inst.num_modes))[0]))
    path = tmp_path / "camera.yaml"
    path.write_text(f"frame_shape: [{RAW}, {RAW}]\ndark: {DARK}\nbad_pixels: bad.npy\ncentre: reference\n"
                    "reference: psf.npy\nnormalisation: photons\n")
    return path


def test_the_daemon_converges_on_raw_frames_through_its_camera_calibration(tmp_path):
    endpoint = free_endpoint()
    inst = instrument_from_spec("subaru-vampires", seed=1)
    path = _calibration_file(tmp_path, inst)
    settings = Settings(instrument="raw", preset="subaru-vampires", zenoh_listen=[endpoint], algorithm="ff",
                        state_file=tmp_path / "s.json", models_dir=tmp_path / "models", api_token="tok",
                        camera_calibration=path)
    inst.set_aberration(inst.random_aberration(0.3, np.random.default_rng(4)))
    start = inst.residual_rms_rad
    cam = RawCamera(inst, SHIFT, dark_adu=DARK)
    latest, lock, pictures = {}, threading.Lock(), []
    app = create_app(settings)
    with TestClient(app) as c:
        app.state.service.daemon.frame_interval_s = 0.0  # every frame's picture, for the dashboards
        app.state.service.daemon.add_listener(lambda kind, doc: pictures.append(doc) if kind == "frame" else None)
        st = c.get("/status").json()
        assert st["frame_shape"] == [RAW, RAW] and st["camera"]["calibration"]["centre"] == "reference"
        session = zenoh.open(make_config(listen=[], connect=[endpoint]))
        try:
            def on_command(sample):
                from lowfc.daemon.codec import decode_command

                msg = decode_command(sample.payload.to_bytes(), sample.attachment.to_bytes())
                with lock:
                    latest["msg"] = msg

            sub = session.declare_subscriber("lowfc/raw/dm/command", on_command)
            pub = session.declare_publisher("lowfc/raw/camera/frame", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.5)
            assert c.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
            residuals, applied = [], None
            for frame_id in range(1, 61):  # the DM follows each command before the next frame
                with lock:
                    msg = latest.get("msg")
                if msg is not None and (applied is None or msg.command_id != applied[0]):
                    inst.apply_dm(msg.coefficients_rad)
                    applied = (msg.command_id, msg.daemon_epoch)
                payload, att = encode_frame(cam.frame(), frame_id, time.time_ns(), 0.001,
                                            None if applied is None else applied[0], "raw", 1,
                                            None if applied is None else applied[1])
                pub.put(payload, attachment=att)
                seen = frame_id
                assert wait_for(lambda: c.get("/status").json()["frames_in"] >= seen, timeout=10)
                wait_for(lambda: (latest.get("msg") is not None and applied is not None
                                  and latest["msg"].command_id != applied[0]), timeout=0.5)
                residuals.append(inst.residual_rms_rad)
            st = c.get("/status").json()
            sub.undeclare()
            pub.undeclare()
        finally:
            session.close()
    assert st["state"] == "closed" and st["rejected"] == {}, (st["rejected"], st["last_opened"])
    dy, dx = st["camera"]["calibration"]["offset_px"]  # the PSF as the camera puts it: SHIFT from the centre
    assert abs(dy - SHIFT[0]) < 0.3 and abs(dx - SHIFT[1]) < 0.3
    # converged (<= 0.1 rad, the campaigns' threshold) from 0.3 rad; this raw camera's photon noise sets a floor
    # of 0.05-0.065 rad on F&F (measured offline through the same calibration, either pupil rendering)
    assert start > 0.25 and min(residuals[-10:]) < 0.1 and max(residuals[-10:]) < 0.12, (start, residuals)
    # the dashboards see the crop the estimators saw (64 px, centred), not the raw 96 px frame
    assert pictures and {tuple(p["shape"]) for p in pictures} == {(64, 64)}


def test_a_bad_calibration_file_names_the_file_and_the_field(tmp_path):
    inst = instrument_from_spec("subaru-vampires")
    path = _calibration_file(tmp_path, inst)
    for text, message in (("frame_shape: [32, 32]\n", "frame_shape must be [rows, columns], the estimators' 64"),
                          ("frame_shape: [65, 70]\n", "at least 66 px each"),
                          (f"frame_shape: [{RAW}, {RAW}]\nflat: 3\n", "flat must be the path of a FITS/.npy"),
                          (f"frame_shape: [{RAW}, {RAW}]\ndark: true\n", "dark must be a level"),
                          (f"frame_shape: [{RAW}, {RAW}]\nnoise_adu: -1\n", "noise_adu must be a positive"),
                          (f"frame_shape: [{RAW}, {RAW}]\ncentre: middle\n", "centre must be one of"),
                          (f"frame_shape: [{RAW}, {RAW}]\ndarkness: 3\n", "unknown field(s) darkness"),
                          (f"frame_shape: [{RAW}, {RAW}]\nflat: none.fits\n", "flat:"),
                          (f"frame_shape: [{RAW}, {RAW}]\nbad_pixels: psf.npy\nreference: bad.npy\n", "no PSF")):
        path.write_text(text)
        with pytest.raises(CameraFileError, match=re.escape(message)) as err:
            load_camera_calibration(path, inst)
        assert str(path) in str(err.value)
    path.write_text(json.dumps({"frame_shape": [RAW, RAW]}))
    cal, shape = load_camera_calibration(path, inst)
    assert shape == (RAW, RAW) and cal.normalisation == "photons" and cal.dark == 0.0  # the detector's background


def test_a_raw_frame_saturated_in_the_crop_or_without_its_psf_never_moves_the_dm(tmp_path):
    """The checks of a raw camera's frames are of the crop: a core saturated over a third of the crop is
    refused though it is a small part of the raw frame; a frame whose PSF sits at the edge is refused and
    does not set the registration the next frames are cut with."""
    from lowfc.control.pipeline import LoopState
    from lowfc.daemon.build import build_pipeline

    inst = instrument_from_spec("subaru-vampires", seed=2)
    path = tmp_path / "camera.yaml"
    path.write_text(f"frame_shape: [{RAW}, {RAW}]\ndark: {DARK}\ncentre: reference\n")
    camera, shape = load_camera_calibration(path, inst)
    pipe = build_pipeline(inst, algorithm="ff", camera=camera, raw_shape=shape)
    pipe.set_state(LoopState.CLOSED)
    cam = RawCamera(inst, SHIFT, dark_adu=DARK)
    edge = np.full((RAW, RAW), DARK, np.float32)
    edge[2:8, 2:8] += 2e4  # a PSF in the corner
    res = pipe.step(edge, 1)
    assert not res.accepted and res.reject_reason == "psf-at-edge" and res.command_rad is None
    assert pipe.step(cam.frame(), 2).accepted  # the registration is this frame's, not the refused one's
    assert pipe.status(0)["camera"]["calibration"]["offset_px"] == pytest.approx(list(SHIFT), abs=0.3)
    burnt = cam.frame()
    burnt[28:68, 24:64] = 65535.0  # 1600 saturated pixels: 17 % of the raw frame, 39 % of the crop
    res = pipe.step(burnt, 3)
    assert not res.accepted and res.reject_reason == "saturated" and "of the crop's pixels" in res.reject_message
    assert res.command_rad is None


def test_a_raw_cameras_record_is_replayed_only_through_the_daemons_calibration(tmp_path):
    """The daemon's status names its calibration's digest; lowfc record keeps it (CAMCALSH); lowfc replay asks
    for that calibration, refuses another, and runs with it."""
    import subprocess

    from lowfc.daemon.build import build_pipeline
    from lowfc.daemon.codec import FrameMessage
    from lowfc.files.telemetry_files import LoopRecord, write_fits
    from tests.test_service_processes import exe

    inst = instrument_from_spec("subaru-vampires", seed=1)
    path = _calibration_file(tmp_path, inst)
    camera, shape = load_camera_calibration(path, inst)
    status = build_pipeline(inst, algorithm="ff", camera=camera, raw_shape=shape).status(0)
    digest = status["camera"]["calibration"]["digest"]
    assert digest == camera.digest and len(digest) == 16
    cam = RawCamera(inst, SHIFT, dark_adu=DARK, seed=9)
    rec = LoopRecord("raw", {"frame_shape": [RAW, RAW], "modes": {"count": 10}, "preset": "subaru-vampires",
                             "camera": status["camera"]})
    for k in range(3):
        rec.frames.append(FrameMessage(k + 1, cam.frame(np.zeros(10)), 0, 0.001))
    record = write_fits(rec, tmp_path / "raw.fits")
    other = tmp_path / "other.yaml"
    other.write_text(path.read_text().replace(f"dark: {DARK}", f"dark: {DARK + 5}"))

    def replay(*extra):
        return subprocess.run([exe(), "replay", str(record), "--out", str(tmp_path / "out"), *extra],
                              capture_output=True, text=True, timeout=180, cwd=tmp_path)

    res = replay()
    assert res.returncode == 2 and f"digest {digest}" in res.stderr and "--camera-calibration" in res.stderr
    res = replay("--camera-calibration", str(other))
    assert res.returncode == 2 and "is not the calibration the daemon ran" in res.stderr
    res = replay("--camera-calibration", str(path))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "out" / "replay.json").read_text())["rows"][0]["refused"] is None
