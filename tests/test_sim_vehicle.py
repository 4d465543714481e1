"""The simulated vehicle behaves like the autopilot it stands in for."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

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
