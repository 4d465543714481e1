"""PI position control with anti-windup and height-scaled speed limits (thesis §3.5)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from companion.config import ControlConfig

F64 = NDArray[np.float64]


class PositionController:
    """Horizontal velocity command from a horizontal position error (NED, metres)."""

    def __init__(self, cfg: ControlConfig) -> None:
        self.cfg = cfg
        self.integral = np.zeros(2)
        self.t_last: float | None = None
        self.disturbance = np.zeros(2)
        self.last_cmd: F64 | None = None
        #: the velocity the autopilot should have now, answering the commands sent (its response model)
        self.expected_velocity: F64 | None = None
        self._sent: deque[tuple[float, F64]] = deque()
        self._before: F64 = np.zeros(2)  # what the vehicle did before the first command

    def reset(self) -> None:
        self.integral = np.zeros(2)
        self.t_last = None
        self.disturbance = np.zeros(2)
        self.last_cmd = None
        self.expected_velocity = None
        self._sent.clear()
        self._before = np.zeros(2)

    def _expect(self, t: float, dt: float) -> F64:
        """Advance the model of the autopilot's velocity response (dead time, then first order) to `t`."""
        c = self.cfg
        assert self.expected_velocity is not None
        cutoff = t - c.response_delay_s
        while len(self._sent) > 1 and self._sent[1][0] <= cutoff + 1e-9:
            self._before = self._sent.popleft()[1]
        if self._sent and self._sent[0][0] <= cutoff + 1e-9:
            self._before = self._sent.popleft()[1]
        u = self._before
        k = 1.0 - math.exp(-dt / c.response_tau_s) if c.response_tau_s > 0.0 else 1.0
        self.expected_velocity = self.expected_velocity + (u - self.expected_velocity) * k
        return self.expected_velocity

    def speed_limit(self, height_m: float) -> float:
        c = self.cfg
        return min(c.max_speed_m_s, max(c.min_speed_limit_m_s, c.max_speed_per_m * max(height_m, 0.0)))

    def update(self, t: float, error_ne: F64, height_m: float, velocity_ne: F64 | None = None,
               feedforward_ne: F64 | None = None) -> F64:
        """Velocity (north, east) in m/s that drives `error_ne` (target minus position) to zero.

        `feedforward_ne` is added to the command (inside the speed limit, and in what the response model
        expects): the EKF's velocity error the fixes show, which the autopilot's velocity loop, flying on
        the EKF, would otherwise carry the vehicle at.

        With the vehicle's measured velocity, the difference between the velocity the autopilot should
        have by now (the commands sent, through a model of its response: response_delay_s of dead time,
        then a first-order lag of response_tau_s) and the one it has (gusts its velocity loop has not
        caught yet) is low-passed and fed back against itself: a disturbance observer that stiffens the
        vehicle from outside the autopilot. Without the response model the autopilot's own lag would
        read as a disturbance, and the feedback would raise the loop gain where the autopilot lags most.
        """
        c = self.cfg
        dt = 0.0 if self.t_last is None else min(max(t - self.t_last, 0.0), 0.5)
        self.t_last = t
        if velocity_ne is not None and c.lead_s > 0.0:  # where the vehicle will be when this command acts
            moving = np.asarray(velocity_ne, dtype=float)  # at the EKF's velocity less its error
            if feedforward_ne is not None:
                moving = moving - np.asarray(feedforward_ne, dtype=float)
            error_ne = np.asarray(error_ne, dtype=float) - c.lead_s * moving
        if velocity_ne is not None and c.disturbance_gain > 0.0:
            vel = np.asarray(velocity_ne, dtype=float)
            if self.expected_velocity is None:
                self.expected_velocity, self._before = vel.copy(), vel.copy()
            else:
                miss = vel - self._expect(t, dt)
                self.disturbance += (miss - self.disturbance) * min(1.0, dt / c.disturbance_tau_s)
        limit = self.speed_limit(height_m)
        e = np.asarray(error_ne, dtype=float)
        p = c.kp * e
        if float(np.hypot(*e)) < c.integral_zone_m:  # integral separation: no windup on the approach
            self.integral = self.integral + c.ki * e * dt
        n = float(np.hypot(*self.integral))
        if n > c.integral_limit_m_s:  # anti-windup: bound the integral term itself
            self.integral *= c.integral_limit_m_s / n
        v = p + self.integral - c.disturbance_gain * self.disturbance
        if feedforward_ne is not None:
            v = v + np.asarray(feedforward_ne, dtype=float)
        speed = float(np.hypot(*v))
        if speed > limit:
            v *= limit / speed
            # conditional integration: do not let the integral grow while saturated
            if float(np.hypot(*e)) < c.integral_zone_m:
                self.integral -= c.ki * e * dt
        self.last_cmd = v.copy()
        self._sent.append((t, v.copy()))
        return v


def height_hold(target_m: float, height_m: float, kp: float, max_rate_m_s: float) -> float:
    """Down velocity (m/s, NED: positive descends) that holds `target_m` above ground."""
    vd = kp * (height_m - target_m)
    return float(max(-max_rate_m_s, min(max_rate_m_s, vd))) if math.isfinite(vd) else 0.0
