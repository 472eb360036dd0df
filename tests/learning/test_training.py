"""Training, checkpoints, model directories, ONNX parity and the TD estimator."""

import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from lowfc.control import IntegratorController
from lowfc.estimators import FrameError
from lowfc.estimators.tokyo_drift import TokyoDrift
from lowfc.learning.dataset import load_arrays, read_spec
from lowfc.estimators.card import ModelCard
from lowfc.files import apply_overrides
from lowfc.learning.model_dir import (ModelDirectoryError, check_matches, list_models, load_network,
                                        load_td_estimator, quantize_dense_int8, read_model, trained_instrument)
from lowfc.learning.network import NetworkConfig, TokyoDriftNet
from lowfc.learning.train import TrainSettings, PairData, evaluate_loss, train, training_step, training_threads
from lowfc.learning.workflow import load_recipe
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import GeometryConfig

from .conftest import tiny_config, tiny_net_config, tiny_norm

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "nirc2-vortex-20"


def _data(tiny_dataset):
    spec = read_spec(tiny_dataset)
    return load_arrays(tiny_dataset), [spec.shard_size] * spec.num_shards, spec


def test_a_tiny_seeded_run_lowers_both_losses(tiny_dataset, tiny_instrument):
    arrays, sizes, spec = _data(tiny_dataset)
    norm = tiny_norm(tiny_instrument, spec.recipe)
    settings = TrainSettings(epochs=6, batch_size=50, learning_rate=3e-3, seed=1, patience=10)
    torch.manual_seed(settings.seed)
    before = evaluate_loss(TokyoDriftNet(tiny_net_config(tiny_instrument)), PairData(arrays, norm), np.arange(400), settings)
    res = train(arrays, sizes, tiny_net_config(tiny_instrument), norm, settings)
    after = evaluate_loss(res.network, PairData(arrays, norm), np.arange(400), settings)  # the training shards
    assert after["val_mae_rad"] < 0.8 * before["val_mae_rad"]
    assert after["val_bce"] < before["val_bce"] - 0.01
    assert len(res.history) == 6 and {"val_loss", "val_sign_accuracy", "train_mae_rad"} <= set(res.history[0])


def test_checkpoints_resume_to_the_same_weights(tiny_dataset, tiny_instrument, tmp_path):
    arrays, sizes, spec = _data(tiny_dataset)
    norm, cfg = tiny_norm(tiny_instrument, spec.recipe), tiny_net_config(tiny_instrument)
    full = TrainSettings(epochs=3, batch_size=100, seed=2, patience=10)
    straight = train(arrays, sizes, cfg, norm, full)
    first = train(arrays, sizes, cfg, norm, TrainSettings(epochs=3, batch_size=100, seed=2, patience=10,
                                                          max_minutes=0.0), tmp_path / "ck")
    assert len(first.history) == 1  # the time budget stopped it after one epoch, checkpoint written
    assert first.stopped.startswith("time budget")
    last = train(arrays, sizes, cfg, norm, TrainSettings(epochs=1, batch_size=100, seed=2, max_minutes=0.0))
    assert last.stopped == "epochs"  # the budget ran out with the last epoch: every epoch ran
    assert (tmp_path / "ck" / "checkpoint.safetensors").exists() and not (tmp_path / "ck" / "checkpoint.json").exists()
    resumed = train(arrays, sizes, cfg, norm, full, tmp_path / "ck", resume=True)
    assert [h["epoch"] for h in resumed.history] == [0, 1, 2]
    for a, b in zip(resumed.history, straight.history):  # every epoch as in the uninterrupted run
        assert a["val_loss"] == pytest.approx(b["val_loss"], rel=1e-4)
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-4)
    for k, v in straight.network.state_dict().items():
        torch.testing.assert_close(resumed.network.state_dict()[k], v, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="another run: its settings"):
        train(arrays, sizes, cfg, norm, TrainSettings(epochs=5, batch_size=100, seed=2), tmp_path / "ck", resume=True)


def test_model_directory_card_and_onnx_parity(tiny_model, tiny_instrument):
    card, net = load_network(tiny_model)
    assert card.preset == "keck-nirc2-lp-vortex" and card.frame_shape == (32, 32) and card.schema_version == 2
    assert card.modes.model_dump() == {"basis": "zernike-noll", "first_noll": 2, "num_modes": 20, "units": "rad"}
    assert card.data["recipe"]["higher_order_rms_rad"] == [0.0, 0.3] and card.data["pairs"] == 600
    assert card.training["hardware"]["gpu"] is False and card.command.startswith("lowfc train")
    assert list_models(tiny_model.parent)[0]["name"] == "tiny-vortex"
    td = load_td_estimator(tiny_model, tiny_instrument)
    rng = np.random.default_rng(0)
    frames = np.abs(rng.normal(size=(5, 32, 32))) * 1e-4
    prev = np.abs(rng.normal(size=(5, 32, 32))) * 1e-4
    act = rng.normal(size=(5, 20)) * 0.3
    coeffs, _ = td.predict(frames, prev, act)
    x = torch.as_tensor(np.stack([td.norm.frames(frames), td.norm.frames(prev)], axis=1))
    with torch.no_grad():
        mag, logit = net(x, torch.as_tensor(act, dtype=torch.float32))
    want = mag.numpy() * np.where(logit.numpy() >= 0, 1, -1)
    np.testing.assert_allclose(coeffs, want, atol=1e-5)


def test_first_step_asks_for_a_probe_and_the_controller_applies_it(tiny_model, tiny_instrument):
    td = load_td_estimator(tiny_model, tiny_instrument)
    frame = tiny_instrument.image() + 1e-6
    est = td.estimate(frame)
    assert not est.sign_resolved and np.allclose(est.coefficients_rad, 0)
    assert np.linalg.norm(est.probe_rad) == pytest.approx(0.1)
    ctl = IntegratorController(tiny_instrument.dm, gain=0.6)
    step = ctl.update(est)
    np.testing.assert_allclose(step.command_rad, est.probe_rad)
    second = td.estimate(frame, frame, step.command_rad)
    assert second.sign_resolved and second.coefficients_rad.shape == (20,) and 0 <= second.quality <= 1
    assert second.probe_rad is None
    still = td.estimate(frame, frame, np.zeros(20))  # the DM did not move: no diversity, probe again
    assert not still.sign_resolved and still.probe_rad is not None


def test_mismatched_models_are_refused_naming_the_field(tiny_model, tiny_instrument):
    card, _ = read_model(tiny_model)
    other = Instrument(tiny_config().model_copy(update={"name": "subaru-vampires-vvc"}))
    with pytest.raises(ModelDirectoryError, match="preset"):
        check_matches(card, other)
    doc = card.to_dict()
    for field, value in (("frame_shape", [64, 64]), ("modes", {"num_modes": 12, "first_noll": 2})):
        with pytest.raises(ModelDirectoryError, match=field if field == "frame_shape" else "num_modes"):
            check_matches(ModelCard.from_dict({**doc, field: value}), tiny_instrument)
    other_band = {**doc["instrument"], "band": {**doc["instrument"]["band"], "name": "K"}}
    with pytest.raises(ModelDirectoryError, match="band.name"):
        check_matches(ModelCard.from_dict({**doc, "instrument": other_band}), tiny_instrument)
    turned = {**doc["instrument"], "geometry": {"camera_rotation_deg": 90.0}}
    with pytest.raises(ModelDirectoryError, match="camera geometry"):  # frames of a turned camera
        check_matches(ModelCard.from_dict({**doc, "instrument": turned}), tiny_instrument)
    sampled = apply_overrides(tiny_config(), ["pupil.rendering=sampled"])
    with pytest.raises(ModelDirectoryError, match="pupil.rendering"):  # point samples: other frames
        check_matches(card, Instrument(sampled))
    # a card from before detector.binning_model (its binned frames sampled at the read-out pixel's centre) is
    # refused on frames that sum the native pixels
    before = {**doc["instrument"], "pupil": {**doc["instrument"]["pupil"], "rendering": "sampled"},
              "detector": {k: v for k, v in doc["instrument"]["detector"].items() if k != "binning_model"}}
    with pytest.raises(ModelDirectoryError, match="detector.binning_model"):
        check_matches(ModelCard.from_dict({**doc, "instrument": before}), Instrument(sampled))
    check_matches(card, tiny_instrument)  # and the right one passes
    # the DM's rotation and scale are the loop's (its G), not the frames': a model runs with them
    dm_only = tiny_config().model_copy(update={"geometry": GeometryConfig(dm_rotation_deg=6.0, dm_actuation_scale=1.3)})
    check_matches(card, Instrument(dm_only))


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_corrupted_model_directories_are_refused(tiny_model, tiny_instrument, tmp_path):
    bad = _copy(tiny_model, tmp_path / "flipped")
    blob = bytearray((bad / "weights.safetensors").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (bad / "weights.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ModelDirectoryError, match="sha256"):  # though its graph is in the cache
        load_td_estimator(bad, tiny_instrument)
    gone = _copy(tiny_model, tmp_path / "gone")
    (gone / "weights.safetensors").unlink()
    with pytest.raises(ModelDirectoryError, match="weights.safetensors is missing"):
        load_network(gone)
    junk = _copy(tiny_model, tmp_path / "junk")
    (junk / "card.json").write_text("{nope")
    with pytest.raises(ModelDirectoryError, match="not valid JSON"):
        load_td_estimator(junk, tiny_instrument)
    old = _copy(tiny_model, tmp_path / "old")
    card = json.loads((old / "card.json").read_text())
    card["format"] = "something-else/0"
    (old / "card.json").write_text(json.dumps(card))
    with pytest.raises(ModelDirectoryError, match="format"):
        load_td_estimator(old, tiny_instrument)
    with pytest.raises(ValueError, match="ONNX graph"):
        TokyoDrift(read_model(tiny_model)[0], b"not an onnx graph")


def test_cli_data_train_and_the_td_campaign(tmp_path):
    """lowfc data generate -> lowfc train -> lowfc evaluate td, as a scientist would run them."""
    from tests.test_cli import lowfc

    inst = tmp_path / "tiny.json"
    inst.write_text(tiny_config().model_dump_json())
    data, model, out = tmp_path / "data", tmp_path / "models" / "tiny", tmp_path / "ev"
    res = lowfc("data", "generate", str(data), "--preset", str(inst), "--recipe", "ideal", "--pairs", "120",
                "--shard-size", "60", "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert "2 shard(s) made" in res.stdout and (data / "shard-00001.npz").exists()
    res = lowfc("train", "--data", str(data), "--out", str(model), "--epochs", "1", "--batch-size", "30",
                "--channels", "4,8", "--dense", "16")
    assert res.returncode == 0, res.stderr
    card = json.loads((model / "card.json").read_text())
    assert card["network"]["channels"] == [4, 8] and card["command"].startswith("lowfc train --data")
    res = lowfc("evaluate", "td", "--model", str(model), "--trials", "8", "--iterations", "2", "--set", "pupil_px=64",
                "--set", "detector.num_px=32", "--algorithm", "td", "--out", str(out))
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "td.json").read_text())
    assert doc["header"]["gain"] == 0.6 and doc["header"]["iterations"] == 2
    assert sum(r["trials"] for r in doc["rows"]) == 8 and all(r["algorithm"] == "td" for r in doc["rows"])
    assert (out / "td.png").exists()
    res = lowfc("evaluate", "td-robust", "--model", str(model), "--trials", "4", "--iterations", "1", "--set",
                "pupil_px=64", "--set", "detector.num_px=32", "--lyot-shift", "0.02", "--record", "--out", str(out))
    assert res.returncode == 0, res.stderr
    metrics = json.loads((model / "card.json").read_text())["metrics"]
    assert [r["x"] for r in metrics["td-robust-lyot0.02"]] == [r["x"] for r in
                                                              json.loads((out / "td-robust-lyot0.02.json").read_text())["rows"]]
    assert json.loads((out / "td-robust-lyot0.02.json").read_text())["header"]["lyot_shift_fraction_of_d"] == 0.02
    # With no --set the campaign runs the instrument the model was trained for (its card's), and the
    # static higher orders are the 24 Noll modes after the corrected ones.
    res = lowfc("evaluate", "td-robust", "--model", str(model), "--trials", "3", "--iterations", "1",
                "--higher-order", "0.1", "--out", str(out))
    assert res.returncode == 0, res.stderr
    head = json.loads((out / "td-robust-ho0.1.json").read_text())["header"]
    assert head["higher_order_noll"] == [22, 45] and head["higher_order_rms_rad"] == 0.1
    res = lowfc("evaluate", "td", "--model", str(model), "--trials", "3", "--iterations", "1", "--algorithm",
                "2f2f", "--set", "name=some-vortex", "--out", str(out))
    assert res.returncode == 2 and "needs a classical Lyot sibling of 'some-vortex'" in res.stderr
    res = lowfc("evaluate", "td-modes", "--model", str(model), "--trials", "6", "--out", str(out))
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "td-modes.json").read_text())
    assert [r["x"] for r in doc["rows"]] == list(range(2, 22)) * 2 and doc["header"]["rms_levels_rad"] == [0.3, 1.0]
    assert all(-1 <= r["correlation"] <= 1 and 0 <= r["sign_accuracy"] <= 1 and r["trials"] == 6 for r in doc["rows"])
    assert (out / "td-modes.png").exists()
    # the int8 graph: its own files, its precision in the header; the card's metrics stay the float32 graph's
    res = lowfc("evaluate", "td", "--model", str(model), "--trials", "3", "--iterations", "1", "--set", "pupil_px=64",
                "--set", "detector.num_px=32", "--td-precision", "int8", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "td-int8.json").read_text())["header"]["td_precision"] == "int8"
    assert json.loads((out / "td.json").read_text())["header"]["td_precision"] == "fp32"
    # one view: its own files and header; the tiny card lists no symmetries, so the default reads one view too
    res = lowfc("evaluate", "td-modes", "--model", str(model), "--trials", "4", "--td-views", "single", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "td-modes-single.json").read_text())["header"]["td_views"] == "single"
    assert json.loads((out / "td.json").read_text())["header"]["td_views"] == "single"
    for bad, says in ((["--td-precision", "fp16"], "--td-precision must be one of fp32, int8"),
                      (["--td-precision", "int8", "--record"], "run without --td-precision"),
                      (["--td-views", "all"], "--td-views must be one of group, half-turn, single"),
                      (["--td-views", "single", "--record"], "run without --td-views")):
        res = lowfc("evaluate", "td", "--model", str(model), "--trials", "3", *bad, "--out", str(out))
        assert res.returncode == 2 and says in res.stderr
    # frames of another renderer than the model's (which refuses to be loaded on it): the estimator is not told
    res = lowfc("evaluate", "td", "--model", str(model), "--trials", "3", "--iterations", "1", "--render-set",
                "pupil.supersampling=8", "--out", str(out))
    assert res.returncode == 0, res.stderr
    head = json.loads((out / "td-render-pupil.supersampling8.json").read_text())["header"]
    assert head["render_overrides"] == ["pupil.supersampling=8"]
    res = lowfc("evaluate", "td", "--model", str(model), "--trials", "3", "--render-set", "pupil_px=64",
                "--higher-order", "0.1", "--out", str(out))
    assert res.returncode == 2 and "give one or the other" in res.stderr
    res = lowfc("evaluate", "td-modes", "--model", str(model), "--iterations", "3", "--out", str(out))
    assert res.returncode == 2 and "does not take --iterations" in res.stderr
    res = lowfc("evaluate", "2f2f-vs-rms", "--model", str(model), "--out", str(out))
    assert res.returncode == 2 and "does not take --model" in res.stderr
    res = lowfc("train", "--data", str(tmp_path / "nothing"), "--out", str(model))
    assert res.returncode == 2 and "not a dataset directory" in res.stderr


def test_search_runs_tpe_with_hyperband_and_resumes_from_sqlite(tiny_dataset, tmp_path):
    import optuna

    from lowfc.learning.search import run_search

    db = tmp_path / "study.sqlite"
    settings = TrainSettings(epochs=2, batch_size=100, seed=0, patience=5)
    first = run_search(tiny_dataset, None, settings, 2, db)
    assert first["trials"] == 2 and np.isfinite(first["value"]) and "learning_rate" in first["params"]
    assert (first["sampler"], first["pruner"]) == ("TPESampler", "HyperbandPruner")
    again = run_search(tiny_dataset, None, settings, 3, db)  # three in all: one more
    assert again["trials"] == 3
    study = optuna.load_study(study_name="lowfc-td", storage=f"sqlite:///{db}")
    assert all(t.state.is_finished() for t in study.trials)


def test_the_previous_frame_input_is_reused_exactly(tiny_model, tiny_instrument):
    cached, fresh = (load_td_estimator(tiny_model, tiny_instrument) for _ in range(2))
    rng = np.random.default_rng(4)
    f1, f2 = (tiny_instrument.images(rng.normal(0, 0.2, (1, 20)))[0].astype(np.float64) for _ in range(2))
    d = rng.normal(0, 0.1, 20)
    cached.estimate(f1)  # a loop's first frame: remembered
    a = cached.estimate(f2, f1, d)  # f1 comes back as the previous frame: its input is reused
    b = fresh.estimate(f2, f1.copy(), d)
    np.testing.assert_allclose(a.coefficients_rad, b.coefficients_rad, atol=1e-6)
    # The loop's bound ONNX Runtime path gives what the batched one does.
    np.testing.assert_allclose(a.coefficients_rad, fresh.predict(f2[None], f1[None], d[None])[0][0], atol=1e-6)
    with pytest.raises(FrameError, match="DM change"):  # a reused previous frame still needs a good DM change
        cached.estimate(f1, f2, np.full(20, np.nan))
    with pytest.raises(FrameError, match="together"):
        cached.estimate(f1, f2, None)


def test_training_runs_torch_on_the_cores_whatever_the_process_ran_with_and_gives_its_threads_back(
        tiny_dataset, tiny_instrument, tiny_model):
    """OMP_NUM_THREADS=1 (numpy's fastest for the loop and the data workers) leaves torch one thread:
    training takes the machine's cores, shared among the ranks, unless told, and the card says so."""
    arrays, sizes, spec = _data(tiny_dataset)
    cores = len(os.sched_getaffinity(0))
    assert training_threads(TrainSettings()) == cores
    assert training_threads(TrainSettings(), world=2) == max(1, cores // 2)
    assert training_threads(TrainSettings(threads=3)) == 3
    before = torch.get_num_threads()
    seen = []
    try:
        torch.set_num_threads(1)
        res = train(arrays, sizes, tiny_net_config(tiny_instrument), tiny_norm(tiny_instrument, spec.recipe),
                    TrainSettings(epochs=1, batch_size=100, seed=2),
                    epoch_callback=lambda e, row: seen.append(torch.get_num_threads()))
        assert seen == [cores] and res.threads == cores
        assert torch.get_num_threads() == 1  # the process's own again
        res = train(arrays, sizes, tiny_net_config(tiny_instrument), tiny_norm(tiny_instrument, spec.recipe),
                    TrainSettings(epochs=1, batch_size=100, seed=2, threads=1),
                    epoch_callback=lambda e, row: seen.append(torch.get_num_threads()))
        assert seen == [cores, 1] and res.threads == 1
    finally:
        torch.set_num_threads(before)
    card = json.loads((tiny_model / "card.json").read_text())
    assert card["training"]["hardware"]["torch_threads"] == cores


def test_bf16_training_runs_the_forward_in_bfloat16_keeps_float32_weights_and_lowers_both_losses(
        tiny_dataset, tiny_instrument, tmp_path):
    """--precision bf16: the conv and dense layers compute in bfloat16 under autocast, the weights, the
    optimiser and the loss stay float32, and the run learns as a float32 one does; its checkpoint is
    another run's for a float32 resume."""
    arrays, sizes, spec = _data(tiny_dataset)
    norm, cfg = tiny_norm(tiny_instrument, spec.recipe), tiny_net_config(tiny_instrument)
    seen = {}
    for precision in ("fp32", "bf16"):
        net = TokyoDriftNet(cfg)
        net.features[0].register_forward_hook(lambda m, i, o, p=precision: seen.update({p: o.dtype}) and None)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        f, a, t = PairData(arrays, norm).batch(torch.arange(8))
        loss, _, _ = training_step(net.to(memory_format=torch.channels_last), opt, f, a, t,
                                   TrainSettings(precision=precision))
        assert loss.dtype == torch.float32 and all(w.dtype == torch.float32 for w in net.parameters())
    assert seen == {"fp32": torch.float32, "bf16": torch.bfloat16}

    settings = TrainSettings(epochs=6, batch_size=50, learning_rate=3e-3, seed=1, patience=10, precision="bf16")
    torch.manual_seed(settings.seed)
    before = evaluate_loss(TokyoDriftNet(cfg), PairData(arrays, norm), np.arange(400), settings)
    res = train(arrays, sizes, cfg, norm, settings, tmp_path / "ck")
    after = evaluate_loss(res.network, PairData(arrays, norm), np.arange(400), settings)
    assert after["val_mae_rad"] < 0.8 * before["val_mae_rad"] and after["val_bce"] < before["val_bce"] - 0.01
    assert all(v.dtype == torch.float32 for v in res.network.state_dict().values() if v.is_floating_point())
    with pytest.raises(ValueError, match="another run: its settings"):
        train(arrays, sizes, cfg, norm, dataclasses.replace(settings, precision="fp32"), tmp_path / "ck", resume=True)


def test_bad_training_settings_are_refused_naming_the_field():
    for fields, word in (({"epochs": 0}, "epochs"), ({"batch_size": 0}, "batch_size"), ({"learning_rate": 0}, "learning_rate"),
                         ({"threads": 0}, "threads"), ({"precision": "fp16"}, "precision")):
        with pytest.raises(ValueError, match=word):
            TrainSettings(**fields)


def test_the_soft_floor_squeezes_dark_pixel_noise_and_maps_stored_data_as_frames():
    from lowfc.estimators.td_inference import InputNormalisation

    peak = 0.02
    hard, soft = InputNormalisation(peak=peak), InputNormalisation(peak=peak, soft_floor=1e-4)
    rng = np.random.default_rng(3)
    # a dark pixel at 1e-6 of the peak, read noise of 2e-4 of the peak: half the draws negative
    contrast = np.concatenate([1e-6 + 2e-4 * rng.normal(size=4000), np.geomspace(1e-3, 1, 50)])
    power = (contrast * peak).reshape(1, -1).astype(np.float32)
    for norm in (hard, soft):  # the loop's path (frames) and the training path (stored log) agree
        stored = norm.log_contrast(power).astype(np.float16)
        np.testing.assert_allclose(norm.frames_from_log(torch.as_tensor(stored).float()).numpy(), norm.frames(power),
                                   atol=2e-3)
        np.testing.assert_allclose(norm.frames_from_log(stored.astype(np.float64)), norm.frames(power), atol=2e-3)
    noise_hard, noise_soft = hard.frames(power)[0, :4000].std(), soft.frames(power)[0, :4000].std()
    assert noise_soft < 0.3 * noise_hard
    bright_hard, bright_soft = hard.frames(power)[0, 4000:], soft.frames(power)[0, 4000:]
    assert np.all(np.diff(bright_soft) > 0) and bright_soft[-1] == pytest.approx(1.0, abs=1e-3)  # contrast 1 still maps to 1
    assert hard.frames(power).min() == pytest.approx(-1.0, abs=1e-5) == soft.frames(power).min()  # the floor still -1
    assert np.all(np.diff(bright_hard) > 0)
    assert InputNormalisation(peak=peak, soft_floor=0.0) == InputNormalisation(peak=peak)  # the old models' map
    with pytest.raises(ValueError, match="soft_floor"):
        InputNormalisation(peak=peak, soft_floor=-1e-5)
    with pytest.raises(ValueError, match="soft_floor"):
        TrainSettings(soft_floor=-1.0)


def test_training_batches_carry_the_soft_floor_and_leave_the_arrays_alone(tiny_dataset, tiny_instrument):
    arrays, _, spec = _data(tiny_dataset)
    stored = arrays["log_contrast"].copy()
    norm = tiny_norm(tiny_instrument, spec.recipe)
    soft = type(norm)(peak=norm.peak, log_floor=norm.log_floor, soft_floor=1e-4)
    frames, _, _ = PairData(arrays, soft).batch(torch.arange(10))
    want = soft.frames_from_log(torch.as_tensor(stored[:10]).float())
    torch.testing.assert_close(frames, want, atol=2e-3, rtol=0)
    np.testing.assert_array_equal(arrays["log_contrast"], stored)
    assert not torch.allclose(frames, PairData(arrays, norm).batch(torch.arange(10))[0], atol=1e-2)


def test_stored_frames_map_in_one_pass_to_the_bit_and_in_place_on_request(tiny_dataset, tiny_instrument):
    arrays, _, spec = _data(tiny_dataset)
    stored = arrays["log_contrast"].copy()
    norm = tiny_norm(tiny_instrument, spec.recipe)
    log = torch.as_tensor(stored)
    for kw in ({"soft_floor": 1e-4, "difference_scale": 3e-4}, {"soft_floor": 1e-4}, {"difference_scale": 3e-4}, {}):
        n = type(norm)(peak=norm.peak, log_floor=norm.log_floor, **kw)
        frames, difference = n.from_stored(log)
        assert torch.equal(frames, n.soft_log(log.float()))  # the two-pass map of the models before, to the bit
        if n.channels == 3:
            assert torch.equal(difference, n.difference_from_log(log))
        else:
            assert difference is None
        copied = PairData(arrays, n)
        np.testing.assert_array_equal(arrays["log_contrast"], stored)  # a copy: the arrays are left alone
        own = {k: v.copy() for k, v in arrays.items()}
        mine = PairData(own, n, in_place=True)
        idx = torch.arange(0, len(copied), 7)
        for a, b in zip(copied.batch(idx), mine.batch(idx)):
            assert torch.equal(a, b)
        assert mine.frames.data_ptr() == torch.from_numpy(own["log_contrast"]).data_ptr()  # no second copy
        if n.soft_floor > 0:
            assert not np.array_equal(own["log_contrast"], stored)  # the caller's frames now hold the soft log


def test_a_difference_channel_model_trains_and_its_loop_path_matches_the_batch_and_torch(tiny_dataset,
                                                                                         tiny_instrument, tmp_path):
    from lowfc.learning.workflow import train_model

    from .conftest import TINY_NET

    settings = TrainSettings(epochs=1, batch_size=50, seed=0, soft_floor=1e-4, difference_scale=1e-4)
    card = train_model(tiny_dataset, tmp_path / "tiny-diff", None, settings, TINY_NET, command=["lowfc", "train"])
    assert card.normalisation.difference_scale == 1e-4 and card.network["in_channels"] == 3
    assert "2 their difference" in card.inputs["frames"]
    card, net = load_network(tmp_path / "tiny-diff")
    td = load_td_estimator(tmp_path / "tiny-diff", tiny_instrument)
    rng = np.random.default_rng(1)
    states = rng.normal(size=(3, 20)) * 0.3
    powers = tiny_instrument.images(states)
    x = td.norm.inputs(powers[1:2], powers[0:1])
    assert x.shape == (1, 3, 32, 32)
    diff = (powers[1] - powers[0]) / td.norm.peak  # the floor is far below these pixels' differences
    bright = np.abs(diff) > 1e-2
    np.testing.assert_allclose(x[0, 2][bright], np.arcsinh(diff[bright] / 1e-4) / np.arcsinh(1e4), rtol=1e-3)
    # the stored data's path (float16 log contrast) gives the loop's input
    stored = np.stack([td.norm.log_contrast(powers[1:2]), td.norm.log_contrast(powers[0:1])], axis=1)
    from_data = PairData({"log_contrast": stored.astype(np.float16), "actuation_rad": np.zeros((1, 20)),
                       "target_rad": np.zeros((1, 20))}, td.norm).batch(torch.arange(1))[0]
    np.testing.assert_allclose(from_data.numpy()[:, :2], x[:, :2], atol=3e-3)
    # float16 logs hold a contrast to about 0.3 %: where the difference is small against the pixel
    # (a bright pixel), the stored data's difference carries that; about photon noise at 1e8 photons
    np.testing.assert_allclose(from_data.numpy()[:, 2], x[:, 2], atol=0.03)
    # the loop path (buffers; the previous frame reused when it is the array given last) = batch = torch
    p0, p1, p2 = powers  # the same objects each call, as a loop hands them on
    change = states[1] - states[0]
    td.estimate(p0)
    loop = td.estimate(p1, p0, change).coefficients_rad
    batch, _ = td.predict(powers[1:2], powers[0:1], change[None])
    np.testing.assert_allclose(loop, batch[0], atol=1e-5)
    assert td._last[0] is p1
    reused = td.estimate(p2, p1, states[2] - states[1]).coefficients_rad
    fresh, _ = td.predict(powers[2:3], powers[1:2], (states[2] - states[1])[None])
    np.testing.assert_allclose(reused, fresh[0], atol=1e-5)
    with torch.no_grad():
        mag, logit = net(torch.as_tensor(x), torch.as_tensor(change[None], dtype=torch.float32))
    np.testing.assert_allclose(batch[0], (mag * torch.where(logit >= 0, 1.0, -1.0)).numpy()[0], atol=1e-5)


def test_a_normalisation_and_a_network_that_disagree_on_the_channels_are_refused(tiny_model, tiny_instrument,
                                                                                   tiny_dataset, tmp_path):
    shutil.copytree(tiny_model, tmp_path / "m")
    card = json.loads((tmp_path / "m" / "card.json").read_text())
    card["normalisation"]["difference_scale"] = 1e-4  # three channels; the graph takes two
    (tmp_path / "m" / "card.json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match="input 'frames' is .* the card says .*3, 32, 32"):
        load_td_estimator(tmp_path / "m", tiny_instrument)
    arrays, sizes, spec = _data(tiny_dataset)
    norm = tiny_norm(tiny_instrument, spec.recipe)
    diff = type(norm)(peak=norm.peak, log_floor=norm.log_floor, difference_scale=1e-4)
    with pytest.raises(ValueError, match="3 input channels, the normalisation makes 2"):
        train(arrays, sizes, NetworkConfig(**{**tiny_net_config(tiny_instrument).__dict__, "in_channels": 3}), norm,
              TrainSettings(epochs=1))
    with pytest.raises(ValueError, match="2 input channels, the normalisation makes 3"):
        train(arrays, sizes, tiny_net_config(tiny_instrument), diff, TrainSettings(epochs=1))


def test_the_trained_instrument_is_the_cards_or_its_preset():
    from lowfc.learning.model_dir import trained_instrument
    from lowfc.optics.presets import get_preset

    from lowfc.estimators.card import ModelCard

    def card(**fields):  # the fields it reads; the rest of a card does not matter here
        return ModelCard.model_construct(**fields)

    assert trained_instrument(card(name="new", instrument=tiny_config().model_dump(mode="json"))) == tiny_config()
    assert trained_instrument(card(name="old", preset="keck-nirc2-lp-vortex")) == get_preset("keck-nirc2-lp-vortex")
    with pytest.raises(ModelDirectoryError, match="records no instrument, and its preset is not known"):
        trained_instrument(card(name="old", preset="nowhere"))
    with pytest.raises(ModelDirectoryError, match="instrument is not valid"):
        trained_instrument(card(name="bad", instrument={"pupil_px": "many"}))
    # a card written before pupil.rendering: its frames were point-sampled, not the exact areas of the default now
    before = tiny_config().model_dump(mode="json")
    del before["pupil"]["rendering"], before["detector"]["binning_model"]
    older = trained_instrument(card(name="older", instrument=before))
    assert older.pupil.rendering == "sampled" and older.detector.binning_model == "centre"  # a binned camera


def _shipped_pairs(seed=5):
    """40 pairs of the shipped model's instrument, 8 at each of 0.05-2 rad (the bench's pairs,
    ``bench.estimators._pairs``), the DM change 0.6 of the error's rms."""
    from lowfc.bench.estimators import _pairs

    inst = Instrument(trained_instrument(read_model(SHIPPED)[0]), seed=seed)
    pairs = [p for k, rms in enumerate(np.geomspace(0.05, 2.0, 5)) for p in _pairs(inst, seed + k, rms, 0.6 * rms)]
    return (inst, *(np.array(x) for x in zip(*pairs)))


def test_the_int8_graph_quantises_the_dense_layers_and_estimates_as_the_float32_one():
    import onnx

    _, onnx_bytes = read_model(SHIPPED)
    ops = lambda b: {n.op_type for n in onnx.load_from_string(b).graph.node}  # noqa: E731
    q = quantize_dense_int8(onnx_bytes)
    assert "Gemm" in ops(onnx_bytes) and "Gemm" not in ops(q) and "Conv" in ops(q)  # the dense layers only
    int8_weights = [t for t in onnx.load_from_string(q).graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert sum(np.prod(t.dims) for t in int8_weights) > 1_000_000  # the dense weights: 2068 x 512 + 512 x 512 + heads
    inst, frames, previous, changes = _shipped_pairs()
    fp32, int8 = load_td_estimator(SHIPPED, inst), load_td_estimator(SHIPPED, inst, precision="int8")
    assert (fp32.precision, int8.precision) == ("fp32", "int8")
    c32 = fp32.predict(frames, previous, changes)[0]
    c8 = np.array([int8.estimate(*x).coefficients_rad for x in zip(frames, previous, changes)])  # the loop's batch 1
    dev = np.abs(c8 - c32)
    assert np.median(dev) < 5e-3  # about 1e-3 rad
    # it grows with the estimate (about 1 % of it, median): 9 in 10 within 10 % of |c| + 0.05 rad
    assert np.percentile(dev / (np.abs(c32) + 0.05), 90) < 0.1
    assert np.mean(np.sign(c8) != np.sign(c32)) < 0.05  # a sign whose logit is near zero flips now and then
    assert int8.estimate(frames[0], previous[0], changes[0]).info["precision"] == "int8"
    # the activations are quantised per call: the batch path runs one pair a call, as the loop does
    np.testing.assert_allclose(int8.predict(frames, previous, changes)[0], c8, atol=1e-5)


def test_an_unknown_precision_is_refused(tiny_model, tiny_instrument, tmp_path):
    with pytest.raises(ValueError, match="precision must be one of fp32, int8, got 'fp16'"):
        load_td_estimator(tiny_model, tiny_instrument, precision="fp16")
    card, onnx_bytes = read_model(tiny_model)
    with pytest.raises(ValueError, match="precision must be one of"):
        TokyoDrift(card, onnx_bytes, precision="bf16")
    with pytest.raises(ModelDirectoryError, match="cannot be quantised to int8"):
        load_td_estimator(_broken_onnx_copy(tiny_model, tmp_path), tiny_instrument, precision="int8")


def _broken_onnx_copy(model, tmp_path):
    """A copy whose model.onnx is not a graph, its card's hash updated (so that it gets past the check)."""
    d = _copy(model, tmp_path / "not-a-graph")
    (d / "model.onnx").write_bytes(b"not an onnx graph")
    card = json.loads((d / "card.json").read_text())
    card["files"]["model.onnx"] = {"sha256": hashlib.sha256(b"not an onnx graph").hexdigest(), "bytes": 17}
    (d / "card.json").write_text(json.dumps(card))
    return d


def _chain_to(card, name: str) -> tuple[list[dict], dict]:
    """(the models of a card's init chain down to the one called ``name``, oldest first; that one).
    An averaged model stands in the chain with its last member's command and init."""
    node, chain = card.init, []
    while node["name"] != name:
        chain.append(node)
        node = node["init"]
    return chain[::-1], node


def _run_recipe_logging_its_commands(script: str, tmp_path, python: bool = False, **variables) -> list[str]:
    """Run models/recipes/SCRIPT from nothing in tmp_path (it runs from its tree's root) with a lowfc (and with
    ``python``, a python run as ``python -c CODE A B``) that only writes down its arguments, ``variables`` (the
    script's, e.g. OUT) in its environment; returns those lines."""
    import stat
    import subprocess

    recipes = tmp_path / "models" / "recipes"
    recipes.mkdir(parents=True)
    shutil.copy(SHIPPED.parent / "recipes" / script, recipes)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fakes = [("lowfc", 'lowfc "$@"')] + ([("python", 'python "$3" "$4"')] if python else [])
    for exe, logged in fakes:
        (bin_dir / exe).write_text(f'#!/bin/sh\necho {logged} >> "$LOWFC_LOG"\n')
        (bin_dir / exe).chmod((bin_dir / exe).stat().st_mode | stat.S_IEXEC)
    log = tmp_path / "commands.log"
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "LOWFC_LOG": str(log), **variables}
    subprocess.run(["bash", str(recipes / script)], check=True, env=env, cwd=tmp_path)
    return log.read_text().splitlines()


def test_the_shipped_recipe_runs_the_commands_its_card_records(tmp_path):
    """models/recipes/nirc2-vortex-20.sh, run from nothing with a lowfc (and a python) that only write down
    their arguments, issues the first training's command, each low-flux round's data and training, the mean of
    those rounds and the last step: the commands and the data its card records. The last step wrote the model
    where its card says (--out), from which it was copied into models/: the script runs with that OUT."""
    card = read_model(SHIPPED)[0]
    out = card.command.split(" --out ")[1].split()[0]
    log = _run_recipe_logging_its_commands("nirc2-vortex-20.sh", tmp_path, python=True, OUT=out)
    rounds, first = _chain_to(card, "nirc2-vortex-20-mean")
    low = card.data["datasets"][5:]
    expected = [first["command"]]
    for d, r in zip(low, rounds, strict=True):
        expected += [f"lowfc data generate {d['directory']} --preset keck-nirc2-lp-vortex --recipe "
                     f"models/recipes/nirc2-low-flux.json --pairs {d['pairs']} --policy {d['policy']['model']} "
                     f"--seed {d['seed']}", r["command"]]
    expected += [f"python {Path(low[0]['directory']).parent} {len(low)}", card.command]
    assert log == expected


def test_the_shipped_model_verifies_fits_its_instrument_and_carries_its_campaigns():
    """The one shipped directory (card and weights: its graph exported into the cache): hashes verified, its
    card's instrument built and matched, the six campaigns recorded, and its cost said."""
    directory = SHIPPED
    assert sorted(p.name for p in directory.iterdir()) == ["card.json", "weights.safetensors"]
    card, onnx_bytes = read_model(directory)
    assert card.name == directory.name  # what the service lists and loads it by
    check_matches(card, Instrument(trained_instrument(card), seed=0))
    assert set(card.metrics) >= {"td", "td-1e08", "td-robust-ho0.2", "td-robust-1e06", "td-robust-lyot0.02",
                                    "td-robust-bw0.1"}
    minutes = card.training["total_minutes_data_and_training"]
    assert card.files["weights.safetensors"].bytes <= 10e6
    # models/recipes/nirc2-vortex-20.sh
    assert minutes <= 45  # the bar, every step counted
    assert card.training["settings"]["precision"] == "bf16"
    # a first training and the mean of five mixed on-policy rounds; four low-flux rounds from that mean and
    # their mean; that mean fine-tuned on the nine rounds' loops together
    init, sets = card.init, card.data["datasets"]
    rounds, first = _chain_to(card, "nirc2-vortex-20-mean")
    assert init["name"] == "mean" and [a["name"] for a in init["averaged"]] == ["r1", "r2", "r3", "r4"]
    # the chain from the mean: its card is its last round's (that round's command), then rounds 3, 2, 1
    assert rounds[-1] is init and [r["weights_sha256"] for r in rounds[:3]] == \
        [a["weights_sha256"] for a in init["averaged"][:3]]
    made = first["loop_rounds"]["made"]
    assert first["loop_rounds"]["rounds"] == 5 and len(first["averaged"]) == 5 and made[0]["pairs"] == 200_000
    low = load_recipe(str(SHIPPED.parent / "recipes" / "nirc2-low-flux.json"))
    mixed = load_recipe("mixed")
    # a recipe field added since (at its default) is absent from the card: compared as recipes, not as text
    assert [type(mixed).model_validate(d["recipe"]) for d in sets] == [mixed] * 5 + [low] * 4
    assert card.data["pairs"] == 270_000
    assert [d["seed"] for d in sets] == [1, 2, 3, 4, 5, 101, 102, 103, 104]
    # each loop steered by the model before it: the mixed rounds' models, then the mean, then each low-flux round
    policies = [m["weights_sha256"] for m in made[:5]] + [first["weights_sha256"]] + \
        [r["weights_sha256"] for r in rounds[:3]]
    assert [d["policy"]["weights_sha256"] for d in sets] == policies
    # the loops' generation is in the rounds' cards, so in the initial model's cost: not counted twice
    assert card.training["generation_seconds_counted_before"] == pytest.approx(card.data["generation_seconds"])
    assert minutes == pytest.approx(init["total_minutes_data_and_training"] + card.training["seconds"] / 60)


def test_the_tried_small_rounds_recipe_runs_its_rounds_on_the_rounds_recipe(tmp_path):
    """models/recipes/nirc2-vortex-20-small-rounds.sh (tried, not shipped; CHANGELOG.md), run with a lowfc that
    only writes down its arguments: the first training with 12 rounds over nirc2-rounds.json, then the last step
    on the last five rounds' loops, written away from the shipped model."""
    first, last = _run_recipe_logging_its_commands("nirc2-vortex-20-small-rounds.sh", tmp_path)
    assert "--loop-rounds 12 --loop-pairs 20000" in first and "--loop-recipe models/recipes/nirc2-rounds.json" in first
    assert "--pairs 80000 --shard-size 2000" in first
    rounds = load_recipe(str(SHIPPED.parent / "recipes" / "nirc2-rounds.json"))
    assert rounds.photons_per_frame == (3e5, 3e7) and rounds.ideal_fraction == 0.15 and rounds.noise_free_fraction == 0.4
    loops = ",".join(f"data/nirc2-vortex-20-v5/rounds/nirc2-vortex-20-mean-loop{k}" for k in range(8, 13))
    assert f"--data {loops} " in last and "--out data/nirc2-vortex-20-v5/nirc2-vortex-20 " in last


def test_the_onnx_graph_is_exported_once_into_the_cache_and_rebuilt_when_stale(tiny_model, tiny_instrument,
                                                                               tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from lowfc.cli import app
    from lowfc.learning import model_dir

    monkeypatch.setenv("LOWFC_CACHE_DIR", str(tmp_path / "cache"))
    model = _copy(tiny_model, tmp_path / "model")
    assert sorted(p.name for p in model.iterdir()) == ["card.json", "weights.safetensors"]  # no graph in git
    exports = []
    real = model_dir.export_onnx
    monkeypatch.setattr(model_dir, "export_onnx", lambda net: exports.append(1) or real(net))
    first = model_dir.onnx_graph(model)
    assert model_dir.onnx_graph(model) == first and len(exports) == 1  # the second load reads the cache
    cached = next((tmp_path / "cache" / "onnx").glob("*.onnx"))
    cached.write_bytes(cached.read_bytes()[:1000])  # truncated: its hash no longer matches, rebuilt
    assert model_dir.onnx_graph(model) == first and len(exports) == 2
    _, net = model_dir.load_network(model)
    with torch.no_grad():
        next(net.parameters()).add_(1.0)
    model_dir.save_model(model, net, model_dir.load_card(model))  # new weights: a new graph, not the old one
    assert model_dir.onnx_graph(model) != first
    est = load_td_estimator(model, tiny_instrument)
    assert est.num_modes == tiny_instrument.num_modes
    res = CliRunner().invoke(app, ["models", "export", str(model), "--out", str(tmp_path / "g.onnx")])
    assert res.exit_code == 0 and (tmp_path / "g.onnx").read_bytes() == model_dir.onnx_graph(model), res.output
    res = CliRunner().invoke(app, ["models", "export", str(tmp_path)])
    assert res.exit_code == 2 and "card.json is missing" in res.output
    res = CliRunner().invoke(app, ["models", "export", str(tmp_path / "no-such-model")])
    assert res.exit_code == 2 and f"no model directory {tmp_path / 'no-such-model'}" in res.output
