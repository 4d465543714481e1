"""One MAVSDK connection: its plugins, its tasks, and every call to the autopilot bounded by a timeout.

Readers (telemetry subscriptions) registered here are started together and restarted when they end;
`bounded` turns MAVSDK errors and timeouts into VehicleError; `require_link` makes commands fail at once
while the link is lost instead of waiting for MAVSDK's retries.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from companion.config import VehicleConfig
from companion.errors import VehicleError

log = logging.getLogger("companion.io.mavsdk_vehicle")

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
#: close() waits this long for MAVSDK calls still running in executor threads
CLOSE_WAIT_S = 8.0
#: a telemetry reader that ends is started again after this long (s)
READER_RESTART_S = 1.0

MAV_RESULT_NAMES = {
    0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
    5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
    9: "COMMAND_UNSUPPORTED_MAV_FRAME",
}

Reader = Callable[[], Coroutine[Any, Any, None]]
"""Makes a reader's coroutine (called again to restart it)."""


class Latest(Generic[T]):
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


class Session:
    """The plugins of one connected autopilot, the adapter's tasks, and bounded calls to it.

    The link's liveness (`link_ok`, `last_heartbeat_t`) is written by the telemetry's HEARTBEAT reader
    and read here, so that every command refuses at once while no HEARTBEAT arrives."""

    def __init__(self, config: VehicleConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.clock = clock
        self.t0 = clock()
        self.stats = LinkStats()
        self.sdk: Any = None
        self.system: Any = None
        self.sysid = 0
        self.tel: Any = None
        self.action: Any = None
        self.direct: Any = None
        self.mission: Any = None
        self.util: Any = None
        self.param: Any = None
        self.closed = False
        self.link_ok = False
        self.last_heartbeat_t = -math.inf
        self._tasks: set[asyncio.Task[None]] = set()
        self._readers: dict[str, Reader] = {}  # restarted when they end
        self._inflight: set[asyncio.Future[Any]] = set()

    def attach(self, system: Any, sysid: int) -> None:
        """Make the plugins of the autopilot found at connect."""
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.server_utility import ServerUtilityAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        self.system, self.sysid = system, sysid
        self.tel = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.direct = MavlinkDirectAsync(system)
        self.mission = MissionRawAsync(system)
        self.util = ServerUtilityAsync(system)
        self.param = ParamAsync(system)

    # ---- tasks ----
    def spawn(self, name: str, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        task = asyncio.get_running_loop().create_task(coro, name=f"vehicle.{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if task.cancelled() or self.closed:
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
        if self.closed or any(t.get_name() == f"vehicle.{name}" for t in self._tasks):
            return
        self.spawn(name, self._readers[name]())

    def start_readers(self, readers: dict[str, Reader]) -> None:
        """Start each reader as a task named after it; one that ends is started again."""
        self._readers = dict(readers)
        for name, make in self._readers.items():
            self.spawn(name, make())

    async def pump(self, stream: AsyncIterator[Any], handler: Callable[[Any], None]) -> None:
        async for item in stream:
            try:
                handler(item)
            except (ValueError, KeyError, TypeError) as e:
                log.warning("bad telemetry ignored: %s", e)

    async def close(self) -> None:
        """Cancel the tasks, wait for pending MAVSDK calls and release the core."""
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(BaseException):
                await task
        self._tasks.clear()
        if self._inflight:
            await asyncio.wait(set(self._inflight), timeout=CLOSE_WAIT_S)
        if self.sdk is not None:
            sdk, self.sdk = self.sdk, None
            if self._inflight:
                log.error("%d MAVSDK calls still pending after %.0f s: the core is left running",
                          len(self._inflight), CLOSE_WAIT_S)
            else:
                sdk.destroy()
        self.link_ok = False

    # ---- bounded calls ----
    async def bounded(self, what: str, aw: Awaitable[T], timeout_s: float) -> T:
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

    def link_lost_text(self) -> str:
        age = self.clock() - self.last_heartbeat_t
        if not math.isfinite(age):
            return "link to the autopilot lost: no HEARTBEAT yet"
        return f"link to the autopilot lost: no HEARTBEAT for {age:.1f} s"

    def require_link(self, what: str) -> None:
        if self.sdk is None or self.closed:
            raise VehicleError(f"{what}: not connected")
        if not self.link_ok:
            raise VehicleError(f"{what}: {self.link_lost_text()}")

    async def command(self, what: str, command: int, *params: float) -> None:
        """COMMAND_LONG to the autopilot; raises VehicleError unless it is ACCEPTED in time."""
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage

        self.require_link(what)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        fields = {"target_system": self.sysid, "target_component": MAV_COMP_ID_AUTOPILOT1,
                  "command": command, "confirmation": 0, **{f"param{i + 1}": p[i] for i in range(7)}}
        msg = MavlinkMessage("COMMAND_LONG", 0, 0, self.sysid, MAV_COMP_ID_AUTOPILOT1, json.dumps(fields))
        ack = await self.bounded(what, self.direct.send_command(msg), self.config.command_timeout_s)
        result = int(json.loads(ack.fields_json).get("result", -1))
        if result != 0:
            raise VehicleError(f"{what}: refused ({MAV_RESULT_NAMES.get(result, result)})")

    async def action_call(self, what: str, aw: Awaitable[Any]) -> None:
        self.require_link(what)
        await self.bounded(what, aw, self.config.command_timeout_s)

    async def send_message(self, what: str, msg: Any) -> None:
        """Send one MavlinkMessage through MavlinkDirect, bounded by the command timeout."""
        await self.bounded(what, self.direct.send_message(msg), self.config.command_timeout_s)

    async def set_message_rate(self, message_id: int, rate_hz: float, name: str = "") -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for one message (rate 0 stops it)."""
        interval_us = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        await self.command(f"set {name or message_id} rate to {rate_hz:g} Hz", MAV_CMD_SET_MESSAGE_INTERVAL,
                           float(message_id), interval_us)

    def boot_ms(self) -> int:
        return int((self.clock() - self.t0) * 1000) & 0xFFFFFFFF


_mavsdk_log_bridge_installed = False


def install_mavsdk_log_bridge() -> None:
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
