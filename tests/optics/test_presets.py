import numpy as np
import pytest
from pydantic import ValidationError

from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import NIRC2_FOCAL_PLANE_MASKS_MAS, PRESETS, InstrumentConfig, get_preset, list_presets


def test_the_issue_presets_exist():
    assert {"keck-nirc2-k", "subaru-vampires"} <= set(list_presets())
    with pytest.raises(ValueError, match="known presets: .*keck-nirc2-k"):
        get_preset("keck-nirc2-j")


def test_nirc2_k_geometry():
    cfg = get_preset("keck-nirc2-k")
    assert cfg.lod_mas == pytest.approx(41.4, abs=0.1)  # 2.196 um / 10.95 m
    # corona100 is a 100 mas DIAMETER spot: 1.21 lambda/D radius in K (the paper's small mask)
    assert cfg.fpm_radius_lod == pytest.approx(1.21, abs=0.01)
    assert cfg.dm.num_modes == 20 and cfg.detector.dtype == "uint16"
    assert cfg.coronagraph.kind == "lyot" and cfg.fpm_catalogue_source


@pytest.mark.parametrize("mask", sorted(NIRC2_FOCAL_PLANE_MASKS_MAS))
def test_every_nirc2_mask_resolves_by_name(mask):
    base = get_preset("keck-nirc2-k").model_dump()
    base["coronagraph"]["fpm"] = mask
    cfg = InstrumentConfig.model_validate(base)
    assert cfg.fpm_radius_lod == pytest.approx(NIRC2_FOCAL_PLANE_MASKS_MAS[mask] / 2 / cfg.lod_mas)


def test_vampires_modes():
    assert get_preset("subaru-vampires").coronagraph.kind == "none"
    assert get_preset("subaru-vampires-lyot").coronagraph.kind == "lyot"
    vvc = get_preset("subaru-vampires-vvc").coronagraph
    assert vvc.kind == "vector-vortex" and vvc.charge == 4
    f750 = InstrumentConfig.model_validate({**get_preset("subaru-vampires").model_dump(), "band": {"name": "F750"}})
    assert f750.wavelength_um == pytest.approx(0.750)
    v35 = get_preset("subaru-vampires-vvc-35")  # the instrument of Tokyo Drift's second model: 35 modes in F750
    assert (v35.dm.num_modes, v35.band.name, v35.coronagraph.model_dump()) == (35, "F750", vvc.model_dump())
    assert v35.wavelength_um == pytest.approx(0.750)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_and_renders(name):
    inst = Instrument(get_preset(name), seed=0)
    frame = inst.frame()
    assert frame.shape == inst.frame_shape and frame.dtype == np.dtype(inst.config.detector.dtype)
    assert frame.max() > 0
    assert inst.strehl() == pytest.approx(1.0)


@pytest.mark.parametrize("update,field", [
    ({"coronagraph": {"kind": "lyot", "fpm_radius_lod": -1.0}}, "coronagraph.fpm_radius_lod"),
    ({"coronagraph": {"kind": "lyot"}}, "exactly one of coronagraph.fpm"),
    ({"coronagraph": {"kind": "lyot", "fpm": "corona42"}}, "coronagraph.fpm 'corona42' is not in"),
    ({"coronagraph": {"kind": "vortex", "charge": 3}}, "coronagraph.charge must be even"),
    ({"dm": {"num_modes": 40}}, "dm.num_modes"),
    ({"pupil_px": 127}, "pupil_px must be even"),
    ({"detector": {"pixel_scale_mas": 9.9, "dtype": "int8"}}, "detector.dtype"),
    ({"band": {"name": "Q"}}, "band.name 'Q'"),
    ({"pupil": {"kind": "user"}}, "pupil.path is required"),
    ({"coronagraph": {"kind": "lyot", "fpm": "corona100", "spot_size": 3}}, "coronagraph.spot_size"),
    # settings that would do nothing
    ({"pupil": {"kind": "keck", "num_spiders": 4}}, "pupil.num_spiders = 4 does nothing with pupil.kind 'keck'"),
    ({"pupil": {"kind": "obstructed", "num_spiders": 4}}, "pupil.num_spiders 4 with pupil.spider_width 0 draws no"),
    ({"pupil": {"kind": "circular", "keck_gap_padding": 3}}, "pupil.keck_gap_padding = 3.0 does nothing"),
    ({"coronagraph": {"kind": "vortex", "vvc_leakage": 0.01}}, "coronagraph.vvc_leakage = 0.01 does nothing with "
                                                               "coronagraph.kind 'vortex'"),
    ({"coronagraph": {"kind": "lyot", "fpm": "corona100", "charge": 4}}, "coronagraph.charge = 4 does nothing"),
])
def test_a_wrong_field_is_refused_with_its_name(update, field):
    data = {**get_preset("keck-nirc2-k").model_dump(), **update}
    with pytest.raises(ValidationError) as err:
        InstrumentConfig.model_validate(data)
    text = str(err.value).replace("\n", " ")
    dotted = [".".join(str(p) for p in e["loc"]) for e in err.value.errors()]
    assert field in text or any(field == d for d in dotted), (field, text)


def test_an_override_is_named_in_the_description():
    from lowfc.files import apply_overrides

    cfg = apply_overrides(get_preset("subaru-vampires"), ["band.name=F750"])
    assert cfg.description.endswith("(with band.name=F750)") and cfg.band.name == "F750"
    assert apply_overrides(cfg, ["description=mine"]).description == "mine"
