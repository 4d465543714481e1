"""The simulated vehicle behaves like the autopilot it stands in for."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from sim_helpers import guided_at

from companion.ports import VehicleError
from companion.sim.vehicle import MissionItem, SimVehicle, VehicleParams
from companion.sim.wind import GpsDrift, Wind
from companion.types import FlightMode


def make(wind: float = 0.0, gust: float = 0.0, drift: float = 2.0, final: float = 0.0, seed: int = 1) -> SimVehicle:
    return SimVehicle(wind=Wind(wind, gust, 45.0, seed), drift=GpsDrift(drift, 30.0, seed),
                      params=VehicleParams(rtl_alt_final_m=final, rtl_alt_m=10.0), seed=seed)


def fly_mission(v: SimVehicle, limit_s: float = 200.0) -> None:
    v.arm()
    v.start_mission([MissionItem(0, 0, 10, 1.0), MissionItem(25, 10, 10, 5.0), MissionItem(rtl=True)])
    while v.t < limit_s and v.armed:
        v.advance(1 / 15)


def test_plain_rtl_lands_at_believed_home_metres_off() -> None:
    v = make(drift=2.0)
    fly_mission(v)
    assert not v.armed and v.touchdown is not None
    err = float(np.hypot(*(v.touchdown.position[:2] - v.takeoff_truth[:2])))  # type: ignore[index]
    assert 1.5 < err < 2.5  # the GPS drift, not the takeoff point
    assert [m for _, m in v.log.modes][:3] == ["AUTO", "RTL", "LAND"]


def test_rtl_with_final_altitude_loiters_there() -> None:
    v = make(final=8.0)
    fly_mission(v, limit_s=120.0)
    assert v.armed and v.mode is FlightMode.RTL
    assert v.height_above_ground() == pytest.approx(8.0, abs=0.4)


def test_guided_velocity_and_timeout_stop() -> None:
    v = make()
    v.arm()
    v.start_mission([MissionItem(0, 0, 5, 1.0)])
    while v.height_above_ground() < 4.9:
        v.advance(0.1)
    asyncio.run(v.take_control())
    asyncio.run(v.send_velocity(1.0, 0.0, 0.0, 0.0))
    for _ in range(20):
        v.advance(0.1)
    assert v.vel[0] == pytest.approx(1.0, abs=0.1)
    for _ in range(40):  # no setpoint for 4 s: GUIDED stops the vehicle
        v.advance(0.1)
    assert abs(v.vel[0]) < 0.15


def test_wind_tilts_and_pushes_but_position_is_held() -> None:
    v = make(wind=8.0, gust=15.0, drift=0.0)
    v.arm()
    v.start_mission([MissionItem(0, 0, 5, 1.0)])
    tilts = []
    for _ in range(600):
        v.advance(1 / 15)
        tilts.append(math.hypot(v.roll, v.pitch))
    assert max(tilts) > math.radians(8)  # leaning into the wind
    assert float(np.hypot(*v.pos[:2])) < 1.5


def test_refuses_non_finite_setpoints_and_disarm_in_air() -> None:
    v = make()
    v.arm()
    v.start_mission([MissionItem(0, 0, 3, 1.0)])
    for _ in range(50):
        v.advance(0.1)
    asyncio.run(v.take_control())
    with pytest.raises(VehicleError):
        asyncio.run(v.send_velocity(math.nan, 0, 0, 0))
    with pytest.raises(VehicleError):
        asyncio.run(v.disarm())


def test_deterministic() -> None:
    a, b = make(wind=5, gust=10, seed=3), make(wind=5, gust=10, seed=3)
    fly_mission(a)
    fly_mission(b)
    assert a.touchdown is not None and b.touchdown is not None
    assert np.array_equal(a.touchdown.position, b.touchdown.position)


def _guided_step(step: float, params: VehicleParams | None = None) -> tuple[list[float], list[float], list[float]]:
    """Hover at 2 m in GUIDED, then a north velocity step at t = 0: (times, velocities, shaped accelerations)."""
    v = guided_at(2.0, 1.0, params)
    for _ in range(80):
        v.command_velocity(0.0, 0.0, 0.0, 0.0)
        v.advance(0.05)
    t0 = v.t
    ts, vs, acc = [], [], []
    for k in range(600):
        if k % 5 == 0:  # setpoints at 20 Hz
            v.command_velocity(step, 0.0, 0.0, 0.0)
        v.advance(0.01, substep=0.01)
        ts.append(v.t - t0)
        vs.append(float(v.vel[0]))
        acc.append(float(v.guided.des_acc[0]))
    return ts, vs, acc


@pytest.mark.parametrize("step", [1.0, 0.3])
def test_guided_velocity_step_is_shaped_like_arducopter(step: float) -> None:
    """ArduCopter SITL (default tuning): ~0.3-0.4 s before 10 %, 50 % at 0.6-0.7 s, ~10-14 % overshoot."""
    ts, vs, acc = _guided_step(step)
    t = np.array(ts)
    v = np.array(vs) / step
    t10 = float(t[np.argmax(v >= 0.1)])
    t50 = float(t[np.argmax(v >= 0.5)])
    assert 0.25 <= t10 <= 0.5
    assert 0.5 <= t50 <= 0.9
    assert 0.05 <= v.max() - 1.0 <= 0.2
    assert abs(v[-1] - 1.0) < 0.05  # settled within 6 s
    p = VehicleParams()
    a = np.array(acc)
    assert np.abs(a).max() <= p.wp_accel_m_s2 + 1e-6  # WP_ACC
    assert np.abs(np.diff(a)).max() / 0.01 <= p.psc_jerk_m_s3 + 1e-6  # PSC_JERK_NE


def test_guided_without_shaping_is_the_fast_pi_loop() -> None:
    ts, vs, _ = _guided_step(1.0, VehicleParams(guided_shaping=False))
    t = np.array(ts)
    assert float(t[np.argmax(np.array(vs) >= 0.5)]) < 0.4
