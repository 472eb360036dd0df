"""A binned camera sums the power of its native pixels, in the renderer, the hcipy reference and the
estimators' models (issue 33: it used to sample the field at the read-out pixel's centre)."""

import numpy as np
import pytest

from lowfc.estimators import build_linear_model
from lowfc.files import apply_overrides, instrument_from_spec
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from lowfc.optics.reference import HcipyReference
from lowfc.optics.system import bin_pixels


def _rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


def test_a_binned_frame_is_the_sum_of_the_native_frame():
    """keck-nirc2-lp-vortex reads 2x2-binned 64 px frames: they equal the 128 px frames of the native pixels
    (the detector's own pixel scale) summed in 2x2 blocks, with and without the coronagraph, in the batched propagator and
    in hcipy; the power in the frame is the native frame's."""
    binned = instrument_from_spec("keck-nirc2-lp-vortex", ["pupil_px=64"], seed=0)
    native = instrument_from_spec("keck-nirc2-lp-vortex", ["pupil_px=64", "detector.binning=1", "detector.num_px=128"],
                                  seed=0)
    assert binned.system.detector_shape == (128, 128) and binned.frame_shape == (64, 64)
    c = binned.random_aberration(0.4, np.random.default_rng(3))[None]
    for coronagraph in (True, False):
        summed = bin_pixels(native.images(c, coronagraph=coronagraph)[0].astype(np.float64), 2)
        frame = binned.images(c, coronagraph=coronagraph)[0]
        assert _rel(frame, summed) < 1e-6 and frame.sum() == pytest.approx(summed.sum(), rel=1e-5)
    reference = HcipyReference(binned.system).image(binned.phases(c)[0].numpy())
    assert reference.shape == (64, 64) and _rel(reference, binned.images(c)[0]) < 1e-5
    # what sampling the read-out pixel's centre gave instead (detector.binning_model centre, the renderer before):
    # the frame of an unbinned camera of twice the pixel scale, a percent apart (1.6 % rms of the unocculted frame)
    centre = instrument_from_spec("keck-nirc2-lp-vortex", ["pupil_px=64", "detector.binning_model=centre"], seed=0)
    twice = instrument_from_spec("keck-nirc2-lp-vortex", ["pupil_px=64", "detector.binning=1",
                                                          "detector.pixel_scale_mas=19.884"], seed=0)
    assert centre.system.binning == 1 and np.array_equal(centre.images(c)[0], twice.images(c)[0])
    assert _rel(centre.images(c, coronagraph=False)[0], binned.images(c, coronagraph=False)[0]) > 5e-3


def test_the_binning_model_is_checked_and_recorded():
    from lowfc.optics.presets import legacy_instrument_doc

    base = get_preset("keck-nirc2-lp-vortex")
    with pytest.raises(ValueError, match="binning_model 'centre' does nothing with detector.binning 1"):
        apply_overrides(base, ["detector.binning=1", "detector.binning_model=centre"])
    with pytest.raises(ValueError, match="at most 1024"):
        apply_overrides(base, ["detector.num_px=512", "detector.binning=4"])
    centre = apply_overrides(base, ["detector.binning_model=centre"])
    assert centre.config_id != base.config_id
    # a document from before the fields: point samples and the centre; exact areas came with the sum
    doc = base.model_dump(mode="json")
    del doc["pupil"]["rendering"], doc["detector"]["binning_model"]
    old = legacy_instrument_doc(doc)
    assert old["pupil"]["rendering"] == "sampled" and old["detector"]["binning_model"] == "centre"
    doc["pupil"]["rendering"] = "exact"
    assert legacy_instrument_doc(doc)["detector"]["binning_model"] == "sum"
    unbinned = get_preset("keck-nirc2-k").model_dump(mode="json")
    del unbinned["detector"]["binning_model"]
    assert "binning_model" not in legacy_instrument_doc(unbinned)["detector"]


def test_the_linear_model_of_a_binned_camera_is_right_to_first_order():
    """F&F's and 2F2F's one field per read-out pixel is chosen so that the image's term linear in the
    coefficients is the binned camera's: I(c) - I(-c) = 4 x (R c).real to third order in c, which the field at
    the pixel's centre misses by percents."""
    binned = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["detector.binning=2", "detector.num_px=32"]),
                        seed=0)
    c = binned.random_aberration(0.01, np.random.default_rng(0))
    truth = (binned.images(c[None])[0] - binned.images(-c[None])[0]).ravel().astype(np.float64)
    model = build_linear_model(binned)
    assert model.shape == (32, 32) and model.x.shape == (32 * 32,)
    assert _rel(4 * model.x * (model.R @ c).real, truth) < 5e-4  # measured 9e-5
    centre = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["detector.num_px=32",
                                                                     "detector.pixel_scale_mas=19.884"]), seed=0)
    m0 = build_linear_model(centre)
    assert _rel(4 * m0.x * (m0.R @ c).real, truth) > 1e-2  # measured 6 %
    # the unaberrated image too: x^2 is the binned power
    flat = binned.images(np.zeros((1, binned.num_modes)))[0].ravel()
    assert _rel(model.x ** 2, flat) < 1e-5


def test_the_field_operator_keeps_its_binning_in_the_cache(tmp_path):
    from lowfc.estimators import build_field_operator
    from lowfc.files.operator_store import OperatorStore

    config = apply_overrides(get_preset("keck-nirc2-lp-vortex"), ["pupil_px=32", "detector.num_px=16"])
    op = build_field_operator(config, pupil_px=None)
    store = OperatorStore(tmp_path)
    store.put("abc123", op)
    back = store.get("abc123")
    assert back is not None and back.binning == op.binning == 2 and back.shape == (16, 16)
    c = np.full((1, op.num_fitted), 0.05)
    assert np.array_equal(back.images(c), op.images(c))
