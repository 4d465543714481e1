"""PI controller and the EKF-bias estimator with its innovation gate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import ControlConfig
from companion.landing.control import PositionController, height_hold
from companion.landing.estimator import BiasEstimator, Judgement


def test_pi_converges_on_a_velocity_tracking_vehicle_with_constant_disturbance() -> None:
    pc = PositionController(ControlConfig())
    x = np.array([2.0, -1.0])
    disturbance = np.array([0.15, 0.0])  # imperfect velocity tracking in wind
    v = np.zeros(2)
    for i in range(600):
        cmd = pc.update(i * 0.05, -x, 5.0)
        v += (cmd + disturbance - v) * 0.05 / 0.3
        x = x + v * 0.05
    assert float(np.hypot(*x)) < 0.02  # the integral removes the steady offset


def test_pi_integral_does_not_wind_up_on_the_approach() -> None:
    pc = PositionController(ControlConfig())
    for i in range(100):
        pc.update(i * 0.05, np.array([3.0, 0.0]), 8.0)  # far away: outside the integral zone
    assert float(np.hypot(*pc.integral)) == 0.0


def test_pi_speed_is_limited_by_height() -> None:
    c = ControlConfig()
    pc = PositionController(c)
    v = pc.update(0.0, np.array([10.0, 0.0]), 1.0)
    assert float(np.hypot(*v)) == pytest.approx(max(c.min_speed_limit_m_s, c.max_speed_per_m * 1.0))
    v = pc.update(0.05, np.array([10.0, 0.0]), 50.0)
    assert float(np.hypot(*v)) == pytest.approx(c.max_speed_m_s)


def test_height_hold_sign_and_limit() -> None:
    assert height_hold(1.0, 2.0, 1.0, 0.5) == 0.5  # too high: descend (NED down positive)
    assert height_hold(1.0, 0.8, 1.0, 0.5) == pytest.approx(-0.2)


def test_estimator_tracks_bias_and_gates_outliers() -> None:
    be = BiasEstimator(gate_sigma=4.0, gate_min_m=0.15, reject_limit=6)
    true_bias = np.array([1.5, -2.0])
    rng = np.random.default_rng(0)
    for i in range(50):
        ekf = np.array([0.1 * i, 0.0])
        vis = ekf - true_bias + rng.normal(0, 0.01, 2)
        assert be.update(i * 0.07, ekf, vis, 1e-4, 0.8).accepted
    pos = be.position(np.array([0.0, 0.0]))
    assert pos is not None and np.allclose(pos, -true_bias, atol=0.03)
    r = be.update(3.6, np.zeros(2), -true_bias + np.array([2.0, 0.0]), 1e-4, 0.9)
    assert not r.accepted  # one wrong fix never moves the estimate
    pos2 = be.position(np.zeros(2))
    assert pos2 is not None and np.allclose(pos2, pos)


def test_estimator_reinitialises_after_persistent_disagreement() -> None:
    be = BiasEstimator(reject_limit=3, reinit_consensus=0.5)
    be.update(0.0, np.zeros(2), np.zeros(2), 1e-4, 0.9)
    results = [be.update(0.1 * i, np.zeros(2), np.array([3.0, 0.0]), 1e-4, 0.9) for i in range(1, 4)]
    assert [r.accepted for r in results] == [False, False, True] and results[-1].reinitialised
    weak = BiasEstimator(reject_limit=1, reinit_consensus=0.5)
    weak.update(0.0, np.zeros(2), np.zeros(2), 1e-4, 0.9)
    assert not weak.update(0.1, np.zeros(2), np.array([3.0, 0.0]), 1e-4, 0.35).accepted


def test_a_weak_first_fix_is_outvoted_by_the_fixes_that_agree_against_it() -> None:
    """A first fix 0.6 m off at 9 m (consensus 0.23) gated out every good fix after it (0.25-0.45, below
    the strong-fix threshold) until the fix timeout: six fixes that agree among themselves and outnumber
    the filter's support restart it; six scattered ones, or six against a well-supported filter, do not."""
    rng = np.random.default_rng(1)
    good = np.array([0.96, -2.2])

    def weak_start() -> BiasEstimator:
        be = BiasEstimator(gate_sigma=4.0, gate_min_m=0.15, reject_limit=6, reinit_consensus=0.5)
        assert be.update(0.0, np.zeros(2), -np.array([0.48, -2.58]), 0.04 ** 2, 0.23).accepted
        return be

    be = weak_start()
    res = [be.update(0.1 * i, np.zeros(2), -(good + rng.normal(0, 0.03, 2)), 0.04 ** 2, 0.3) for i in range(1, 7)]
    assert [r.accepted for r in res] == [False] * 5 + [True] and res[-1].reinitialised
    pos = be.position(np.zeros(2))
    assert pos is not None and np.allclose(-pos, good, atol=0.1)
    scattered = weak_start()
    for i in range(1, 13):  # 0.6 m off in ever-changing directions: no agreement, no restart
        ang = 2.4 * i
        z = np.array([0.48, -2.58]) + 0.6 * np.array([math.cos(ang), math.sin(ang)])
        assert not scattered.update(0.1 * i, np.zeros(2), -z, 0.04 ** 2, 0.3).accepted
    strong = BiasEstimator(gate_sigma=4.0, gate_min_m=0.15, reject_limit=6, reinit_consensus=0.5)
    for i in range(20):
        strong.update(0.1 * i, np.zeros(2), -good, 0.04 ** 2, 0.6)
    wrong = good + np.array([0.6, 0.0])  # e.g. one paver period off, consistently
    assert not any(strong.update(2.0 + 0.1 * i, np.zeros(2), -wrong, 0.04 ** 2, 0.3).accepted for i in range(12))


def test_judgement_ages() -> None:
    be = BiasEstimator()
    assert be.judgement(0.0, 1.0, 5.0) is Judgement.NEVER_SEEN
    be.update(10.0, np.zeros(2), np.zeros(2), 1e-4, 0.9)
    assert be.judgement(10.5, 1.0, 5.0) is Judgement.FOUND
    assert be.judgement(12.0, 1.0, 5.0) is Judgement.RECENTLY_LOST
    assert be.judgement(16.0, 1.0, 5.0) is Judgement.LOST


def test_lead_takes_the_error_where_the_vehicle_will_be() -> None:
    """control.lead_s: moving towards the target at 0.5 m/s with 0.4 s of lead, the error counts 0.2 m
    smaller (the command brakes earlier); without lead it is the plain P term."""
    cfg = ControlConfig(ki=0.0, disturbance_gain=0.0, lead_s=0.4)
    v = PositionController(cfg).update(0.0, np.array([1.0, 0.0]), 10.0, np.array([0.5, 0.0]))
    assert v[0] == pytest.approx(cfg.kp * (1.0 - 0.4 * 0.5))
    plain = PositionController(ControlConfig(ki=0.0, disturbance_gain=0.0, lead_s=0.0))
    assert plain.update(0.0, np.array([1.0, 0.0]), 10.0, np.array([0.5, 0.0]))[0] == pytest.approx(plain.cfg.kp)


def test_bias_rate_is_the_ekf_velocity_error_the_fixes_show() -> None:
    """An EKF whose position runs off at 0.15 m/s north while the vehicle stands: the fixes move the
    bias at that rate, and the estimate carries it on between fixes."""
    est = BiasEstimator(rate_window_s=1.0)
    for i in range(15):
        t = 10.0 + i / 12.0
        est.update(t, np.array([0.15 * (t - 10.0), 0.0]), np.zeros(2), 1e-4, 0.8)
    t_last = 10.0 + 14 / 12.0
    assert est.rate(t_last) == pytest.approx([0.15, 0.0], abs=1e-6)
    ekf = np.array([0.15 * (t_last + 0.1 - 10.0), 0.0])  # 0.1 s on, the EKF has run on
    pos = est.position(ekf, t_last + 0.1)
    assert pos is not None and np.hypot(*pos) < 0.01  # the vehicle has not moved
    assert np.array_equal(est.rate(t_last + 1.5), np.zeros(2))  # no fix for longer than the window


def test_bias_rate_ignores_a_change_of_keyframe_and_short_spans() -> None:
    """A change of keyframe moves the fixes by the teach's chaining error at once: not a velocity."""
    est = BiasEstimator(rate_window_s=1.0)
    for i in range(12):
        t = 10.0 + i / 12.0
        kf, off = (3, 0.0) if i < 6 else (4, 0.2)
        est.update(t, np.array([off, 0.0]), np.zeros(2), 1e-2, 0.8, kf)
    assert est.rate(10.95) == pytest.approx([0.0, 0.0], abs=1e-9)
    short = BiasEstimator(rate_window_s=1.0)
    for i in range(3):
        short.update(10.0 + i * 0.05, np.array([0.01 * i, 0.0]), np.zeros(2), 1e-4, 0.8)
    assert np.array_equal(short.rate(10.1), np.zeros(2))  # three fixes in 0.1 s give no slope
    off = BiasEstimator()  # the default: no rate at all
    off.update(10.0, np.zeros(2), np.zeros(2), 1e-4, 0.8)
    off.update(10.5, np.array([0.1, 0.0]), np.zeros(2), 1e-4, 0.8)
    assert np.array_equal(off.rate(10.5), np.zeros(2))


def test_feedforward_is_part_of_the_command_and_of_what_the_response_model_expects() -> None:
    """The autopilot answers the command sent, feedforward included: a vehicle whose EKF velocity follows
    it exactly shows no disturbance."""
    cfg = ControlConfig(ki=0.0, lead_s=0.0)
    pc = PositionController(cfg)
    ff = np.array([0.1, -0.05])
    v = pc.update(0.0, np.zeros(2), 5.0, np.zeros(2), ff)
    assert v == pytest.approx(ff)
    vel = np.zeros(2)
    for k in range(1, 40):
        vel = vel + (v - vel) * (1 - math.exp(-0.05 / cfg.response_tau_s)) if k * 0.05 > cfg.response_delay_s else vel
        v = pc.update(k * 0.05, np.zeros(2), 5.0, vel, ff)
    assert np.hypot(*pc.disturbance) < 0.02
    assert v == pytest.approx(ff, abs=0.02)


def test_lead_takes_the_vehicle_velocity_less_the_ekf_error() -> None:
    """With the EKF's velocity error as feedforward, the lead uses the vehicle's own velocity: an EKF
    that reads 0.2 m/s while the vehicle stands adds no lead."""
    cfg = ControlConfig(ki=0.0, disturbance_gain=0.0, lead_s=0.5)
    ff = np.array([0.2, 0.0])
    v = PositionController(cfg).update(0.0, np.array([1.0, 0.0]), 10.0, np.array([0.2, 0.0]), ff)
    assert v[0] == pytest.approx(cfg.kp * 1.0 + 0.2)
