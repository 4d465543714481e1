"""What the autopilot tells: HEARTBEAT (true flight mode, armed, link liveness), local position and
velocity, attitude and body rates, home, landed state and the downward DISTANCE_SENSOR, folded into
one VehicleState snapshot per update; and the stream rates asked for at connect."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from companion.errors import VehicleError
from companion.io import ardupilot_modes as modes
from companion.io.mavsdk.session import (
    MAV_COMP_ID_AUTOPILOT1,
    MAV_TYPE_GCS,
    MSG_DISTANCE_SENSOR,
    MSG_HOME_POSITION,
    MSG_MISSION_CURRENT,
    Latest,
    Reader,
    Session,
    log,
)
from companion.types import Attitude, FlightMode, Ned, Range, VehicleState

if TYPE_CHECKING:
    from companion.io.mavsdk.mission import MissionSync


class Telemetry:
    """The newest of everything the autopilot reports, and its snapshot as a VehicleState.

    `on_mode` is called with the decoded mode of every HEARTBEAT (the adapter's control check)."""

    def __init__(self, session: Session, mission: MissionSync, on_mode: Callable[[FlightMode], None]) -> None:
        self._s = session
        self._mission = mission
        self._on_mode = on_mode
        self.autopilot = -1
        self.mav_type = -1
        self.mode = modes.DecodedMode(FlightMode.UNKNOWN, "unknown", -1)
        self.armed = False
        self.in_air = False
        self.position: Ned | None = None
        self.velocity: Ned | None = None
        self.attitude: Attitude | None = None
        self.home: Ned | None = None
        self.state: Latest[VehicleState] = Latest()
        self.range: Latest[Range] = Latest()
        self.tick: Latest[float] = Latest()

    @property
    def is_px4(self) -> bool:
        return self.autopilot == modes.MAV_AUTOPILOT_PX4

    def readers(self) -> dict[str, Reader]:
        """The telemetry subscriptions, by task name."""
        s = self._s
        tel, direct = s.tel, s.direct
        return {
            "heartbeat": lambda: s.pump(direct.subscribe_message("HEARTBEAT"), self._on_heartbeat),
            "home": lambda: s.pump(direct.subscribe_message("HOME_POSITION"), self._on_home),
            "posvel": lambda: s.pump(tel.subscribe_position_velocity_ned(), self._on_posvel),
            "attitude": lambda: s.pump(tel.subscribe_attitude_euler(), self._on_euler),
            "rates": lambda: s.pump(tel.subscribe_attitude_angular_velocity_body(), self._on_rates),
            "landed": lambda: s.pump(tel.subscribe_landed_state(), self._on_landed),
            "distance": lambda: s.pump(tel.subscribe_distance_sensor(), self._on_distance),
        }

    def _on_heartbeat(self, msg: Any) -> None:
        s = self._s
        f = json.loads(msg.fields_json)
        if (msg.system_id != s.sysid or msg.component_id != MAV_COMP_ID_AUTOPILOT1
                or f["autopilot"] == modes.MAV_AUTOPILOT_INVALID or f["type"] == MAV_TYPE_GCS):
            s.stats.ignored_heartbeats += 1
            return
        now = s.clock()
        s.stats.heartbeats += 1
        s.last_heartbeat_t = now
        if not s.link_ok:
            if s.stats.heartbeats > 1:
                log.warning("link to the autopilot regained")
            s.link_ok = True
        self.autopilot, self.mav_type = int(f["autopilot"]), int(f["type"])
        base_mode = int(f["base_mode"])
        self.armed = bool(base_mode & modes.MAV_MODE_FLAG_SAFETY_ARMED)
        decoded = modes.decode_heartbeat_mode(self.autopilot, self.mav_type, base_mode, int(f["custom_mode"]))
        if decoded.custom_mode != self.mode.custom_mode or decoded.mode != self.mode.mode:
            log.info("mode %s -> %s", self.mode.name, decoded.name)
        self.mode = decoded
        self._on_mode(decoded.mode)
        self.publish(now)

    def _on_home(self, msg: Any) -> None:
        f = json.loads(msg.fields_json)
        if msg.system_id != self._s.sysid:
            return
        now = self._s.clock()
        self.home = Ned(now, float(f["x"]), float(f["y"]), float(f["z"]))

    def _on_posvel(self, pv: Any) -> None:
        now = self._s.clock()
        p, v = pv.position, pv.velocity
        self.position = Ned(now, p.north_m, p.east_m, p.down_m)
        self.velocity = Ned(now, v.north_m_s, v.east_m_s, v.down_m_s)
        self.publish(now)

    def _on_euler(self, e: Any) -> None:
        now = self._s.clock()
        a = self.attitude or Attitude(now, 0.0, 0.0, 0.0)
        self.attitude = replace(a, t=now, roll=math.radians(e.roll_deg), pitch=math.radians(e.pitch_deg),
                                yaw=math.radians(e.yaw_deg))
        self.publish(now)

    def _on_rates(self, w: Any) -> None:
        if self.attitude is None:
            return
        self.attitude = replace(self.attitude, p=w.roll_rad_s, q=w.pitch_rad_s, r=w.yaw_rad_s)

    def _on_landed(self, landed: Any) -> None:
        # mavsdk LandedState: UNKNOWN 0, ON_GROUND 1, IN_AIR 2, TAKING_OFF 3, LANDING 4
        self.in_air = int(landed) in (2, 3, 4)

    def _on_distance(self, d: Any) -> None:
        pitch = d.orientation.pitch_deg % 360.0
        if abs(pitch - 270.0) > 1.0:  # only the downward sensor (MAV_SENSOR_ROTATION_PITCH_270)
            return
        now = self._s.clock()
        m, lo, hi = d.current_distance_m, d.minimum_distance_m, d.maximum_distance_m
        valid = math.isfinite(m) and lo <= m <= hi
        self.range.set(Range(now, float(m), valid, float(hi) if math.isfinite(hi) and hi > 0 else math.inf))

    def publish(self, now: float) -> None:
        """A new VehicleState from the newest of everything (once pose, attitude and HEARTBEAT are in)."""
        self.tick.set(now)
        if self.position is None or self.velocity is None or self.attitude is None or self.autopilot < 0:
            return
        m = self._mission
        self.state.set(VehicleState(
            t=now, armed=self.armed, in_air=self.in_air, mode=self.mode.mode,
            position=self.position, velocity=self.velocity, attitude=self.attitude, home=self.home,
            mission_item=m.current, mission_item_is_rtl=m.current_is_rtl(),
            extra={"custom_mode": float(self.mode.custom_mode),
                   "heartbeat_age_s": max(0.0, now - self._s.last_heartbeat_t)}))

    async def link_watch(self) -> None:
        """Declare the link lost after link_timeout_s without HEARTBEAT (states() then raises)."""
        s = self._s
        period = min(0.1, s.config.link_timeout_s / 4)
        while True:
            await asyncio.sleep(period)
            if s.link_ok and s.clock() - s.last_heartbeat_t > s.config.link_timeout_s:
                s.link_ok = False
                s.stats.link_losses += 1
                text = s.link_lost_text()
                log.error("%s", text)
                self.state.fail(VehicleError(text))
                self.tick.set(s.clock())

    async def wait_until(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Wait (checking at each telemetry update) until pred() holds; VehicleError naming `what` after
        timeout_s."""
        clock = self._s.clock
        deadline = clock() + timeout_s
        while not pred():
            left = deadline - clock()
            if left <= 0:
                raise VehicleError(f"no {what} within {timeout_s:.1f} s")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(left, 0.25)):
                    await self.tick.next()

    async def configure_rates(self) -> None:
        """Request the stream rates (all at once, so the whole takes at most one command timeout).

        A refused request is logged, not fatal: the autopilot may stream the message anyway
        (ArduPilot SRn_ parameters, PX4 MAVLink modes), and connect() checks that telemetry flows.
        """
        s = self._s
        cfg, tel = s.config, s.tel
        requests: list[tuple[str, Awaitable[Any]]] = [
            ("ATTITUDE", s.action_call("set ATTITUDE rate", tel.set_rate_attitude_euler(cfg.telemetry_rate_hz))),
            ("LOCAL_POSITION_NED", s.action_call("set LOCAL_POSITION_NED rate",
                                                 tel.set_rate_position_velocity_ned(cfg.telemetry_rate_hz))),
            ("EXTENDED_SYS_STATE", s.action_call("set EXTENDED_SYS_STATE rate",
                                                 tel.set_rate_landed_state(cfg.status_rate_hz))),
            ("DISTANCE_SENSOR", s.set_message_rate(MSG_DISTANCE_SENSOR, cfg.rangefinder_rate_hz, "DISTANCE_SENSOR")),
            ("HOME_POSITION", s.set_message_rate(MSG_HOME_POSITION, min(cfg.status_rate_hz, 1.0), "HOME_POSITION")),
        ]
        if not self.is_px4:  # PX4 sends MISSION_CURRENT on every change (and slowly besides) and refuses a rate
            requests.append(("MISSION_CURRENT", s.set_message_rate(MSG_MISSION_CURRENT, cfg.status_rate_hz,
                                                                   "MISSION_CURRENT")))
        results = await asyncio.gather(*(aw for _, aw in requests), return_exceptions=True)
        for (name, _), res in zip(requests, results, strict=True):
            if isinstance(res, VehicleError):
                s.stats.rate_requests_refused.append(name)
                log.warning("%s", res)
            elif isinstance(res, BaseException):
                raise res
