"""The pre-flight check in the app: at connect and at arming, in a task of its own, the autopilot
settings the landing needs are read (companion.io.preflight) and what would stop the landing is said
once on the GCS and published on the ground link. Adapters without a parameter list (the built-in
simulator) are not checked."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

from companion.config import Config
from companion.errors import CompanionError
from companion.ports import Vehicle
from companion.types import Severity

log = logging.getLogger("companion.app")


class AutopilotChecks:
    """Runs the pre-flight check; the newest findings stay in `findings`."""

    def __init__(self, vehicle: Vehicle, cfg: Config, say: Callable[[Severity, str], None],
                 event: Callable[[dict[str, Any]], None]) -> None:
        self.vehicle, self.cfg, self.say, self.event = vehicle, cfg, say, event
        self.findings: list[Any] = []
        self._task: asyncio.Task[None] | None = None

    def start(self, tg: asyncio.TaskGroup, when: str) -> None:
        if not hasattr(self.vehicle, "get_all_params"):
            return
        if self._task is not None and not self._task.done():
            return
        self._task = tg.create_task(self._run(when), name="preflight")

    async def _run(self, when: str) -> None:
        from companion.io.preflight import check_autopilot, summarise

        try:
            findings = await check_autopilot(self.vehicle, self.cfg)  # type: ignore[arg-type]
        except CompanionError as e:
            self.say(Severity.WARNING, f"PL check {when} not done: {e}")
            return
        except Exception:
            log.exception("pre-flight check failed")
            return
        self.findings = findings
        for sev, text in summarise(findings):
            self.say(sev, text)
        self.event({"preflight": when, "findings": [f.as_dict() for f in findings]})
