"""The model-based sequential estimator and the TD + model hybrid, on a small vortex instrument."""

import numpy as np
import pytest
import torch

from lowfc.estimators import FrameError, Hybrid, ModelBased, build_field_operator, make_estimator
from lowfc.evaluation.closed_loop import LoopSettings, run_trials
from lowfc.files import apply_overrides
from lowfc.optics.instrument import Instrument
from lowfc.optics.presets import get_preset
from lowfc.optics.zernike import make_zernike_modes
from tests.learning.conftest import tiny_config


@pytest.fixture(scope="module")
def inst():
    return Instrument(tiny_config(), seed=0)


@pytest.fixture(scope="module")
def model(inst):
    return ModelBased.from_instrument(inst, pupil_px=32, streams=64)


def test_the_operator_reproduces_the_propagator(inst):
    """Exact sampling: the low-rank model is the propagator to its truncation; interpolated: close."""
    rng = np.random.default_rng(1)
    exact = build_field_operator(inst.config, pupil_px=None)
    coarse = build_field_operator(inst.config, pupil_px=32)
    for rms, tol_coarse in ((0.05, 2e-3), (0.5, 4e-2)):
        c = inst.random_aberration(rms, rng)
        ref = inst.images(c[None])[0].ravel().astype(np.float64)
        for op, tol in ((exact, 1e-3), (coarse, tol_coarse)):
            img = op.images(c[None])[:, 0]
            assert np.linalg.norm(img - ref) / np.linalg.norm(ref) < tol, (rms, op.pupil_px)
    assert exact.channels[0].rank < 0.5 * exact.Z.shape[0]  # low rank: far fewer than the pupil samples


def test_it_closes_the_loop_on_a_vortex(inst, model):
    rng = np.random.default_rng(2)
    initial = np.array([inst.random_aberration(r, rng) for r in (0.2, 0.4, 0.6, 0.8) for _ in range(3)])
    res = run_trials(inst, model, initial, LoopSettings(iterations=12, gain=0.6))
    assert np.all(res.final_rms_rad < 0.02), res.final_rms_rad
    assert res.rejected_frames == 0


def test_first_frame_probes_and_a_still_dm_does_not(inst):
    est = ModelBased.from_instrument(inst, pupil_px=32)
    c = inst.random_aberration(0.3, np.random.default_rng(3))
    f0 = inst.images(c[None])[0].astype(np.float64)
    first = est.estimate(f0)
    assert first.probe_rad is not None and np.isclose(np.linalg.norm(first.probe_rad), 0.1)
    assert not first.sign_resolved and first.quality == 0.0
    f1 = inst.images((c + first.probe_rad)[None])[0].astype(np.float64)
    e1 = est.estimate(f1, f0, first.probe_rad)
    assert e1.probe_rad is None and np.linalg.norm(e1.coefficients_rad - (c + first.probe_rad)) < 0.05
    # The DM did not move: the stream's propagated estimate carries on, no probe.
    e2 = est.estimate(f1.copy(), f1, np.zeros(inst.num_modes))
    assert e2.probe_rad is None and np.linalg.norm(e2.coefficients_rad - (c + first.probe_rad)) < 0.05
    # No stream and no move: a probe again.
    assert est.estimate(f0 * 1.5, f0 * 2.0, np.zeros(inst.num_modes)).probe_rad is not None


def test_a_bad_frame_is_refused_and_the_stream_survives(inst, model):
    c = inst.random_aberration(0.3, np.random.default_rng(4))
    d = np.full(inst.num_modes, 0.02)
    cur = inst.images(c[None])[0].astype(np.float64)
    prev = inst.images((c - d)[None])[0].astype(np.float64)
    model.estimate(prev)
    bad = cur.copy()
    bad[3, 3] = np.nan
    with pytest.raises(FrameError, match="NaN"):
        model.estimate(bad, prev, d)
    with pytest.raises(FrameError, match="shape"):
        model.estimate(cur[:-1], prev, d)
    e = model.estimate(cur, prev, d)
    assert e.probe_rad is None and np.linalg.norm(e.coefficients_rad - c) < 0.05


def test_extra_modes_are_fitted_not_corrected(inst):
    """Static Noll 22-30 outside the corrected modes: fitted as extra modes they do not bias the estimate."""
    rng = np.random.default_rng(5)
    first = inst.first_noll
    modes = make_zernike_modes(30 - first + 1, inst.system.pupil_grid, first)[22 - first:]
    h = rng.normal(size=len(modes))
    h *= 0.15 / np.linalg.norm(h)
    extra = torch.as_tensor((h @ modes)[None], dtype=torch.float32)
    c = inst.random_aberration(0.2, rng)
    d = inst.random_aberration(0.1, rng)

    def frame(coef):
        return inst.propagator.images(inst.phases(coef[None], include_extra=False) + extra).numpy()[0].astype(np.float64)

    errors = {}
    for name, extra_noll in (("plain", None), ("extra", (22, 30))):
        est = ModelBased.from_instrument(inst, pupil_px=32, extra_noll=extra_noll, jacobians=6, chord_steps=4)
        est.estimate(frame(c - 2 * d))
        est.estimate(frame(c - d), frame(c - 2 * d), d)
        e = est.estimate(frame(c), frame(c - d), d)
        errors[name] = np.linalg.norm(e.coefficients_rad - c)
        if extra_noll:
            assert len(e.info["extra_rad"]) == len(h) and np.linalg.norm(np.array(e.info["extra_rad"]) - h) < 0.03
            assert e.coefficients_rad.shape == (inst.num_modes,)  # only the corrected modes go to the DM
    assert errors["extra"] < 0.02 < errors["plain"], errors


def test_settings_are_checked(inst):
    with pytest.raises(ValueError, match="extra_noll"):
        build_field_operator(inst.config, extra_noll=(10, 12))
    with pytest.raises(ValueError, match="jacobians"):
        ModelBased.from_instrument(inst, pupil_px=32, jacobians=0)
    with pytest.raises(ValueError, match="Tokyo Drift"):
        make_estimator("hybrid", inst)


def test_vector_vortex_and_lyot_are_modelled():
    """A vector vortex is three channels (charges +4 and -4, the leak) that reproduce its images; a classical
    Lyot closes the loop as the vortex does."""
    cfg = apply_overrides(get_preset("subaru-vampires"), ["coronagraph.kind=vector-vortex", "coronagraph.charge=4",
                                                          "coronagraph.vvc_leakage=0.01", "pupil_px=64",
                                                          "detector.num_px=32"])
    vvc = Instrument(cfg, seed=0)
    op = build_field_operator(cfg, pupil_px=None)
    assert [ch.weight for ch in op.channels] == pytest.approx([0.495, 0.495, 0.01])
    c = vvc.random_aberration(0.3, np.random.default_rng(6))
    ref = vvc.images(c[None])[0].ravel().astype(np.float64)
    assert np.linalg.norm(op.images(c[None])[:, 0] - ref) / np.linalg.norm(ref) < 1e-3
    lyot = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["pupil_px=64", "detector.num_px=32"]), seed=0)
    est = ModelBased.from_instrument(lyot, pupil_px=32)
    rng = np.random.default_rng(6)
    initial = np.array([lyot.random_aberration(0.3, rng) for _ in range(3)])
    res = run_trials(lyot, est, initial, LoopSettings(iterations=12, gain=0.6))
    assert np.all(res.final_rms_rad < 0.02), res.final_rms_rad


class _Fixed:
    """A stand-in TD for the hybrid's switching logic (the real TD is tested in tests/learning)."""

    name = "td"
    frame_shape = (32, 32)
    num_modes = 20
    first_noll = 2
    model_name = "fixed"

    def __init__(self, coefficients):
        self.c = np.asarray(coefficients, float)

    def estimate(self, frame, previous=None, dm_change_rad=None, mask=None):
        from lowfc.estimators import ModalEstimate

        if previous is None:
            return ModalEstimate(np.zeros(20), 0.0, False, "td", {}, probe_rad=np.full(20, 0.02))
        return ModalEstimate(self.c.copy(), 0.9, True, "td", {})


def test_the_hybrid_captures_with_td_and_refines_with_the_model(inst):
    rng = np.random.default_rng(7)
    c, d = inst.random_aberration(0.3, rng), inst.random_aberration(0.1, rng)
    cur = inst.images(c[None])[0].astype(np.float64)
    prev = inst.images((c - d)[None])[0].astype(np.float64)
    far = _Fixed(np.full(20, 0.5))  # TD says 2.2 rad: capture, TD's estimate as it is
    h = Hybrid(far, ModelBased.from_instrument(inst, pupil_px=32), switch_rms_rad=1.0)
    e = h.estimate(cur, prev, d)
    assert e.algorithm == "hybrid" and e.info["stage"] == "capture" and np.allclose(e.coefficients_rad, 0.5)
    near = _Fixed(c + 0.05 * rng.normal(size=20))  # TD close to the truth: the model refines it
    h = Hybrid(near, ModelBased.from_instrument(inst, pupil_px=32), switch_rms_rad=1.0)
    e = h.estimate(cur, prev, d)
    assert e.info["stage"] == "refine" and np.linalg.norm(e.coefficients_rad - c) < 0.02
    with pytest.raises(ValueError, match="same loop"):
        Hybrid(_Fixed(np.zeros(20)), ModelBased.from_instrument(Instrument(apply_overrides(
            tiny_config(), ["detector.num_px=48"])), pupil_px=32))


def test_a_poor_fit_holds_the_dm_at_a_diversity_offset_and_the_hybrid_falls_back_on_td(inst):
    """chi-square above hold_chi2: no correction, the DM held at a fresh random offset of hold_probe_rms_rad
    from where the hold began (offsets never add up)."""
    est = ModelBased.from_instrument(inst, pupil_px=32, hold_chi2=1e-30, hold_probe_rms_rad=0.8)  # every fit poor
    c = inst.random_aberration(0.3, np.random.default_rng(8))
    f = inst.images(c[None])[0].astype(np.float64)
    cmd = est.estimate(f).probe_rad.copy()  # the first frame's 0.1 rad probe
    base, prev_cmd, offsets = cmd.copy(), np.zeros(inst.num_modes), []
    for _ in range(3):
        f, prev = inst.images((c + cmd)[None])[0].astype(np.float64), f
        e = est.estimate(f, prev, cmd - prev_cmd)
        assert e.info["hold"] and e.info["poor_fit"] and np.all(e.coefficients_rad == 0)
        prev_cmd, cmd = cmd.copy(), cmd + e.probe_rad
        offsets.append(cmd - base)
        assert np.linalg.norm(cmd - base) == pytest.approx(0.8, rel=1e-6)
    assert np.linalg.norm(offsets[1] - offsets[0]) > 0.1  # a fresh offset each frame
    # The hybrid never holds: a poor fit gives TD's estimate.
    near = _Fixed(c + 0.01)
    h = Hybrid(near, ModelBased.from_instrument(inst, pupil_px=32, hold_chi2=1e-30), switch_rms_rad=1.0)
    d = np.full(inst.num_modes, 0.02)
    f0, f1 = (inst.images(x[None])[0].astype(np.float64) for x in (c, c + d))
    h.estimate(f0)
    e = h.estimate(f1, f0, d)
    assert e.probe_rad is None and e.info["stage"] == "capture" and np.allclose(e.coefficients_rad, c + 0.01)


def test_a_point_symmetric_fit_stuck_at_the_even_saddle_steps_off_it():
    """A classical Lyot (real, even), a pure even error and no even diversity: the frames depend on
    the even modes only quadratically around zero, so a fit that starts there cannot move (its
    Jacobian has no even column) and explains nothing. The estimator then tries a step along each
    even mode and refines from the best: it finds the error's size (either twin; the next DM
    change tells the signs). Without the escape it stays at zero, as the loop did."""
    lyot = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["pupil_px=64", "detector.num_px=32"]), seed=0)
    truth = np.zeros(lyot.num_modes)
    truth[2], truth[3] = -0.096, 0.064  # focus and astigmatism (Noll 4, 5): 0.115 rad
    frame = lyot.images(truth[None])[0].astype(np.float64)
    found = {}
    for stuck_chi2 in (1.2, np.inf):
        est = ModelBased.from_instrument(lyot, pupil_px=32, stuck_chi2=stuck_chi2, seed_with=None)
        est.remember(frame, np.zeros(est.op.num_fitted))  # a stream that believes the error is gone
        e = est.estimate(frame.copy(), frame, np.zeros(lyot.num_modes))
        found[stuck_chi2] = e
    escaped, stuck = found[1.2], found[np.inf]
    assert not stuck.info["saddle_escape"] and np.linalg.norm(stuck.coefficients_rad) < 1e-3
    assert stuck.info["chi2"] > 1.2  # it does not explain the frames
    assert escaped.info["saddle_escape"] and escaped.info["chi2"] < 0.1
    np.testing.assert_allclose(np.abs(escaped.coefficients_rad[2:4]), [0.096, 0.064], atol=0.01)
    odd = np.array([j not in (2, 3) for j in range(lyot.num_modes)])
    assert np.linalg.norm(escaped.coefficients_rad[odd]) < 0.02


def test_on_a_lyot_2f2f_seeds_the_fit_and_a_start_that_explains_nothing_has_a_runner_up():
    """First frame pairs at 1 rad behind a classical Lyot: from zero alone the fit ends in a basin that
    explains nothing (and holds) for many; seeded with 2F2F's estimate of the same pair (the default on
    an amplitude coronagraph), with the runner-up start refined when the best one fails, every fit
    explains its frames and is within 0.1 rad of the truth. A vortex has no such seed."""
    lyot = Instrument(apply_overrides(get_preset("keck-nirc2-k"), ["pupil_px=64", "detector.num_px=32"]), seed=0)
    bare = ModelBased.from_instrument(lyot, pupil_px=32, seed_with=None)
    seeded = ModelBased.from_instrument(lyot, pupil_px=32)
    assert bare.seeder is None and seeded.seeder.name == "2f2f"
    rng = np.random.default_rng(11)
    held, starts = 0, set()
    for _ in range(12):
        c, d = lyot.random_aberration(1.0, rng), lyot.random_aberration(0.2, rng)
        cur, prev = (lyot.images(x[None])[0].astype(np.float64) for x in (c, c - d))
        e0, e1 = bare.estimate(cur, prev, d), seeded.estimate(cur, prev, d)
        held += bool(e0.info.get("hold"))
        assert not e1.info["poor_fit"] and e1.info["chi2"] < 2.0, e1.info
        assert np.linalg.norm(e1.coefficients_rad - c) < 0.1
        starts.add(e1.info["start"])
    assert held >= 3  # the bare fit fails where the seeded one does not
    assert "seed" in starts
    assert ModelBased.from_instrument(Instrument(tiny_config(), seed=0), pupil_px=32).seeder is None  # a vortex
    with pytest.raises(ValueError, match="phase mask"):
        ModelBased.from_instrument(Instrument(tiny_config(), seed=0), pupil_px=32, seed_with="2f2f")
    with pytest.raises(ValueError, match="seed_with"):
        ModelBased.from_instrument(lyot, pupil_px=32, seed_with="td")


def test_in_disk_harmonics_the_fit_recovers_the_aberration_as_in_zernike_modes(tmp_path):
    """keck-osiris-k (no coronagraph, 35 disk harmonics over 11.3/10.9 D) and the same instrument in 35
    Zernike modes, the fit's phasor on a 32-px grid (the modes evaluated there with the 64-px pupil's
    normalisation): its images are the propagator's, one frame pair gives a known aberration back, and
    a closed loop converges, in disk harmonics as well as in Zernike modes."""
    from lowfc.files import instrument_from_spec
    from lowfc.files.operator_store import OperatorStore

    found = {}
    for basis, over in (("disk-harmonics", []), ("zernike-noll", ["dm.basis=zernike"])):
        inst = instrument_from_spec("keck-osiris-k", over, seed=0)  # its detector noise seeded
        est = ModelBased.from_instrument(inst, pupil_px=32, streams=64)
        op = est.op
        assert op.basis == basis and op.pupil_px == 32 and list(op.parity) == list(inst.mode_parity)
        rng = np.random.default_rng(12)
        for rms, tol in ((0.05, 2e-3), (0.5, 3e-2)):
            c = inst.random_aberration(rms, rng)
            ref = inst.images(c[None])[0].ravel().astype(np.float64)
            assert np.linalg.norm(op.images(c[None])[:, 0] - ref) / np.linalg.norm(ref) < tol, (basis, rms)
        c, d = inst.random_aberration(0.3, rng), inst.random_aberration(0.1, rng)
        cur, prev = (inst.images(x[None])[0].astype(np.float64) for x in (c, c - d))
        one = np.linalg.norm(est.estimate(cur, prev, d).coefficients_rad - c)
        initial = np.array([inst.random_aberration(r, rng) for r in (0.2, 0.4, 0.6, 0.8)])
        loop = run_trials(inst, est, initial, LoopSettings(iterations=12, gain=0.6))
        noisy = run_trials(inst, est, initial, LoopSettings(iterations=12, gain=0.6, noise=True))
        assert loop.rejected_frames == 0 and noisy.rejected_frames == 0
        found[basis] = (one, loop.final_rms_rad.max(), noisy.final_rms_rad.max(), loop.final_rms_rad.mean(),
                        noisy.final_rms_rad.mean())
        if basis == "disk-harmonics":  # kept and read back with its basis and parity
            store = OperatorStore(tmp_path)
            store.put("dh", op)
            back = store.get("dh")
            assert (back.basis, back.parity, back.noll) == (op.basis, op.parity, op.noll)
    dh, zern = found["disk-harmonics"], found["zernike-noll"]
    assert dh[0] < 0.05 and dh[1] < 0.01 and dh[2] < 0.04, found  # 0.3 rad in one pair; floors of the loops
    assert zern[0] < 0.05 and zern[1] < 0.02 and zern[2] < 0.05, found
    assert dh[3] <= 1.5 * zern[3] and dh[4] <= 1.5 * zern[4], found  # on average no worse than in Zernike modes
    with pytest.raises(ValueError, match="extra_noll .* names Zernike modes; this DM's modes are disk-harmonics"):
        build_field_operator(instrument_from_spec("keck-osiris-k").config, extra_noll=(37, 40))
