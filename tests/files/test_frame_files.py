"""Camera frames from files: FITS frames and cubes, .npy, folders, lowfc records, iteration runs."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from astropy.io import fits

from lowfc.files.frame_files import FrameFileError, read_frames, read_iteration_run


def psf(shape=(16, 16), seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 100, shape)


def test_a_fits_frame_a_cube_and_an_npy_cube_are_read_with_their_exposure(tmp_path):
    one = tmp_path / "one.fits"
    hdu = fits.PrimaryHDU(psf().astype(np.uint16))
    hdu.header["EXPTIME"], hdu.header["DATE-OBS"] = 0.25, "2024-06-27T08:00:00"
    hdu.writeto(one)
    (f,) = read_frames(one)
    assert f.image.dtype == np.float64 and f.image.shape == (16, 16) and f.exposure_s == 0.25
    assert f.date_obs == "2024-06-27T08:00:00" and f.source == str(one)
    np.testing.assert_array_equal(f.image, psf().astype(np.uint16))
    cube = np.stack([psf(seed=k) for k in range(3)])
    ext = tmp_path / "cube.fits"  # the image in an extension, a table before it
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(cube, name="SCI")]).writeto(ext)
    frames = read_frames(ext)
    assert [fr.source for fr in frames] == [f"{ext}[{k}]" for k in range(3)]
    np.testing.assert_array_equal(frames[2].image, cube[2])
    np.save(tmp_path / "cube.npy", cube)
    assert len(read_frames(tmp_path / "cube.npy")) == 3


def test_a_folder_is_read_in_name_order_and_must_hold_one_shape(tmp_path):
    for k in (2, 0, 1):
        fits.PrimaryHDU(psf(seed=k)).writeto(tmp_path / f"frame_{k:03d}.fits")
    (tmp_path / "notes.txt").write_text("not a frame")
    frames = read_frames(tmp_path)
    assert [fr.source.rsplit("/", 1)[1] for fr in frames] == ["frame_000.fits", "frame_001.fits", "frame_002.fits"]
    np.testing.assert_array_equal(frames[1].image, psf(seed=1))
    fits.PrimaryHDU(psf((8, 8))).writeto(tmp_path / "frame_003.fits")
    with pytest.raises(FrameFileError, match=r"frame_003.fits: frames of shape \(8, 8\), the folder's first"):
        read_frames(tmp_path)


def test_a_lowfc_record_gives_its_frames_with_ids_and_dm_commands(tmp_path):
    from lowfc.files.telemetry_files import LoopRecord, write_fits

    frames = [SimpleNamespace(image=psf(seed=k).astype(np.uint16), frame_id=10 + k, t_acq_ns=1_700_000_000_000_000_000 + k,
                              exposure_s=0.01, dm_command_id=None if k == 0 else k) for k in range(3)]
    record = LoopRecord("sim", {"modes": {"count": 20}}, frames)
    path = write_fits(record, tmp_path / "night.fits")
    got = read_frames(path)
    assert [g.frame_id for g in got] == [10, 11, 12] and [g.dm_command_id for g in got] == [None, 1, 2]
    assert got[0].exposure_s == 0.01 and got[0].date_obs.startswith("2023-11-14")
    np.testing.assert_array_equal(got[2].image, frames[2].image)


@pytest.mark.parametrize("make, message", [
    (lambda p: fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(
        [fits.Column("a", "D", array=[1.0])])]).writeto(p), "no image data in any HDU"),
    (lambda p: fits.PrimaryHDU(np.arange(5.0)).writeto(p), r"expected a 2-D frame or a 3-D cube of frames, got shape \(5,\)"),
    (lambda p: fits.PrimaryHDU(np.where(np.eye(8) > 0, np.nan, 1.0)).writeto(p), "8 non-finite pixel"),
    (lambda p: p.write_bytes(b"SIMPLE  = not really"), "not a readable FITS file"),
])
def test_a_bad_fits_file_is_refused_naming_the_file(tmp_path, make, message):
    path = tmp_path / "bad.fits"
    make(path)
    with pytest.raises(FrameFileError, match=message) as err:
        read_frames(path)
    assert str(path) in str(err.value)


def test_other_bad_paths_are_refused(tmp_path):
    with pytest.raises(FrameFileError, match="no such file or folder"):
        read_frames(tmp_path / "missing.fits")
    with pytest.raises(FrameFileError, match="no FITS or .npy file in the folder"):
        read_frames(tmp_path)
    (tmp_path / "frame.png").write_bytes(b"\x89PNG")
    with pytest.raises(FrameFileError, match="expected a FITS"):
        read_frames(tmp_path / "frame.png")
    np.save(tmp_path / "s.npy", np.array(["a", "b"]))
    with pytest.raises(FrameFileError, match="expected numbers"):
        read_frames(tmp_path / "s.npy")


def test_an_iteration_run_gives_frames_products_metadata_and_config(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"LOOP_SETTINGS": {"gain": 0.3}}))
    for k in (1, 0, 10):  # iter_010 after iter_001
        d = tmp_path / f"iter_{k:03d}"
        d.mkdir()
        fits.PrimaryHDU(psf(seed=k)).writeto(d / "processed.fits")
        fits.PrimaryHDU(np.full((8, 8), float(k))).writeto(d / "phase_estimate.fits")
        fits.PrimaryHDU(np.full(5, float(k), np.float32)).writeto(d / "dm_command.fits")
        (d / "metadata.json").write_text(json.dumps({"iteration": k, "strehl_ratio": 0.1 * k}))
    run = read_iteration_run(tmp_path)
    assert run.iterations == [0, 1, 10] and run.config == {"LOOP_SETTINGS": {"gain": 0.3}}
    assert set(run.products[0]) == {"phase_estimate", "dm_command"} and run.products[2]["dm_command"][0] == 10.0
    assert [m["strehl_ratio"] for m in run.metadata] == [0.0, 0.1, 1.0]
    np.testing.assert_array_equal(run.frames[1].image, psf(seed=1))
    (tmp_path / "iter_010" / "processed.fits").unlink()
    with pytest.raises(FrameFileError, match="iter_010: no processed.fits"):
        read_iteration_run(tmp_path)
    with pytest.raises(FrameFileError, match="no iter_NNN folder"):
        read_iteration_run(tmp_path / "iter_000")
