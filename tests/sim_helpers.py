"""Shared set-ups for tests that fly the simulated vehicle directly (no app)."""

from __future__ import annotations

from companion.sim.vehicle import SimVehicle, VehicleParams
from companion.sim.wind import GpsDrift, Wind
from companion.types import FlightMode


def guided_at(height_m: float, climb_m_s: float, params: VehicleParams | None = None) -> SimVehicle:
    """A calm, noise-free simulated vehicle armed in GUIDED and climbed to `height_m`."""
    v = SimVehicle(wind=Wind(0.0, 0.0, 0.0, 0), drift=GpsDrift(0.0, 30.0, 0, jitter_m=0.0), params=params, seed=0)
    v.p.imu_noise_rad = 0.0
    v.arm()
    v.set_mode(FlightMode.GUIDED)
    while v.height_above_ground() < height_m:
        v.command_velocity(0.0, 0.0, -climb_m_s, 0.0)
        v.advance(0.05)
    return v
