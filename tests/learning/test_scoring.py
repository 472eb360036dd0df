"""lowfc data score: a model's estimates of a dataset's pairs against the truth, per regime."""

import json

import numpy as np
import pytest

from lowfc.learning.dataset import DatasetSpec, generate
from lowfc.learning.model_dir import ModelDirectoryError
from lowfc.learning.recipe import DataRecipe
from lowfc.learning.scoring import REGIMES, score_estimates, score_model_on_data
from lowfc.files import apply_overrides

from .conftest import tiny_config


def _pairs(n=900, m=5, k=4, seed=0):
    """Synthetic recorded arrays: errors of 0.05-0.3 rad rms, half the pairs with higher orders."""
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(n, m))
    t *= rng.uniform(0.06, 0.29, n)[:, None] / np.linalg.norm(t, axis=1, keepdims=True)
    with_ho = np.arange(n) % 2 == 1
    ho = np.where(with_ho[:, None], rng.normal(scale=0.05, size=(n, k)), 0.0)
    return {"target_rad": t, "photons": np.zeros(n), "higher_order_rms_rad": np.where(with_ho, 0.2, 0.0),
            "bandwidth": np.zeros(n), "misaligned": np.zeros(n, bool), "higher_order_rad": ho}


def _row(rows, name):
    return next(r for r in rows if r["regime"] == name)


def test_scores_of_known_estimates():
    d = _pairs()
    t = d["target_rad"]
    exact = _row(score_estimates(t, d), "all")
    assert exact["pairs"] == 900
    assert exact["slope"] == pytest.approx(1) and exact["correlation"] == pytest.approx(1)
    assert exact["sign_accuracy"] == 1 and exact["mae_rad"] == pytest.approx(0, abs=1e-12)
    assert exact["step_left"] == pytest.approx(0.4)  # a step at gain 0.6 leaves 40 % of an exact estimate's error
    half = _row(score_estimates(0.5 * t, d, gain=0.6), "all")
    assert half["slope"] == pytest.approx(0.5) and half["step_left"] == pytest.approx(0.7)
    # An error that is a linear image of the higher orders is explained by them; an independent one is not.
    rng = np.random.default_rng(1)
    crosstalk = t + d["higher_order_rad"] @ rng.normal(size=(4, 5))
    assert _row(score_estimates(crosstalk, d), "higher orders")["higher_order_share"] > 0.99
    noisy = t + rng.normal(scale=0.05, size=t.shape)
    share = _row(score_estimates(noisy, d), "higher orders")["higher_order_share"]
    assert abs(share) < 0.05
    assert _row(score_estimates(noisy, d), "nominal")["higher_order_share"] is None  # no higher orders there
    # Regimes split by what was drawn; a range leaves the other pairs out; too few pairs give a count only.
    rows = score_estimates(t, d)
    assert [r["regime"] for r in rows] == [g.name for g in REGIMES]
    assert _row(rows, "nominal")["pairs"] == 450 == _row(rows, "higher orders")["pairs"]
    assert _row(rows, "photons < 3e6") == {"regime": "photons < 3e6", "description": REGIMES[3].description, "pairs": 0}
    narrow = _row(score_estimates(t, d, rms_range=(0.1, 0.2)), "all")["pairs"]
    rms = np.linalg.norm(t, axis=1)
    assert narrow == int(np.sum((rms >= 0.1) & (rms < 0.2))) < 900


def test_bad_arguments_are_refused():
    d = _pairs(n=60)
    with pytest.raises(ValueError, match="0 <= low < high"):
        score_estimates(d["target_rad"], d, rms_range=(0.3, 0.1))
    with pytest.raises(ValueError, match="gain must be in"):
        score_estimates(d["target_rad"], d, gain=0)
    with pytest.raises(ValueError, match="estimates of"):
        score_estimates(d["target_rad"][:, :3], d)


def test_a_model_is_scored_on_its_instruments_data_only(tiny_model, tiny_dataset, tmp_path):
    doc = score_model_on_data(tiny_model, tiny_dataset, rms_range=(0.0, 5.0))
    assert doc["pairs"] == 600 and doc["model_name"] == "tiny-vortex" and not doc["on_policy"]
    every = _row(doc["rows"], "all")
    assert every["pairs"] == 600 and -1 <= every["correlation"] <= 1 and 0 <= every["sign_accuracy"] <= 1
    assert every["mae_rad"] > 0 and every["step_left"] > 0
    assert every["higher_order_share"] is not None  # the data record each frame's higher orders
    # Data of another instrument (16-px frames) is refused, naming the field.
    other = apply_overrides(tiny_config(), ["detector.num_px=16"])
    generate(tmp_path / "other", DatasetSpec(other, DataRecipe(), seed=0, shard_size=10, num_shards=1))
    with pytest.raises(ModelDirectoryError, match="frame_shape"):
        score_model_on_data(tiny_model, tmp_path / "other")


def test_cli_data_score(tiny_model, tiny_dataset, tmp_path):
    from tests.test_cli import lowfc

    out = tmp_path / "score.json"
    res = lowfc("data", "score", str(tiny_dataset), "--model", str(tiny_model), "--rms", "0,5", "--json", str(out))
    assert res.returncode == 0, res.stderr
    assert "higher orders" in res.stdout and "HO share" in res.stdout
    doc = json.loads(out.read_text())
    assert doc["rms_range_rad"] == [0.0, 5.0] and doc["gain"] == 0.6 and len(doc["rows"]) == len(REGIMES)
    res = lowfc("data", "score", str(tiny_dataset), "--model", str(tiny_model), "--rms", "0.3")
    assert res.returncode == 2 and "--rms takes LOW,HIGH" in res.stderr
    res = lowfc("data", "score", str(tmp_path / "nothing"), "--model", str(tiny_model))
    assert res.returncode == 2 and "not a dataset directory" in res.stderr
    res = lowfc("data", "score", str(tiny_dataset), "--model", str(tmp_path / "no-model"))
    assert res.returncode == 2 and "error:" in res.stderr
