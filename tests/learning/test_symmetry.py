"""Instrument symmetries as training augmentation: found on the optics, exact on rendered pairs."""

import json

import numpy as np
import pytest
import torch

from lowfc.files import apply_overrides
from lowfc.learning.dataset import DatasetSpec, generate, load_arrays, read_spec
from lowfc.learning.recipe import DataRecipe
from lowfc.learning.symmetry import apply_symmetries, find_symmetries
from lowfc.estimators.td_inference import FrameSymmetry
from lowfc.learning.train import TrainSettings, train
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset

from .conftest import tiny_config, tiny_net_config, tiny_norm


def test_the_vortex_has_a_half_turn_and_two_conjugate_flips(tiny_instrument):
    found = {s.name: s for s in find_symmetries(tiny_instrument)}
    # A charge-2 vortex is not mirror-symmetric (a flip turns it into charge -2): only the half
    # turn and the conjugate flips remain; the conjugation inverts the focal plane, so a flip of
    # the pupil along x shows up as a flip of the frame along y.
    assert set(found) == {"half turn", "conjugate, x flip", "conjugate, y flip"}
    assert found["half turn"].frame_axes == (0, 1)
    assert found["conjugate, x flip"].frame_axes == (0,) and found["conjugate, y flip"].frame_axes == (1,)
    tip, tilt, focus = (found["half turn"].mode_signs[k] for k in range(3))  # Noll 2, 3, 4
    assert (tip, tilt, focus) == (-1.0, -1.0, 1.0)


def test_a_classical_lyot_has_the_mirror_flips_too():
    lyot = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["pupil_px=64", "detector.num_px=32"]), seed=0)
    names = {s.name for s in find_symmetries(lyot)}
    assert {"half turn", "x flip", "y flip", "conjugate, x flip", "conjugate, y flip"} <= names


def test_a_shifted_lyot_stop_keeps_only_the_flip_along_the_other_axis():
    shifted = Instrument(apply_overrides(tiny_config(), ["coronagraph.lyot_stop.shift_x_fraction=0.05"]), seed=0)
    assert [s.name for s in find_symmetries(shifted)] == ["conjugate, y flip"]


def test_a_mapped_pair_is_the_pair_of_the_mapped_aberration(tiny_instrument):
    """The augmentation applied to rendered frames gives the frames rendered from the mapped
    coefficients: for the previous frame (error e1) and the current one (e1 + actuation)."""
    rng = np.random.default_rng(3)
    e1 = tiny_instrument.random_aberration(0.9, rng)
    act = tiny_instrument.random_aberration(0.4, rng)
    e2 = e1 + act
    for sym in find_symmetries(tiny_instrument):
        s = np.asarray(sym.mode_signs)
        frames = tiny_instrument.images(np.stack([e2, e1]))
        mapped = tiny_instrument.images(np.stack([s * e2, s * e1]))
        f, a, t = sym.apply(torch.as_tensor(frames[None]), torch.as_tensor(act[None]), torch.as_tensor(e2[None]))
        np.testing.assert_allclose(f[0].numpy(), mapped, atol=2e-4 * frames.max())
        np.testing.assert_allclose(a[0].numpy(), s * act)
        np.testing.assert_allclose(t[0].numpy(), s * e2)


def test_apply_symmetries_maps_each_sample_by_one_element_and_leaves_the_inputs():
    sym = FrameSymmetry("half turn", (0, 1), (-1.0, 1.0))
    f = torch.arange(2 * 1 * 2 * 2, dtype=torch.float32).reshape(2, 1, 2, 2)
    a, t = torch.ones(2, 2), torch.full((2, 2), 2.0)
    g = torch.Generator().manual_seed(0)
    picks = torch.randint(0, 2, (2,), generator=torch.Generator().manual_seed(0))
    f2, a2, t2 = apply_symmetries(f, a, t, [sym], g)
    for i in range(2):
        if picks[i] == 1:
            assert torch.equal(f2[i], torch.flip(f[i], [1, 2])) and a2[i].tolist() == [-1.0, 1.0]
            assert t2[i].tolist() == [-2.0, 2.0]
        else:
            assert torch.equal(f2[i], f[i]) and torch.equal(a2[i], a[i]) and torch.equal(t2[i], t[i])
    assert torch.equal(f, torch.arange(8, dtype=torch.float32).reshape(2, 1, 2, 2)) and torch.equal(a, torch.ones(2, 2))


def test_training_with_augmentation_records_the_symmetries_and_resumes_exactly(tiny_dataset, tiny_instrument, tmp_path):
    spec = read_spec(tiny_dataset)
    arrays, sizes = load_arrays(tiny_dataset), [spec.shard_size] * spec.num_shards
    norm, cfg = tiny_norm(tiny_instrument, spec.recipe), tiny_net_config(tiny_instrument)
    syms = find_symmetries(tiny_instrument)
    full = TrainSettings(epochs=2, batch_size=100, seed=4, patience=10, augment=True)
    straight = train(arrays, sizes, cfg, norm, full, symmetries=syms)
    plain = train(arrays, sizes, cfg, norm, TrainSettings(epochs=2, batch_size=100, seed=4, patience=10))
    assert straight.history[0]["train_loss"] != pytest.approx(plain.history[0]["train_loss"], rel=1e-6)
    train(arrays, sizes, cfg, norm, TrainSettings(epochs=2, batch_size=100, seed=4, patience=10, augment=True,
                                                  max_minutes=0.0), tmp_path / "ck", symmetries=syms)
    resumed = train(arrays, sizes, cfg, norm, full, tmp_path / "ck", resume=True, symmetries=syms)
    assert resumed.history[1]["train_loss"] == pytest.approx(straight.history[1]["train_loss"], rel=1e-4)
    with pytest.raises(ValueError, match="no symmetry"):
        train(arrays, sizes, cfg, norm, full)


def test_a_dataset_file_without_a_later_default_field_is_the_same_data(tmp_path):
    spec = DatasetSpec(tiny_config(), DataRecipe(), seed=3, shard_size=8, num_shards=1)
    generate(tmp_path, spec)
    doc = json.loads((tmp_path / "dataset.json").read_text())
    del doc["instrument"]["coronagraph"]["lyot_stop"]["shift_x_fraction"]  # as written before the field existed
    (tmp_path / "dataset.json").write_text(json.dumps(doc))
    assert generate(tmp_path, spec)["shards_made"] == 0
    moved = DatasetSpec(apply_overrides(tiny_config(), ["coronagraph.lyot_stop.shift_x_fraction=0.01"]), DataRecipe(),
                        seed=3, shard_size=8, num_shards=1)
    with pytest.raises(ValueError, match="different instrument"):
        generate(tmp_path, moved)


def test_training_symmetries_follow_the_setting_and_refuse_an_asymmetric_instrument(tiny_instrument):
    from lowfc.learning.symmetry import training_symmetries

    assert training_symmetries(tiny_instrument, TrainSettings()) == []
    assert len(training_symmetries(tiny_instrument, TrainSettings(augment=True))) == 3
    skew = Instrument(apply_overrides(tiny_config(), ["coronagraph.lyot_stop.shift_x_fraction=0.05",
                                                      "coronagraph.lyot_stop.shift_y_fraction=0.03"]), seed=0)
    with pytest.raises(ValueError, match="no frame symmetry"):
        training_symmetries(skew, TrainSettings(augment=True))
