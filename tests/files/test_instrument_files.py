import json

import numpy as np
import pytest
import yaml

from lowfc.files import (
    apply_overrides,
    instrument_from_spec,
    load_instrument_file,
    read_pupil_file,
    resolve_instrument_config,
)
from lowfc.files.instrument_files import InstrumentFileError
from lowfc.optics.presets import get_preset


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_a_preset_round_trips_through_a_file(tmp_path, suffix):
    cfg = get_preset("keck-nirc2-k")
    path = tmp_path / f"inst{suffix}"
    data = cfg.model_dump(mode="json")
    path.write_text(json.dumps(data) if suffix == ".json" else yaml.safe_dump(data))
    assert load_instrument_file(path) == cfg


def test_a_file_with_a_wrong_field_names_it(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("preset: keck-nirc2-k\ncoronagraph:\n  kind: lyot\n  fpm: null\n  fpm_radius_lod: -2\n"
                    "detector:\n  num_px: 4\n")
    with pytest.raises(InstrumentFileError) as err:
        load_instrument_file(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "coronagraph.fpm_radius_lod: Input should be greater than 0" in msg
    assert "detector.num_px: Input should be greater than or equal to 8" in msg


def test_a_file_that_is_not_yaml_or_a_mapping_is_refused(tmp_path):
    bad = tmp_path / "x.yaml"
    bad.write_text("- just\n- a list\n")
    with pytest.raises(InstrumentFileError, match="expected a mapping"):
        load_instrument_file(bad)
    broken = tmp_path / "y.json"
    broken.write_text("{not json")
    with pytest.raises(InstrumentFileError, match="not valid JSON"):
        load_instrument_file(broken)
    with pytest.raises(InstrumentFileError, match="does not exist"):
        load_instrument_file(tmp_path / "missing.yaml")


def test_overrides_are_validated():
    cfg = apply_overrides(get_preset("keck-nirc2-k"), ["coronagraph.fpm=corona300", "band.num_wavelengths=3"])
    assert cfg.coronagraph.fpm == "corona300" and cfg.band.num_wavelengths == 3
    with pytest.raises(InstrumentFileError, match="band.num_wavelengths"):
        apply_overrides(cfg, ["band.num_wavelengths=0"])
    with pytest.raises(InstrumentFileError, match="form field.sub=value"):
        apply_overrides(cfg, ["band.num_wavelengths"])
    with pytest.raises(InstrumentFileError, match="neither a preset"):
        resolve_instrument_config("no-such-thing")


def _circle(n):
    y, x = (np.mgrid[:n, :n] - (n - 1) / 2) / n
    return (np.hypot(x, y) <= 0.5).astype(float)


@pytest.mark.parametrize("suffix", [".npy", ".fits"])
def test_a_user_pupil_file_drives_the_instrument(tmp_path, suffix):
    from astropy.io import fits

    pupil = _circle(256)
    path = tmp_path / f"pupil{suffix}"
    if suffix == ".npy":
        np.save(path, pupil)
    else:
        fits.PrimaryHDU(pupil).writeto(path)
    assert read_pupil_file(path).shape == (256, 256)
    inst_file = tmp_path / "inst.yaml"
    inst_file.write_text(f"preset: subaru-vampires\npupil:\n  kind: user\n  path: {path.name}\n")
    user = instrument_from_spec(str(inst_file))
    circ = instrument_from_spec("subaru-vampires", ["pupil.kind=circular"])
    a, b = user.image(coronagraph=False), circ.image(coronagraph=False)
    assert np.abs(a - b).max() < 2e-2 * b.max()


def test_a_bad_user_pupil_is_refused(tmp_path):
    path = tmp_path / "p.npy"
    np.save(path, np.ones((10, 12)))
    with pytest.raises(InstrumentFileError, match="square"):
        read_pupil_file(path)
    other = tmp_path / "p.txt"
    other.write_text("1")
    with pytest.raises(InstrumentFileError, match="expected .fits or .npy"):
        read_pupil_file(other)


def test_a_new_coronagraph_kind_resets_the_old_kinds_fields_and_says_so(tmp_path):
    from lowfc.files import load_instrument_config

    bare = apply_overrides(get_preset("keck-nirc2-k"), ["coronagraph.kind=none"])  # was refused: the preset's mask
    assert bare.coronagraph.fpm is None and bare.coronagraph.lyot_stop.kind == "none"
    assert "coronagraph.kind lyot -> none: coronagraph.fpm, coronagraph.lyot_stop reset" in bare.description
    vortex = apply_overrides(get_preset("keck-nirc2-k"), ["coronagraph.kind=vortex"])
    assert vortex.coronagraph.fpm is None and vortex.coronagraph.lyot_stop.kind == "pupil"  # a vortex keeps its stop
    stop = apply_overrides(get_preset("keck-nirc2-k"), ["coronagraph.kind=none", "coronagraph.lyot_stop.kind=circular"])
    assert stop.coronagraph.lyot_stop.kind == "circular" and stop.coronagraph.lyot_stop.outer_diameter_fraction == 0.9
    path = tmp_path / "bare.yaml"
    path.write_text(yaml.safe_dump({"preset": "keck-nirc2-k", "coronagraph": {"kind": "none"}}))
    assert load_instrument_file(path).coronagraph == bare.coronagraph
    with pytest.raises(InstrumentFileError, match="coronagraph.fpm is only used with kind 'lyot'"):
        apply_overrides(get_preset("keck-nirc2-k"), ["coronagraph.kind=none", "coronagraph.fpm=corona100"])
    with pytest.raises(InstrumentFileError, match="coronagraph.fpm is only used with kind 'lyot'"):
        load_instrument_config({"preset": "keck-nirc2-k", "coronagraph": {"kind": "none", "fpm": "corona100"}})


def test_a_new_dm_basis_resets_the_old_basis_fields_and_says_so():
    inst = instrument_from_spec("keck-osiris-k", ["dm.basis=zernike"])
    assert inst.config.dm.basis == "zernike" and inst.config.dm.basis_diameter == 1.0
    assert "dm.basis disk-harmonics -> zernike: dm.basis_diameter reset" in inst.config.description
    with pytest.raises(InstrumentFileError, match="dm.basis_diameter applies to disk harmonics"):
        instrument_from_spec("keck-osiris-k", ["dm.basis=zernike", "dm.basis_diameter=1.2"])  # given: kept, refused
