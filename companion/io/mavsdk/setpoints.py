"""The setpoint stream: from take_control() until release, a task re-sends the newest velocity setpoint
at VehicleConfig.setpoint_rate_hz; if the core sends none for setpoint_watchdog_s it sends zero velocity
(the vehicle holds) until the core resumes. It runs on the application's event loop on purpose: if the
whole process stalls, the stream stalls with it and the autopilot's own GUIDED / offboard timeout stops
the vehicle."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from dataclasses import dataclass

from companion.errors import VehicleError
from companion.io.mavsdk.session import MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED, Session, log

#: SET_POSITION_TARGET type_mask: ignore position (1|2|4), acceleration (64|128|256) and yaw (1024)
VELOCITY_YAW_RATE_MASK = 1 | 2 | 4 | 64 | 128 | 256 | 1024


@dataclass(slots=True)
class Setpoint:
    north: float = 0.0
    east: float = 0.0
    down: float = 0.0
    yaw_rate: float = 0.0


class SetpointStream:
    """SET_POSITION_TARGET_LOCAL_NED with NED velocity and yaw rate, re-sent by its own task."""

    def __init__(self, session: Session) -> None:
        self._s = session
        self._setpoint = Setpoint()
        self._setpoint_t = -math.inf
        self._last_sent_t = -math.inf
        self._task: asyncio.Task[None] | None = None
        self._watchdog_latched = False
        self._send_error_latched = False

    def start(self) -> None:
        """Begin with zero velocity (the hold); the task is started unless it runs already."""
        self._setpoint = Setpoint()
        self._setpoint_t = self._s.clock()
        self._watchdog_latched = False
        if self._task is None or self._task.done():
            self._task = self._s.spawn("setpoints", self._run())

    def cancel(self) -> None:
        """Stop the task now, without waiting (someone else took the vehicle)."""
        if self._task is not None:
            self._task.cancel()

    async def stop(self) -> None:
        """Stop the task and wait until it has ended."""
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def update(self, north: float, east: float, down: float, yaw_rate: float) -> None:
        """The newest setpoint: sent now (the link permitting) and re-sent by the stream."""
        self._setpoint = Setpoint(north, east, down, yaw_rate)
        self._setpoint_t = self._s.clock()
        if self._watchdog_latched:
            self._watchdog_latched = False
            log.info("setpoints resumed")
        self._s.require_link("send setpoint")
        await self._send(self._setpoint)

    async def _run(self) -> None:
        s = self._s
        period = 1.0 / s.config.setpoint_rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            now = s.clock()
            sp = self._setpoint
            if now - self._setpoint_t > s.config.setpoint_watchdog_s:
                if not self._watchdog_latched:
                    self._watchdog_latched = True
                    s.stats.watchdog_trips += 1
                    log.warning("no setpoint from the core for %.2f s: sending zero velocity",
                                now - self._setpoint_t)
                sp = Setpoint()
            if now - self._last_sent_t >= 0.5 * period:
                await self._send(sp)
            next_t += period
            delay = next_t - loop.time()
            if delay < -period:  # fell behind (loop stalled): restart the schedule
                next_t, delay = loop.time(), 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def _send(self, sp: Setpoint) -> None:
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        s = self._s
        fields = {"time_boot_ms": s.boot_ms(), "target_system": s.sysid,
                  "target_component": MAV_COMP_ID_AUTOPILOT1, "coordinate_frame": MAV_FRAME_LOCAL_NED,
                  "type_mask": VELOCITY_YAW_RATE_MASK, "vx": sp.north, "vy": sp.east, "vz": sp.down,
                  "yaw_rate": sp.yaw_rate}
        msg = MavlinkMessage("SET_POSITION_TARGET_LOCAL_NED", 0, 0, s.sysid, MAV_COMP_ID_AUTOPILOT1,
                             json.dumps(fields))
        self._last_sent_t = s.clock()
        try:
            await s.send_message("send setpoint", msg)
        except VehicleError as e:
            s.stats.setpoint_send_errors += 1
            if not self._send_error_latched:
                self._send_error_latched = True
                log.error("%s", e)
            return
        self._send_error_latched = False
        s.stats.setpoints_sent += 1
