"""A Camera port for SITL flights: frames rendered from SITL's true pose (SIM_STATE).

SITL has no camera. The bridge asks ArduPilot for SIM_STATE (ground truth of the simulated vehicle:
attitude, body rates, geodetic position), converts it to NED metres relative to the true takeoff
point, and renders the downward fisheye view with the project's renderer, off the event loop. Frames
carry the time the pose arrived (the vehicle adapter's monotonic clock); the newest pose wins.

It also keeps the newest true position, which the landing tests use to measure the landing error
against the true takeoff point rather than against the (drifting) EKF estimate.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.types import Frame

MSG_SIM_STATE = 108
EARTH_RADIUS_M = 6378137.0


class PoseSource(Protocol):
    """What the bridge needs from the vehicle adapter (MavsdkVehicle provides it)."""

    def messages(self, name: str) -> AsyncIterator[dict[str, Any]]: ...

    async def set_message_rate(self, message_id: int, rate_hz: float, name: str = "") -> None: ...


class ImageRenderer(Protocol):
    def render(self, position_ned: Any, roll: float, pitch: float, yaw: float,
               body_rates: tuple[float, float, float] = ..., exposure: float = ..., t: float = ...) -> Any: ...


@dataclass(frozen=True, slots=True)
class TruePose:
    """SITL ground truth: NED (m) from the true takeoff point (ground level), attitude (rad), rates (rad/s)."""

    t: float
    north: float
    east: float
    down: float
    roll: float
    pitch: float
    yaw: float
    p: float
    q: float
    r: float

    def position(self) -> NDArray[np.float64]:
        return np.array([self.north, self.east, self.down])


def sim_state_pose(fields: dict[str, Any], origin_lat_e7: int, origin_lon_e7: int, ground_alt_m: float,
                   t: float) -> TruePose:
    """Convert SIM_STATE fields (lat/lon in degE7, alt AMSL m) to a TruePose."""
    lat_e7 = int(fields.get("lat_int") or round(float(fields["lat"])))
    lon_e7 = int(fields.get("lon_int") or round(float(fields["lon"])))
    lat0 = math.radians(origin_lat_e7 * 1e-7)
    north = math.radians((lat_e7 - origin_lat_e7) * 1e-7) * EARTH_RADIUS_M
    east = math.radians((lon_e7 - origin_lon_e7) * 1e-7) * EARTH_RADIUS_M * math.cos(lat0)
    down = ground_alt_m - float(fields["alt"])
    return TruePose(t, north, east, down, float(fields["roll"]), float(fields["pitch"]), float(fields["yaw"]),
                    float(fields["xgyro"]), float(fields["ygyro"]), float(fields["zgyro"]))


class SitlCamera:
    """Camera port over SITL ground truth. `home` is SITL's --home "lat,lon,alt,yaw" (the takeoff point)."""

    def __init__(self, source: PoseSource, renderer: ImageRenderer, home: str, fps: float = 15.0,
                 pose_rate_hz: float = 50.0, min_height_m: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        lat, lon, alt, *_ = (float(x) for x in home.split(","))
        self._origin = (round(lat * 1e7), round(lon * 1e7))
        self._ground_alt = alt
        self._source = source
        self._renderer = renderer
        self._period = 1.0 / fps
        self._pose_rate_hz = pose_rate_hz
        self._min_height = min_height_m
        self._clock = clock
        self._pose: TruePose | None = None
        self._closed = False
        self._reader: asyncio.Task[None] | None = None

    @property
    def truth(self) -> TruePose | None:
        """Newest true pose (None before the first SIM_STATE)."""
        return self._pose

    async def start(self) -> None:
        """Request SIM_STATE and start following it."""
        await self._source.set_message_rate(MSG_SIM_STATE, self._pose_rate_hz, "SIM_STATE")
        self._reader = asyncio.get_running_loop().create_task(self._follow(), name="sitl.sim_state")

    async def _follow(self) -> None:
        async for fields in self._source.messages("SIM_STATE"):
            self._pose = sim_state_pose(fields, *self._origin, self._ground_alt, self._clock())

    async def frames(self) -> AsyncIterator[Frame]:
        """Rendered frames at `fps` from the newest true pose; skips while the camera is at the ground."""
        seq = 0
        next_t = self._clock()
        while not self._closed:
            pose = self._pose
            if pose is not None:
                cam = pose.position()
                cam[2] = min(cam[2], -self._min_height)  # the lens never goes below the ground plane
                image = await asyncio.to_thread(self._renderer.render, cam, pose.roll, pose.pitch, pose.yaw,
                                                (pose.p, pose.q, pose.r), 1.0, pose.t)
                yield Frame(pose.t, np.asarray(image, np.uint8), seq)
                seq += 1
            next_t += self._period
            await asyncio.sleep(max(0.0, next_t - self._clock()))
            if self._clock() - next_t > self._period:  # rendering is slower than fps: newest pose wins
                next_t = self._clock()

    async def close(self) -> None:
        self._closed = True
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader
