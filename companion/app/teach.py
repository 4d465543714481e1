"""The teach lifecycle: a keyframe store per flight, begun at arming on the ground, fed during the
takeoff, chained in the background once the climb is over, resumed after a restart.

A store that cannot be written (disk full, read-only) or read ends the teach, never the flight: the
machine goes on without a teach and the autopilot lands by itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import sqlite3
from collections.abc import Callable
from pathlib import Path

from companion.config import Config
from companion.errors import CompanionError
from companion.geometry import vertical_height
from companion.landing.height import GroundHeight
from companion.landing.machine import ACTIVE, LandingMachine, LandingState
from companion.teach.model import KeyframeInfo
from companion.teach.session import TeachSession, load_summary
from companion.teach.store import KeyframeStore, StoreError
from companion.types import Fix, FlightMode, Frame, NoFix, Range, Severity, VehicleState
from companion.vision.localizer import GroundFeatures, Localizer

log = logging.getLogger("companion.app")

#: the takeoff is over when the climb has stopped (|vertical speed| below CLIMB_STILL_M_S) this long (s)
CLIMB_STILL_S = 1.5
CLIMB_STILL_M_S = 0.1
#: ... or when the vehicle is this far from the takeoff point horizontally (m): it is flying its mission
TEACH_RADIUS_M = 15.0
#: before its first keyframe the vehicle counts as standing on the takeoff point while the autopilot says it
#: is landed and its speed is below this (m/s) both ways; the takeoff point follows the EKF by steps of
#: GROUND_FOLLOW_M (m) meanwhile. Not beyond the autopilot's landed state: in a slow liftoff in wind
#: (PX4 SIH, with the rangefinder blind below 0.2 m) the vehicle slid off at less than that speed
GROUND_STILL_M_S = 0.2
GROUND_FOLLOW_M = 0.01
#: the store's own failures
STORE_ERRORS = (StoreError, sqlite3.Error, OSError)


class TeachKeeper:
    """Owns the keyframe store, the teach session and the background chain of one flight."""

    def __init__(self, cfg: Config, localizer: Localizer, store_path: Path, calibration_hash: str,
                 machine: LandingMachine, ground: GroundHeight, say: Callable[[Severity, str], None],
                 clock: Callable[[], float]) -> None:
        self.cfg = cfg
        self.localizer = localizer
        self.store_path = store_path
        self.calibration_hash = calibration_hash
        self.machine = machine
        self.ground = ground
        self.say = say
        self.clock = clock
        self.store: KeyframeStore | None = None
        self.teach: TeachSession | None = None
        self.features: dict[int, GroundFeatures] = {}
        self.chain_task: asyncio.Task[None] | None = None
        #: the teach ended this step (the machine's teach_done input)
        self.done_now = False
        self.broken = False
        self._still_since: float | None = None

    def add_landing_keyframe(self, where: tuple[float, float, float] | None, frame: Frame | None,
                             vs: VehicleState | None, height_m: float | None, fix: Fix | NoFix | None) -> None:
        """If the machine asked for it (`where`: anchor north, east, heading; teach.descent_keyframes),
        describe this landing frame at its exposure's attitude, corrected as its fix found, and hand it to
        the machine as a keyframe."""
        if where is None or frame is None or vs is None or height_m is None or not isinstance(fix, Fix):
            return
        roll, pitch = vs.attitude.roll + fix.droll, vs.attitude.pitch + fix.dpitch
        try:
            gf = self.localizer.describe(frame.image, roll, pitch, height_m)
        except ValueError as e:
            log.debug("no landing keyframe: %s", e)
            return
        index = self.machine.next_keyframe_index()
        self.features[index] = gf
        self.machine.add_keyframe(KeyframeInfo(index, height_m, roll, pitch, where[2], vs.position.north,
                                               vs.position.east, vs.position.down, frame.t, where[0], where[1],
                                               chained=True, landing=True))

    # ---- restart and clearing -----------------------------------------------------------------------
    def resume(self) -> tuple[str | None, bool]:
        """A completed store of this flight on disk: load it (a restart mid-flight resumes).
        Returns (a warning for the GCS, whether a landing was active)."""
        if not self.store_path.exists():
            return None, False
        try:
            store = KeyframeStore.open(self.store_path, self.calibration_hash)
            if not store.complete:
                store.close()
                return None, False
            summary, feats = load_summary(store)
        except (*STORE_ERRORS, ValueError) as e:
            log.error("keyframe store refused: %s", e)
            return f"PL teach store refused: {e}", False
        self.store, self.features = store, feats
        self.machine.set_teach(summary)
        log.info("resumed %d keyframes from %s", len(feats), self.store_path)
        return None, store.meta("landing_active") == "1"

    def clear(self) -> None:
        """Forget the stored teach, but never while the app has (or is about to have) control."""
        st = self.machine.state
        if st in ACTIVE or st is LandingState.ASCEND_RECORD or self.pending():
            log.warning("clear-teach refused in %s", st.value)
            return
        self.close()
        for suffix in ("", "-wal", "-shm"):
            Path(str(self.store_path) + suffix).unlink(missing_ok=True)
        self.features, self.teach = {}, None
        self.machine.set_teach(None)
        log.info("teach cleared")

    def close(self) -> None:
        if self.store is not None:
            with contextlib.suppress(*STORE_ERRORS):
                self.store.close()
            self.store = None

    def mark_landing(self, active: bool) -> None:
        """Record whether a landing is under way (a restart then resumes it)."""
        if self.store is None:
            return
        try:
            self.store.set_meta("landing_active", "1" if active else "0")
        except STORE_ERRORS as e:
            log.error("keyframe store: write failed: %s", e)
            self.say(Severity.ERROR, f"PL store write failed: {e}")

    # ---- the teach ------------------------------------------------------------------------------------
    async def begin(self, frame: Frame, vs: VehicleState, r: Range | None) -> bool:
        """A new teach pass: the store is created and the takeoff point taken at arming, on the ground."""
        await self.settled()
        self.broken, self._still_since = False, None
        if self.store is not None:  # the teach of an earlier flight
            self.close()
            self.features = {}
        try:
            self.store = await asyncio.to_thread(KeyframeStore.create, self.store_path, self.calibration_hash,
                                                 f"{frame.t:.3f}")
            self.teach = TeachSession(self.cfg, self.localizer, self.store)
            self.teach.set_ground(vs.position.north, vs.position.east)
        except STORE_ERRORS as e:
            self.fail(f"cannot write the keyframe store: {e}")
            return False
        if r is not None and r.usable:  # the takeoff plane is the ground the vehicle stands on
            self.ground.anchor(vertical_height(r.metres, vs.attitude.roll, vs.attitude.pitch), vs.position.down)
        return True

    def _follow_ground(self, teach: TeachSession, vs: VehicleState) -> None:
        """Still on the ground before the first keyframe: the takeoff point is where the EKF puts the
        vehicle now. An EKF can wander on the ground between arming and liftoff (PX4 SIH's did by 0.3 m in
        the 8 s of its spool-up); the keyframes will be placed in the EKF's frame of their own time, so
        the takeoff point taken last before the vehicle moves is the one least off against them."""
        g = teach.ground_ne
        if g is not None and math.hypot(vs.position.north - g[0], vs.position.east - g[1]) < GROUND_FOLLOW_M:
            return
        try:
            teach.set_ground(vs.position.north, vs.position.east)
        except STORE_ERRORS as e:
            self.fail(f"cannot write the keyframe store: {e}")

    def fail(self, why: str) -> None:
        log.error("teach failed: %s", why)
        self.say(Severity.ERROR, f"PL teach failed: {why}; the autopilot will land by itself")
        self.broken = True
        self.teach, self.features = None, {}
        self.machine.set_teach(None)
        self.done_now = True  # ends ASCEND_RECORD: PASSIVE without a teach

    def climb_over(self, vs: VehicleState, h: float) -> str:
        """Why the takeoff is over ("" while it goes on), in any flight mode: the climb has stopped for
        CLIMB_STILL_S, the vehicle has flown away from the takeoff point, or it is returning already."""
        teach = self.teach
        assert teach is not None
        if vs.mode in (FlightMode.RTL, FlightMode.SMART_RTL, FlightMode.AUTO_RTL, FlightMode.LAND) or \
                vs.mission_item_is_rtl:
            return f"mode {vs.mode.value}"
        g = teach.ground_ne
        if g is not None and math.hypot(vs.position.north - g[0], vs.position.east - g[1]) > TEACH_RADIUS_M:
            return f"left the takeoff point by {TEACH_RADIUS_M:.0f} m"
        now = self.clock()
        if teach.count >= 5 and h > 2.0 and abs(vs.velocity.down) < CLIMB_STILL_M_S:
            if self._still_since is None:
                self._still_since = now
            if now - self._still_since >= CLIMB_STILL_S:
                return f"climb stopped at {h:.1f} m"
        else:
            self._still_since = None
        return ""

    async def step(self, frame: Frame, vs: VehicleState, h: float | None, r: Range | None) -> None:
        """Consider this frame for a keyframe while the machine records; end the teach when the climb is over."""
        if self.machine.state is not LandingState.ASCEND_RECORD or self.broken:
            return
        if self.teach is None and not await self.begin(frame, vs, r):  # normally begun at arming already
            return
        teach = self.teach
        assert teach is not None
        if teach.count == 0 and not vs.in_air and abs(vs.velocity.down) < GROUND_STILL_M_S and \
                math.hypot(vs.velocity.north, vs.velocity.east) < GROUND_STILL_M_S:
            self._follow_ground(teach, vs)
            if self.broken:
                return
        if self.chain_task is not None or h is None:  # the climb is over; the chain is being computed
            return
        try:
            took = await asyncio.to_thread(teach.consider, frame, vs.attitude, h, vs.position.north,
                                           vs.position.east, vs.position.down)
        except STORE_ERRORS as e:
            self.fail(f"cannot write the keyframe store: {e}")
            return
        if took and teach.count % 10 == 1:
            self.say(Severity.INFO, f"PL teach: {teach.count} keyframes, {h:.1f} m")
        over = "top keyframe taken" if teach.policy.done else self.climb_over(vs, h)
        if over and teach.count == 0:
            self.fail(f"no keyframe before the takeoff ended ({over})")
        elif over:
            await self._end(teach, over)

    async def _end(self, teach: TeachSession, why: str) -> None:
        """The chain registration (finish) takes tens of seconds: it runs in the background while the loop
        goes on. Until it is done the machine holds the unchained keyframes, enough for PASSIVE; a landing
        that starts before it is done waits for it with the vehicle held (App._wait_for_chain)."""
        log.info("teach: %s", why)
        try:
            summary, self.features = await asyncio.to_thread(teach.provisional)
        except (*STORE_ERRORS, ValueError) as e:
            self.fail(f"cannot read the keyframe store: {e}")
            return
        self.machine.set_teach(summary)
        self.done_now = True
        self.chain_task = asyncio.get_running_loop().create_task(self._finish(teach), name="teach-chain")

    async def _finish(self, teach: TeachSession) -> None:
        try:
            summary = await asyncio.to_thread(teach.finish)
        except (CompanionError, ValueError, sqlite3.Error, OSError) as e:
            log.error("teach chain failed: %s", e)
            if self.teach is teach:
                self.features = {}
                self.machine.set_teach(None)
            self.say(Severity.ERROR, f"PL teach failed: {e}")
            return
        if self.teach is not teach:  # cleared meanwhile
            return
        self.machine.set_teach(summary)  # the features from provisional() stand: the chain moves anchors only
        ok = sum(1 for lk in teach.links if lk.ok)
        self.say(Severity.INFO, f"PL teach done: {teach.count} keyframes, {ok}/{len(teach.links)} chained, "
                                f"learnability {summary.learnability:.2f}")
        if summary.learnability < self.cfg.teach.learnability_min:
            self.say(Severity.WARNING, f"PL home hard to learn (score {summary.learnability:.2f}): "
                                       "precision landing may fail")

    def pending(self) -> bool:
        return self.chain_task is not None and not self.chain_task.done()

    async def settled(self) -> None:
        """Wait for a chain still being computed (its thread uses the store), then forget the task."""
        task, self.chain_task = self.chain_task, None
        if task is not None:
            with contextlib.suppress(Exception):
                await task
