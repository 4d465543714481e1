"""Short histories of the vehicle's streams, to see the vehicle as it was when a frame was exposed.

A frame's time stamp is the driver's (after readout); its exposure was `camera.latency_s` earlier, and
the vehicle has moved and turned since. The vision must project the frame with the attitude of its
exposure, and the estimator must compare the visual position with the EKF position of that moment (it
then carries the correction forward to now through the EKF: companion.landing.estimator). Each stream
(position, velocity, attitude) has its own time stamps; each is interpolated on its own.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import replace

from companion.types import Attitude, Ned, VehicleState

#: how far back the history reaches (s)
HISTORY_S = 2.0


def _lerp(a: float, b: float, w: float) -> float:
    return a + (b - a) * w


def _lerp_angle(a: float, b: float, w: float) -> float:
    d = math.atan2(math.sin(b - a), math.cos(b - a))
    return math.atan2(math.sin(a + d * w), math.cos(a + d * w))


class StreamHistory:
    """Samples of one stream by their own time; `at(t)` interpolates between the two around t (the
    nearest sample outside the span)."""

    def __init__(self) -> None:
        self._t: deque[float] = deque()
        self._v: deque[Ned | Attitude] = deque()

    def add(self, t: float, value: Ned | Attitude) -> None:
        if self._t and t <= self._t[-1]:
            return  # the same sample again (telemetry without a new message), or out of order
        self._t.append(t)
        self._v.append(value)
        while self._t and self._t[0] < t - HISTORY_S:
            self._t.popleft()
            self._v.popleft()

    def at(self, t: float) -> Ned | Attitude | None:
        if not self._t:
            return None
        ts = list(self._t)
        i = bisect.bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self._v[i]
        if i == 0:
            return self._v[0]
        if i >= len(ts):
            return self._v[-1]
        a, b = self._v[i - 1], self._v[i]
        w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
        if isinstance(a, Attitude) and isinstance(b, Attitude):
            return Attitude(t, _lerp(a.roll, b.roll, w), _lerp(a.pitch, b.pitch, w), _lerp_angle(a.yaw, b.yaw, w),
                            _lerp(a.p, b.p, w), _lerp(a.q, b.q, w), _lerp(a.r, b.r, w))
        assert isinstance(a, Ned) and isinstance(b, Ned)
        return Ned(t, _lerp(a.north, b.north, w), _lerp(a.east, b.east, w), _lerp(a.down, b.down, w))


class VehicleHistory:
    """The vehicle's position, velocity and attitude over the last HISTORY_S seconds."""

    def __init__(self) -> None:
        self.position = StreamHistory()
        self.velocity = StreamHistory()
        self.attitude = StreamHistory()

    def add(self, vs: VehicleState) -> None:
        self.position.add(vs.position.t, vs.position)
        self.velocity.add(vs.velocity.t, vs.velocity)
        self.attitude.add(vs.attitude.t, vs.attitude)

    def at(self, vs: VehicleState, t: float) -> VehicleState:
        """`vs` with its position, velocity and attitude as they were at time t (the newest snapshot's
        other fields: mode, armed, home); `vs` itself when t is its own time or no history reaches it."""
        if t >= vs.position.t and t >= vs.attitude.t and t >= vs.velocity.t:
            return vs
        pos, vel, att = self.position.at(t), self.velocity.at(t), self.attitude.at(t)
        return replace(vs, position=pos if isinstance(pos, Ned) else vs.position,
                       velocity=vel if isinstance(vel, Ned) else vs.velocity,
                       attitude=att if isinstance(att, Attitude) else vs.attitude)

    def at_exposure(self, vs: VehicleState, h: float | None, exposure_t: float) \
            -> tuple[VehicleState, float | None]:
        """The vehicle and its height as they were at a frame's exposure: the attitude that projects the
        frame, the EKF position its fix is compared with; the height is raised by what it sank since."""
        past = self.at(vs, exposure_t)
        if past is vs or h is None:
            return past, h
        return past, h + (vs.position.down - past.position.down)
