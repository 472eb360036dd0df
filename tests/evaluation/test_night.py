"""``lowfc evaluate night`` on a small instrument: the world, the references, the checkpoint."""

import json

import numpy as np
import pytest

from lowfc.evaluation import night as nt
from lowfc.files import apply_overrides
from lowfc.files.screen_library import ScreenLibrary, make_library
from lowfc.optics.instrument import Instrument
from lowfc.optics.night import NightWorld
from lowfc.optics.presets import get_preset

IDEAL_AO = ["conditions.ao.simulator=ideal", "conditions.ao.exposure_steps=4", "conditions.ao.samples_per_exposure=2",
            "conditions.ao.warmup_steps=0"]
SMALL = ["pupil_px=48", "detector.num_px=32", *IDEAL_AO]


@pytest.fixture(scope="module")
def config():
    return apply_overrides(get_preset("keck-k-night"), SMALL)


@pytest.fixture(scope="module")
def screens(tmp_path_factory, config):
    d = tmp_path_factory.mktemp("screens") / "lib"
    pupil = Instrument(config.observed()).system.pupil
    make_library(d, config.conditions.ao, config.telescope_diameter_m, pupil, exposures=8, shard_exposures=4)
    return d


def test_the_night_instrument_keeps_the_nominal_identity(config):
    assert config.nominal().name == "keck-nirc2-k"
    assert config.config_id == config.model_copy(update={"conditions": None}).config_id
    seen = config.observed()
    assert seen.band.num_wavelengths == 3 and seen.coronagraph.lyot_stop.shift_x_fraction == pytest.approx(0.01)
    assert seen.detector.photons_per_frame == 1e6 == config.nominal().detector.photons_per_frame
    assert config.nominal().band.num_wavelengths == 1  # the estimators are not told the band's sampling


def test_a_frame_is_the_mean_of_its_ao_samples(config, screens):
    w = NightWorld(config, ScreenLibrary(screens), seed=1)
    lo = w.low_order_rad()
    other = w.other_phase(3)
    assert other.shape == (2, w.truth.system.pupil_grid.size)
    img = w.images(lo[None], other)[0]
    import torch

    each = [w.truth.propagator.images(w.truth.phases(lo, include_extra=False) + torch.as_tensor(o, dtype=torch.float32))
            .numpy()[0] for o in other]
    np.testing.assert_allclose(img, np.mean(each, axis=0), rtol=1e-5, atol=1e-12)
    assert not np.allclose(each[0], each[1])  # the samples differ: the residual moves within the exposure


def test_the_drift_is_a_random_walk_at_its_stated_rate(config):
    c = config.model_copy(update={"conditions": config.conditions.model_copy(
        update={"ao": None, "drift_rad_per_min": 0.3, "frame_period_s": 6.0})})
    w = NightWorld(c, None, seed=2)
    d = []
    for i in range(2001):
        w.advance_drift(i)
        d.append(w.drift_rad.copy())
    d = np.array(d)
    per_minute = d[10::10] - d[:-10:10]  # 10 frames of 6 s
    rms = np.sqrt(np.mean(np.sum(per_minute ** 2, axis=1)))
    assert rms == pytest.approx(0.3, rel=0.1)


def test_the_oracle_removes_exactly_the_low_order_part_and_nothing_else(config, screens):
    g = nt._Group("small", config, ["2f2f"], ScreenLibrary(screens), nt.NightSettings(frames=4), {})
    g.step(0, 2)
    opened, oracle = g.rows[0], g.rows[1]
    assert oracle.residual[0] == 0.0 and opened.residual[0] == pytest.approx(0.5, rel=1e-6)
    w = g.world
    other = w.other_phase(0)
    bare = w.images(np.zeros((1, w.truth.num_modes)), other)[0]
    assert oracle.contrast[0] == pytest.approx(bare[g.annulus].mean() / g.peak, rel=1e-6)
    perfect = w.images(np.zeros((1, w.truth.num_modes)), np.zeros_like(other))[0]
    assert bare[g.annulus].mean() > 1.05 * perfect[g.annulus].mean()  # the AO residual, jitter and higher orders stay
    assert opened.contrast[0] > oracle.contrast[0]


def test_a_night_resumes_from_its_checkpoint(tmp_path, screens):
    kw = dict(preset="keck-k-night", algorithms=("2f2f", "ff"), frames=12, screens=str(screens), overrides=SMALL,
              checkpoint_every=4)
    whole = nt.run_night(tmp_path / "whole", **kw)
    assert nt.run_night(tmp_path / "cut", stop_after=6, **kw) == {"stopped_at": 6}
    assert (tmp_path / "cut" / nt.CHECKPOINT).exists() and not (tmp_path / "cut" / "night.json").exists()
    resumed = nt.run_night(tmp_path / "cut", **kw)
    assert resumed["header"]["resumed_at_frame"] == 6
    assert not (tmp_path / "cut" / nt.CHECKPOINT).exists()
    for a, b in zip(whole["rows"], resumed["rows"]):
        a, b = dict(a), dict(b)
        a.pop("estimate_ms_median"), b.pop("estimate_ms_median")
        assert a == b
    doc = json.loads((tmp_path / "cut" / "night.json").read_text())
    assert {(r["instrument"], r["algorithm"]) for r in doc["rows"]} == {
        ("keck-k-night", "open"), ("keck-k-night", "oracle"), ("keck-k-night", "2f2f"),
        ("keck-k-night (no coronagraph)", "open"), ("keck-k-night (no coronagraph)", "oracle"),
        ("keck-k-night (no coronagraph)", "ff")}
    ff = [r for r in doc["rows"] if r["algorithm"] == "ff"][0]
    assert 0 < ff["strehl"] <= 1 and (tmp_path / "cut" / "night.png").stat().st_size > 10_000
    for r in doc["rows"]:
        assert set(r) >= {"contrast_2_6_lod", "contrast_vs_oracle", "contrast_vs_open", "lo_residual_median_rad",
                          "lo_residual_p95_rad", "frames_to_converge", "divergences", "interlock_trips",
                          "estimate_ms_median"}


def test_a_checkpoint_of_another_night_is_refused(tmp_path, screens):
    kw = dict(preset="keck-k-night", algorithms=("2f2f",), frames=12, screens=str(screens), overrides=SMALL)
    nt.run_night(tmp_path, stop_after=3, **kw)
    with pytest.raises(ValueError, match="checkpoint of another night.*seed"):
        nt.run_night(tmp_path, seed=1, **kw)
    (tmp_path / nt.CHECKPOINT).write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot be read"):
        nt.run_night(tmp_path, **kw)


def test_a_night_needs_its_screens_and_conditions(tmp_path, screens):
    with pytest.raises(ValueError, match="give --screens"):
        nt.run_night(tmp_path, "keck-k-night", ("2f2f",), frames=12, overrides=SMALL)
    with pytest.raises(ValueError, match="no conditions"):
        nt.run_night(tmp_path, "keck-nirc2-k", ("2f2f",), frames=12)
    with pytest.raises(ValueError, match="model-extra-modes"):
        nt.run_night(tmp_path, "keck-k-night", ("2f2f",), frames=12, screens=str(screens), overrides=SMALL,
                     model_extra_modes=-1)
    with pytest.raises(ValueError, match="ao.subapertures"):  # a library of another AO set-up
        nt.run_night(tmp_path, "keck-k-night", ("2f2f",), frames=12, screens=str(screens),
                     overrides=[*SMALL, "conditions.ao.subapertures=10"])


def test_night_groups_put_ff_and_2f2f_on_the_lyot_sibling():
    groups = nt.night_groups("keck-l-night", ("td", "model", "2f2f", "ff"))
    assert [(g[0], g[3]) for g in groups] == [("keck-l-night", ["td", "model"]), ("keck-k-night", ["2f2f"]),
                                              ("keck-k-night (no coronagraph)", ["ff"])]
    with pytest.raises(ValueError, match="sibling"):
        nt.night_groups("scexao-night", ("2f2f",))


def test_the_daemon_corrects_a_night_served_over_zenoh(tmp_path):
    """lowfc sim's night (AO residuals, drift, jitter, band, stop shift) against the real daemon on loopback
    Zenoh: the frames carry the nominal instrument's identity and the loop brings the NCPA down."""
    from lowfc.control.pipeline import LoopState
    from lowfc.daemon.build import build_daemon
    from lowfc.daemon.zenoh_config import make_config
    from lowfc.simulator import Simulator
    from tests.net import free_endpoint, wait_for

    config = apply_overrides(get_preset("keck-k-night"), IDEAL_AO)  # the full-size instrument
    screens = tmp_path / "lib"
    make_library(screens, config.conditions.ao, config.telescope_diameter_m, Instrument(config.observed()).system.pupil,
                 exposures=4, shard_exposures=4)
    ep = free_endpoint()
    daemon = build_daemon("night", Instrument(config.nominal()), make_config(listen=[ep], connect=[]),
                          algorithm="2f2f")
    world = NightWorld(config, ScreenLibrary(screens), seed=3)
    sim = Simulator(None, "night", make_config(listen=[], connect=[ep]), rate_hz=40, night=world)
    with daemon, sim:
        assert wait_for(lambda: daemon.pipeline.frames_in >= 3)
        start = sim.residual_rms_rad
        with daemon.lock:
            daemon.pipeline.set_state(LoopState.CLOSED)
        # 2 AO samples a frame at K: speckle noise holds 2F2F near 0.3 rad (lowfc evaluate night has the figures)
        assert wait_for(lambda: sim.residual_rms_rad < 0.75 * start, timeout=40), sim.residual_rms_rad
        st = daemon.status()
        assert st["rejected"] == {} and st["state"] == "closed", st["rejected"]
    assert start == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("name", ["keck-l-night", "keck-k-night", "scexao-night"])
def test_a_night_preset_is_its_nominal_instrument_with_the_nights_flux(name):
    from lowfc.optics.presets import list_presets

    cfg = get_preset(name)
    nominal = cfg.nominal()
    assert nominal.name in list_presets() and nominal.conditions is None
    base = apply_overrides(get_preset(nominal.name), [f"detector.photons_per_frame={cfg.conditions.photons_per_frame}"])
    assert base.config_id == nominal.config_id  # nothing else of the instrument changes
    assert cfg.observed().band.num_wavelengths == cfg.conditions.num_wavelengths
