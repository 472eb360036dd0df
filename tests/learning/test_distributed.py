"""`lowfc train` under torchrun: 2 CPU ranks (gloo, DistributedDataParallel) follow the 1-rank run,
on all the data and on the training shards split across them."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lowfc.learning.train import Ranks
from tests.test_service_processes import exe

ARGS = ["--epochs", "3", "--batch-size", "40", "--learning-rate", "3e-3", "--channels", "4,8", "--dense", "32",
        "--patience", "5", "--seed", "0"]


def _history(model_dir: Path) -> list[dict]:
    return json.loads((model_dir / "card.json").read_text())["training"]["history"]


def _train(launcher: list[str], data: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    return subprocess.run([*launcher, exe(), "train", "--data", str(data), "--out", str(out), *ARGS, *extra],
                          capture_output=True, text=True, env=env, timeout=600)


def _run(launcher: list[str], data: Path, out: Path, *extra: str) -> list[dict]:
    r = _train(launcher, data, out, *extra)
    assert r.returncode == 0, r.stderr[-3000:]
    return _history(out)


def _torchrun() -> list[str]:
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    return [torchrun, "--standalone", "--nproc_per_node", "2"]


def _curve(history: list[dict], key: str) -> np.ndarray:
    return np.array([r[key] for r in history])


KEYS = ("train_loss", "val_loss", "val_mae_rad", "val_bce")


@pytest.fixture(scope="module")
def one_rank(tiny_dataset, tmp_path_factory) -> list[dict]:
    """The 1-rank run both 2-rank tests compare with."""
    return _run([], tiny_dataset, tmp_path_factory.mktemp("one-rank") / "one")


def test_two_cpu_ranks_on_all_the_data_give_the_one_rank_loss_curve(tiny_dataset, one_rank, tmp_path):
    h1 = one_rank
    h2 = _run(_torchrun(), tiny_dataset, tmp_path / "two", "--rank-data", "all")
    card2 = json.loads((tmp_path / "two" / "card.json").read_text())
    assert card2["training"]["ranks"] == 2 and card2["training"]["rank_data"] == "all" and len(h1) == len(h2) == 3
    for key in KEYS:  # the same global batches: only batch norm (per rank) differs
        np.testing.assert_allclose(_curve(h2, key), _curve(h1, key), rtol=0.02, err_msg=key)
    assert (tmp_path / "two" / "weights.safetensors").is_file() and not (tmp_path / "two.rank1").exists()


def test_two_cpu_ranks_on_split_shards_follow_the_one_rank_loss_curve(tiny_dataset, one_rank, tmp_path):
    """Each rank holds one of the two training shards and draws its half of every batch from it:
    other batches than the 1-rank run's, so its curve may differ from that run's as much as a
    1-rank run of another seed does, and no more (twice that, or 2 %)."""
    h1 = one_rank
    h1b = _run([], tiny_dataset, tmp_path / "one-seed1", "--seed", "1")
    h2 = _run(_torchrun(), tiny_dataset, tmp_path / "two")
    t = json.loads((tmp_path / "two" / "card.json").read_text())["training"]
    assert t["ranks"] == 2 and t["rank_data"] == "shards" and t["rank0_shards"] == [0] and len(h2) == 3
    for key in KEYS:
        a, b, c = _curve(h1, key), _curve(h1b, key), _curve(h2, key)
        tol = np.maximum(2 * np.abs(b - a), 0.02 * np.abs(a))
        assert np.all(np.abs(c - a) <= tol), (key, a, b, c)
    assert h2[-1]["train_loss"] < h2[0]["train_loss"] and h2[-1]["val_mae_rad"] < h2[0]["val_mae_rad"]


def test_more_ranks_than_training_shards_are_refused(tiny_dataset, tmp_path):
    three = _torchrun()[:-1] + ["3"]  # 3 ranks, 2 training shards
    r = _train(three, tiny_dataset, tmp_path / "m")
    assert r.returncode != 0 and "3 ranks need at least 3 training shards" in r.stderr + r.stdout
    assert not (tmp_path / "m" / "card.json").exists()


def test_one_rank_without_torchrun(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    r = Ranks.from_env()
    assert (r.rank, r.world, r.root) == (0, 1, True) and r.mean([2.0, 4.0]).tolist() == [2.0, 4.0] and not r.any(False)
