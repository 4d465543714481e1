"""The Vehicle port over MAVSDK (mavsdk 4.x, ctypes over the C++ library, no mavsdk_server).

ArduCopter is the primary target, PX4 the second. What comes from where:

- MAVSDK plugins: connection and discovery (`Mavsdk.first_autopilot`), local position and velocity
  (`Telemetry.position_velocity_ned`), attitude and body rates (`attitude_euler`,
  `attitude_angular_velocity_body`), landed state, distance sensor, stream rates of those
  (`Telemetry.set_rate_*`), arm / disarm / takeoff / land (`Action`), mission progress and the mission
  itself (`MissionRaw`: the high-level Mission plugin mishandles ArduPilot's seq 0, the home item),
  STATUSTEXT (`ServerUtility`), parameters (`Param`). The mission is downloaded at connect, when MAVSDK
  reports it changed, and again whenever MISSION_CURRENT (its total, read through MavlinkDirect, or its
  current item) disagrees with the downloaded one: a mission uploaded later by another ground station
  is noticed that way. MAVSDK's own progress total cannot serve: it is the size of MAVSDK's last download.
- `MavlinkDirect` only where MAVSDK has no call:
  * HEARTBEAT, for the true flight mode: MAVSDK's flight-mode enum is PX4's and folds ArduCopter's
    LOITER and BRAKE into HOLD (see ardupilot_modes.py); armed comes from the same message.
  * MAV_CMD_DO_SET_MODE: MAVSDK cannot select GUIDED or most other ArduCopter modes.
  * SET_POSITION_TARGET_LOCAL_NED with NED velocity and yaw *rate*: MAVSDK's Offboard takes NED velocity
    only with an absolute yaw, and it re-sends the last setpoint from its own thread, which would hide a
    stalled control loop. The adapter streams setpoints itself (see "Setpoint stream").
  * MAV_CMD_SET_MESSAGE_INTERVAL for DISTANCE_SENSOR, MISSION_CURRENT and HOME_POSITION, which have no
    `set_rate_*` call; HOME_POSITION for home in local NED (MAVSDK's Home is geodetic only);
    NAMED_VALUE_FLOAT for live figures; any other message by name (`messages()`, e.g. SITL's SIM_STATE).

The parts, one job each, live in companion.io.mavsdk: `session` (plugins, tasks, bounded calls),
`telemetry`, `mission` (mission sync) and `setpoints` (the setpoint stream); this class is the one
Vehicle port over them.

Setpoint stream: from take_control() until release_control()/land(), a task re-sends the newest setpoint
at VehicleConfig.setpoint_rate_hz; if the core sends none for setpoint_watchdog_s it sends zero velocity
(the vehicle holds) until the core resumes. The stream runs on the application's event loop on purpose:
if the whole process stalls, the stream stalls with it and ArduCopter's GUIDED timeout (GUID_TIMEOUT,
~3 s) or PX4's offboard loss failsafe stops the vehicle.

The pilot always wins: when the mode leaves GUIDED/Offboard while the adapter holds control, it stops
streaming at once, refuses further setpoints, and a later release_control() does not switch the mode.

Failures: every await is bounded by a timeout and raises VehicleError. A link without HEARTBEAT for
link_timeout_s is "lost": state() keeps the last snapshot (its `t` shows its age), states() raises,
commands fail at once instead of waiting for MAVSDK's retries. Status text and NAMED_VALUE_FLOAT are side
channels: they never raise, a failure is logged once.
"""


from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np

from companion.config import VehicleConfig
from companion.errors import VehicleError
from companion.geometry import r_world_body
from companion.io import ardupilot_modes as modes
from companion.io.mavsdk.mission import MissionSync
from companion.io.mavsdk.session import (
    LANDING_TARGET_TYPE_VISION,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_FRAME_BODY_FRD,
    MAV_FRAME_LOCAL_NED,
    LinkStats,
    Session,
    install_mavsdk_log_bridge,
)
from companion.io.mavsdk.setpoints import SetpointStream
from companion.io.mavsdk.telemetry import Telemetry
from companion.types import FlightMode, LandingTarget, Range, Severity, VehicleState

log = logging.getLogger(__name__)

STATUSTEXT_CHUNK = 50
#: get_all_params() waits this long by default (a full table over a slow telemetry radio takes a while)
PARAM_LIST_TIMEOUT_S = 60.0
NAMED_VALUE_NAME_MAX = 10

def chunk_text(text: str, size: int = STATUSTEXT_CHUNK) -> list[str]:
    """Split text into STATUSTEXT-sized pieces, at spaces where possible."""
    text = " ".join(text.split())
    chunks: list[str] = []
    while len(text) > size:
        cut = text.rfind(" ", 0, size + 1)
        if cut <= 0:
            cut = size
        chunks.append(text[:cut].rstrip())
        text = text[cut:].lstrip()
    if text or not chunks:
        chunks.append(text)
    return chunks


class MavsdkVehicle:
    """The Vehicle port for ArduCopter (GUIDED) and PX4 (Offboard) over MAVSDK.

    `clock` is the monotonic clock used for every timestamp (VehicleState.t, Range.t).
    """

    def __init__(self, config: VehicleConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._s = Session(config, clock)
        self._mission = MissionSync(self._s, lambda now: self._tel.publish(now), lambda: self.is_px4)
        self._tel = Telemetry(self._s, self._mission, self._check_control)
        self._stream = SetpointStream(self._s)
        # control
        self._in_control = False
        self._control_confirmed = False
        self._control_lost_to: FlightMode | None = None
        self._releasing_to: FlightMode | None = None  # release_control() is asking for this mode
        self._side_error_latched = False

    @property
    def stats(self) -> LinkStats:
        """Counters for logs and tests."""
        return self._s.stats

    # ------------------------------------------------------------------ connection

    async def connect(self) -> None:
        """Find the autopilot at config.url and wait for heartbeat, attitude and local position."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

        s, tel = self._s, self._tel
        if s.sdk is not None:
            raise VehicleError("already connected")
        install_mavsdk_log_bridge()
        cfg = self.config
        deadline = s.clock() + cfg.connect_timeout_s
        s.sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await s.bounded(f"open {cfg.url}", s.sdk.add_any_connection(cfg.url), cfg.command_timeout_s)
            system = await s.bounded(
                f"find an autopilot at {cfg.url}", s.sdk.first_autopilot(timeout_s=cfg.connect_timeout_s),
                cfg.connect_timeout_s + 1.0)
            if system is None:
                raise VehicleError(f"no autopilot at {cfg.url} within {cfg.connect_timeout_s:g} s")
            s.attach(system, await system.get_system_id())
            s.start_readers(tel.readers() | self._mission.readers())
            s.spawn("link", tel.link_watch())
            await tel.wait_until(lambda: tel.autopilot >= 0, deadline - s.clock(), "a HEARTBEAT")
            self._check_flavour()
            if cfg.configure_rates:
                await tel.configure_rates()
            await tel.wait_until(lambda: tel.position is not None, deadline - s.clock(),
                                 "local position (LOCAL_POSITION_NED; is the EKF origin set?)")
            await tel.wait_until(lambda: tel.attitude is not None, deadline - s.clock(), "attitude (ATTITUDE)")
            s.spawn("mission", self._mission.run())
        except BaseException:
            await self.close()
            raise
        log.info("connected to %s (system %d, %s, mode %s)", cfg.url, s.sysid, self.autopilot_name,
                 tel.mode.name)

    def _check_flavour(self) -> None:
        tel = self._tel
        want = {"ardupilot": modes.MAV_AUTOPILOT_ARDUPILOTMEGA, "px4": modes.MAV_AUTOPILOT_PX4}[
            self.config.autopilot]
        if tel.autopilot != want:
            raise VehicleError(f"vehicle.autopilot is {self.config.autopilot!r} but the autopilot reports "
                               f"MAV_AUTOPILOT {tel.autopilot} ({self.autopilot_name})")
        if tel.autopilot == modes.MAV_AUTOPILOT_ARDUPILOTMEGA and tel.mav_type not in modes.COPTER_MAV_TYPES:
            raise VehicleError(f"MAV_TYPE {tel.mav_type} is not a multirotor flown by ArduCopter")

    @property
    def autopilot_name(self) -> str:
        return {modes.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", modes.MAV_AUTOPILOT_PX4: "PX4"}.get(
            self._tel.autopilot, f"autopilot {self._tel.autopilot}")

    @property
    def is_px4(self) -> bool:
        return self._tel.is_px4

    @property
    def link_ok(self) -> bool:
        """HEARTBEATs arrive (newer than link_timeout_s)."""
        return self._s.link_ok

    @property
    def in_control(self) -> bool:
        """Setpoints are being streamed (take_control done, not released, not taken over)."""
        return self._in_control

    @property
    def control_lost_to(self) -> FlightMode | None:
        """The mode someone else switched to while the adapter held control, else None."""
        return self._control_lost_to

    @property
    def mode_name(self) -> str:
        """The autopilot's own name of its current mode (e.g. 'GUIDED', 'PX4 4.5')."""
        return self._tel.mode.name

    async def close(self) -> None:
        """Stop the stream and the readers and release the link. Safe to call twice."""
        if self._s.closed:
            return
        self._s.closed = True
        await self._stream.stop()
        await self._s.close()

    # ------------------------------------------------------------------ telemetry

    def state(self) -> VehicleState | None:
        return self._tel.state.value

    async def states(self) -> AsyncIterator[VehicleState]:
        """Snapshots as they arrive (newest wins). Raises VehicleError when the link is lost."""
        if not self._s.link_ok:
            raise VehicleError(self._s.link_lost_text())
        async for s in self._tel.state.changes():
            yield s

    def distance_sensor(self) -> Range | None:
        """Newest downward DISTANCE_SENSOR reading, or None before the first."""
        return self._tel.range.value

    async def ranges(self) -> AsyncIterator[Range]:
        """Downward DISTANCE_SENSOR readings as they arrive (newest wins)."""
        async for r in self._tel.range.changes():
            yield r

    def _check_control(self, mode: FlightMode) -> None:
        """Each HEARTBEAT's mode: the pilot (or a failsafe) taking over ends the adapter's control."""
        if not self._in_control:
            return
        if mode is FlightMode.GUIDED:
            self._control_confirmed = True
        elif mode is self._releasing_to:
            return  # the mode this adapter asked for: release_control() stops the stream
        elif self._control_confirmed:
            # Someone else (pilot, failsafe) changed the mode: stop fighting at once.
            self._control_lost_to = mode
            self._in_control = False
            self._stream.cancel()
            log.warning("mode changed to %s while in control: setpoints stopped", self._tel.mode.name)

    def expected_progress_total(self, items: int) -> int:
        """The mission progress total the autopilot reports for a mission of `items` downloaded items:
        ArduPilot counts without its seq 0 (home), PX4 counts every item."""
        return self._mission.expected_progress_total(items)

    async def refresh_mission(self) -> bool:
        """Download the mission (MissionRaw); False (logged) when the download fails."""
        return await self._mission.refresh()

    @property
    def mission_commands(self) -> dict[int, int]:
        """MAV_CMD of each mission item by sequence number (seq 0 is home on ArduPilot)."""
        return dict(self._mission.commands or {})

    # ------------------------------------------------------------------ commands

    async def command(self, what: str, command: int, *params: float) -> None:
        """COMMAND_LONG to the autopilot; raises VehicleError unless it is ACCEPTED in time."""
        await self._s.command(what, command, *params)

    async def set_message_rate(self, message_id: int, rate_hz: float, name: str = "") -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for one message (rate 0 stops it)."""
        await self._s.set_message_rate(message_id, rate_hz, name)

    # ------------------------------------------------------------------ modes and actions

    async def set_mode(self, mode: FlightMode) -> None:
        """Switch the autopilot to `mode` (MAV_CMD_DO_SET_MODE) and wait for HEARTBEAT to show it."""
        try:
            params = modes.set_mode_params(self._tel.autopilot, mode)
        except modes.UnsupportedModeError as e:
            raise VehicleError(f"set mode {mode.value}: {e}") from None
        await self._s.command(f"set mode {mode.value}", MAV_CMD_DO_SET_MODE, *params)
        await self._tel.wait_until(lambda: self._tel.mode.mode is mode, self.config.command_timeout_s,
                               f"HEARTBEAT showing mode {mode.value} (still {self._tel.mode.name})")

    async def arm(self) -> None:
        """Arm (pre-arm checks are the autopilot's) and wait until HEARTBEAT shows it armed."""
        await self._s.action_call("arm", self._s.action.arm())
        await self._tel.wait_until(lambda: self._tel.armed, self.config.command_timeout_s, "HEARTBEAT showing armed")

    async def disarm(self) -> None:
        await self._s.action_call("disarm", self._s.action.disarm())

    async def takeoff(self, alt_m: float) -> None:
        """Take off to `alt_m` above home (ArduCopter: in GUIDED and armed). Returns once accepted."""
        if not (math.isfinite(alt_m) and 0.5 <= alt_m <= 120.0):
            raise VehicleError(f"takeoff altitude {alt_m!r} m is outside [0.5, 120] m")
        await self._s.action_call("set takeoff altitude", self._s.action.set_takeoff_altitude(float(alt_m)))
        await self._s.action_call("takeoff", self._s.action.takeoff())

    async def land(self) -> None:
        """Stop streaming and command the autopilot's own LAND (MAV_CMD_NAV_LAND)."""
        await self._stream.stop()
        self._in_control = False
        await self._s.action_call("land", self._s.action.land())

    async def take_control(self) -> None:
        """GUIDED (ArduCopter) or Offboard (PX4), with the zero-velocity stream started first."""
        self._s.require_link("take control")
        st = self.state()
        if st is None or self._s.clock() - st.t > self.config.link_timeout_s:
            raise VehicleError("take control: telemetry is stale")
        self._control_lost_to = None
        self._control_confirmed = self._tel.mode.mode is FlightMode.GUIDED
        self._in_control = True
        self._stream.start()
        try:
            if self.is_px4 and self.config.offboard_preroll_s > 0:
                await asyncio.sleep(self.config.offboard_preroll_s)
            await self.set_mode(FlightMode.GUIDED)
        except BaseException:
            self._in_control = False
            await self._stream.stop()
            raise
        self._control_confirmed = True
        log.info("in control (%s)", self._tel.mode.name)

    async def send_velocity(self, north: float, east: float, down: float, yaw_rate: float) -> None:
        """Newest velocity setpoint (NED m/s, yaw rate rad/s); it is sent now and re-sent by the stream."""
        if not all(math.isfinite(v) for v in (north, east, down, yaw_rate)):
            raise VehicleError(f"non-finite setpoint ({north}, {east}, {down}, {yaw_rate})")
        if not self._in_control:
            if self._control_lost_to is not None:
                raise VehicleError(f"setpoint refused: control lost, mode is {self._tel.mode.name}")
            raise VehicleError("setpoint refused: take_control() first")
        await self._stream.update(north, east, down, yaw_rate)

    async def release_control(self, mode: FlightMode | None) -> None:
        """Switch to `mode` and then stop the stream (None: stop the stream, leave the mode as it is).

        The stream goes on sending the newest setpoint (the caller's hold) while the mode is asked
        for, and the control is let go only once HEARTBEAT shows `mode`: a refused or unanswered
        request raises VehicleError with the adapter still in control, so the caller can hold and
        ask again (companion.landing.handoff). If someone else (pilot, failsafe) changed the mode while the
        adapter held control, the mode is left alone whatever `mode` says: the pilot always wins.
        """
        if mode is None or self._control_lost_to is not None:
            await self._stream.stop()
            self._in_control = False
            if mode is not None:
                log.info("not switching to %s: the mode was changed to %s while in control", mode.value,
                         self._tel.mode.name)
            return
        if self._tel.mode.mode is mode:
            await self._stream.stop()
            self._in_control = False
            return
        self._releasing_to = mode
        try:
            await self.set_mode(mode)
        finally:
            self._releasing_to = None
        await self._stream.stop()
        self._in_control = False

    # ------------------------------------------------------------------ side channels

    async def status_text(self, text: str, severity: Severity = Severity.INFO) -> None:
        """STATUSTEXT to the ground station, chunked to 50 characters. Never raises (logged once)."""
        from mavsdk.asyncio.plugins.server_utility import StatusTextType

        kind = StatusTextType[severity.name]
        for chunk in chunk_text(text):
            try:
                self._s.require_link("status text")
                await self._s.bounded("status text", self._s.util.send_status_text(kind, chunk),
                                    self.config.command_timeout_s)
            except VehicleError as e:
                self._side_failed(e)
                return

    async def send_landing_target(self, target: LandingTarget) -> None:
        """LANDING_TARGET with position_valid = 1, in the frame the autopilot reads:

        - ArduPilot (AC_PrecLand MAVLink backend, PLND_TYPE 1): MAV_FRAME_BODY_FRD, x/y/z the vector from
          the vehicle to the target in the body frame at the frame's attitude, `distance` its length (the
          backend divides x/y/z by it and times the message on arrival, minus PLND_LAG);
        - PX4 (mavlink receiver -> landing_target_pose): MAV_FRAME_LOCAL_NED, x/y/z the target's absolute
          position in the autopilot's local frame.
        The side channel never raises on the link (a failure is logged once)."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        off = np.array([target.offset_n, target.offset_e, target.offset_d])
        if self.is_px4:
            frame, xyz = MAV_FRAME_LOCAL_NED, (target.target_n, target.target_e, target.target_d)
        else:
            body = r_world_body(target.roll, target.pitch, target.yaw).T @ off
            frame, xyz = MAV_FRAME_BODY_FRD, (float(body[0]), float(body[1]), float(body[2]))
        distance = float(np.linalg.norm(off))
        if not all(math.isfinite(v) for v in (*xyz, distance)) or distance <= 0.0:
            raise VehicleError(f"landing target not finite or at zero distance: {xyz}, {distance}")
        fields = {"time_usec": int(max(target.t - self._s.t0, 0.0) * 1e6), "target_num": 0, "frame": frame,
                  "angle_x": 0.0, "angle_y": 0.0, "distance": distance, "size_x": 0.0, "size_y": 0.0,
                  "x": xyz[0], "y": xyz[1], "z": xyz[2], "q": [1.0, 0.0, 0.0, 0.0], "type": LANDING_TARGET_TYPE_VISION,
                  "position_valid": 1}
        msg = MavlinkMessage("LANDING_TARGET", 0, 0, self._s.sysid, MAV_COMP_ID_AUTOPILOT1, json.dumps(fields))
        try:
            self._s.require_link("landing target")
            await self._s.bounded("landing target", self._s.direct.send_message(msg), self.config.command_timeout_s)
            self.stats.landing_targets_sent += 1
        except VehicleError as e:
            self._side_failed(e)

    async def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name of at most 10 ASCII characters) for live plots. Never raises on the link."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        if not name or len(name) > NAMED_VALUE_NAME_MAX or not name.isascii():
            raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} must be 1..10 ASCII characters")
        fields = {"time_boot_ms": self._s.boot_ms(), "name": name, "value": float(value)}
        msg = MavlinkMessage("NAMED_VALUE_FLOAT", 0, 0, 0, 0, json.dumps(fields))
        try:
            self._s.require_link("named value")
            await self._s.bounded("named value", self._s.direct.send_message(msg), self.config.command_timeout_s)
        except VehicleError as e:
            self._side_failed(e)

    def _side_failed(self, e: VehicleError) -> None:
        if not self._side_error_latched:
            self._side_error_latched = True
            log.warning("ground-station message dropped: %s", e)

    # ------------------------------------------------------------------ extras for tests and tools

    async def messages(self, name: str) -> AsyncIterator[dict[str, Any]]:
        """Every incoming MAVLink message `name` from the autopilot's system, as a dict of fields."""
        if self._s.direct is None:
            raise VehicleError(f"subscribe {name}: not connected")
        async for msg in self._s.direct.subscribe_message(name):
            if msg.system_id == self._s.sysid:
                yield json.loads(msg.fields_json)

    async def send_message(self, name: str, fields: dict[str, Any]) -> None:
        """Send any MAVLink message by name (fields as in the MAVLink XML)."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        self._s.require_link(f"send {name}")
        msg = MavlinkMessage(name, 0, 0, self._s.sysid, MAV_COMP_ID_AUTOPILOT1, json.dumps(fields))
        await self._s.bounded(f"send {name}", self._s.direct.send_message(msg), self.config.command_timeout_s)

    async def get_param(self, name: str) -> float:
        """Read a parameter (integer parameters are returned as floats)."""
        self._s.require_link(f"get {name}")
        try:
            return float(await self._s.bounded(f"get {name}", self._s.param.get_param_float(name),
                                             self.config.command_timeout_s))
        except VehicleError:
            return float(await self._s.bounded(f"get {name}", self._s.param.get_param_int(name),
                                             self.config.command_timeout_s))

    async def get_all_params(self, timeout_s: float = PARAM_LIST_TIMEOUT_S) -> dict[str, float]:
        """The autopilot's whole parameter table (one PARAM_REQUEST_LIST; integers as floats).

        For checks that look for names which may not exist: get_param() of a missing name costs MAVSDK's
        retries twice (float, then int type), about 6 s, and holds up MAVSDK's parameter queue meanwhile.
        MAVSDK hands over the table only when it is complete (it asks for lost entries by index) and an
        empty one when it gives up, which raises VehicleError here.
        """
        self._s.require_link("read the parameters")
        table = await self._s.bounded("read the parameters", self._s.param.get_all_params(), timeout_s)
        params = {str(p.name): float(p.value) for p in (*table.int_params, *table.float_params)}
        if not params:
            raise VehicleError("read the parameters: the autopilot sent none")
        return params

    async def set_param(self, name: str, value: float) -> None:
        """Write a parameter; tries the float type, then the integer type for integral values."""
        self._s.require_link(f"set {name}")
        try:
            await self._s.bounded(f"set {name}", self._s.param.set_param_float(name, float(value)),
                                self.config.command_timeout_s)
        except VehicleError:
            if float(value) != int(value):
                raise
            await self._s.bounded(f"set {name}", self._s.param.set_param_int(name, int(value)),
                                self.config.command_timeout_s)
