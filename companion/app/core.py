"""The App: the control loop that feeds the pure LandingMachine and carries out what it says.

Each step: take the newest frame (with a timeout, so a silent camera is noticed), the newest
telemetry, range and command; let the teach (companion.app.teach) and the vision run on the frame; step
the machine; send its setpoint first, then its LANDING_TARGET, transition action and messages; advance
a hand-off in progress (companion.app.leave); record the step (companion.app.recorder). The same code flies
the built-in simulator (lockstep or real time), ArduPilot and PX4 SITL and a real vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.app.channels import CommandIntake, GroundLinkLike, TextChannel
from companion.app.checks import AutopilotChecks
from companion.app.history import VehicleHistory
from companion.app.leave import HandOffRunner
from companion.app.recorder import FlightRecorder, Opener, open_file
from companion.app.records import step_record
from companion.app.sources import Liveness, NewestFrame, keep_newest_range
from companion.app.teach import TeachKeeper
from companion.config import Config
from companion.geometry import vertical_height
from companion.landing.height import ground_height_from_config
from companion.landing.machine import (
    ACTIVE,
    LOCATING,
    Action,
    Command,
    Inputs,
    LandingMachine,
    LandingState,
    Outputs,
)
from companion.ports import CompanionError, FrameSource, Rangefinder, Vehicle, VehicleError
from companion.types import Fix, FlightMode, Frame, NoFix, Range, Severity, VehicleState
from companion.vision.attempt import locate_in_order
from companion.vision.localizer import Localizer

log = logging.getLogger("companion.app")

#: a stop (SIGTERM) mid-landing waits at most this long for the autopilot to confirm LAND (s)
STOP_HANDOFF_S = 15.0
#: unexpected errors in a row after which the control loop hands the vehicle to LAND and ends
LOOP_ERRORS_MAX = 3


@dataclass
class RunResult:
    states: list[str] = field(default_factory=list)
    final_state: str = ""
    transitions: list[dict[str, Any]] = field(default_factory=list)
    frames: int = 0
    vision_ms: list[float] = field(default_factory=list)
    fixes: int = 0
    nofixes: int = 0
    #: every hand-off: target mode, reason, requests made, outcome
    handoffs: list[dict[str, Any]] = field(default_factory=list)
    texts_dropped: int = 0
    record_failures: int = 0
    record_problem: str | None = None
    interrupted: bool = False
    targets_sent: int = 0


@dataclass
class Sensed:
    """What one step sees."""

    now: float
    frame: Frame | None
    vs: VehicleState | None
    h: float | None
    cmd: Command | None


class App:
    """Companion application. `run()` until `stop()` / `request_stop()` or, with `exit_when_done`, the
    landing has ended."""

    def __init__(self, cfg: Config, *, vehicle: Vehicle, frames: FrameSource, rangefinder: Rangefinder,
                 localizer: Localizer, store_path: Path, calibration_hash: str,
                 clock: Callable[[], float] = time.monotonic, record_dir: Path | None = None,
                 exit_when_done: bool = False, frame_hook: Callable[[dict[str, Any]], None] | None = None,
                 commands: asyncio.Queue[Command] | None = None, status_hook: Callable[[dict[str, Any]], None] | None = None,
                 watchdog: Callable[[], object] | None = None, max_duration_s: float | None = None,
                 ground_link: GroundLinkLike | None = None, ready: Callable[[], object] | None = None,
                 record_opener: Opener = open_file) -> None:
        self.cfg, self.vehicle, self.frames, self.rangefinder = cfg, vehicle, frames, rangefinder
        self.localizer, self.clock = localizer, clock
        self.exit_when_done, self.max_duration_s = exit_when_done, max_duration_s
        self.frame_hook, self.status_hook = frame_hook, status_hook
        self.ground_link, self.ready = ground_link, ready
        self.liveness = Liveness(watchdog) if watchdog is not None else None
        self.machine = LandingMachine(cfg)
        self.result = RunResult()
        self.range: Range | None = None
        #: height above the takeoff plane, held by the EKF height where the ground below steps
        self.ground = ground_height_from_config(cfg.rangefinder)
        self.texts = TextChannel(self._send_text, cfg.vehicle.command_timeout_s)
        self.intake = CommandIntake(commands)
        self.commands = self.intake.queue
        self.keeper = TeachKeeper(cfg, localizer, store_path, calibration_hash, self.machine, self.ground,
                                  self.texts.say, clock)
        self.handoffs = HandOffRunner(cfg, vehicle, self._timed, self.texts.say, self._event, clock,
                                      self._mode_change_s())
        self.recorder = FlightRecorder(record_dir, cfg.record, record_opener) if record_dir is not None else None
        self.store_path, self.calibration_hash = store_path, calibration_hash
        self._stop = asyncio.Event()
        self._stopping = False  # a stop was asked for: hand any landing to LAND first
        self._stop_deadline: float | None = None
        self._fault: str | None = None
        self._record_reported = False
        self._attempt: dict[str, Any] = {}
        self._t0: float | None = None
        self._resume_start = False  # a restart mid-landing: RESUME is offered until the machine has seen it
        self._handoff_mode: FlightMode | None = None  # the stop path hands to LAND whatever fallback_mode says
        self._last_frame_t: float | None = None
        self.history = VehicleHistory()  # each stream's recent samples: the vehicle at a frame's exposure
        self._tg: asyncio.TaskGroup | None = None
        self.checks = AutopilotChecks(vehicle, cfg, self.texts.say, self._event)

    @property
    def store(self) -> Any:
        return self.keeper.store

    # ---- lifecycle ------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Stop now (tests, a simulated crash): no hand-off."""
        self._stop.set()

    def request_stop(self) -> None:
        """Stop after handing any landing to the autopilot's LAND (SIGTERM): the control loop ends once
        the autopilot confirms LAND, or after STOP_HANDOFF_S."""
        self._stopping = True
        self.result.interrupted = True

    async def run(self) -> RunResult:
        """Connect (the service watchdog is fed across the bounded wait), say ready, then serve."""
        wd = asyncio.get_running_loop().create_task(self.liveness.run(0.5), name="watchdog") \
            if self.liveness is not None else None
        try:
            await self._timed(self.vehicle.connect(), self.cfg.vehicle.connect_timeout_s + 5.0, "connect")
            if self.ready is not None:
                self.ready()
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                self.checks.start(tg, "at connect")
                await self._serve(tg)
        finally:
            if wd is not None:
                wd.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await wd
        self.result.final_state = self.machine.state.value
        return self.result

    async def _serve(self, tg: asyncio.TaskGroup) -> None:
        warning, self._resume_start = self.keeper.resume()
        self._write_meta()
        tasks = [tg.create_task(keep_newest_range(self.rangefinder, self._put_range), name="rangefinder"),
                 tg.create_task(self.texts.run(), name="gcs-text")]
        if isinstance(self.frames, NewestFrame):
            tasks.append(tg.create_task(self.frames.pump(), name="camera"))
        if self.ground_link is not None:
            tasks.append(tg.create_task(self._ground_link_task(), name="ground-link"))
            tasks.append(tg.create_task(self.intake.read(self.ground_link, self.keeper.clear), name="ground-commands"))
        ctl = tg.create_task(self._control_loop(warning), name="control")
        ctl.add_done_callback(lambda _t: self._stop.set())
        try:
            await self._stop.wait()
        finally:
            if not ctl.done():
                ctl.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ctl
            await self.texts.flush()
            for t in tasks:  # the readers end with the control loop
                t.cancel()
            await self._close()

    async def _close(self) -> None:
        if self.keeper.pending():
            log.info("waiting for the teach chain before closing the store")
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(120.0):
                await self.keeper.settled()
        self.handoffs.finish()
        self.result.handoffs = self.handoffs.records
        self.result.texts_dropped = self.texts.dropped
        if self.recorder is not None:
            self.recorder.close()
            self.result.record_failures = self.recorder.failures
            self.result.record_problem = self.recorder.problem
        self.keeper.close()

    # ---- helpers ----------------------------------------------------------------------------------------
    def _put_range(self, r: Range) -> None:
        self.range = r

    async def _timed(self, aw: Awaitable[Any], timeout_s: float, what: str) -> Any:
        cm = self.liveness.waiting(timeout_s) if self.liveness is not None else contextlib.nullcontext()
        with cm:
            try:
                async with asyncio.timeout(timeout_s):
                    return await aw
            except TimeoutError:
                raise VehicleError(f"{what}: no answer within {timeout_s:g} s") from None

    async def _send_text(self, sev: Severity, text: str) -> None:
        try:
            await self._timed(self.vehicle.status_text(text, sev), self.cfg.vehicle.command_timeout_s, "statustext")
        except CompanionError as e:
            log.warning("status text not sent: %s", e)

    def _event(self, event: dict[str, Any]) -> None:
        if self.ground_link is not None:
            self.ground_link.publish_event(event)

    def _write_meta(self) -> None:
        if self.recorder is not None:
            self.recorder.write_meta({"camera": getattr(self.localizer.camera, "name", ""),
                                      "calibration_hash": self.calibration_hash, "store": self.store_path.name,
                                      "vision": self.cfg.vision.model_dump()})

    async def _ground_link_task(self) -> None:
        assert self.ground_link is not None
        try:
            await self.ground_link.run()
        except CompanionError as e:  # the ground link never takes the flight down with it
            log.error("ground link stopped: %s", e)

    def _mode_change_s(self) -> float:
        # mode changes wait for the command's ack and then for HEARTBEAT to show the new mode
        return 2.0 * self.cfg.vehicle.command_timeout_s + 1.0 + self.cfg.vehicle.offboard_preroll_s

    # ---- the control loop ---------------------------------------------------------------------------------
    async def _control_loop(self, warning: str | None) -> None:
        """Step until stopped. An unexpected error in a step is a fault (FALLBACK and its hand-off);
        LOOP_ERRORS_MAX of them in a row hand the vehicle to LAND directly and end the loop."""
        if warning:
            self.texts.say(Severity.ERROR, warning)
        errors = 0
        while not self._stop.is_set():
            try:
                if await self._step():
                    break
                errors = 0
            except Exception as e:
                errors += 1
                log.exception("control loop error %d", errors)
                self._fault = f"{type(e).__name__}: {e}"
                if errors >= LOOP_ERRORS_MAX:
                    await self.handoffs.emergency(f"{type(e).__name__}: {e}")
                    break

    async def _sense(self) -> Sensed:
        """The newest frame, telemetry, height and command for this step."""
        self.frames.want_images(self.machine.state in LOCATING or self.machine.state in
                                (LandingState.IDLE, LandingState.ASCEND_RECORD))
        try:
            frame = await self.frames.next_frame(timeout_s=max(3.0 / self.cfg.camera.fps, 0.2))
        except CompanionError as e:  # the frame source failed: no frame this step (the machine judges the gap)
            log.warning("camera: %s", e)
            frame = None
        await asyncio.sleep(0)  # let the readers store what arrived with this frame
        if self.keeper.pending() and self.machine.state in ACTIVE:
            await self._wait_for_chain()  # the machine waits: it would fly on the unchained teach
        now = self.clock()
        if self._t0 is None:
            self._t0 = now
        if frame is not None and frame.image is not None:
            self._last_frame_t = frame.t
        vs = self.vehicle.state()
        if vs is not None:
            self.history.add(vs)
        h = None if vs is None else self._height(vs)  # once per step: the step detector keeps time
        cmd = self.intake.next()
        if self._stopping and self.machine.state in ACTIVE:
            cmd, self._handoff_mode = Command.ABORT, FlightMode.LAND
        if self._resume_start and cmd is None:
            cmd = Command.RESUME  # IDLE ignores commands: offered until the machine (PASSIVE or later) has seen it
        return Sensed(now, frame, vs, h, cmd)

    async def _step(self) -> bool:
        """One step of the control loop; True ends the loop."""
        s = await self._sense()
        frame, vs, h = s.frame, s.vs, s.h
        vision: Fix | NoFix | None = None
        vision_ne: tuple[float, float] | None = None
        t_vis, vs_x, h_x = 0.0, vs, h
        try:
            if frame is not None and frame.image is not None and vs is not None:
                vs_x, h_x = self._at_exposure(frame, vs, h)
                await self.keeper.step(frame, vs_x, h_x, self.range)
                vision, t_vis = await self._vision_step(frame, vs_x, h_x)
                vision_ne = (vs_x.position.north, vs_x.position.east)
        except CompanionError as e:
            self._fault = f"{type(e).__name__}: {e}"
        except Exception as e:  # a bug in the pipeline must not keep a sick vehicle flying
            log.exception("pipeline error")
            self._fault = f"{type(e).__name__}: {e}"
        state_before = self.machine.state
        out = self.machine.step(Inputs(now=s.now, vehicle=vs, range=self.range, frame_t=self._last_frame_t,
                                       vision=vision, vision_ekf_ne=vision_ne, teach_done=self.keeper.done_now,
                                       command=s.cmd, fault=self._fault, height_m=h))
        if state_before is not LandingState.IDLE:
            self._resume_start = False
        self.keeper.done_now, self._fault = False, None
        self.keeper.add_landing_keyframe(out.descent_keyframe, frame, vs_x, h_x, vision)
        await self._carry_out(out)
        await self.handoffs.step(s.now)
        tr = out.transition
        if tr is not None and tr.prev is LandingState.IDLE and self._tg is not None:
            self.checks.start(self._tg, "at arming")
        # armed, still on the ground: the store and the takeoff point now, this frame the anchor
        if tr is not None and tr.next is LandingState.ASCEND_RECORD and frame is not None and \
                frame.image is not None and vs is not None and await self.keeper.begin(frame, vs, self.range):
            with contextlib.suppress(CompanionError):
                await self.keeper.step(frame, vs, h, self.range)
        self._record(frame, vs, vision, out, t_vis)
        if self.liveness is not None and (out.setpoint is not None or self.machine.state not in ACTIVE):
            self.liveness.beat()
        return self._ends(s.now, vs)

    def _ends(self, now: float, vs: VehicleState | None) -> bool:
        if self._stopping and (self._stop_overdue(now) or (self.machine.state not in ACTIVE and
                                                           not self.handoffs.busy)):
            return True
        if self.exit_when_done and self._done(vs):
            return True
        if self.max_duration_s is not None and self._t0 is not None and now - self._t0 > self.max_duration_s:
            log.warning("run time limit reached")
            return True
        return False

    def _stop_overdue(self, now: float) -> bool:
        if self._stop_deadline is None:
            self._stop_deadline = now + STOP_HANDOFF_S
        if now < self._stop_deadline:
            return False
        log.error("stopping: the autopilot did not confirm the hand-off within %.0f s", STOP_HANDOFF_S)
        return True

    def _done(self, vs: VehicleState | None) -> bool:
        if self.handoffs.busy:
            return False
        st = self.machine.state
        landed = vs is not None and not vs.in_air
        return (st is LandingState.LANDED and landed) or (st is LandingState.FALLBACK and landed) or \
            (st is LandingState.IDLE and any(h.prev in (LandingState.LANDED, LandingState.FALLBACK)
                                            for h in self.machine.history))

    async def _wait_for_chain(self) -> None:
        """A landing began before the teach chain is done: hold the vehicle (zero velocity) until it is.

        The frame in hand waits with the loop, so in lockstep simulation no simulated time passes
        (the result does not depend on how fast the chain was computed). The hold is re-sent and the
        watchdog kept alive meanwhile; a pilot taking over ends the wait (the machine then sees it)."""
        task = self.keeper.chain_task
        assert task is not None
        self.texts.say(Severity.WARNING, "PL waiting for the teach chain: holding")
        while not task.done():
            vs = self.vehicle.state()
            if vs is None or not vs.armed or vs.mode is not FlightMode.GUIDED or self.intake.abort_pending or \
                    self._stopping:
                return
            try:
                await self._timed(self.vehicle.send_velocity(0.0, 0.0, 0.0, 0.0),
                                  self.cfg.vehicle.command_timeout_s, "setpoint")
            except CompanionError as e:
                log.warning("hold while waiting for the teach chain: %s", e)
                return
            if self.liveness is not None:
                self.liveness.beat()
            await asyncio.wait({task}, timeout=0.2)
        self.texts.say(Severity.INFO, "PL teach chain ready: landing goes on")

    def _at_exposure(self, frame: Frame, vs: VehicleState, h: float | None) -> tuple[VehicleState, float | None]:
        """The vehicle at the frame's exposure (camera.latency_s before its stamp); with camera.time_align
        off the newest telemetry, as a frame callback without a history sees it."""
        if not self.cfg.camera.time_align:
            return vs, h
        return self.history.at_exposure(vs, h, frame.t - self.cfg.camera.latency_s)

    def _height(self, vs: VehicleState) -> float | None:
        """Height above the takeoff plane: the rangefinder's while it sees the takeoff plane, else (a
        step below, a dropout, beyond its reach) the EKF-held height; None before any valid reading."""
        r = self.range
        raw = vertical_height(r.metres, vs.attitude.roll, vs.attitude.pitch) if r is not None and r.usable else None
        reading = self.ground.update(vs.t, raw, vs.position.down)
        return None if reading is None else reading.height_m

    async def _vision_step(self, frame: Frame, vs: VehicleState, h: float | None) -> tuple[Fix | NoFix | None, float]:
        req = self.machine.vision_request()
        if req is None or h is None or self.machine.teach is None:
            return None, 0.0
        kfs = self.machine.teach.keyframes
        att = vs.attitude
        order = [kfs[p].index for p in req.keyframes]
        self._attempt = {"kfs": order, "pred": list(req.predicted), "att": [att.roll, att.pitch, att.yaw],
                         "h": h, "t": frame.t}
        features = self.keeper.features

        def work() -> Fix | NoFix:
            return locate_in_order(self.localizer, frame, att, h, order, req.predicted, features)

        t0 = time.perf_counter()
        res = await asyncio.to_thread(work)
        ms = (time.perf_counter() - t0) * 1000.0
        self.result.vision_ms.append(ms)
        if isinstance(res, Fix):
            self.result.fixes += 1
        else:
            self.result.nofixes += 1
        return res, ms

    # ---- carrying out what the machine says -------------------------------------------------------------------
    async def _carry_out(self, out: Outputs) -> None:
        """The setpoint first (GCS text and the ground link are queues drained elsewhere), then the
        landing target, the transition's action and the messages."""
        if out.setpoint is not None:
            sp = out.setpoint
            try:
                await self._timed(self.vehicle.send_velocity(sp.north, sp.east, sp.down, sp.yaw_rate),
                                  self.cfg.vehicle.command_timeout_s, "setpoint")
            except CompanionError as e:
                vs = self.vehicle.state()
                if vs is not None and self.clock() - vs.t <= self.cfg.safety.telemetry_timeout_s:
                    self._fault = f"setpoint failed: {e}"
                else:  # the link is down: the machine's staleness rule decides (hold, then FALLBACK)
                    log.warning("setpoint not sent: %s", e)
        if out.target is not None:  # landing_target mode: the autopilot's precision landing steers by it
            try:
                await self._timed(self.vehicle.send_landing_target(out.target), self.cfg.vehicle.command_timeout_s,
                                  "landing target")
                self.result.targets_sent += 1
            except CompanionError as e:
                log.warning("landing target not sent: %s", e)
        tr = out.transition
        if tr is not None:
            self.result.states.append(tr.next.value)
            self.result.transitions.append({"t": tr.t, "from": tr.prev.value, "to": tr.next.value,
                                            "event": tr.event.name, "detail": tr.detail})
            self.keeper.mark_landing(tr.next in ACTIVE)
            try:
                await self._action(tr.action, tr.event.value)
            except CompanionError as e:
                self._fault = f"{tr.action.value} failed: {e}"
        for sev, text in out.messages:
            self.texts.say(sev, text)
        if self.status_hook is not None:
            self.status_hook(dict(out.info))
        if self.ground_link is not None:
            self.ground_link.publish_status(dict(out.info))
            if tr is not None:
                self._event({"from": tr.prev.value, "to": tr.next.value, "event": tr.event.name,
                             "detail": tr.detail})

    async def _action(self, action: Action, why: str) -> None:
        if action is Action.TAKE_CONTROL:
            await self._timed(self.vehicle.take_control(), self._mode_change_s(), "take control")
        elif action is Action.RELEASE_FALLBACK:
            self.handoffs.begin(self._handoff_mode or FlightMode[self.cfg.safety.fallback_mode], why)
        elif action is Action.RELEASE_LAND:
            self.handoffs.begin(FlightMode.LAND, why)
        elif action is Action.RELEASE_TO_PILOT:
            self.handoffs.begin(None, why)
            await self._timed(self.vehicle.release_control(None), self._mode_change_s(), "release")
        elif action is Action.DISARM:
            try:
                await self._timed(self.vehicle.disarm(), self._mode_change_s(), "disarm")
            except CompanionError as e:  # the autopilot's LAND disarms once its own detector agrees
                self.texts.say(Severity.WARNING, f"PL disarm refused ({e}): handing to LAND")
                self.handoffs.begin(FlightMode.LAND, "disarm refused")

    # ---- records -------------------------------------------------------------------------------------------
    def _record(self, frame: Frame | None, vs: VehicleState | None, vision: Fix | NoFix | None, out: Outputs,
                vision_ms: float) -> None:
        self.result.frames += 1
        rec = step_record(frame, vs, vision, out, vision_ms, self._attempt, self.handoffs.status(),
                          self.machine.position_estimate())
        if vision and frame is not None and self.recorder is not None:
            rec["image"] = self.recorder.save_frame(frame)
        if self.frame_hook is not None:
            self.frame_hook(rec)
        if self.recorder is not None:
            self.recorder.record(rec)
            if self.recorder.problem is not None and not self._record_reported:
                self._record_reported = True
                self.texts.say(Severity.WARNING, f"PL recording failed ({self.recorder.problem}): flying on")
