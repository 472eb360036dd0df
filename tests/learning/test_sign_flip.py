"""The sign a vector vortex's frame hides: found on the optics, trained up to it, set from the pair."""

import numpy as np
import pytest
import torch

from lowfc.files import apply_overrides
from lowfc.learning.dataset import DatasetSpec, LoopPolicy, generate, load_arrays
from lowfc.learning.model_dir import load_network, load_td_estimator
from lowfc.learning.network import magnitude_sign_loss
from lowfc.estimators.td_inference import pair_estimate, resolve_sign_flip, reverse_pair
from lowfc.learning.recipe import DataRecipe
from lowfc.learning.symmetry import find_symmetries, invisible_sign_flip
from lowfc.estimators.td_inference import FrameSymmetry
from lowfc.learning.train import TrainSettings, PairData, sign_hits
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from lowfc.optics.zernike import noll_parity

from .conftest import TINY_NET


def tiny_vvc_config():
    return apply_overrides(get_preset("subaru-vampires-vvc-35"), ["pupil_px=64", "detector.num_px=32"])


@pytest.fixture(scope="module")
def tiny_vvc():
    return Instrument(tiny_vvc_config(), seed=0)


def _even(inst):
    return np.array([noll_parity(inst.first_noll + j) == "even" for j in range(inst.num_modes)])


def test_a_vector_vortex_frame_hides_the_even_modes_common_sign(tiny_vvc, tiny_instrument):
    group = invisible_sign_flip(find_symmetries(tiny_vvc))
    even = _even(tiny_vvc)
    assert group == tuple(np.flatnonzero(even)) and len(group) == 15  # Noll 4-6, 11-15, 22-28 of 2-36
    # on the rendered frames: flipping the even part leaves the frame, flipping one even mode does not
    rng = np.random.default_rng(2)
    e = tiny_vvc.random_aberration(0.8, rng)
    flipped, one = e.copy(), e.copy()
    flipped[even] *= -1
    one[group[0]] *= -1
    f, g, h = tiny_vvc.images(np.stack([e, flipped, one]))
    assert np.abs(f - g).max() < 1e-3 * f.max() < np.abs(f - h).max()
    # NIRC2's scalar charge-2 vortex shows every sign
    assert invisible_sign_flip(find_symmetries(tiny_instrument)) == ()


def test_invisible_sign_flip_is_the_product_of_two_symmetries_with_one_frame_flip():
    a = FrameSymmetry("half turn", (0, 1), (-1.0, 1.0, 1.0, -1.0))
    b = FrameSymmetry("conjugate", (0, 1), (-1.0, -1.0, -1.0, -1.0))
    c = FrameSymmetry("conjugate, x flip", (0,), (1.0, -1.0, 1.0, -1.0))
    assert invisible_sign_flip([a, b, c]) == (1, 2)
    assert invisible_sign_flip([a, c]) == ()
    d = FrameSymmetry("y flip", (0,), (1.0, -1.0, 1.0, 1.0))  # with c: another flip, of mode 3 alone
    with pytest.raises(ValueError, match="more than one sign flip"):
        invisible_sign_flip([a, b, c, d])


def test_validation_counts_the_group_with_its_better_flip():
    target = torch.tensor([[0.3, -0.2, 0.4, 0.0], [0.3, 0.2, -0.4, -0.5]])
    group = torch.tensor([False, True, True, True])
    logits = torch.where(target > 0, 1.0, -1.0)
    logits[0, 1:] *= -1  # sample 0: the whole group flipped
    logits[1, 3] *= -1  # sample 1: one mode of the group wrong
    # counted: |target| > 0.1 (7 of 8); plain: 0.3 of sample 0 and 3 of sample 1 right
    assert sign_hits(logits, target, 0.1) == (4, 7)
    # up to the flip: sample 0's group is right as a whole (2), sample 1's better flip keeps 2 of 3
    assert sign_hits(logits, target, 0.1, group) == (1 + 2 + 1 + 2, 7)


def test_the_loss_scores_the_group_up_to_its_common_sign():
    gen = torch.Generator().manual_seed(0)
    mag, logit = torch.rand(8, 6, generator=gen), torch.randn(8, 6, generator=gen)
    target = torch.randn(8, 6, generator=gen)
    group = torch.tensor([False, True, True, False, True, False])
    plain = magnitude_sign_loss(mag, logit, target)
    assert torch.allclose(magnitude_sign_loss(mag, logit, target, flip_group=torch.zeros(6, dtype=torch.bool))[0],
                          plain[0])
    base = magnitude_sign_loss(mag, logit, target, flip_group=group)
    flipped = target.clone()
    flipped[:3, group] *= -1  # the whole group of some samples
    torch.testing.assert_close(magnitude_sign_loss(mag, logit, flipped, flip_group=group)[2], base[2])
    assert not torch.allclose(magnitude_sign_loss(mag, logit, flipped)[2], plain[2])
    one = target.clone()
    one[:3, 1] *= -1  # one mode of the group: no longer the same sample
    assert not torch.allclose(magnitude_sign_loss(mag, logit, one, flip_group=group)[2], base[2])
    # the lower of the two: never above the plain BCE, equal when every sample's group is right
    assert base[2] <= plain[2]
    right = torch.where(logit > 0, 1.0, -1.0) * target.abs()
    torch.testing.assert_close(magnitude_sign_loss(mag, logit, right, flip_group=group)[2],
                               magnitude_sign_loss(mag, logit, right)[2])


def test_resolve_sign_flip_sets_the_common_sign_from_the_dm_change():
    rng = np.random.default_rng(4)
    group = [0, 2, 3]
    previous = rng.normal(size=(200, 5))
    change = -0.6 * previous + 0.2 * rng.normal(size=(200, 5))
    current = previous + change
    s1, s0 = rng.choice([-1.0, 1.0], size=(2, 200, 1))
    seen_now, seen_before = current.copy(), previous.copy()
    seen_now[:, group] *= s1
    seen_before[:, group] *= s0
    np.testing.assert_allclose(resolve_sign_flip(seen_now, seen_before, change, group), current)
    # the modes outside the group, and an empty group, are left as they are (a copy)
    out = resolve_sign_flip(seen_now, seen_before, change, [])
    np.testing.assert_array_equal(out, seen_now)
    assert out is not seen_now


def test_reverse_pair_swaps_the_frames_and_negates_the_difference():
    x = np.random.default_rng(0).normal(size=(2, 3, 4, 4)).astype(np.float32)
    r = reverse_pair(x)
    np.testing.assert_array_equal(r[:, 0], x[:, 1])
    np.testing.assert_array_equal(r[:, 1], x[:, 0])
    np.testing.assert_array_equal(r[:, 2], -x[:, 2])
    np.testing.assert_array_equal(reverse_pair(r), x)
    torch.testing.assert_close(reverse_pair(torch.as_tensor(x)), torch.as_tensor(r))
    np.testing.assert_array_equal(reverse_pair(x[:, :2]), x[:, [1, 0]])


@pytest.fixture(scope="module")
def tiny_vvc_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("vvc-data")
    generate(d, DatasetSpec(tiny_vvc_config(), DataRecipe(higher_order_noll=(37, 60)), seed=3, shard_size=100, num_shards=2))
    return d


def test_reversed_batches_take_the_previous_error_as_their_target(tiny_vvc_data, tiny_vvc):
    from lowfc.estimators.td_inference import InputNormalisation

    arrays = load_arrays(tiny_vvc_data, keys=("log_contrast", "actuation_rad", "target_rad", "initial_rad"))
    data = PairData(arrays, InputNormalisation(peak=tiny_vvc.unocculted_peak, difference_scale=3e-4))
    idx = torch.arange(40)
    f, a, t = data.batch(idx)
    rf, ra, rt = data.reversed_in_part(idx, f, a, t, torch.Generator().manual_seed(1))
    back = (ra == -a).all(dim=1) & ~(a == 0).all(dim=1)
    assert 5 < int(back.sum()) < 35  # about half
    torch.testing.assert_close(rt[back], torch.as_tensor(arrays["initial_rad"][:40])[back])
    torch.testing.assert_close(rf[back], reverse_pair(f[back]))
    torch.testing.assert_close(rt[~back], t[~back])
    torch.testing.assert_close(rf[~back], f[~back])
    # the data's pairs: the previous error plus the actuation (and the jitter) is the current one
    np.testing.assert_allclose(arrays["initial_rad"] + arrays["actuation_rad"], arrays["target_rad"], atol=0.1)


def test_a_model_trained_up_to_the_flip_records_its_group_and_every_path_sets_it_alike(tiny_vvc_data, tiny_vvc,
                                                                                       tmp_path):
    from lowfc.learning.workflow import train_model

    settings = TrainSettings(epochs=1, batch_size=50, seed=0, soft_floor=1e-4, difference_scale=3e-4,
                             resolve_flip=True)
    card = train_model(tiny_vvc_data, tmp_path / "tiny-vvc", None, settings, TINY_NET,
                       command=["lowfc", "train"]).to_dict()
    even = _even(tiny_vvc)
    assert card["sign_flip_group"]["modes"] == np.flatnonzero(even).tolist()
    assert card["sign_flip_group"]["noll"][:3] == [4, 5, 6]
    assert card["training"]["settings"]["resolve_flip"] is True
    td = load_td_estimator(tmp_path / "tiny-vvc", tiny_vvc)
    rng = np.random.default_rng(5)
    states = np.array([tiny_vvc.random_aberration(0.5, rng) for _ in range(3)])
    powers = tiny_vvc.images(states)
    change = states[1] - states[0]
    # the batch path: the torch network on the pair and on the reversed pair, then the flip resolved
    _, net = load_network(tmp_path / "tiny-vvc")
    x = td.norm.inputs(powers[1:2], powers[0:1])
    with torch.no_grad():
        m, lg = net(torch.as_tensor(np.concatenate([x, reverse_pair(x)])),
                    torch.as_tensor(np.stack([change, -change]), dtype=torch.float32))
    both = (m * torch.where(lg >= 0, 1.0, -1.0)).numpy().astype(np.float64)
    want = resolve_sign_flip(both[:1], both[1:], change[None], card["sign_flip_group"]["modes"])
    batch, p_positive = td.predict(powers[1:2], powers[0:1], change[None])
    np.testing.assert_allclose(batch, want, atol=1e-5)
    assert np.all((p_positive > 0.5) == (batch > 0))  # the group's probabilities follow the flip set
    # the loop path (bound buffers, the previous frame reused) gives the batch's estimate
    p0, p1, p2 = powers
    td.estimate(p0)
    np.testing.assert_allclose(td.estimate(p1, p0, change).coefficients_rad, batch[0], atol=1e-5)
    fresh, _ = td.predict(powers[2:3], powers[1:2], (states[2] - states[1])[None])
    np.testing.assert_allclose(td.estimate(p2, p1, states[2] - states[1]).coefficients_rad, fresh[0], atol=1e-5)
    # the on-policy data's steering function sets it alike
    policy = LoopPolicy.of_model(tmp_path / "tiny-vvc").load(tiny_vvc)
    np.testing.assert_allclose(policy(torch.as_tensor(powers[1:2]), torch.as_tensor(powers[0:1]), change[None]),
                               batch, atol=1e-5)
    # without the group: the network's own signs, the odd modes the same, the even ones as resolved
    # up to one common factor
    plain, _ = pair_estimate(lambda f, a: tuple(t.detach().numpy() for t in net(torch.as_tensor(f), torch.as_tensor(a))),
                             x, change[None], td.norm.actuation_scale_rad)
    np.testing.assert_allclose(plain[0, ~even], batch[0, ~even], atol=1e-5)
    factor = np.sign(batch[0, even] * plain[0, even])
    assert np.all(factor == factor[0])


def test_resolve_flip_is_refused_where_every_sign_shows_and_on_a_model_trained_without(tiny_dataset, tiny_model,
                                                                                      tmp_path):
    from lowfc.learning.workflow import train_model

    settings = TrainSettings(epochs=1, batch_size=50, seed=0, resolve_flip=True)
    with pytest.raises(ValueError, match="shows in one frame"):
        train_model(tiny_dataset, tmp_path / "m", None, settings, TINY_NET, command=["lowfc", "train"])
    with pytest.raises(ValueError, match="does not resolve the invisible sign flip: fine-tune it without"):
        train_model(tiny_dataset, tmp_path / "m", None, settings, TINY_NET, command=["lowfc", "train"],
                    init_model=tiny_model)



@pytest.fixture(scope="module")
def tiny_vvc_model(tmp_path_factory, tiny_vvc_data):
    from lowfc.learning.workflow import train_model

    out = tmp_path_factory.mktemp("vvc-model") / "tiny-vvc"
    train_model(tiny_vvc_data, out, None, TrainSettings(epochs=1, batch_size=50, seed=0, resolve_flip=True), TINY_NET,
                command=["lowfc", "train"])
    return out


@pytest.mark.parametrize("group", [{"modes": [2, 99]}, {"modes": [2, 2]}, [2, 3], {"modes": "even"}])
def test_a_card_with_a_bad_sign_flip_group_is_refused_naming_it(tiny_vvc_model, tiny_vvc, tmp_path, group):
    import json
    import shutil

    from lowfc.learning.model_dir import ModelDirectoryError

    bad = tmp_path / "bad-vvc"
    shutil.copytree(tiny_vvc_model, bad)
    card = json.loads((bad / "card.json").read_text())
    card["sign_flip_group"] = group
    (bad / "card.json").write_text(json.dumps(card))
    with pytest.raises(ModelDirectoryError, match="card.json: sign_flip_group"):
        load_td_estimator(bad, tiny_vvc)
    with pytest.raises(ValueError, match="card.json: sign_flip_group"):
        LoopPolicy.of_model(bad).load(tiny_vvc)
    assert load_td_estimator(tiny_vvc_model, tiny_vvc).flip_group.tolist() == np.flatnonzero(_even(tiny_vvc)).tolist()
