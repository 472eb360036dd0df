"""TD's estimate averaged over the instrument's frame symmetries: the group, exact equivariance,
one batch of views in the loop's path, and a single view where the card gives no group."""

import numpy as np
import pytest
import torch

from lowfc.evaluation.campaigns import _higher_order_phases
from lowfc.evaluation.closed_loop import render_frames
from lowfc.learning.model_dir import load_network, load_td_estimator, read_model, trained_instrument
from lowfc.estimators.card import ModelCard
from lowfc.estimators.td_inference import FrameSymmetry, SymmetryViews, pair_estimate, symmetry_group
from lowfc.optics.instrument import Instrument

SHIPPED = "models/nirc2-vortex-20"


def test_the_group_closes_over_products_and_refuses_a_flip_no_frame_shows():
    x = FrameSymmetry("conjugate, x flip", (0,), (1.0, -1.0, -1.0))
    y = FrameSymmetry("conjugate, y flip", (1,), (-1.0, 1.0, -1.0))
    half = FrameSymmetry("half turn", (0, 1), (-1.0, -1.0, 1.0))
    assert [(e.name, e.frame_axes, e.mode_signs) for e in symmetry_group([x, y])] == [
        ("conjugate, x flip", (0,), x.mode_signs), ("conjugate, y flip", (1,), y.mode_signs),
        ("conjugate, x flip + conjugate, y flip", (0, 1), half.mode_signs)]
    assert [e.name for e in symmetry_group([half, x, y])] == ["conjugate, x flip", "conjugate, y flip", "half turn"]
    assert [e.name for e in symmetry_group([half])] == ["half turn"]
    assert symmetry_group([]) == []
    hidden = FrameSymmetry("conjugate", (0, 1), (-1.0, 1.0, -1.0))  # the half turn's frame flip, other signs
    with pytest.raises(ValueError, match="no frame shows"):
        symmetry_group([half, hidden])
    with pytest.raises(ValueError, match="signs 3 modes, the model has 4"):
        SymmetryViews([half], 4)


def test_views_stack_pair_by_pair_and_map_the_estimates_back():
    half = FrameSymmetry("half turn", (0, 1), (-1.0, 1.0))
    views = SymmetryViews([half], 2)
    x = np.arange(2 * 3 * 2 * 2, dtype=np.float32).reshape(2, 3, 2, 2)
    a = np.array([[0.5, 0.25], [1.0, -2.0]])
    xs, acts = views.stack(x, a)
    assert xs.shape == (4, 3, 2, 2) and np.array_equal(xs[0], x[0]) and np.array_equal(xs[1], x[0, :, ::-1, ::-1])
    assert np.array_equal(xs[3], x[1, :, ::-1, ::-1]) and acts.tolist() == [[0.5, 0.25], [-0.5, 0.25], [1, -2], [-1, -2]]
    # view 1 of pair 0 says (+0.3, +0.1) in its own frame: (-0.3, +0.1) in the pair's
    mag = np.array([[0.1, 0.2], [0.3, 0.1], [1.0, 1.0], [1.0, 3.0]])
    logit = np.array([[-2.0, 1.0], [4.0, 3.0], [1.0, -1.0], [-1.0, -1.0]])
    coeff, mean_logit = views.mean(mag, logit)
    np.testing.assert_allclose(coeff, [[-0.2, 0.15], [1.0, -2.0]])
    np.testing.assert_allclose(mean_logit, [[-3.0, 2.0], [1.0, -1.0]])
    # a zero logit reads as positive in its own view, as one view reads it: +0.5 there, -0.5 mapped back
    coeff, _ = views.mean(np.array([[0.0, 0.0], [0.5, 0.0]]), np.array([[1.0, 1.0], [0.0, 1.0]]))
    np.testing.assert_allclose(coeff, [[-0.25, 0.0]])


@pytest.fixture(scope="module")
def shipped():
    """The shipped model's instrument, a few pairs of its frames (with static higher orders: an
    asymmetric phase), and its estimators."""
    card, _ = read_model(SHIPPED)
    inst = Instrument(trained_instrument(card), seed=0)
    rng = np.random.default_rng(5)
    before = np.array([inst.random_aberration(r, rng) for r in (0.2, 0.7, 1.5)])
    change = -0.6 * before + np.array([inst.random_aberration(0.1, rng) for _ in before])
    hi = _higher_order_phases(inst, 0.2, 3, seed=5)  # the campaign's static Noll 22-45
    frames = [render_frames(inst, c, False, hi)[0] for c in (before, before + change)]
    return {"card": card, "inst": inst, "previous": frames[0], "current": frames[1], "change": change,
            "group": load_td_estimator(SHIPPED, inst), "single": load_td_estimator(SHIPPED, inst, views="single")}


def _flip(frames, axes):
    return np.ascontiguousarray(np.flip(frames, [a + 1 for a in axes]))


def test_the_averaged_estimate_is_exactly_equivariant_and_one_view_is_not(shipped):
    group, single, cur, prev, d = (shipped[k] for k in ("group", "single", "current", "previous", "change"))
    assert group.views.size == 4 and group.views_used == "group" and single.views_used == "single"
    base = group.predict(cur, prev, d)[0]
    single_base = single.predict(cur, prev, d)[0]
    worst_single = 0.0
    for sym in symmetry_group(shipped["card"].symmetries()):
        s = np.asarray(sym.mode_signs)
        mapped = group.predict(_flip(cur, sym.frame_axes), _flip(prev, sym.frame_axes), d * s)[0]
        np.testing.assert_allclose(mapped, base * s, atol=1e-6)
        one = single.predict(_flip(cur, sym.frame_axes), _flip(prev, sym.frame_axes), d * s)[0]
        worst_single = max(worst_single, float(np.abs(one - single_base * s).max()))
    assert worst_single > 1e-3  # the network alone is equivariant only as far as its training made it
    # the average is the mean of the single view's estimates of the mapped pairs
    views = [np.asarray(e.mode_signs) * single.predict(_flip(cur, e.frame_axes), _flip(prev, e.frame_axes),
                                                       d * np.asarray(e.mode_signs))[0]
             for e in symmetry_group(shipped["card"].symmetries())]
    np.testing.assert_allclose(base, np.mean([single_base] + views, axis=0), atol=1e-6)


def test_the_half_turn_views_are_the_pair_and_its_half_turn_exactly_equivariant_under_it(shipped):
    cur, prev, d = (shipped[k] for k in ("current", "previous", "change"))
    half = load_td_estimator(SHIPPED, shipped["inst"], views="half-turn")
    assert half.views.size == 2 and half.views.names[1] == "half turn" and half.views_used == "half-turn"
    turn = next(e for e in symmetry_group(shipped["card"].symmetries()) if e.name == "half turn")
    s = np.asarray(turn.mode_signs)
    base = half.predict(cur, prev, d)[0]
    np.testing.assert_allclose(half.predict(_flip(cur, (0, 1)), _flip(prev, (0, 1)), d * s)[0], base * s, atol=1e-6)
    one = shipped["single"]
    np.testing.assert_allclose(base, 0.5 * (one.predict(cur, prev, d)[0] + s * one.predict(
        _flip(cur, (0, 1)), _flip(prev, (0, 1)), d * s)[0]), atol=1e-6)
    np.testing.assert_allclose(half.estimate(cur[2].copy(), prev[2].copy(), d[2]).coefficients_rad, base[2], atol=1e-6)


def test_the_loop_path_runs_every_view_in_one_batch_as_the_batched_path_and_torch(shipped):
    group, cur, prev, d = (shipped[k] for k in ("group", "current", "previous", "change"))
    batched = group.predict(cur, prev, d)[0]
    for k in range(len(cur)):
        e = group.estimate(cur[k].copy(), prev[k].copy(), d[k])
        assert e.info["views"] == 4
        np.testing.assert_allclose(e.coefficients_rad, batched[k], atol=1e-6)
    _, net = load_network(SHIPPED)

    @torch.no_grad()
    def run(x, a):
        return tuple(t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(a)))

    torch_est = pair_estimate(run, group.norm.inputs(cur, prev), d, group.norm.actuation_scale_rad, (), group.views)[0]
    np.testing.assert_allclose(torch_est, batched, atol=1e-5)
    # the loop's reuse of the previous frame's input (the frame handed on is the last call's frame)
    fresh = load_td_estimator(SHIPPED, shipped["inst"])
    assert fresh.estimate(prev[1]).probe_rad is not None
    np.testing.assert_allclose(fresh.estimate(cur[1], prev[1], d[1]).coefficients_rad, batched[1], atol=1e-6)
    int8 = load_td_estimator(SHIPPED, shipped["inst"], precision="int8")
    assert int8.views.size == 4
    np.testing.assert_allclose(int8.predict(cur, prev, d)[0],
                               [int8.estimate(cur[k].copy(), prev[k].copy(), d[k]).coefficients_rad for k in range(3)],
                               atol=1e-6)


def test_a_card_without_a_group_or_with_a_flip_group_reads_one_view_and_bad_views_are_refused(shipped):
    from lowfc.estimators.tokyo_drift import TokyoDrift

    card, onnx = read_model(SHIPPED)
    doc = card.to_dict()
    bare = ModelCard.from_dict({**doc, "training": {k: v for k, v in doc["training"].items() if k != "augmentation"}})
    assert TokyoDrift(bare, onnx).views_used == "single"
    flip = ModelCard.from_dict({**doc, "sign_flip_group": {"modes": [2, 3]}})
    assert TokyoDrift(flip, onnx).views_used == "single"
    # symmetries whose product hides a sign flip (a vector vortex trained without --resolve-flip): one view
    half = doc["training"]["augmentation"][0]
    hidden = {**half, "name": "conjugate", "mode_signs": [-s for s in half["mode_signs"]]}
    hiding = ModelCard.from_dict({**doc, "training": {**doc["training"], "augmentation": [half, hidden]}})
    assert TokyoDrift(hiding, onnx).views_used == "single"
    with pytest.raises(ValueError, match="views must be one of group, half-turn, single, got 'all'"):
        TokyoDrift(card, onnx, views="all")
    with pytest.raises(ValueError, match="reads a single view"):
        pair_estimate(lambda x, a: (x, a), np.zeros((1, 3, 64, 64), np.float32), np.zeros((1, 20)), 1.0, [2, 3],
                      shipped["group"].views)


def test_the_campaigns_run_the_shipped_model_with_its_four_views_by_default(tmp_path):
    from lowfc.evaluation.campaigns import run_campaign

    # the default with TD alone; one view with the hybrid beside it (its TD reads one view too)
    for views, name, algorithms in ((None, "td-robust-ho0.2", ("td",)),
                                    ("single", "td-robust-ho0.2-single", ("td", "hybrid"))):
        opts = {} if views is None else {"td_views": views}
        doc = run_campaign("td-robust", tmp_path, trials=4, higher_order=0.2, iterations=2, algorithms=algorithms,
                           **opts)
        assert doc["json_path"].endswith(f"{name}.json")
        assert doc["header"]["td_views"] == (views or "group") and doc["header"]["model"] == SHIPPED
        assert sum(r["trials"] for r in doc["rows"] if r["algorithm"] == "td") == 4
