"""`lowfc train` under torchrun: 2 CPU ranks (gloo, DistributedDataParallel) follow the 1-rank run."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from service.learning.train import Ranks
from tests.test_service_processes import exe

ARGS = ["--epochs", "3", "--batch-size", "40", "--learning-rate", "3e-3", "--channels", "4,8", "--dense", "32",
        "--patience", "5", "--seed", "0"]


def _history(model_dir: Path) -> list[dict]:
    return json.loads((model_dir / "card.json").read_text())["training"]["history"]


def test_two_cpu_ranks_give_the_one_rank_loss_curve(tiny_dataset, tmp_path):
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).with_name("torchrun"))
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    one = subprocess.run([exe(), "train", "--data", str(tiny_dataset), "--out", str(tmp_path / "one"), *ARGS],
                         capture_output=True, text=True, env=env, timeout=600)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", exe(), "train", "--data",
                          str(tiny_dataset), "--out", str(tmp_path / "two"), *ARGS],
                         capture_output=True, text=True, env=env, timeout=600)
    assert two.returncode == 0, two.stderr[-3000:]
    h1, h2 = _history(tmp_path / "one"), _history(tmp_path / "two")
    card2 = json.loads((tmp_path / "two" / "card.json").read_text())
    assert card2["training"]["ranks"] == 2 and len(h1) == len(h2) == 3
    for key in ("train_loss", "val_loss", "val_mae_rad", "val_bce"):
        a, b = np.array([r[key] for r in h1]), np.array([r[key] for r in h2])
        np.testing.assert_allclose(b, a, rtol=0.02, err_msg=key)  # batch norm is per rank: close, not equal
    assert (tmp_path / "two" / "model.onnx").is_file() and not (tmp_path / "two.rank1").exists()


def test_one_rank_without_torchrun(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    r = Ranks.from_env()
    assert (r.rank, r.world, r.root) == (0, 1, True) and r.mean([2.0, 4.0]).tolist() == [2.0, 4.0] and not r.any(False)
