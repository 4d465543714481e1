"""The side channels: GCS text and operator commands. Neither ever waits on the setpoint path.

`TextChannel` is a bounded queue of STATUSTEXT lines drained by its own task (the oldest is dropped
when it is full, and counted). `CommandIntake` takes the ground link's typed commands: `abort` is a
flag taken at the next step ahead of everything else, never queued and never dropped; `start` waits in
a small queue (a flood drops the newest, counted); `clear-teach` is handed to the app's callback.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Protocol

from companion.errors import CompanionError
from companion.ground_commands import AbortCommand, ClearTeachCommand, GroundCommand, StartCommand
from companion.landing.machine import Command
from companion.types import Severity

log = logging.getLogger("companion.app")

#: GCS texts waiting for the link; beyond that the oldest is dropped (and counted)
TEXT_QUEUE_SIZE = 32
#: operator commands (other than abort) waiting for the control loop
COMMAND_QUEUE_SIZE = 16


class GroundLinkLike(Protocol):
    """What the app needs of the ground link (companion.io.mqtt.GroundLink): never blocks flight."""

    def publish_status(self, status: dict[str, Any]) -> None: ...

    def publish_event(self, event: dict[str, Any]) -> None: ...

    def commands(self) -> AsyncIterator[GroundCommand]: ...

    async def run(self) -> None: ...


class TextChannel:
    """STATUSTEXT lines to the GCS, sent by `run()` through `send` (bounded by the caller)."""

    def __init__(self, send: Callable[[Severity, str], Awaitable[None]], flush_s: float) -> None:
        self._send = send
        self._flush_s = flush_s
        self._q: asyncio.Queue[tuple[Severity, str]] = asyncio.Queue(TEXT_QUEUE_SIZE)
        self.dropped = 0

    def say(self, sev: Severity, text: str) -> None:
        """Queue a line (never waits); when the queue is full the oldest line is dropped and counted."""
        log.log(logging.WARNING if sev <= Severity.WARNING else logging.INFO, "%s", text)
        if self._q.full():
            with contextlib.suppress(asyncio.QueueEmpty):
                self._q.get_nowait()
            self.dropped += 1
        self._q.put_nowait((sev, text))

    async def run(self) -> None:
        while True:
            sev, text = await self._q.get()
            try:
                await self._send(sev, text)
            except Exception:  # a side channel never ends the app
                log.exception("status text failed")

    async def flush(self) -> None:
        """At the end: send what is still queued, within flush_s in all."""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self._flush_s):
                while not self._q.empty():
                    sev, text = self._q.get_nowait()
                    with contextlib.suppress(CompanionError):
                        await self._send(sev, text)


class CommandIntake:
    """Operator commands for the control loop: abort first, always."""

    def __init__(self, queue: asyncio.Queue[Command] | None = None) -> None:
        self.queue: asyncio.Queue[Command] = queue or asyncio.Queue(maxsize=COMMAND_QUEUE_SIZE)
        self._abort = False
        self.dropped = 0

    def offer(self, cmd: Command) -> None:
        if cmd is Command.ABORT:
            self._abort = True  # never dropped, never behind a queue
            return
        try:
            self.queue.put_nowait(cmd)
        except asyncio.QueueFull:
            self.dropped += 1
            if self.dropped in (1, 10, 100, 1000) or self.dropped % 10000 == 0:
                log.warning("command %s dropped: queue full (%d dropped)", cmd.value, self.dropped)

    @property
    def abort_pending(self) -> bool:
        return self._abort

    def next(self) -> Command | None:
        """The command for this step: a pending abort, else the first queued one (an ABORT put on the
        queue directly still goes first)."""
        if self._abort:
            self._abort = False
            return Command.ABORT
        cmd = None
        while True:
            try:
                c = self.queue.get_nowait()
            except asyncio.QueueEmpty:
                return cmd
            if c is Command.ABORT:
                return c
            cmd = cmd or c

    async def read(self, link: GroundLinkLike, clear_teach: Callable[[], None]) -> None:
        """Take the ground link's typed commands for ever."""
        async for c in link.commands():
            if isinstance(c, StartCommand):
                self.offer(Command.START)
            elif isinstance(c, AbortCommand):
                self.offer(Command.ABORT)
            elif isinstance(c, ClearTeachCommand):
                clear_teach()
            else:  # the link's parser admits only these three: anything else is a bug in the link
                raise TypeError(f"ground link yielded {type(c).__name__}, not a GroundCommand")
