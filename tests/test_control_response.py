"""The disturbance observer of the position controller expects the autopilot's own response lag.

A vehicle that answers velocity commands the way ArduCopter's GUIDED does (dead time, then a lag) is
not disturbed: the estimate must stay near zero while the command moves, and find a real gust; the
hold on the ArduCopter-like simulated vehicle must not circle.
"""

from __future__ import annotations

import math

import numpy as np
from sim_helpers import guided_at

from companion.config import ControlConfig
from companion.landing.control import PositionController

DT = 1.0 / 15.0


class LaggedVehicle:
    """Velocity = command after `delay` s, through a first-order lag `tau`, plus a gust."""

    def __init__(self, delay: float, tau: float) -> None:
        self.delay, self.tau = delay, tau
        self.queue: list[tuple[float, np.ndarray]] = []
        self.u = np.zeros(2)
        self.v = np.zeros(2)
        self.x = np.zeros(2)

    def step(self, t: float, cmd: np.ndarray, gust: np.ndarray) -> None:
        self.queue.append((t, cmd.copy()))
        while self.queue and self.queue[0][0] <= t - self.delay + 1e-9:
            self.u = self.queue.pop(0)[1]
        self.v = self.v + (self.u - self.v) * (1.0 - math.exp(-DT / self.tau))
        self.x = self.x + (self.v + gust) * DT


def test_the_autopilot_lag_is_not_a_disturbance_but_a_gust_is() -> None:
    cfg = ControlConfig()
    pc = PositionController(cfg)
    veh = LaggedVehicle(cfg.response_delay_s, cfg.response_tau_s)
    target = np.array([0.6, 0.0])
    worst = 0.0
    for k in range(150):  # 10 s approach and hold, no wind
        t = k * DT
        cmd = pc.update(t, target - veh.x, 2.0, veh.v.copy())
        veh.step(t, cmd, np.zeros(2))
        worst = max(worst, float(np.hypot(*pc.disturbance)))
    assert worst < 0.06  # the lag alone: next to nothing to fight (expecting no lag: ~0.6 m/s here)
    gust = np.array([0.0, 0.25])
    for k in range(150, 300):
        t = k * DT
        cmd = pc.update(t, target - veh.x, 2.0, veh.v + gust)
        veh.step(t, cmd, gust)
    assert pc.disturbance[1] > 0.1  # a gust the autopilot has not caught is found


def test_hold_on_the_arducopter_like_vehicle_does_not_circle() -> None:
    v = guided_at(1.0, 0.5)
    target = v.pos[:2] + np.array([0.3, -0.2])
    pc = PositionController(ControlConfig())
    errors = []
    for _ in range(int(30 / DT)):
        cmd = pc.update(v.t, target - v.pos[:2], 1.0, v.vel[:2].copy())
        v.command_velocity(float(cmd[0]), float(cmd[1]), 0.0, 0.0)
        v.advance(DT)
        errors.append(float(np.hypot(*(target - v.pos[:2]))))
    assert max(errors[int(12 / DT):]) < 0.03  # settled at the 1 m hold, no limit cycle
