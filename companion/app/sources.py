"""What the control loop reads, kept fresh by tasks that never give up: the newest camera frame, the
newest range, and the service watchdog's view of whether the loop is alive."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Iterator

from companion.errors import CompanionError
from companion.ports import Camera, FrameSlot, Rangefinder
from companion.types import Frame, Range

log = logging.getLogger("companion.app")


class NewestFrame:
    """FrameSource over a Camera port: a task keeps only the newest frame."""

    def __init__(self, camera: Camera, *, retry_min_s: float = 0.5, retry_max_s: float = 8.0) -> None:
        self.camera = camera
        self._slot = FrameSlot()
        self.retry_min_s, self.retry_max_s = retry_min_s, retry_max_s
        self.failures = 0

    async def pump(self) -> None:
        """Keep the newest frame for ever. A camera that fails or whose frames() ends (a live device
        does not end) is listened to again with a doubling pause; the control loop meanwhile sees no
        frames and the state machine decides what that means."""
        wait = self.retry_min_s
        while True:
            try:
                async for f in self.camera.frames():
                    self._slot.put(f)
                    wait = self.retry_min_s
                log.warning("camera: frames ended; listening again in %.1f s", wait)
            except CompanionError as e:
                log.warning("camera: %s; listening again in %.1f s", e, wait)
            except Exception:  # a driver bug must not end capture for good
                log.exception("camera failed; listening again in %.1f s", wait)
            self.failures += 1
            await asyncio.sleep(wait)
            wait = min(wait * 2.0, self.retry_max_s)

    async def next_frame(self, timeout_s: float) -> Frame | None:
        return await self._slot.next_frame(timeout_s)

    def want_images(self, wanted: bool) -> None:
        return None


class Liveness:
    """The service watchdog (systemd WatchdogSec) fed from one task: while the control loop steps, and
    across a bounded wait (connect, a mode change) until that wait's own deadline. A loop that hangs
    outside a bounded wait stops the pings, and systemd restarts the service."""

    def __init__(self, ping: Callable[[], object], loop_stale_s: float = 2.0) -> None:
        self.ping = ping
        self.loop_stale_s = loop_stale_s
        self._beat = time.monotonic()
        self._waits: dict[int, float] = {}
        self._n = 0

    def beat(self) -> None:
        self._beat = time.monotonic()

    @contextlib.contextmanager
    def waiting(self, timeout_s: float) -> Iterator[None]:
        """Inside this block the loop is busy in a wait that ends by itself within timeout_s."""
        self._n += 1
        key = self._n
        self._waits[key] = time.monotonic() + timeout_s + 1.0
        try:
            yield
        finally:
            self._waits.pop(key, None)
            self.beat()

    def healthy(self) -> bool:
        now = time.monotonic()
        return now - self._beat <= self.loop_stale_s or any(now <= d for d in self._waits.values())

    async def run(self, period_s: float) -> None:
        while True:
            if self.healthy():
                self.ping()
            await asyncio.sleep(period_s)


async def keep_newest_range(rangefinder: Rangefinder, put: Callable[[Range], None]) -> None:
    """Hand every range to `put` for ever; a reader that fails or ends is listened to again with a
    doubling pause (the machine judges the silence meanwhile)."""
    wait = 0.5
    while True:
        try:
            async for r in rangefinder.ranges():
                put(r)
                wait = 0.5
            log.warning("rangefinder: readings ended; listening again in %.1f s", wait)
        except CompanionError as e:
            log.warning("rangefinder: %s; listening again in %.1f s", e, wait)
        except Exception:
            log.exception("rangefinder failed; listening again in %.1f s", wait)
        await asyncio.sleep(wait)
        wait = min(2 * wait, 8.0)
