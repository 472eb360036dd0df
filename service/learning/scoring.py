"""How a Tokyo Drift model's estimates of a dataset's pairs compare with the truth, per regime.

A closed-loop campaign says whether a model converges; this says why, in a fraction of its time, on pairs made
once (``lowfc data generate``, random or on-policy): for the pairs whose current error lies in
a range of rms (by default 0.05-0.3 rad, where a loop converges or stalls), grouped by what the
recipe drew for them (noise-free or not, higher orders, flux, bandwidth, misalignment):

* ``slope``: the least-squares factor s of estimate ~ s x truth over every mode of every pair
  (1: unbiased; below 1: the estimate is shrunk towards zero);
* ``correlation`` between estimates and truths, every mode of every pair;
* ``sign_accuracy`` over the modes whose true coefficient exceeds ``sign_min_rad``;
* ``mae_rad``, the mean absolute error per mode;
* ``step_left``: mean |truth - gain x estimate| / mean |truth| (norms over the modes), what one loop
  step at ``gain`` leaves of the error;
* ``higher_order_share``: the part of the estimate error's variance that a linear map (least
  squares on two thirds of the pairs, scored on the other third) of the frame's higher-order
  coefficients (``higher_order_rad``) explains: 1 if the error is a fixed crosstalk from the
  aberration outside the corrected modes, 0 if it is unrelated. Only where the data record
  those coefficients and the regime holds enough pairs.

The model's torch network runs on the pairs as the card's normalisation maps them; a model whose
card has a sign flip group sets that flip from the reversed pair, as the estimator does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["REGIMES", "Regime", "model_estimates", "score_estimates", "score_model_on_data"]

_KEYS = ("log_contrast", "actuation_rad", "target_rad", "photons", "higher_order_rms_rad", "bandwidth", "misaligned")


def _nominal_optics(d: dict) -> np.ndarray:
    return (d["bandwidth"] == 0) & ~d["misaligned"]


@dataclass(frozen=True)
class Regime:
    """A group of pairs by what the recipe drew for them (``select``: the recorded arrays -> a mask)."""
    name: str
    description: str
    select: Callable[[dict], np.ndarray]


REGIMES = (
    Regime("all", "every pair in the range", lambda d: np.ones(d["photons"].shape, bool)),
    Regime("nominal", "noise-free, no higher orders, monochromatic, aligned",
           lambda d: (d["photons"] == 0) & (d["higher_order_rms_rad"] == 0) & _nominal_optics(d)),
    Regime("higher orders", "noise-free, monochromatic, aligned, >= 0.1 rad of static higher orders",
           lambda d: (d["photons"] == 0) & (d["higher_order_rms_rad"] >= 0.1) & _nominal_optics(d)),
    Regime("photons < 3e6", "detector noise at fewer than 3e6 photons a frame",
           lambda d: (d["photons"] > 0) & (d["photons"] < 3e6)),
    Regime("photons 3e6-3e7", "detector noise at 3e6 to 3e7 photons a frame",
           lambda d: (d["photons"] >= 3e6) & (d["photons"] < 3e7)),
    Regime("photons >= 3e7", "detector noise at 3e7 photons a frame or more", lambda d: d["photons"] >= 3e7),
    Regime("bandwidth", "polychromatic frames", lambda d: d["bandwidth"] > 0),
    Regime("misaligned", "shifted or rotated Lyot stop and pupil", lambda d: d["misaligned"].astype(bool)),
)


def model_estimates(card, net, arrays: dict, batch: int = 2048) -> np.ndarray:
    """The network's estimates (N, M) rad of the pairs' current errors (``pair_estimate``)."""
    import torch

    from ..estimators.td_inference import pair_estimate
    from .train import PairData

    norm = card.input_normalisation()
    data = PairData({k: arrays[k] for k in ("log_contrast", "actuation_rad", "target_rad")}, norm)
    group = card.flip_group()
    net.eval()

    @torch.no_grad()
    def run(x, a):
        return tuple(t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(a)))

    out = []
    for i in range(0, len(data), batch):
        idx = torch.arange(i, min(i + batch, len(data)))
        frames, _, _ = data.batch(idx)
        change = np.asarray(arrays["actuation_rad"][i:i + len(idx)], dtype=np.float64)
        out.append(pair_estimate(run, frames.numpy(), change, norm.actuation_scale_rad, group)[0])
    return np.concatenate(out) if out else np.zeros((0, card.num_modes))


def _higher_order_share(err: np.ndarray, ho: np.ndarray) -> float | None:
    n, k = ho.shape
    if k == 0 or n < 3 * (k + 1) or not np.any(ho):
        return None
    fit, test = np.arange(n) % 3 != 2, np.arange(n) % 3 == 2
    x = np.c_[ho, np.ones(n)]
    coef, *_ = np.linalg.lstsq(x[fit], err[fit], rcond=None)
    left = err[test] - x[test] @ coef
    total = ((err[test] - err[fit].mean(axis=0)) ** 2).sum()
    return float(1.0 - (left ** 2).sum() / total) if total > 0 else None


def score_estimates(estimate: np.ndarray, arrays: dict, rms_range=(0.05, 0.3), gain: float = 0.6,
                    sign_min_rad: float = 0.05, min_pairs: int = 50) -> list[dict]:
    """One row per regime (``REGIMES``) of the pairs whose current error rms lies in ``rms_range``;
    a regime with fewer than ``min_pairs`` pairs gives only its count."""
    lo, hi = rms_range
    if not 0 <= lo < hi:
        raise ValueError(f"the rms range must be 0 <= low < high, got ({lo}, {hi})")
    if not 0 < gain <= 2:
        raise ValueError(f"the loop gain must be in (0, 2], got {gain}")
    truth = np.asarray(arrays["target_rad"], dtype=np.float64)
    est = np.asarray(estimate, dtype=np.float64)
    if est.shape != truth.shape:
        raise ValueError(f"{est.shape[0]} estimates of {est.shape[1:]} for {truth.shape[0]} pairs of {truth.shape[1:]}")
    rms = np.linalg.norm(truth, axis=1)
    in_range = (rms >= lo) & (rms < hi)
    ho = arrays.get("higher_order_rad")
    rows = []
    for regime in REGIMES:
        sel = in_range & regime.select(arrays)
        row = {"regime": regime.name, "description": regime.description, "pairs": int(sel.sum())}
        if sel.sum() >= min_pairs:
            t, e = truth[sel], est[sel]
            big = np.abs(t) > sign_min_rad
            row.update({
                "slope": float((e * t).sum() / (t * t).sum()),
                "correlation": float(np.corrcoef(e.ravel(), t.ravel())[0, 1]),
                "sign_accuracy": float(np.mean(np.sign(e[big]) == np.sign(t[big]))) if big.any() else None,
                "mae_rad": float(np.abs(e - t).mean()),
                "step_left": float(np.linalg.norm(t - gain * e, axis=1).mean() / np.linalg.norm(t, axis=1).mean()),
                "higher_order_share": None if ho is None else _higher_order_share(e - t, np.asarray(ho)[sel]),
            })
        rows.append(row)
    return rows


def score_model_on_data(model_dir, data_dir, rms_range=(0.05, 0.3), gain: float = 0.6,
                        sign_min_rad: float = 0.05) -> dict:
    """Score a model directory on a dataset directory: the document ``lowfc data score`` writes."""
    from ..optics.instrument import Instrument
    from .dataset import load_arrays, read_spec, shard_path
    from .model_dir import check_matches, load_network

    spec = read_spec(data_dir)
    card, net = load_network(model_dir)
    check_matches(card, Instrument(spec.instrument_config, seed=0))
    present = [k for k in range(spec.num_shards) if shard_path(data_dir, k).exists()]
    if not present:
        raise FileNotFoundError(f"{data_dir} holds no shard yet: run lowfc data generate")
    with np.load(shard_path(data_dir, present[0])) as z:
        keys = _KEYS + (("higher_order_rad",) if "higher_order_rad" in z.files else ())
    arrays = load_arrays(data_dir, keys=keys)
    rows = score_estimates(model_estimates(card, net, arrays), arrays, rms_range, gain, sign_min_rad)
    return {"model": str(model_dir), "model_name": card.name, "data": str(Path(data_dir)),
            "data_identity": spec.identity(), "pairs": int(arrays["target_rad"].shape[0]),
            "on_policy": spec.policy is not None, "rms_range_rad": list(rms_range), "gain": gain,
            "sign_min_rad": sign_min_rad, "rows": rows}
