"""Carrying out a hand-off (companion.landing.handoff decides, this awaits): one step per control-loop step.

The first thing a hand-off does is send a hold, whatever the link looks like (a one-way link may still
carry it). Then, step by step: confirm, hold, ask again, stop streaming while the link is down, take the
stream back when the link returns with the vehicle still in GUIDED, land straight down as a last resort.
Every try is said on the GCS and published on the ground link.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from companion.config import Config
from companion.errors import CompanionError
from companion.landing.handoff import Do, HandOff
from companion.ports import Vehicle
from companion.types import FlightMode, Severity

log = logging.getLogger("companion.app")

Timed = Callable[[Awaitable[Any], float, str], Awaitable[Any]]


class HandOffRunner:
    """The hand-off in progress, if any, and the record of every one of this run."""

    def __init__(self, cfg: Config, vehicle: Vehicle, timed: Timed, say: Callable[[Severity, str], None],
                 event: Callable[[dict[str, Any]], None], clock: Callable[[], float], mode_change_s: float) -> None:
        self.cfg, self.vehicle, self.timed = cfg, vehicle, timed
        self.say, self.event, self.clock = say, event, clock
        self.mode_change_s = mode_change_s
        self.current: HandOff | None = None
        self.records: list[dict[str, Any]] = []

    @property
    def busy(self) -> bool:
        return self.current is not None and not self.current.done

    def begin(self, mode: FlightMode | None, why: str) -> None:
        self._close_record()
        self.current = HandOff(self.cfg, mode, why, self.clock())
        self.records.append({"to": None if mode is None else mode.value, "reason": why, "t": self.clock(),
                             "requests": 0, "outcome": ""})

    def _close_record(self) -> None:
        ho = self.current
        if ho is not None and self.records:
            self.records[-1].update(requests=ho.attempts, outcome=ho.outcome or "not finished")

    def status(self) -> dict[str, Any] | None:
        ho = self.current
        if ho is None or ho.done:
            return None
        return {"to": ho.target.value if ho.target else None, "requests": ho.attempts}

    async def _try(self, aw: Awaitable[Any], timeout_s: float, what: str) -> bool:
        try:
            await self.timed(aw, timeout_s, what)
            return True
        except CompanionError as e:
            log.warning("hand-off: %s", e)
            return False

    def _hold(self) -> Awaitable[None]:
        return self.vehicle.send_velocity(0.0, 0.0, 0.0, 0.0)

    async def step(self, now: float) -> None:
        """One step of the hand-off in progress."""
        ho = self.current
        if ho is None or ho.done:
            return
        v, timeout = self.vehicle, self.cfg.vehicle.command_timeout_s
        vs = v.state()
        if not ho.held and ho.target is not None:
            ho.held = True
            await self._try(self._hold(), timeout, "hold")
        st = ho.step(now, vs)
        if st.message:
            self.say(Severity.INFO if ho.done else Severity.WARNING, st.message)
            self.event({"handoff": ho.target.value if ho.target else None, "message": st.message})
        if ho.done:
            self._close_record()  # confirmed: the adapter has stopped streaming already
            await self._try(v.release_control(None), timeout, "release")
            return
        link_up = vs is not None and now - vs.t <= self.cfg.safety.telemetry_timeout_s
        if st.do is Do.STOP_STREAM:
            await self._try(v.release_control(None), timeout, "stop streaming")
        elif st.do is Do.HOLD:
            await self._try(self._hold(), timeout, "hold")
        elif st.do is Do.DESCEND:
            await self._try(v.send_velocity(0.0, 0.0, ho.descent_speed(), 0.0), timeout, "descend")
        elif st.do is Do.DISARM:
            await self._try(v.disarm(), self.mode_change_s, "disarm")
        elif st.do is Do.REQUEST:
            await self._request(ho, link_up, vs is not None and vs.mode is FlightMode.GUIDED)

    async def _request(self, ho: HandOff, link_up: bool, in_guided: bool) -> None:
        assert ho.target is not None
        v, timeout = self.vehicle, self.cfg.vehicle.command_timeout_s
        if link_up and ho.streaming:  # the stream repeats a hold while the mode is asked for
            await self._try(self._hold(), timeout, "hold")
        elif link_up and in_guided and await self._try(v.take_control(), self.mode_change_s, "resume the hold"):
            ho.streaming = True  # the link is back with the vehicle still in GUIDED: hold while asking
            await self._try(self._hold(), timeout, "hold")
        try:
            await self.timed(v.release_control(ho.target), self.mode_change_s, f"hand-off to {ho.target.value}")
        except CompanionError as e:
            text = ho.request_failed(self.clock(), str(e), link_up)
            self.say(Severity.WARNING, text)
            self.event({"handoff": ho.target.value, "message": text})
            return
        ho.request_sent(self.clock())
        ho.streaming = False

    async def emergency(self, why: str) -> None:
        """The loop itself is broken: ask for LAND a few times, directly."""
        self.say(Severity.CRITICAL, f"PL companion failing ({why}): LAND")
        for _ in range(3):
            if await self._try(self.vehicle.release_control(FlightMode.LAND), self.mode_change_s, "LAND"):
                return
            await asyncio.sleep(0.5)

    def finish(self) -> None:
        self._close_record()
