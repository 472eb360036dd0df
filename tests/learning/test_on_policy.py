"""On-policy data (pairs along closed loops a model steers) and fine-tuning from a model."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from lowfc.learning.dataset import DatasetSpec, LoopPolicy, generate, generate_shard, load_arrays, read_spec
from lowfc.learning.model_dir import WEIGHTS, ModelDirectoryError, load_card, load_network, load_td_estimator
from lowfc.learning.recipe import DataRecipe, Generator
from lowfc.learning.train import TrainSettings

from lowfc.optics.instrument import Instrument

from .conftest import tiny_config


class _ConstantPolicy:
    """Estimates a fixed vector whatever the frames; records what it was given."""

    def __init__(self, m):
        self.value = np.linspace(-0.05, 0.05, m)
        self.calls = []

    def __call__(self, current, previous, change):
        self.calls.append((current.clone(), previous.clone(), np.array(change)))
        return np.tile(self.value, (current.shape[0], 1))


def _by_step(a, loops, steps):
    return a.reshape(steps, loops, *a.shape[1:])


def test_closed_loop_pairs_chain_the_frames_and_follow_the_policy(tiny_instrument):
    loops, steps = 6, 4
    gen = Generator(tiny_instrument, DataRecipe())  # the ideal recipe: no noise, no jitter
    policy = _ConstantPolicy(gen.num_modes)
    b = gen.closed_loop_sample(loops, steps, policy, (0.3, 0.8), np.random.default_rng(4))
    assert b.log_contrast.shape == (loops * steps, 2, 32, 32) and b.log_contrast.dtype == np.float16
    lc, act, tgt, ini = (_by_step(x, loops, steps) for x in (b.log_contrast, b.actuation_rad, b.target_rad,
                                                            b.initial_rad))
    gain, probe = _by_step(b.gain, loops, steps), _by_step(b.probe, loops, steps)
    np.testing.assert_allclose(ini + act, tgt, atol=1e-6)  # each pair: error before + DM change = error after
    np.testing.assert_array_equal(ini[1:], tgt[:-1])  # one loop: each step starts where the last ended
    np.testing.assert_array_equal(lc[1:, :, 1], lc[:-1, :, 0])  # the previous frame is the last current one
    assert probe[0].all() and not probe[1:].any() and (gain[0] == 0).all()
    r = DataRecipe()
    probe_rms = np.linalg.norm(act[0], axis=1)
    assert probe_rms.min() >= r.probe_rms_rad[0] - 1e-6 and probe_rms.max() <= r.probe_rms_rad[1] + 1e-6
    g = gain[1]
    assert (g >= 0.3).all() and (g <= 0.8).all() and (gain[1:] == g).all()  # one gain per loop
    np.testing.assert_allclose(act[1:], np.broadcast_to(-g[None, :, None] * policy.value, act[1:].shape), rtol=1e-5)  # the policy steers
    assert len(policy.calls) == steps
    for k, (current, previous, change) in enumerate(policy.calls):  # it saw each step's pair and change
        np.testing.assert_allclose(change, act[k], rtol=1e-6)
        lcur = torch.log10(torch.clamp(current / gen.peak, min=r.log_floor)).to(torch.float16).numpy()
        np.testing.assert_array_equal(lcur, lc[k, :, 0])
    # The frames are the instrument's frames of the errors.
    want = np.log10(np.maximum(tiny_instrument.images(tgt[2], include_extra=False) / gen.peak, r.log_floor))
    np.testing.assert_allclose(lc[2, :, 0].astype(np.float64), want, atol=2e-2)


def test_closed_loop_instruments_are_drawn_per_loop(tiny_instrument):
    loops, steps = 40, 3
    gen = Generator(tiny_instrument, DataRecipe.mixed(bandwidth_wavelengths=2, misalignment_bank=4))
    b = gen.closed_loop_sample(loops, steps, _ConstantPolicy(gen.num_modes), (0.2, 1.0), np.random.default_rng(5))
    for key in ("photons", "higher_order_rms_rad", "bandwidth", "misaligned"):
        per_step = _by_step(getattr(b, key), loops, steps)
        assert (per_step == per_step[0]).all(), key  # the same instrument for the whole loop
    ph = _by_step(b.photons, loops, steps)[0]
    assert 0 < np.mean(ph > 0) < 1 and np.mean(_by_step(b.higher_order_rms_rad, loops, steps)[0] > 0) > 0.5
    # Each frame's higher orders: the loop's static part, plus a varying part drawn anew every frame.
    ho = _by_step(b.higher_order_rad, loops, steps)
    vary = gen.recipe.higher_order_varying_rms_rad
    assert ho.shape == (steps, loops, gen.num_higher_orders)
    assert np.linalg.norm(ho[1:] - ho[:1], axis=-1).max() <= 2 * vary + 1e-6
    assert not np.array_equal(ho[1], ho[0])
    rms = np.linalg.norm(ho, axis=-1)
    assert np.abs(rms - _by_step(b.higher_order_rms_rad, loops, steps)).max() <= vary + 1e-6
    lc = _by_step(b.log_contrast, loops, steps)
    noisy = ph > 0
    # Noise is drawn for every frame, and the previous frame is still the one the loop saw.
    np.testing.assert_array_equal(lc[1:, :, 1], lc[:-1, :, 0])
    assert not np.array_equal(lc[1, noisy, 0], lc[0, noisy, 0])


def test_on_policy_shards_are_seeded_and_tied_to_the_policy_weights(tiny_model, tiny_instrument, tmp_path):
    policy = LoopPolicy.of_model(tiny_model, steps=5, gain_range=(0.4, 0.9))
    assert policy.weights_sha256 == load_card(tiny_model).file_sha256(WEIGHTS)
    spec = DatasetSpec(tiny_config(), DataRecipe.randomised(bandwidth_wavelengths=2), seed=2, shard_size=20,
                       num_shards=2, policy=policy)
    made = generate(tmp_path / "d", spec)
    assert made["shards_made"] == 2
    again = generate_shard(spec, 1)
    np.testing.assert_array_equal(load_arrays(tmp_path / "d", [1])["log_contrast"], again["log_contrast"])
    assert read_spec(tmp_path / "d").policy == policy
    assert json.loads((tmp_path / "d" / "dataset.json").read_text())["policy"]["steps"] == 5
    other = DatasetSpec(tiny_config(), spec.recipe, seed=2, shard_size=20, num_shards=2,
                        policy=policy.model_copy(update={"steps": 4}))
    with pytest.raises(ValueError, match="different policy"):
        generate(tmp_path / "d", other)
    with pytest.raises(ValueError, match="not a multiple of the 3 steps"):
        DatasetSpec(tiny_config(), spec.recipe, 2, 20, 2, LoopPolicy.of_model(tiny_model, steps=3))
    # the identity that counts a dataset's generation once: the data's, not where the policy's model lay
    moved = DatasetSpec(tiny_config(), spec.recipe, 2, 20, 2, policy.model_copy(update={"model": "elsewhere"}))
    assert moved.identity() == spec.identity()
    for changed in (DatasetSpec(tiny_config(), spec.recipe, 3, 20, 2, policy),
                    DatasetSpec(tiny_config(), spec.recipe, 2, 20, 2, policy.model_copy(update={"weights_sha256": "0" * 64}))):
        assert changed.identity() != spec.identity()
    stale = policy.model_copy(update={"weights_sha256": "0" * 64})
    with pytest.raises(ModelDirectoryError, match="not the model this dataset was made with"):
        stale.load(tiny_instrument)
    with pytest.raises(ValueError, match="gain_range"):
        LoopPolicy.of_model(tiny_model, gain_range=(0.0, 0.5))


def test_the_policy_function_is_the_estimators_estimate(tiny_model, tiny_instrument):
    """The loops that make the data run the model as the TD estimator does (torch, not ONNX)."""
    from lowfc.learning.model_dir import load_td_estimator

    policy = LoopPolicy.of_model(tiny_model).load(tiny_instrument)
    rng = np.random.default_rng(8)
    e0 = np.stack([tiny_instrument.random_aberration(0.4, rng) for _ in range(3)])
    change = np.stack([tiny_instrument.random_aberration(0.1, rng) for _ in range(3)])
    prev = torch.as_tensor(tiny_instrument.images(e0, include_extra=False))
    cur = torch.as_tensor(tiny_instrument.images(e0 + change, include_extra=False))
    got = policy(cur, prev, change)
    est = load_td_estimator(tiny_model, tiny_instrument)
    for t in range(3):
        want = est.estimate(cur[t].numpy().astype(np.float64), prev[t].numpy().astype(np.float64), change[t])
        np.testing.assert_allclose(got[t], want.coefficients_rad, atol=1e-4)


def test_fine_tuning_starts_from_the_model_and_adds_its_cost(tiny_model, tmp_path):
    from lowfc.learning.workflow import train_model

    data = tmp_path / "loops"
    spec = DatasetSpec(tiny_config(), DataRecipe.randomised(bandwidth_wavelengths=2), seed=3, shard_size=40,
                       num_shards=2, policy=LoopPolicy.of_model(tiny_model, steps=4))
    generate(data, spec)
    base_card, base = load_network(tiny_model)
    base_card = base_card.to_dict()
    # A learning rate too small to move the weights: the run starts from the model's weights.
    still = TrainSettings(epochs=1, batch_size=20, learning_rate=1e-12, seed=0)
    card = train_model(data, tmp_path / "tuned", None, still, init_model=tiny_model, command=["lowfc", "..."]).to_dict()
    _, tuned = load_network(tmp_path / "tuned")
    for (name, p), q in zip(base.named_parameters(), tuned.parameters()):
        torch.testing.assert_close(q, p, atol=1e-6, rtol=0, msg=name)
    assert card["init"]["weights_sha256"] == base_card["files"][WEIGHTS]["sha256"]
    assert card["data"]["policy"]["steps"] == 4 and card["network"] == base_card["network"]
    before = base_card["training"]["total_minutes_data_and_training"]
    assert card["init"]["total_minutes_data_and_training"] == before
    this = (card["data"]["generation_seconds"] + card["training"]["seconds"]) / 60
    assert card["training"]["total_minutes_data_and_training"] == pytest.approx(before + this)
    moving = TrainSettings(epochs=1, batch_size=20, learning_rate=3e-3, seed=0)
    train_model(data, tmp_path / "moved", None, moving, init_model=tiny_model, command=["lowfc", "..."])
    _, moved = load_network(tmp_path / "moved")
    assert any(not torch.allclose(p, q) for p, q in zip(base.parameters(), moved.parameters()))
    soft = TrainSettings(epochs=1, batch_size=20, seed=0, soft_floor=1e-4)
    with pytest.raises(ValueError, match="normalises its inputs"):
        train_model(data, tmp_path / "bad", None, soft, init_model=tiny_model)
    assert not (tmp_path / "bad").exists()


def test_cli_on_policy_data_and_fine_tuning(tiny_model, tmp_path):
    """lowfc data generate --policy MODEL -> lowfc train --init MODEL, as the shipped model is made."""
    from tests.test_cli import lowfc

    inst = tmp_path / "tiny.json"
    inst.write_text(tiny_config().model_dump_json())
    data, out = tmp_path / "loops", tmp_path / "models" / "tuned"
    res = lowfc("data", "generate", str(data), "--preset", str(inst), "--recipe", "ideal", "--pairs", "40",
                "--shard-size", "20", "--workers", "1", "--policy", str(tiny_model), "--loop-steps", "5",
                "--loop-gain", "0.5,0.7")
    assert res.returncode == 0, res.stderr
    doc = json.loads((data / "dataset.json").read_text())
    assert doc["policy"]["steps"] == 5 and doc["policy"]["gain_range"] == [0.5, 0.7]
    res = lowfc("train", "--data", str(data), "--out", str(out), "--epochs", "1", "--batch-size", "10",
                "--init", str(tiny_model))
    assert res.returncode == 0, res.stderr
    card = json.loads((out / "card.json").read_text())
    assert card["init"]["name"] == "tiny-vortex" and "--init" in card["command"]
    res = lowfc("data", "generate", str(tmp_path / "x"), "--preset", str(inst), "--pairs", "40", "--shard-size", "20",
                "--policy", str(tiny_model), "--loop-gain", "0.5")
    assert res.returncode == 2 and "--loop-gain is LOW,HIGH" in res.stderr
    res = lowfc("data", "generate", str(tmp_path / "y"), "--preset", str(inst), "--pairs", "40", "--shard-size", "20",
                "--policy", str(tmp_path / "nothing"))
    assert res.returncode == 2 and "no model directory" in res.stderr and "nothing" in res.stderr
    res = lowfc("train", "--data", str(data), "--out", str(out), "--search", "2", "--init", str(tiny_model))
    assert res.returncode == 2 and "takes no --init" in res.stderr
    # a model of another renderer is refused before any pair is made for it
    res = lowfc("train", "--data", str(tmp_path / "exact"), "--out", str(tmp_path / "e"), "--preset", str(inst),
                "--set", "pupil.supersampling=8", "--pairs", "40", "--shard-size", "20", "--workers", "1",
                "--init", str(tiny_model))
    assert res.returncode == 2 and "trained for pupil.supersampling = 4" in res.stderr
    assert not list((tmp_path / "exact").glob("shard-*.npz"))
    res = lowfc("train", "--data", str(data), "--out", str(tmp_path / "z"), "--loop-recipe", "ideal")
    assert res.returncode == 2 and "give --loop-rounds too" in res.stderr and not (tmp_path / "z").exists()
    res = lowfc("train", "--data", str(data), "--out", str(tmp_path / "z"), "--loop-rounds", "1",
                "--loop-recipe", str(tmp_path / "no-such-recipe.json"))
    assert res.returncode == 2 and "no-such-recipe.json' is neither" in res.stderr and not (tmp_path / "z").exists()


def test_loop_rounds_chain_the_models_their_data_and_their_cost(tiny_dataset, tmp_path):
    from lowfc.learning.workflow import LoopRounds, round_paths, train_with_loop_rounds

    out = tmp_path / "models" / "tiny-rounds"
    settings = TrainSettings(epochs=1, batch_size=50, learning_rate=3e-3, seed=0)
    loop = LoopRounds(rounds=2, pairs=40, epochs=1, steps=4, gain_range=(0.4, 0.8))
    card = train_with_loop_rounds(tiny_dataset, out, None, settings, loop, {"channels": (4, 8), "dense": (32,)},
                                  workers=1, command=["lowfc", "train", "..."]).to_dict()
    assert card == json.loads((out / "card.json").read_text()) and card["loop_rounds"]["rounds"] == 2
    cards = []
    for k in range(3):
        data_k, model_k = round_paths(tiny_dataset, out, k, 2)
        cards.append(load_card(model_k).to_dict())
        if k:
            spec_k = read_spec(data_k)
            assert spec_k.policy.weights_sha256 == cards[k - 1]["files"][WEIGHTS]["sha256"]  # the last model steers
            assert spec_k.num_shards * spec_k.shard_size >= 40 and spec_k.seed == read_spec(tiny_dataset).seed + k
            assert cards[k]["init"]["name"] == cards[k - 1]["name"]
            assert cards[k]["training"]["settings"]["epochs"] == 1
            assert cards[k]["training"]["settings"]["learning_rate"] == loop.learning_rate
            own = (cards[k]["data"]["generation_seconds"] + cards[k]["training"]["seconds"]) / 60
            assert cards[k]["training"]["total_minutes_data_and_training"] == pytest.approx(
                cards[k - 1]["training"]["total_minutes_data_and_training"] + own)
    assert [c["name"] for c in cards] == ["tiny-rounds-r0", "tiny-rounds-r1", "tiny-rounds"]
    made = card["loop_rounds"]["made"]  # the last card tells the whole chain
    assert [m["name"] for m in made] == [c["name"] for c in cards] and made[0]["data"] == str(tiny_dataset)
    assert [m["weights_sha256"] for m in made] == [c["files"][WEIGHTS]["sha256"] for c in cards]
    assert sum(m["generation_minutes"] + m["training_minutes"] for m in made) == pytest.approx(
        card["training"]["total_minutes_data_and_training"])
    assert load_network(out)[1].config == load_network(round_paths(tiny_dataset, out, 0, 2)[1])[1].config
    odd = tmp_path / "models" / "odd"
    with pytest.raises(ValueError, match="not a multiple of the 7 steps"):  # before any training
        train_with_loop_rounds(tiny_dataset, odd, None, settings, LoopRounds(rounds=1, pairs=40, steps=7))
    assert not odd.exists() and not round_paths(tiny_dataset, odd, 0, 1)[1].exists()
    assert "recipe" not in card["loop_rounds"] and read_spec(round_paths(tiny_dataset, out, 1, 2)[0]).recipe == \
        read_spec(tiny_dataset).recipe  # without a loop recipe the rounds run on the first data's instruments
    # averaged: every round's model under DATA/rounds, the model the mean of the last two's weights; the rounds'
    # loops on a recipe of their own (low flux, no ideal loops), the first training's data left as it was
    low_flux = DataRecipe.randomised(bandwidth_wavelengths=2, photons_per_frame=(1e6, 1e7), noise_free_fraction=0.0)
    mean_out = tmp_path / "models" / "tiny-mean"
    card = train_with_loop_rounds(tiny_dataset, mean_out, None, settings,
                                  dataclasses.replace(loop, average=2, recipe=low_flux),
                                  {"channels": (4, 8), "dense": (32,)}, workers=1,
                                  command=["lowfc", "train", "..."]).to_dict()
    r1, r2 = (round_paths(tiny_dataset, mean_out, k, 2, averaged=True)[1] for k in (1, 2))
    for k in (1, 2):
        data_k = round_paths(tiny_dataset, mean_out, k, 2, averaged=True)[0]
        assert read_spec(data_k).recipe == low_flux
        photons = load_arrays(data_k, keys=("photons",))["photons"]
        assert photons.min() >= 1e6 and photons.max() <= 1e7  # every loop noisy, in the recipe's flux range
    assert read_spec(tiny_dataset).recipe != low_flux
    assert DataRecipe.model_validate(card["loop_rounds"]["recipe"]) == low_flux
    assert r2.name == "tiny-mean-r2" and card["name"] == "tiny-mean" and card["loop_rounds"]["average"] == 2
    (_, n1), (_, n2), (_, mean) = (load_network(d) for d in (r1, r2, mean_out))
    for k, v in mean.state_dict().items():
        want = (n1.state_dict()[k] + n2.state_dict()[k]) / 2 if v.is_floating_point() else n2.state_dict()[k]
        torch.testing.assert_close(v, want)
    assert not torch.equal(n1.state_dict()["sign.weight"], n2.state_dict()["sign.weight"])  # two models, one mean
    assert [a["name"] for a in card["averaged"]] == ["tiny-mean-r1", "tiny-mean-r2"] and not card["metrics"]
    assert [m["name"] for m in card["loop_rounds"]["made"]] == ["tiny-mean-r0", "tiny-mean-r1", "tiny-mean-r2"]
    assert card["training"]["total_minutes_data_and_training"] == load_card(r2).training[
        "total_minutes_data_and_training"]
    td = load_td_estimator(mean_out, Instrument(tiny_config(), seed=0))
    frames = np.abs(np.random.default_rng(3).normal(size=(2, 32, 32))) * 1e-4
    got, _ = td.predict(frames[:1], frames[1:], np.full((1, 20), 0.1))
    with torch.no_grad():
        mag, logit = mean(torch.as_tensor(td.norm.inputs(frames[:1], frames[1:])), torch.full((1, 20), 0.1))
    np.testing.assert_allclose(got, (mag * torch.where(logit >= 0, 1.0, -1.0)).numpy(), atol=1e-5)  # its ONNX
    with pytest.raises(ValueError, match="averages 1 to 2 rounds"):
        LoopRounds(rounds=2, average=3)
    with pytest.raises(ValueError, match="gain_range"):
        LoopRounds(rounds=1, gain_range=(0.5, 1.5))
    with pytest.raises(ValueError, match="pairs >= steps"):
        LoopRounds(rounds=1, pairs=5, steps=10)


def test_a_policy_for_another_instrument_is_refused_before_any_shard(tiny_model, tmp_path):
    from lowfc.files import apply_overrides
    from lowfc.learning.workflow import make_dataset

    other = apply_overrides(tiny_config(), ["dm.num_modes=12"])
    spec = DatasetSpec(other, DataRecipe(), seed=0, shard_size=20, num_shards=1,
                       policy=LoopPolicy.of_model(tiny_model, steps=5))
    with pytest.raises(ModelDirectoryError, match="num_modes"):
        make_dataset(tmp_path / "d", spec, workers=1)
    assert not (tmp_path / "d").exists()  # nothing written


def test_a_peak_that_differs_in_its_last_float32_digits_still_fine_tunes(tiny_model, tiny_instrument):
    """The instrument's peak is a float32 sum whose last digits depend on the thread count: a
    fine-tune on data made with other threads keeps the model's normalisation; a real change of
    the input map is still refused."""
    from lowfc.estimators.td_inference import InputNormalisation
    from lowfc.learning.workflow import _initial_network

    card = load_card(tiny_model).to_dict()
    have = InputNormalisation(**card["normalisation"])
    near = dataclasses.replace(have, peak=have.peak * (1 + 3e-7))
    assert _initial_network(tiny_model, tiny_instrument, near)[3] == have
    with pytest.raises(ValueError, match="normalises its inputs"):
        _initial_network(tiny_model, tiny_instrument, dataclasses.replace(have, peak=have.peak * 1.01))


def test_several_datasets_train_together_and_their_data_is_counted(tiny_model, tiny_dataset, tmp_path):
    """The loops of several rounds trained on as one dataset (``lowfc train --data A,B``): the arrays
    are theirs in order, the card lists each and counts the generation of all; another instrument
    or shard size is refused before any training."""
    from lowfc.files import apply_overrides
    from lowfc.learning.workflow import datasets, train_model

    made = []
    for seed, recipe in ((3, DataRecipe.randomised(bandwidth_wavelengths=2)), (4, DataRecipe.mixed(bandwidth_wavelengths=2))):
        d = tmp_path / f"loops{seed}"
        generate(d, DatasetSpec(tiny_config(), recipe, seed=seed, shard_size=40, num_shards=2,
                                policy=LoopPolicy.of_model(tiny_model, steps=4)))
        made.append(d)
    keys = ("log_contrast", "actuation_rad", "target_rad")
    arrays, shards = datasets(made, keys)
    assert shards == [0, 1, 2, 3]
    for k in keys:
        np.testing.assert_array_equal(arrays[k], np.concatenate([load_arrays(d)[k] for d in made]))
    settings = TrainSettings(epochs=1, batch_size=20, learning_rate=1e-3, seed=0)
    card = train_model(made, tmp_path / "both", None, settings, init_model=tiny_model, command=["lowfc", "..."]).to_dict()
    data = card["data"]
    assert data["pairs"] == 160 and [e["directory"] for e in data["datasets"]] == [str(d) for d in made]
    assert [e["seed"] for e in data["datasets"]] == [3, 4] and data["datasets"][1]["recipe"]["ideal_fraction"] == 0.25
    assert data["generation_seconds"] == pytest.approx(sum(e["generation_seconds"] for e in data["datasets"]))
    before = card["init"]["total_minutes_data_and_training"]
    assert card["training"]["total_minutes_data_and_training"] == pytest.approx(
        before + (data["generation_seconds"] + card["training"]["seconds"]) / 60)
    ids = [read_spec(d).identity() for d in made]
    assert [e["identity"] for e in data["datasets"]] == ids and card["training"]["datasets_counted"][-2:] == ids
    assert card["training"]["generation_seconds_counted_before"] == 0
    # trained on again from that model (the aggregate step after rounds whose cards counted their loops):
    # their generation is in the cost once, this run adds its training only
    again = train_model(made[::-1], tmp_path / "again", None, settings, init_model=tmp_path / "both").to_dict()
    assert again["training"]["datasets_counted"] == card["training"]["datasets_counted"]
    assert again["init"]["name"] == "both" and again["init"]["init"] == card["init"]  # the chain, whole
    assert again["training"]["generation_seconds_counted_before"] == pytest.approx(data["generation_seconds"])
    assert again["training"]["total_minutes_data_and_training"] == pytest.approx(
        card["training"]["total_minutes_data_and_training"] + again["training"]["seconds"] / 60)
    with pytest.raises(ValueError, match="shard size"):
        datasets([made[0], tiny_dataset], keys)
    with pytest.raises(ValueError, match="given twice"):
        datasets([made[0], made[1], made[0]], keys)
    other = tmp_path / "other"
    generate(other, DatasetSpec(apply_overrides(tiny_config(), ["detector.num_px=24"]), DataRecipe(), seed=5,
                                shard_size=40, num_shards=1))
    with pytest.raises(ValueError, match="another instrument"):
        train_model([made[0], other], tmp_path / "bad", None, settings, init_model=tiny_model)
    assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="made first|several datasets"):
        train_model(made, tmp_path / "bad", DatasetSpec(tiny_config(), DataRecipe(), seed=6, shard_size=40,
                                                         num_shards=1), settings)
