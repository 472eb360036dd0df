"""`lowfc record`: a loop over real Zenoh recorded to FITS and AOT, read back by astropy and aotpy."""

import json
import subprocess

import aotpy
import numpy as np
import pytest
from astropy.io import fits
from fastapi.testclient import TestClient

from lowfc.recorder import Recorder
from lowfc.api import create_app
from lowfc.config import Settings
from lowfc.daemon.zenoh_config import make_config
from lowfc.files.telemetry_files import write_aot, write_fits
from tests.net import free_endpoint, wait_for
from tests.test_deploy import SMALL, _simulator
from tests.test_service_processes import exe

AUTH = {"Authorization": "Bearer tok"}


def test_a_closed_loop_is_recorded_and_read_back(tmp_path):
    endpoint = free_endpoint()
    settings = Settings(instrument="rec", overrides=SMALL, zenoh_listen=[endpoint], state_file=tmp_path / "s.json",
                        models_dir=tmp_path / "models", api_token="tok")
    with TestClient(create_app(settings)) as c:
        assert c.put("/loop", json={"state": "closed"}, headers=AUTH).json()["state"] == "closed"
        with Recorder("rec", make_config(listen=[], connect=[endpoint])) as rec:
            with _simulator("rec", endpoint, 30.0, 3) as sim:
                assert wait_for(lambda: len(rec.record().commands) >= 15, timeout=30)
        record = rec.record()
    assert record.status["preset"] == "keck-nirc2-k" and rec.bad_messages == 0
    assert len(record.frames) <= sim.frame_id and len(record.telemetry) >= 15
    path = write_fits(record, tmp_path / "session.fits")
    with fits.open(path) as h:
        assert h[0].header["INSTRUME"] == "rec" and h[0].header["NMODES"] == 20 and h[0].header["DATE-OBS"]
        assert h["FRAMES"].data.shape == (len(record.frames), 32, 32) and h["FRAMES"].header["BUNIT"] == "adu"
        np.testing.assert_array_equal(h["FRAMES"].data[-1], record.frames[-1].image)
        np.testing.assert_array_equal(h["FRAMETAB"].data["frame_id"], [f.frame_id for f in record.frames])
        np.testing.assert_allclose(h["COMMANDS"].data, [m.coefficients_rad for m in record.commands])
        assert h["COMMANDS"].header["BUNIT"] == "rad"
        tel = h["TELEMTAB"].data
        assert tel["accepted"].sum() >= 15 and set(tel["algorithm"]) == {"2f2f"}
        est = h["ESTIMATE"].data
        assert est.shape == (len(record.telemetry), 20) and np.isfinite(est[tel["accepted"]]).all()
    # replayed offline (lowfc replay): the daemon's estimator on the recorded frames, paired as the daemon
    # pairs them, with the DM changes of the recorded commands, gives the daemon's own estimates
    res = subprocess.run([exe(), "replay", str(path), *sum((["--set", o] for o in SMALL), []), "--algorithm", "2f2f",
                          "--out", str(tmp_path / "replay")], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert doc["header"]["kind"] == "lowfc-record" and doc["header"]["calibration"]["normalisation"] == "photons"
    compared = [r for r in doc["rows"] if r["paired"] and r["correlation"] is not None]
    assert len(compared) >= 10 and np.median([r["correlation"] for r in compared]) > 0.999
    assert np.median([abs(r["rms_ratio"] - 1) for r in compared]) < 1e-3
    from lowfc.files import instrument_from_spec

    aot = write_aot(record, tmp_path / "session.aot.fits", instrument_from_spec("keck-nirc2-k", SMALL).config)
    back = aotpy.AOSystem.read_from_file(str(aot))
    cam = back.scoring_cameras[0]
    np.testing.assert_allclose(cam.detector.pixel_intensities.data, np.stack([f.image for f in record.frames]))
    assert cam.detector.pixel_intensities.time.frame_numbers == [f.frame_id for f in record.frames]
    assert back.main_telescope.enclosing_diameter == 10.95 and back.wavefront_correctors[0].n_valid_actuators == 20
    assert cam.detector.pixel_scale * 180 * 3600e3 / np.pi == pytest.approx(9.942) and cam.wavelength > 2e-6


def test_lowfc_record_refuses_bad_options_and_an_empty_record_still_writes(tmp_path):
    res = subprocess.run([exe(), "record", str(tmp_path / "x"), "--connect", free_endpoint(), "--seconds", "0.5"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "cannot reach" in res.stderr  # no daemon or router there
    res = subprocess.run([exe(), "record", str(tmp_path / "x"), "--seconds", "0"], capture_output=True, text=True)
    assert res.returncode == 2 and "--seconds must be positive" in res.stderr
    from lowfc.files.telemetry_files import LoopRecord

    empty = LoopRecord("quiet", {"frame_shape": [32, 32], "modes": {"count": 20}})
    with fits.open(write_fits(empty, tmp_path / "empty.fits")) as h:
        assert h["FRAMES"].data is None or h["FRAMES"].data.shape[0] == 0
        assert h[0].header["NFRAMES"] == 0
    assert aotpy.AOSystem.read_from_file(str(write_aot(empty, tmp_path / "empty.aot.fits"))).name == "lowfc quiet"
