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
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from dataclasses import dataclass, field, replace
from typing import Any, Generic, TypeVar

import numpy as np

from companion.config import VehicleConfig
from companion.errors import VehicleError
from companion.geometry import r_world_body
from companion.io import ardupilot_modes as modes
from companion.types import Attitude, FlightMode, LandingTarget, Ned, Range, Severity, VehicleState

log = logging.getLogger(__name__)

T = TypeVar("T")

# MAVLink numbers used here
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_TYPE_GCS = 6
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
#: LANDING_TARGET.type: LANDING_TARGET_TYPE_VISION_OTHER (not a fiducial, not a beacon)
LANDING_TARGET_TYPE_VISION = 3
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_MISSION_CURRENT = 42
MSG_DISTANCE_SENSOR = 132
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
#: SET_POSITION_TARGET type_mask: ignore position (1|2|4), acceleration (64|128|256) and yaw (1024)
VELOCITY_YAW_RATE_MASK = 1 | 2 | 4 | 64 | 128 | 256 | 1024
STATUSTEXT_CHUNK = 50
#: get_all_params() waits this long by default (a full table over a slow telemetry radio takes a while)
PARAM_LIST_TIMEOUT_S = 60.0
#: close() waits this long for MAVSDK calls still running in executor threads
CLOSE_WAIT_S = 8.0
NAMED_VALUE_NAME_MAX = 10
#: MISSION_CURRENT.total when the vehicle holds no mission
MISSION_TOTAL_NONE = 65535
#: a telemetry reader that ends is started again after this long (s)
READER_RESTART_S = 1.0
#: downloads of a changed mission tried before waiting for the next change
MISSION_RETRIES = 6

MAV_RESULT_NAMES = {
    0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
    5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
    9: "COMMAND_UNSUPPORTED_MAV_FRAME",
}


class _Latest(Generic[T]):
    """The newest value of a stream; waiters wake on each new value (newest wins, no backlog)."""

    def __init__(self) -> None:
        self.value: T | None = None
        self._event = asyncio.Event()
        self._error: Exception | None = None

    def set(self, value: T) -> None:
        self.value = value
        self._error = None
        self._wake()

    def fail(self, error: Exception) -> None:
        """Wake the waiters with an error (they raise it); the next set() clears it."""
        self._error = error
        self._wake()

    def _wake(self) -> None:
        ev, self._event = self._event, asyncio.Event()
        ev.set()

    async def next(self) -> T:
        """Wait for the next value (or raise the pending error)."""
        if self._error is not None:
            raise self._error
        await self._event.wait()
        if self._error is not None:
            raise self._error
        assert self.value is not None
        return self.value

    async def changes(self) -> AsyncIterator[T]:
        while True:
            yield await self.next()


@dataclass(slots=True)
class _Setpoint:
    north: float = 0.0
    east: float = 0.0
    down: float = 0.0
    yaw_rate: float = 0.0


@dataclass(slots=True)
class LinkStats:
    """Counters for logs and tests."""

    setpoints_sent: int = 0
    setpoint_send_errors: int = 0
    watchdog_trips: int = 0
    heartbeats: int = 0
    link_losses: int = 0
    ignored_heartbeats: int = 0
    rate_requests_refused: list[str] = field(default_factory=list)
    reader_restarts: int = 0
    landing_targets_sent: int = 0


_mavsdk_log_bridge_installed = False


def _install_mavsdk_log_bridge() -> None:
    """Route the C++ core's log lines into Python logging (instead of coloured stdout)."""
    global _mavsdk_log_bridge_installed
    if _mavsdk_log_bridge_installed:
        return
    import mavsdk

    core_log = logging.getLogger("mavsdk")
    levels = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}

    def bridge(level: Any, message: str, file: str | None, line: int) -> bool:
        core_log.log(levels.get(int(level), logging.INFO), "%s", message)
        return True

    mavsdk.log_subscribe(bridge)
    _mavsdk_log_bridge_installed = True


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
        self._clock = clock
        self._t0 = clock()
        self.stats = LinkStats()
        self._sdk: Any = None
        self._system: Any = None
        self._sysid = 0
        self._tel: Any = None
        self._action: Any = None
        self._direct: Any = None
        self._mission: Any = None
        self._util: Any = None
        self._param: Any = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._readers: dict[str, Callable[[], Coroutine[Any, Any, None]]] = {}  # restarted when they end
        self._inflight: set[asyncio.Future[Any]] = set()
        self._closed = False
        # telemetry
        self._autopilot = -1
        self._mav_type = -1
        self._mode = modes.DecodedMode(FlightMode.UNKNOWN, "unknown", -1)
        self._armed = False
        self._in_air = False
        self._position: Ned | None = None
        self._velocity: Ned | None = None
        self._attitude: Attitude | None = None
        self._home: Ned | None = None
        self._mission_current = -1
        self._mission_commands: dict[int, int] | None = None  # by seq, from the last download (None: none yet)
        self._mission_dirty = asyncio.Event()  # the mission may have changed: download it (again)
        self._progress_total: int | None = None  # the newest MISSION_CURRENT.total (None: not seen yet)
        self._last_heartbeat_t = -math.inf
        self._link_ok = False
        self._state: _Latest[VehicleState] = _Latest()
        self._range: _Latest[Range] = _Latest()
        self._tick: _Latest[float] = _Latest()
        # control
        self._setpoint = _Setpoint()
        self._setpoint_t = -math.inf
        self._last_sent_t = -math.inf
        self._streamer: asyncio.Task[None] | None = None
        self._in_control = False
        self._control_confirmed = False
        self._control_lost_to: FlightMode | None = None
        self._releasing_to: FlightMode | None = None  # release_control() is asking for this mode
        self._watchdog_latched = False
        self._send_error_latched = False
        self._side_error_latched = False

    # ------------------------------------------------------------------ connection

    async def connect(self) -> None:
        """Find the autopilot at config.url and wait for heartbeat, attitude and local position."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.server_utility import ServerUtilityAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        if self._sdk is not None:
            raise VehicleError("already connected")
        _install_mavsdk_log_bridge()
        cfg = self.config
        deadline = self._clock() + cfg.connect_timeout_s
        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
        try:
            await self._bounded(f"open {cfg.url}", self._sdk.add_any_connection(cfg.url), cfg.command_timeout_s)
            system = await self._bounded(
                f"find an autopilot at {cfg.url}", self._sdk.first_autopilot(timeout_s=cfg.connect_timeout_s),
                cfg.connect_timeout_s + 1.0)
            if system is None:
                raise VehicleError(f"no autopilot at {cfg.url} within {cfg.connect_timeout_s:g} s")
            self._system = system
            self._sysid = await system.get_system_id()
            self._tel = TelemetryAsync(system)
            self._action = ActionAsync(system)
            self._direct = MavlinkDirectAsync(system)
            self._mission = MissionRawAsync(system)
            self._util = ServerUtilityAsync(system)
            self._param = ParamAsync(system)
            self._start_readers()
            await self._wait_until(lambda: self._autopilot >= 0, deadline - self._clock(), "a HEARTBEAT")
            self._check_flavour()
            if cfg.configure_rates:
                await self._configure_rates()
            await self._wait_until(lambda: self._position is not None, deadline - self._clock(),
                                   "local position (LOCAL_POSITION_NED; is the EKF origin set?)")
            await self._wait_until(lambda: self._attitude is not None, deadline - self._clock(),
                                   "attitude (ATTITUDE)")
            self._spawn("mission", self._mission_sync())
        except BaseException:
            await self.close()
            raise
        log.info("connected to %s (system %d, %s, mode %s)", cfg.url, self._sysid, self.autopilot_name,
                 self._mode.name)

    def _check_flavour(self) -> None:
        want = {"ardupilot": modes.MAV_AUTOPILOT_ARDUPILOTMEGA, "px4": modes.MAV_AUTOPILOT_PX4}[
            self.config.autopilot]
        if self._autopilot != want:
            raise VehicleError(f"vehicle.autopilot is {self.config.autopilot!r} but the autopilot reports "
                               f"MAV_AUTOPILOT {self._autopilot} ({self.autopilot_name})")
        if self._autopilot == modes.MAV_AUTOPILOT_ARDUPILOTMEGA and self._mav_type not in modes.COPTER_MAV_TYPES:
            raise VehicleError(f"MAV_TYPE {self._mav_type} is not a multirotor flown by ArduCopter")

    @property
    def autopilot_name(self) -> str:
        return {modes.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", modes.MAV_AUTOPILOT_PX4: "PX4"}.get(
            self._autopilot, f"autopilot {self._autopilot}")

    @property
    def is_px4(self) -> bool:
        return self._autopilot == modes.MAV_AUTOPILOT_PX4

    @property
    def link_ok(self) -> bool:
        """HEARTBEATs arrive (newer than link_timeout_s)."""
        return self._link_ok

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
        return self._mode.name

    async def close(self) -> None:
        """Stop the stream and the readers and release the link. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        await self._stop_streaming()
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(BaseException):
                await task
        self._tasks.clear()
        if self._inflight:
            await asyncio.wait(set(self._inflight), timeout=CLOSE_WAIT_S)
        if self._sdk is not None:
            sdk, self._sdk = self._sdk, None
            if self._inflight:
                log.error("%d MAVSDK calls still pending after %.0f s: the core is left running",
                          len(self._inflight), CLOSE_WAIT_S)
            else:
                sdk.destroy()
        self._link_ok = False

    # ------------------------------------------------------------------ telemetry

    def state(self) -> VehicleState | None:
        return self._state.value

    async def states(self) -> AsyncIterator[VehicleState]:
        """Snapshots as they arrive (newest wins). Raises VehicleError when the link is lost."""
        if not self._link_ok:
            raise VehicleError(self._link_lost_text())
        async for s in self._state.changes():
            yield s

    def distance_sensor(self) -> Range | None:
        """Newest downward DISTANCE_SENSOR reading, or None before the first."""
        return self._range.value

    async def ranges(self) -> AsyncIterator[Range]:
        """Downward DISTANCE_SENSOR readings as they arrive (newest wins)."""
        async for r in self._range.changes():
            yield r

    def _spawn(self, name: str, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = asyncio.get_running_loop().create_task(coro, name=f"vehicle.{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if task.cancelled() or self._closed:
            return
        exc = task.exception()
        name = task.get_name().removeprefix("vehicle.")
        restart = self._readers.get(name)
        if exc is not None:
            log.error("%s stopped: %r%s", task.get_name(), exc, "; restarting it in 1 s" if restart else "")
        elif restart is not None:
            log.error("%s ended; restarting it in 1 s", task.get_name())
        if restart is not None:  # a dead reader would freeze its stream: the machine sees it stale meanwhile
            self.stats.reader_restarts += 1
            asyncio.get_running_loop().call_later(READER_RESTART_S, self._respawn, name)

    def _respawn(self, name: str) -> None:
        if self._closed or any(t.get_name() == f"vehicle.{name}" for t in self._tasks):
            return
        self._spawn(name, self._readers[name]())

    def _start_readers(self) -> None:
        tel, direct = self._tel, self._direct
        self._readers = {
            "heartbeat": lambda: self._pump(direct.subscribe_message("HEARTBEAT"), self._on_heartbeat),
            "home": lambda: self._pump(direct.subscribe_message("HOME_POSITION"), self._on_home),
            "posvel": lambda: self._pump(tel.subscribe_position_velocity_ned(), self._on_posvel),
            "attitude": lambda: self._pump(tel.subscribe_attitude_euler(), self._on_euler),
            "rates": lambda: self._pump(tel.subscribe_attitude_angular_velocity_body(), self._on_rates),
            "landed": lambda: self._pump(tel.subscribe_landed_state(), self._on_landed),
            "distance": lambda: self._pump(tel.subscribe_distance_sensor(), self._on_distance),
            "progress": lambda: self._pump(self._mission.subscribe_mission_progress(), self._on_progress),
            "mission-current": lambda: self._pump(direct.subscribe_message("MISSION_CURRENT"),
                                                  self._on_mission_current),
        }
        for name, make in self._readers.items():
            self._spawn(name, make())
        self._spawn("link", self._link_watch())

    async def _pump(self, stream: AsyncIterator[Any], handler: Callable[[Any], None]) -> None:
        async for item in stream:
            try:
                handler(item)
            except (ValueError, KeyError, TypeError) as e:
                log.warning("bad telemetry ignored: %s", e)

    def _on_heartbeat(self, msg: Any) -> None:
        f = json.loads(msg.fields_json)
        if (msg.system_id != self._sysid or msg.component_id != MAV_COMP_ID_AUTOPILOT1
                or f["autopilot"] == modes.MAV_AUTOPILOT_INVALID or f["type"] == MAV_TYPE_GCS):
            self.stats.ignored_heartbeats += 1
            return
        now = self._clock()
        self.stats.heartbeats += 1
        self._last_heartbeat_t = now
        if not self._link_ok:
            if self.stats.heartbeats > 1:
                log.warning("link to the autopilot regained")
            self._link_ok = True
        self._autopilot, self._mav_type = int(f["autopilot"]), int(f["type"])
        base_mode = int(f["base_mode"])
        self._armed = bool(base_mode & modes.MAV_MODE_FLAG_SAFETY_ARMED)
        decoded = modes.decode_heartbeat_mode(self._autopilot, self._mav_type, base_mode, int(f["custom_mode"]))
        if decoded.custom_mode != self._mode.custom_mode or decoded.mode != self._mode.mode:
            log.info("mode %s -> %s", self._mode.name, decoded.name)
        self._mode = decoded
        self._check_control(decoded.mode)
        self._publish(now)

    def _check_control(self, mode: FlightMode) -> None:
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
            if self._streamer is not None:
                self._streamer.cancel()
            log.warning("mode changed to %s while in control: setpoints stopped", self._mode.name)

    def _on_home(self, msg: Any) -> None:
        f = json.loads(msg.fields_json)
        if msg.system_id != self._sysid:
            return
        now = self._clock()
        self._home = Ned(now, float(f["x"]), float(f["y"]), float(f["z"]))

    def _on_posvel(self, pv: Any) -> None:
        now = self._clock()
        p, v = pv.position, pv.velocity
        self._position = Ned(now, p.north_m, p.east_m, p.down_m)
        self._velocity = Ned(now, v.north_m_s, v.east_m_s, v.down_m_s)
        self._publish(now)

    def _on_euler(self, e: Any) -> None:
        now = self._clock()
        a = self._attitude or Attitude(now, 0.0, 0.0, 0.0)
        self._attitude = replace(a, t=now, roll=math.radians(e.roll_deg), pitch=math.radians(e.pitch_deg),
                                 yaw=math.radians(e.yaw_deg))
        self._publish(now)

    def _on_rates(self, w: Any) -> None:
        if self._attitude is None:
            return
        self._attitude = replace(self._attitude, p=w.roll_rad_s, q=w.pitch_rad_s, r=w.yaw_rad_s)

    def _on_landed(self, landed: Any) -> None:
        # mavsdk LandedState: UNKNOWN 0, ON_GROUND 1, IN_AIR 2, TAKING_OFF 3, LANDING 4
        self._in_air = int(landed) in (2, 3, 4)

    def _on_distance(self, d: Any) -> None:
        pitch = d.orientation.pitch_deg % 360.0
        if abs(pitch - 270.0) > 1.0:  # only the downward sensor (MAV_SENSOR_ROTATION_PITCH_270)
            return
        now = self._clock()
        m, lo, hi = d.current_distance_m, d.minimum_distance_m, d.maximum_distance_m
        valid = math.isfinite(m) and lo <= m <= hi
        self._range.set(Range(now, float(m), valid, float(hi) if math.isfinite(hi) and hi > 0 else math.inf))

    def _on_progress(self, p: Any) -> None:
        if p.current != self._mission_current:
            self._mission_current = int(p.current)
            log.info("mission item %d%s", self._mission_current, " (RTL)" if self._current_is_rtl() else "")
            self._publish(self._clock())
        if not self._mission_agrees():
            self._mission_dirty.set()

    def _on_mission_current(self, msg: Any) -> None:
        """MISSION_CURRENT.total is the autopilot's own item count (MAVSDK's progress total is only the
        size of MAVSDK's own last download, so it cannot show a mission uploaded by someone else)."""
        if msg.system_id != self._sysid:
            return
        total = int(json.loads(msg.fields_json).get("total", 0))
        if total == 0:
            return  # "not supported" (the extension field left out), and ArduPilot's "home only": no evidence
        self._progress_total = 0 if total == MISSION_TOTAL_NONE else total
        if not self._mission_agrees():
            self._mission_dirty.set()

    def expected_progress_total(self, items: int) -> int:
        """The mission progress total the autopilot reports for a mission of `items` downloaded items:
        ArduPilot counts without its seq 0 (home), PX4 counts every item."""
        if self.is_px4:
            return items
        return max(items - 1, 0)

    def _mission_agrees(self) -> bool:
        """The downloaded mission is the autopilot's: its size matches the progress total and it holds
        the current item. Either check failing means a mission was uploaded after the last download."""
        if self._mission_commands is None:
            return False
        if self._progress_total is not None and \
                self._progress_total != self.expected_progress_total(len(self._mission_commands)):
            return False
        return self._mission_current <= 0 or self._mission_current in self._mission_commands

    def _current_is_rtl(self) -> bool:
        return (self._mission_commands or {}).get(self._mission_current) == MAV_CMD_NAV_RETURN_TO_LAUNCH

    def _publish(self, now: float) -> None:
        self._tick.set(now)
        if self._position is None or self._velocity is None or self._attitude is None or self._autopilot < 0:
            return
        self._state.set(VehicleState(
            t=now, armed=self._armed, in_air=self._in_air, mode=self._mode.mode,
            position=self._position, velocity=self._velocity, attitude=self._attitude, home=self._home,
            mission_item=self._mission_current, mission_item_is_rtl=self._current_is_rtl(),
            extra={"custom_mode": float(self._mode.custom_mode),
                   "heartbeat_age_s": max(0.0, now - self._last_heartbeat_t)}))

    async def _link_watch(self) -> None:
        period = min(0.1, self.config.link_timeout_s / 4)
        while True:
            await asyncio.sleep(period)
            if self._link_ok and self._clock() - self._last_heartbeat_t > self.config.link_timeout_s:
                self._link_ok = False
                self.stats.link_losses += 1
                text = self._link_lost_text()
                log.error("%s", text)
                self._state.fail(VehicleError(text))
                self._tick.set(self._clock())

    def _link_lost_text(self) -> str:
        age = self._clock() - self._last_heartbeat_t
        if not math.isfinite(age):
            return "link to the autopilot lost: no HEARTBEAT yet"
        return f"link to the autopilot lost: no HEARTBEAT for {age:.1f} s"

    async def _mission_sync(self) -> None:
        """Keep the downloaded mission in step with the autopilot's, in one task: download at connect,
        when MAVSDK reports the mission changed, and whenever the progress disagrees with the download
        (see _mission_agrees). A download that fails, or still disagrees (it raced an upload), is retried
        with a growing pause, MISSION_RETRIES times; after that only a new progress report retries."""
        self._spawn("mission-changed", self._pump(self._mission.subscribe_mission_changed(),
                                                  lambda _changed: self._mission_dirty.set()))
        self._mission_dirty.set()
        failures = 0
        while True:
            await self._mission_dirty.wait()
            self._mission_dirty.clear()
            if await self.refresh_mission() and self._mission_agrees():
                self._mission_dirty.clear()  # progress seen during the download agrees with it
                failures = 0
                continue
            failures += 1
            log.info("mission download %d disagrees with the progress (total %s, item %d, downloaded %s)",
                     failures, self._progress_total, self._mission_current,
                     None if self._mission_commands is None else len(self._mission_commands))
            if failures > MISSION_RETRIES:
                if failures == MISSION_RETRIES + 1:
                    log.warning("the mission still disagrees with the progress (total %s, item %d) after %d "
                                "downloads: waiting for the next change", self._progress_total,
                                self._mission_current, failures)
                continue
            await asyncio.sleep(min(0.5 * 2 ** (failures - 1), 4.0))
            self._mission_dirty.set()

    async def refresh_mission(self) -> bool:
        """Download the mission (MissionRaw); False (logged) when the download fails."""
        try:
            items = await self._bounded("download the mission", self._mission.download_mission(),
                                        self.config.mission_timeout_s)
        except VehicleError as e:
            log.warning("%s", e)
            return False
        self._mission_commands = {int(i.seq): int(i.command) for i in items}
        rtl = sorted(s for s, c in self._mission_commands.items() if c == MAV_CMD_NAV_RETURN_TO_LAUNCH)
        log.info("mission: %d items, RTL at %s", len(self._mission_commands), rtl or "none")
        self._publish(self._clock())
        return True

    @property
    def mission_commands(self) -> dict[int, int]:
        """MAV_CMD of each mission item by sequence number (seq 0 is home on ArduPilot)."""
        return dict(self._mission_commands or {})

    # ------------------------------------------------------------------ bounded calls

    async def _bounded(self, what: str, aw: Awaitable[T], timeout_s: float) -> T:
        """Await with a timeout; MAVSDK errors and timeouts become VehicleError naming `what`.

        MAVSDK's blocking calls run in executor threads that cannot be interrupted; a call that
        times out here keeps running until MAVSDK's own timeout ends it, and close() waits for it
        (destroying the core under a pending call leaves that thread blocked for good).
        """
        from mavsdk import MavsdkError

        task: asyncio.Future[T] = asyncio.ensure_future(aw)
        self._inflight.add(task)
        task.add_done_callback(_forget(self._inflight))
        done, _ = await asyncio.wait({task}, timeout=max(timeout_s, 0.0))
        if not done:
            raise VehicleError(f"{what}: no answer within {timeout_s:.1f} s")
        try:
            return task.result()
        except MavsdkError as e:
            raise VehicleError(f"{what}: {_mavsdk_reason(e)}") from None

    async def _wait_until(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = self._clock() + timeout_s
        while not pred():
            left = deadline - self._clock()
            if left <= 0:
                raise VehicleError(f"no {what} within {timeout_s:.1f} s")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(left, 0.25)):
                    await self._tick.next()

    def _require_link(self, what: str) -> None:
        if self._sdk is None or self._closed:
            raise VehicleError(f"{what}: not connected")
        if not self._link_ok:
            raise VehicleError(f"{what}: {self._link_lost_text()}")

    async def command(self, what: str, command: int, *params: float) -> None:
        """COMMAND_LONG to the autopilot; raises VehicleError unless it is ACCEPTED in time."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        self._require_link(what)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        fields = {"target_system": self._sysid, "target_component": MAV_COMP_ID_AUTOPILOT1,
                  "command": command, "confirmation": 0, **{f"param{i + 1}": p[i] for i in range(7)}}
        msg = MavlinkMessage("COMMAND_LONG", 0, 0, self._sysid, MAV_COMP_ID_AUTOPILOT1, json.dumps(fields))
        ack = await self._bounded(what, self._direct.send_command(msg), self.config.command_timeout_s)
        result = int(json.loads(ack.fields_json).get("result", -1))
        if result != 0:
            raise VehicleError(f"{what}: refused ({MAV_RESULT_NAMES.get(result, result)})")

    async def _action_call(self, what: str, aw: Awaitable[Any]) -> None:
        self._require_link(what)
        await self._bounded(what, aw, self.config.command_timeout_s)

    async def _configure_rates(self) -> None:
        """Request the stream rates (all at once, so the whole takes at most one command timeout).

        A refused request is logged, not fatal: the autopilot may stream the message anyway
        (ArduPilot SRn_ parameters, PX4 MAVLink modes), and connect() checks that telemetry flows.
        """
        cfg = self.config
        requests: list[tuple[str, Awaitable[Any]]] = [
            ("ATTITUDE", self._action_call("set ATTITUDE rate", self._tel.set_rate_attitude_euler(
                cfg.telemetry_rate_hz))),
            ("LOCAL_POSITION_NED", self._action_call("set LOCAL_POSITION_NED rate",
                                                     self._tel.set_rate_position_velocity_ned(cfg.telemetry_rate_hz))),
            ("EXTENDED_SYS_STATE", self._action_call("set EXTENDED_SYS_STATE rate",
                                                     self._tel.set_rate_landed_state(cfg.status_rate_hz))),
            ("DISTANCE_SENSOR", self.set_message_rate(MSG_DISTANCE_SENSOR, cfg.rangefinder_rate_hz,
                                                      "DISTANCE_SENSOR")),
            ("MISSION_CURRENT", self.set_message_rate(MSG_MISSION_CURRENT, cfg.status_rate_hz, "MISSION_CURRENT")),
            ("HOME_POSITION", self.set_message_rate(MSG_HOME_POSITION, min(cfg.status_rate_hz, 1.0),
                                                    "HOME_POSITION")),
        ]
        results = await asyncio.gather(*(aw for _, aw in requests), return_exceptions=True)
        for (name, _), res in zip(requests, results, strict=True):
            if isinstance(res, VehicleError):
                self.stats.rate_requests_refused.append(name)
                log.warning("%s", res)
            elif isinstance(res, BaseException):
                raise res

    async def set_message_rate(self, message_id: int, rate_hz: float, name: str = "") -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for one message (rate 0 stops it)."""
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        await self.command(f"set {name or message_id} rate to {rate_hz:g} Hz", MAV_CMD_SET_MESSAGE_INTERVAL,
                           float(message_id), interval_us)

    # ------------------------------------------------------------------ modes and actions

    async def set_mode(self, mode: FlightMode) -> None:
        """Switch the autopilot to `mode` (MAV_CMD_DO_SET_MODE) and wait for HEARTBEAT to show it."""
        try:
            params = modes.set_mode_params(self._autopilot, mode)
        except modes.UnsupportedModeError as e:
            raise VehicleError(f"set mode {mode.value}: {e}") from None
        await self.command(f"set mode {mode.value}", MAV_CMD_DO_SET_MODE, *params)
        await self._wait_until(lambda: self._mode.mode is mode, self.config.command_timeout_s,
                               f"HEARTBEAT showing mode {mode.value} (still {self._mode.name})")

    async def arm(self) -> None:
        """Arm (pre-arm checks are the autopilot's) and wait until HEARTBEAT shows it armed."""
        await self._action_call("arm", self._action.arm())
        await self._wait_until(lambda: self._armed, self.config.command_timeout_s, "HEARTBEAT showing armed")

    async def disarm(self) -> None:
        await self._action_call("disarm", self._action.disarm())

    async def takeoff(self, alt_m: float) -> None:
        """Take off to `alt_m` above home (ArduCopter: in GUIDED and armed). Returns once accepted."""
        if not (math.isfinite(alt_m) and 0.5 <= alt_m <= 120.0):
            raise VehicleError(f"takeoff altitude {alt_m!r} m is outside [0.5, 120] m")
        await self._action_call("set takeoff altitude", self._action.set_takeoff_altitude(float(alt_m)))
        await self._action_call("takeoff", self._action.takeoff())

    async def land(self) -> None:
        """Stop streaming and command the autopilot's own LAND (MAV_CMD_NAV_LAND)."""
        await self._stop_streaming()
        self._in_control = False
        await self._action_call("land", self._action.land())

    async def take_control(self) -> None:
        """GUIDED (ArduCopter) or Offboard (PX4), with the zero-velocity stream started first."""
        self._require_link("take control")
        st = self.state()
        if st is None or self._clock() - st.t > self.config.link_timeout_s:
            raise VehicleError("take control: telemetry is stale")
        self._setpoint = _Setpoint()
        self._setpoint_t = self._clock()
        self._control_lost_to = None
        self._control_confirmed = self._mode.mode is FlightMode.GUIDED
        self._in_control = True
        self._watchdog_latched = False
        if self._streamer is None or self._streamer.done():
            self._streamer = self._spawn("setpoints", self._stream())
        try:
            if self.is_px4 and self.config.offboard_preroll_s > 0:
                await asyncio.sleep(self.config.offboard_preroll_s)
            await self.set_mode(FlightMode.GUIDED)
        except BaseException:
            self._in_control = False
            await self._stop_streaming()
            raise
        self._control_confirmed = True
        log.info("in control (%s)", self._mode.name)

    async def send_velocity(self, north: float, east: float, down: float, yaw_rate: float) -> None:
        """Newest velocity setpoint (NED m/s, yaw rate rad/s); it is sent now and re-sent by the stream."""
        if not all(math.isfinite(v) for v in (north, east, down, yaw_rate)):
            raise VehicleError(f"non-finite setpoint ({north}, {east}, {down}, {yaw_rate})")
        if not self._in_control:
            if self._control_lost_to is not None:
                raise VehicleError(f"setpoint refused: control lost, mode is {self._mode.name}")
            raise VehicleError("setpoint refused: take_control() first")
        self._setpoint = _Setpoint(north, east, down, yaw_rate)
        self._setpoint_t = self._clock()
        if self._watchdog_latched:
            self._watchdog_latched = False
            log.info("setpoints resumed")
        self._require_link("send setpoint")
        await self._send_setpoint(self._setpoint)

    async def release_control(self, mode: FlightMode | None) -> None:
        """Switch to `mode` and then stop the stream (None: stop the stream, leave the mode as it is).

        The stream goes on sending the newest setpoint (the caller's hold) while the mode is asked
        for, and the control is let go only once HEARTBEAT shows `mode`: a refused or unanswered
        request raises VehicleError with the adapter still in control, so the caller can hold and
        ask again (companion.landing.handoff). If someone else (pilot, failsafe) changed the mode while the
        adapter held control, the mode is left alone whatever `mode` says: the pilot always wins.
        """
        if mode is None or self._control_lost_to is not None:
            await self._stop_streaming()
            self._in_control = False
            if mode is not None:
                log.info("not switching to %s: the mode was changed to %s while in control", mode.value,
                         self._mode.name)
            return
        if self._mode.mode is mode:
            await self._stop_streaming()
            self._in_control = False
            return
        self._releasing_to = mode
        try:
            await self.set_mode(mode)
        finally:
            self._releasing_to = None
        await self._stop_streaming()
        self._in_control = False

    async def _stop_streaming(self) -> None:
        task, self._streamer = self._streamer, None
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def _stream(self) -> None:
        period = 1.0 / self.config.setpoint_rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            now = self._clock()
            sp = self._setpoint
            if now - self._setpoint_t > self.config.setpoint_watchdog_s:
                if not self._watchdog_latched:
                    self._watchdog_latched = True
                    self.stats.watchdog_trips += 1
                    log.warning("no setpoint from the core for %.2f s: sending zero velocity",
                                now - self._setpoint_t)
                sp = _Setpoint()
            if now - self._last_sent_t >= 0.5 * period:
                await self._send_setpoint(sp)
            next_t += period
            delay = next_t - loop.time()
            if delay < -period:  # fell behind (loop stalled): restart the schedule
                next_t, delay = loop.time(), 0.0
            await asyncio.sleep(max(delay, 0.0))

    async def _send_setpoint(self, sp: _Setpoint) -> None:
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        fields = {"time_boot_ms": self._boot_ms(), "target_system": self._sysid,
                  "target_component": MAV_COMP_ID_AUTOPILOT1, "coordinate_frame": MAV_FRAME_LOCAL_NED,
                  "type_mask": VELOCITY_YAW_RATE_MASK, "vx": sp.north, "vy": sp.east, "vz": sp.down,
                  "yaw_rate": sp.yaw_rate}
        msg = MavlinkMessage("SET_POSITION_TARGET_LOCAL_NED", 0, 0, self._sysid, MAV_COMP_ID_AUTOPILOT1,
                             json.dumps(fields))
        self._last_sent_t = self._clock()
        try:
            await self._bounded("send setpoint", self._direct.send_message(msg), self.config.command_timeout_s)
        except VehicleError as e:
            self.stats.setpoint_send_errors += 1
            if not self._send_error_latched:
                self._send_error_latched = True
                log.error("%s", e)
            return
        self._send_error_latched = False
        self.stats.setpoints_sent += 1

    def _boot_ms(self) -> int:
        return int((self._clock() - self._t0) * 1000) & 0xFFFFFFFF

    # ------------------------------------------------------------------ side channels

    async def status_text(self, text: str, severity: Severity = Severity.INFO) -> None:
        """STATUSTEXT to the ground station, chunked to 50 characters. Never raises (logged once)."""
        from mavsdk.asyncio.plugins.server_utility import StatusTextType

        kind = StatusTextType[severity.name]
        for chunk in chunk_text(text):
            try:
                self._require_link("status text")
                await self._bounded("status text", self._util.send_status_text(kind, chunk),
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
        fields = {"time_usec": int(max(target.t - self._t0, 0.0) * 1e6), "target_num": 0, "frame": frame,
                  "angle_x": 0.0, "angle_y": 0.0, "distance": distance, "size_x": 0.0, "size_y": 0.0,
                  "x": xyz[0], "y": xyz[1], "z": xyz[2], "q": [1.0, 0.0, 0.0, 0.0], "type": LANDING_TARGET_TYPE_VISION,
                  "position_valid": 1}
        msg = MavlinkMessage("LANDING_TARGET", 0, 0, self._sysid, MAV_COMP_ID_AUTOPILOT1, json.dumps(fields))
        try:
            self._require_link("landing target")
            await self._bounded("landing target", self._direct.send_message(msg), self.config.command_timeout_s)
            self.stats.landing_targets_sent += 1
        except VehicleError as e:
            self._side_failed(e)

    async def send_named_float(self, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT (name of at most 10 ASCII characters) for live plots. Never raises on the link."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        if not name or len(name) > NAMED_VALUE_NAME_MAX or not name.isascii():
            raise ValueError(f"NAMED_VALUE_FLOAT name {name!r} must be 1..10 ASCII characters")
        fields = {"time_boot_ms": self._boot_ms(), "name": name, "value": float(value)}
        msg = MavlinkMessage("NAMED_VALUE_FLOAT", 0, 0, 0, 0, json.dumps(fields))
        try:
            self._require_link("named value")
            await self._bounded("named value", self._direct.send_message(msg), self.config.command_timeout_s)
        except VehicleError as e:
            self._side_failed(e)

    def _side_failed(self, e: VehicleError) -> None:
        if not self._side_error_latched:
            self._side_error_latched = True
            log.warning("ground-station message dropped: %s", e)

    # ------------------------------------------------------------------ extras for tests and tools

    async def messages(self, name: str) -> AsyncIterator[dict[str, Any]]:
        """Every incoming MAVLink message `name` from the autopilot's system, as a dict of fields."""
        if self._direct is None:
            raise VehicleError(f"subscribe {name}: not connected")
        async for msg in self._direct.subscribe_message(name):
            if msg.system_id == self._sysid:
                yield json.loads(msg.fields_json)

    async def send_message(self, name: str, fields: dict[str, Any]) -> None:
        """Send any MAVLink message by name (fields as in the MAVLink XML)."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        self._require_link(f"send {name}")
        msg = MavlinkMessage(name, 0, 0, self._sysid, MAV_COMP_ID_AUTOPILOT1, json.dumps(fields))
        await self._bounded(f"send {name}", self._direct.send_message(msg), self.config.command_timeout_s)

    async def get_param(self, name: str) -> float:
        """Read a parameter (integer parameters are returned as floats)."""
        self._require_link(f"get {name}")
        try:
            return float(await self._bounded(f"get {name}", self._param.get_param_float(name),
                                             self.config.command_timeout_s))
        except VehicleError:
            return float(await self._bounded(f"get {name}", self._param.get_param_int(name),
                                             self.config.command_timeout_s))

    async def get_all_params(self, timeout_s: float = PARAM_LIST_TIMEOUT_S) -> dict[str, float]:
        """The autopilot's whole parameter table (one PARAM_REQUEST_LIST; integers as floats).

        For checks that look for names which may not exist: get_param() of a missing name costs MAVSDK's
        retries twice (float, then int type), about 6 s, and holds up MAVSDK's parameter queue meanwhile.
        MAVSDK hands over the table only when it is complete (it asks for lost entries by index) and an
        empty one when it gives up, which raises VehicleError here.
        """
        self._require_link("read the parameters")
        table = await self._bounded("read the parameters", self._param.get_all_params(), timeout_s)
        params = {str(p.name): float(p.value) for p in (*table.int_params, *table.float_params)}
        if not params:
            raise VehicleError("read the parameters: the autopilot sent none")
        return params

    async def set_param(self, name: str, value: float) -> None:
        """Write a parameter; tries the float type, then the integer type for integral values."""
        self._require_link(f"set {name}")
        try:
            await self._bounded(f"set {name}", self._param.set_param_float(name, float(value)),
                                self.config.command_timeout_s)
        except VehicleError:
            if float(value) != int(value):
                raise
            await self._bounded(f"set {name}", self._param.set_param_int(name, int(value)),
                                self.config.command_timeout_s)


def _forget(pending: set[asyncio.Future[Any]]) -> Callable[[asyncio.Future[Any]], None]:
    def done(fut: asyncio.Future[Any]) -> None:
        pending.discard(fut)
        if not fut.cancelled():
            fut.exception()  # retrieved: a late failure of an abandoned call is not an error here

    return done


def _mavsdk_reason(e: Exception) -> str:
    result = getattr(e, "result", None)
    if result is not None and hasattr(result, "name"):
        return str(result.name)
    return str(e) or type(e).__name__
