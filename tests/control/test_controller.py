import numpy as np
import pytest

from lowfc.control import DivergenceMonitor, IntegratorController
from lowfc.estimators import ModalEstimate
from lowfc.optics.dm import ModalDM


def est(c, resolved=True):
    return ModalEstimate(np.asarray(c, float), 1.0, resolved, "test")


def test_leaky_integrator_subtracts_the_estimate():
    ctl = IntegratorController(ModalDM(10, 3.0, 6.0), gain=0.5, leak=0.9, first_step_gain=0.2)
    ctl.reset(np.full(10, 0.1))
    step = ctl.update(est(np.full(10, 0.2)))
    np.testing.assert_allclose(step.command_rad, 0.9 * 0.1 - 0.5 * 0.2)
    np.testing.assert_allclose(step.delta_rad, step.command_rad - 0.1)
    assert step.gain_used == 0.5


def test_unresolved_signs_take_the_first_step_gain():
    ctl = IntegratorController(ModalDM(10, 3.0, 6.0), gain=0.5, first_step_gain=0.2)
    step = ctl.update(est(np.ones(10), resolved=False))
    assert step.gain_used == 0.2
    np.testing.assert_allclose(step.command_rad, -0.2)


def test_stroke_limits_apply():
    ctl = IntegratorController(ModalDM(10, 0.5, 1.0), gain=1.0)
    step = ctl.update(est(np.r_[2.0, np.zeros(9)]))
    assert step.command_rad[0] == -0.5 and step.stroke.clipped_modes == (0,)


def test_bad_gains_and_estimates_are_refused_and_change_nothing():
    ctl = IntegratorController(ModalDM(10, 3.0, 6.0), gain=0.4, leak=0.99)
    for g, l in ((0.0, 1.0), (1.5, 1.0), (0.5, 0.0), (0.5, 1.2)):
        with pytest.raises(ValueError, match="must be in \\(0, 1\\]"):
            ctl.set_gains(g, l)
    assert (ctl.gain, ctl.leak) == (0.4, 0.99)
    before = ctl.command_rad.copy()
    with pytest.raises(ValueError, match="10 finite coefficients"):
        ctl.update(est(np.full(10, np.nan)))
    np.testing.assert_array_equal(ctl.command_rad, before)


def test_divergence_trips_after_n_growing_frames_above_the_floor():
    mon = DivergenceMonitor(frames=4, floor_rad=0.3)
    assert [mon.update(r) for r in (0.5, 0.6, 0.7)] == [False, False, False]
    assert mon.update(0.8)  # fourth consecutive growing frame
    mon.reset()
    assert not any(mon.update(r) for r in (0.01, 0.02, 0.03, 0.04, 0.05))  # below the floor: noise, not divergence
    mon.reset()
    assert not any(mon.update(r) for r in (0.5, 0.6, 0.55, 0.7, 0.8))  # a dip restarts the count


def test_controller_reports_divergence():
    ctl = IntegratorController(ModalDM(10, 3.0, 6.0), divergence_frames=3, divergence_floor_rad=0.1)
    flags = [ctl.update(est(np.full(10, a))).diverging for a in (0.1, 0.2, 0.3)]
    assert flags == [False, False, True]


def test_the_step_limit_scales_a_large_change_and_keeps_its_direction():
    ctl = IntegratorController(ModalDM(10, 3.0, 6.0), gain=1.0, max_step_rad=0.5)
    step = ctl.update(est(np.r_[1.5, 2.0, np.zeros(8)]))  # asks for a 2.5 rad move
    assert step.step_limited and np.isclose(np.linalg.norm(step.delta_rad), 0.5)
    np.testing.assert_allclose(step.command_rad[:2], [-0.3, -0.4])
    small = ctl.update(est(np.full(10, 0.01)))
    assert not small.step_limited and np.isclose(np.linalg.norm(small.delta_rad), 0.01 * np.sqrt(10))
    with pytest.raises(ValueError, match="max_step_rad must be positive"):
        IntegratorController(ModalDM(10, 3.0, 6.0), max_step_rad=0.0)


def test_frames_of_one_dm_state_ask_for_one_command_from_the_command_in_effect():
    """A camera slower than the loop shows one DM state frame after frame: each asks for
    C_eff - g e, the same command, not a further step; an unresolved sign keeps its first-step gain."""
    ctl = IntegratorController(ModalDM(10, 3.0, 6.0), gain=0.5, first_step_gain=0.2)
    aberration = np.full(10, 0.2)
    c_eff = np.full(10, -0.05)
    ctl.reset(c_eff)
    e = aberration + c_eff  # the residual in a frame taken under c_eff
    for _ in range(21):
        ctl.update(est(e), c_eff)
    np.testing.assert_allclose(ctl.command_rad, c_eff - 0.5 * e, atol=1e-12)
    for _ in range(21):
        ctl.update(est(e, resolved=False), c_eff)
    np.testing.assert_allclose(ctl.command_rad, c_eff - 0.2 * e, atol=1e-12)
    plain = IntegratorController(ModalDM(10, 3.0, 6.0), gain=0.5)
    for _ in range(21):
        plain.update(est(e))
    assert np.linalg.norm(plain.command_rad + aberration) > 1.0  # integrated 21 times: far past the correction