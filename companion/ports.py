"""Ports: what the landing app needs from the world. Adapters in io/ and sim/ implement them.

The control loop is driven by camera frames and uses their timestamps, so the same code runs in real
time on the drone and in lockstep (faster than real time) in the simulator.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Protocol, runtime_checkable

from companion.errors import CompanionError, SensorError, VehicleError  # noqa: F401 (re-exported)
from companion.types import FlightMode, Frame, LandingTarget, Range, Severity, VehicleState


@runtime_checkable
class Vehicle(Protocol):
    """The autopilot, seen from the companion computer."""

    async def connect(self) -> None:
        """Connect and wait until telemetry flows (bounded by the adapter's timeout)."""

    def state(self) -> VehicleState | None:
        """Newest telemetry snapshot, or None before the first one."""

    def states(self) -> AsyncIterator[VehicleState]:
        """Telemetry snapshots as they arrive (newest wins, no backlog)."""

    async def take_control(self) -> None:
        """Enter the mode that accepts velocity setpoints (ArduPilot GUIDED, PX4 Offboard)."""

    async def send_velocity(self, north: float, east: float, down: float, yaw_rate: float) -> None:
        """Velocity setpoint in NED (m/s) and yaw rate (rad/s)."""

    async def release_control(self, mode: FlightMode | None) -> None:
        """Stop streaming setpoints and switch the autopilot to `mode` (e.g. LAND, RTL, LOITER);
        None leaves the mode as it is (the pilot has taken over)."""

    async def land(self) -> None:
        """Command the autopilot's own LAND."""

    async def disarm(self) -> None:
        """Disarm (only valid on the ground)."""

    async def status_text(self, text: str, severity: Severity = Severity.INFO) -> None:
        """Send a message to the ground station (MAVLink STATUSTEXT)."""

    async def send_landing_target(self, target: LandingTarget) -> None:
        """Tell the autopilot's own precision landing where the target is (MAVLink LANDING_TARGET, in the
        frame that autopilot reads: ArduPilot body FRD, PX4 local NED)."""

    async def close(self) -> None:
        """Release the link."""


@runtime_checkable
class Camera(Protocol):
    """Async iterator of frames; newest frame wins, never a backlog."""

    def frames(self) -> AsyncIterator[Frame]: ...

    async def close(self) -> None: ...


@runtime_checkable
class Rangefinder(Protocol):
    """Async iterator of timestamped range readings."""

    def ranges(self) -> AsyncIterator[Range]: ...

    async def close(self) -> None: ...


class FrameSource(Protocol):
    """What the control loop reads: the newest camera frame, or None when none arrived in time."""

    async def next_frame(self, timeout_s: float) -> Frame | None: ...

    def want_images(self, wanted: bool) -> None:
        """Hint: the app does not need images now (a simulator may skip rendering)."""


class FrameSlot:
    """Newest-frame-wins hand-over between a producer task and the control loop (no backlog)."""

    def __init__(self) -> None:
        self._frame: Frame | None = None
        self._new = asyncio.Event()

    def put(self, frame: Frame) -> None:
        self._frame = frame
        self._new.set()

    async def next_frame(self, timeout_s: float) -> Frame | None:
        try:
            async with asyncio.timeout(timeout_s):
                await self._new.wait()
        except TimeoutError:
            return None
        self._new.clear()
        return self._frame
