"""The mission, kept in step with the autopilot's: downloaded (MissionRaw) at connect, when MAVSDK says
it changed, and whenever MISSION_CURRENT (its total, or its current item) disagrees with the download.
A mission uploaded later by another ground station is noticed that way; MAVSDK's own progress total
cannot serve, being the size of MAVSDK's last download."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

from companion.errors import VehicleError
from companion.io.mavsdk.session import MAV_CMD_NAV_RETURN_TO_LAUNCH, Reader, Session, log

#: MISSION_CURRENT.total when the vehicle holds no mission
MISSION_TOTAL_NONE = 65535
#: downloads of a changed mission tried before waiting for the next change
MISSION_RETRIES = 6


class MissionSync:
    """The current mission item, the downloaded mission's commands by seq, and the task that keeps
    them in step. `publish(now)` is called when the current item changes or a download lands (a new
    VehicleState shows it); `is_px4()` tells how the autopilot counts its items."""

    def __init__(self, session: Session, publish: Callable[[float], None], is_px4: Callable[[], bool]) -> None:
        self._s = session
        self._publish = publish
        self._is_px4 = is_px4
        self.current = -1
        self.commands: dict[int, int] | None = None  # by seq, from the last download (None: none yet)
        self._dirty = asyncio.Event()  # the mission may have changed: download it (again)
        self._progress_total: int | None = None  # the newest MISSION_CURRENT.total (None: not seen yet)

    def readers(self) -> dict[str, Reader]:
        """The mission subscriptions, by task name."""
        s = self._s
        return {
            "progress": lambda: s.pump(s.mission.subscribe_mission_progress(), self._on_progress),
            "mission-current": lambda: s.pump(s.direct.subscribe_message("MISSION_CURRENT"),
                                              self._on_mission_current),
        }

    def _on_progress(self, p: Any) -> None:
        if p.current != self.current:
            self.current = int(p.current)
            log.info("mission item %d%s", self.current, " (RTL)" if self.current_is_rtl() else "")
            self._publish(self._s.clock())
        if not self.agrees():
            self._dirty.set()

    def _on_mission_current(self, msg: Any) -> None:
        """MISSION_CURRENT.total is the autopilot's own item count (MAVSDK's progress total is only the
        size of MAVSDK's own last download, so it cannot show a mission uploaded by someone else)."""
        if msg.system_id != self._s.sysid:
            return
        total = int(json.loads(msg.fields_json).get("total", 0))
        if total == 0:
            return  # "not supported" (the extension field left out), and ArduPilot's "home only": no evidence
        self._progress_total = 0 if total == MISSION_TOTAL_NONE else total
        if not self.agrees():
            self._dirty.set()

    def expected_progress_total(self, items: int) -> int:
        """The mission progress total the autopilot reports for a mission of `items` downloaded items:
        ArduPilot counts without its seq 0 (home), PX4 counts every item."""
        if self._is_px4():
            return items
        return max(items - 1, 0)

    def agrees(self) -> bool:
        """The downloaded mission is the autopilot's: its size matches the progress total and it holds
        the current item. Either check failing means a mission was uploaded after the last download."""
        if self.commands is None:
            return False
        if self._progress_total is not None and \
                self._progress_total != self.expected_progress_total(len(self.commands)):
            return False
        return self.current <= 0 or self.current in self.commands

    def current_is_rtl(self) -> bool:
        return (self.commands or {}).get(self.current) == MAV_CMD_NAV_RETURN_TO_LAUNCH

    async def run(self) -> None:
        """Keep the downloaded mission in step with the autopilot's, in one task: download at connect,
        when MAVSDK reports the mission changed, and whenever the progress disagrees with the download
        (see agrees). A download that fails, or still disagrees (it raced an upload), is retried
        with a growing pause, MISSION_RETRIES times; after that only a new progress report retries."""
        s = self._s
        s.spawn("mission-changed", s.pump(s.mission.subscribe_mission_changed(), lambda _changed: self._dirty.set()))
        self._dirty.set()
        failures = 0
        while True:
            await self._dirty.wait()
            self._dirty.clear()
            if await self.refresh() and self.agrees():
                self._dirty.clear()  # progress seen during the download agrees with it
                failures = 0
                continue
            failures += 1
            log.info("mission download %d disagrees with the progress (total %s, item %d, downloaded %s)",
                     failures, self._progress_total, self.current,
                     None if self.commands is None else len(self.commands))
            if failures > MISSION_RETRIES:
                if failures == MISSION_RETRIES + 1:
                    log.warning("the mission still disagrees with the progress (total %s, item %d) after %d "
                                "downloads: waiting for the next change", self._progress_total,
                                self.current, failures)
                continue
            await asyncio.sleep(min(0.5 * 2 ** (failures - 1), 4.0))
            self._dirty.set()

    async def refresh(self) -> bool:
        """Download the mission (MissionRaw); False (logged) when the download fails."""
        s = self._s
        try:
            items = await s.bounded("download the mission", s.mission.download_mission(), s.config.mission_timeout_s)
        except VehicleError as e:
            log.warning("%s", e)
            return False
        self.commands = {int(i.seq): int(i.command) for i in items}
        rtl = sorted(q for q, c in self.commands.items() if c == MAV_CMD_NAV_RETURN_TO_LAUNCH)
        log.info("mission: %d items, RTL at %s", len(self.commands), rtl or "none")
        self._publish(s.clock())
        return True
