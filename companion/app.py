"""The application: asyncio wiring of the ports to the pure core.

One asyncio.TaskGroup holds the long-lived tasks (rangefinder reader, control loop, and the optional
ground link); vision runs off the event loop with asyncio.to_thread, newest frame wins. The control
loop is clocked by camera frames (with a timeout, so a silent camera is noticed), feeds the
LandingMachine and carries out what it says. The same code flies the built-in simulator (lockstep or
real time), ArduPilot SITL and a real vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

import cv2

from companion.config import Config, RecordConfig
from companion.geometry import vertical_height
from companion.landing.height import ground_height_from_config
from companion.landing.machine import ACTIVE, Action, Command, Inputs, LandingMachine, LandingState, Outputs
from companion.ports import Camera, CompanionError, FrameSlot, FrameSource, Rangefinder, Vehicle, VehicleError
from companion.teach.session import TeachSession, load_summary
from companion.teach.store import KeyframeStore, StoreError
from companion.types import Fix, FlightMode, Frame, NoFix, Range, Severity, VehicleState
from companion.vision.attempt import locate_in_order
from companion.vision.localizer import GroundFeatures, Localizer

log = logging.getLogger("companion.app")


class GroundLinkLike(Protocol):
    """What the app needs of the ground link (companion.io.mqtt.GroundLink): never blocks flight."""

    def publish_status(self, status: dict[str, Any]) -> None: ...

    def publish_event(self, event: dict[str, Any]) -> None: ...

    def commands(self) -> Any: ...

    async def run(self) -> None: ...


class NewestFrame:
    """FrameSource over a Camera port: a task keeps only the newest frame."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self._slot = FrameSlot()

    async def pump(self) -> None:
        """Keep the newest frame. A camera that goes silent raises SensorError: log it and keep
        listening (the control loop sees no frames and the state machine decides what that means)."""
        while True:
            try:
                async for f in self.camera.frames():
                    self._slot.put(f)
                return
            except CompanionError as e:
                log.warning("camera: %s", e)
                await asyncio.sleep(0.5)

    async def next_frame(self, timeout_s: float) -> Frame | None:
        return await self._slot.next_frame(timeout_s)

    def want_images(self, wanted: bool) -> None:
        return None


class FrameWriter:
    """Saves live frames losslessly (PNG) beside the records: all, every Nth, or none, within a disk budget."""

    def __init__(self, record_dir: Path, cfg: RecordConfig) -> None:
        self.dir = record_dir / "live"
        self.cfg = cfg
        self.n = 0
        self.bytes = 0
        self.full = False

    def save(self, frame: Frame) -> str | None:
        self.n += 1
        c = self.cfg
        if c.live_frames == "none" or self.full or (c.live_frames == "every_nth" and (self.n - 1) % c.every_nth):
            return None
        ok, png = cv2.imencode(".png", frame.image)
        if not ok:
            return None
        if self.bytes + png.nbytes > c.disk_budget_mb * 1e6:
            self.full = True
            log.warning("live frame recording stopped: disk budget of %s MB reached", c.disk_budget_mb)
            return None
        self.dir.mkdir(parents=True, exist_ok=True)
        name = f"{frame.seq:07d}.png"
        tmp = self.dir / (name + ".tmp")
        tmp.write_bytes(png.tobytes())
        tmp.replace(self.dir / name)
        self.bytes += png.nbytes
        return f"live/{name}"


@dataclass
class RunResult:
    states: list[str] = field(default_factory=list)
    final_state: str = ""
    transitions: list[dict[str, Any]] = field(default_factory=list)
    frames: int = 0
    vision_ms: list[float] = field(default_factory=list)
    fixes: int = 0
    nofixes: int = 0


class App:
    """Companion application. `run()` until `stop()` or, with `exit_when_done`, the landing has ended."""

    def __init__(self, cfg: Config, *, vehicle: Vehicle, frames: FrameSource, rangefinder: Rangefinder,
                 localizer: Localizer, store_path: Path, calibration_hash: str,
                 clock: Callable[[], float] = time.monotonic, record_dir: Path | None = None,
                 exit_when_done: bool = False, frame_hook: Callable[[dict[str, Any]], None] | None = None,
                 commands: asyncio.Queue[Command] | None = None, status_hook: Callable[[dict[str, Any]], None] | None = None,
                 watchdog: Callable[[], object] | None = None, max_duration_s: float | None = None,
                 ground_link: GroundLinkLike | None = None) -> None:
        self.cfg = cfg
        self.vehicle = vehicle
        self.frames = frames
        self.rangefinder = rangefinder
        self.localizer = localizer
        self.store_path = store_path
        self.calibration_hash = calibration_hash
        self.clock = clock
        self.exit_when_done = exit_when_done
        self.frame_hook = frame_hook
        self.status_hook = status_hook
        self.watchdog = watchdog
        self.max_duration_s = max_duration_s
        self.ground_link = ground_link
        self.commands: asyncio.Queue[Command] = commands or asyncio.Queue(maxsize=16)
        self.machine = LandingMachine(cfg)
        self.result = RunResult()
        self.range: Range | None = None
        #: height above the takeoff plane, held by the EKF height where the ground below steps
        self.ground = ground_height_from_config(cfg.rangefinder)
        self.features: dict[int, GroundFeatures] = {}
        self.teach: TeachSession | None = None
        self.store: KeyframeStore | None = None
        self._stop = asyncio.Event()
        self._fault: str | None = None
        self._teach_done = False
        self._records: IO[str] | None = None
        if record_dir is not None:
            record_dir.mkdir(parents=True, exist_ok=True)
            self._records = (record_dir / "frames.jsonl").open("a", encoding="utf-8")
            meta = {"camera": getattr(localizer.camera, "name", ""), "calibration_hash": calibration_hash,
                    "store": store_path.name, "vision": cfg.vision.model_dump()}
            (record_dir / "meta.json").write_text(json.dumps(meta, indent=2))
        self._frame_writer = FrameWriter(record_dir, cfg.record) if record_dir is not None else None
        self._attempt: dict[str, Any] = {}
        self._startup_warning: str | None = None
        self._t0: float | None = None
        #: a restart mid-landing: START is offered to the machine until it has left IDLE and seen it
        self._resume_start = False
        self._chain_task: asyncio.Task[None] | None = None

    # ---- lifecycle ------------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    async def run(self) -> RunResult:
        await self._timed(self.vehicle.connect(), self.cfg.vehicle.connect_timeout_s, "connect")
        self._resume_from_store()
        try:
            async with asyncio.TaskGroup() as tg:
                readers = [tg.create_task(self._range_task(), name="rangefinder")]
                if isinstance(self.frames, NewestFrame):
                    readers.append(tg.create_task(self.frames.pump(), name="camera"))
                if self.ground_link is not None:
                    readers.append(tg.create_task(self._ground_link_task(), name="ground-link"))
                    readers.append(tg.create_task(self._command_task(), name="ground-commands"))
                ctl = tg.create_task(self._control_loop(), name="control")
                ctl.add_done_callback(lambda _t: self._stop.set())
                await self._stop.wait()
                for t in readers:  # the readers end with the control loop
                    t.cancel()
        except* asyncio.CancelledError:
            pass
        finally:
            if self._chain_pending():
                log.info("waiting for the teach chain before closing the store")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(120.0):
                    await self._chain_settled()
            if self._records:
                self._records.close()
            if self.store:
                self.store.close()
        self.result.final_state = self.machine.state.value
        return self.result

    async def shutdown_landing(self) -> None:
        """SIGTERM path: mid-landing, hand the vehicle to the autopilot's LAND before exiting."""
        if self.machine.state in ACTIVE:
            with contextlib.suppress(CompanionError, TimeoutError):
                await self._timed(self.vehicle.release_control(FlightMode.LAND),
                                  2.0 * self.cfg.vehicle.command_timeout_s + 1.0, "release")
                await self._say(Severity.WARNING, "PL companion stopping: vehicle handed to LAND")
        self.stop()

    # ---- helpers ----------------------------------------------------------------------------------------
    async def _timed(self, aw: Awaitable[Any], timeout_s: float, what: str) -> Any:
        try:
            async with asyncio.timeout(timeout_s):
                return await aw
        except TimeoutError:
            raise VehicleError(f"{what}: no answer within {timeout_s:g} s") from None

    async def _say(self, sev: Severity, text: str) -> None:
        log.log(logging.WARNING if sev <= Severity.WARNING else logging.INFO, "%s", text)
        try:
            await self._timed(self.vehicle.status_text(text, sev), self.cfg.vehicle.command_timeout_s, "statustext")
        except CompanionError as e:
            log.warning("status text not sent: %s", e)

    def _resume_from_store(self) -> None:
        """A completed store of this flight on disk: load it (a restart mid-flight resumes)."""
        if not self.store_path.exists():
            return
        try:
            store = KeyframeStore.open(self.store_path, self.calibration_hash)
            if not store.complete:
                store.close()
                return
            summary, feats = load_summary(store)
        except (StoreError, ValueError) as e:
            log.error("keyframe store refused: %s", e)
            self._startup_warning = f"PL teach store refused: {e}"
            return
        self.store, self.features = store, feats
        self.machine.set_teach(summary)
        if store.meta("landing_active") == "1":
            self._resume_start = True
        log.info("resumed %d keyframes from %s", len(feats), self.store_path)

    async def _ground_link_task(self) -> None:
        assert self.ground_link is not None
        try:
            await self.ground_link.run()
        except CompanionError as e:  # the ground link never takes the flight down with it
            log.error("ground link stopped: %s", e)

    async def _command_task(self) -> None:
        assert self.ground_link is not None
        async for c in self.ground_link.commands():
            name = getattr(c, "cmd", "")
            if name == "start":
                self._offer_command(Command.START)
            elif name == "abort":
                self._offer_command(Command.ABORT)
            elif name == "clear-teach":
                self._clear_teach()

    def _offer_command(self, cmd: Command) -> None:
        try:
            self.commands.put_nowait(cmd)
        except asyncio.QueueFull:
            log.warning("command %s dropped: queue full", cmd.value)

    def _clear_teach(self) -> None:
        """Forget the stored teach, but never while the app has (or is about to have) control."""
        if self.machine.state in ACTIVE or self.machine.state is LandingState.ASCEND_RECORD or self._chain_pending():
            log.warning("clear-teach refused in %s", self.machine.state.value)
            return
        if self.store is not None:
            self.store.close()
            self.store = None
        for suffix in ("", "-wal", "-shm"):
            Path(str(self.store_path) + suffix).unlink(missing_ok=True)
        self.features = {}
        self.teach = None
        self.machine.set_teach(None)
        log.info("teach cleared")

    async def _range_task(self) -> None:
        async for r in self.rangefinder.ranges():
            self.range = r

    # ---- the control loop ---------------------------------------------------------------------------------
    async def _control_loop(self) -> None:
        if self._startup_warning:
            await self._say(Severity.ERROR, self._startup_warning)
        period = 1.0 / self.cfg.camera.fps
        last_frame_t: float | None = None
        while not self._stop.is_set():
            self.frames.want_images(self.machine.state in ACTIVE or self.machine.state in
                                    (LandingState.IDLE, LandingState.ASCEND_RECORD))
            frame = await self.frames.next_frame(timeout_s=max(3 * period, 0.2))
            await asyncio.sleep(0)  # let the readers store what arrived with this frame
            if self._chain_pending() and self.machine.state in ACTIVE:
                await self._wait_for_chain()  # the machine waits: it would fly on the unchained teach
            now = self.clock()
            if self._t0 is None:
                self._t0 = now
            if frame is not None and frame.image is not None:
                last_frame_t = frame.t
            vs = self.vehicle.state()
            h = None if vs is None else self._height(vs)  # once per step: the step detector keeps time
            cmd = None
            with contextlib.suppress(asyncio.QueueEmpty):
                cmd = self.commands.get_nowait()
            state_before = self.machine.state
            if self._resume_start and cmd is None:
                # IDLE ignores commands: keep START offered until the machine (PASSIVE or later) has seen it
                cmd = Command.START
            vision: Fix | NoFix | None = None
            vision_ne: tuple[float, float] | None = None
            t_vis = 0.0
            try:
                if frame is not None and frame.image is not None and vs is not None:
                    await self._teach_step(frame, vs, h)
                    vision, t_vis = await self._vision_step(frame, vs, h)
                    vision_ne = (vs.position.north, vs.position.east)
            except CompanionError as e:
                self._fault = f"{type(e).__name__}: {e}"
            except Exception as e:  # a bug in the pipeline must not keep a sick vehicle flying
                log.exception("pipeline error")
                self._fault = f"{type(e).__name__}: {e}"
            inp = Inputs(now=now, vehicle=vs, range=self.range, frame_t=last_frame_t, vision=vision,
                         vision_ekf_ne=vision_ne, teach_done=self._teach_done, command=cmd, fault=self._fault,
                         height_m=h)
            out = self.machine.step(inp)
            if state_before is not LandingState.IDLE:
                self._resume_start = False
            self._teach_done = False
            self._fault = None
            await self._carry_out(out)
            tr = out.transition
            if tr is not None and tr.next is LandingState.ASCEND_RECORD and frame is not None and \
                    frame.image is not None and vs is not None:
                try:  # armed, still on the ground: the store and the takeoff point now, this frame the anchor
                    await self._begin_teach(frame, vs)
                    await self._teach_step(frame, vs, h)
                except CompanionError as e:
                    self._fault = f"{type(e).__name__}: {e}"
            self._record(frame, vs, vision, out, t_vis)
            if self.watchdog is not None and (out.setpoint is not None or self.machine.state not in ACTIVE):
                self.watchdog()
            if self.exit_when_done and self._done(vs):
                break
            if self.max_duration_s is not None and now - self._t0 > self.max_duration_s:
                log.warning("run time limit reached")
                break

    def _done(self, vs: VehicleState | None) -> bool:
        st = self.machine.state
        landed = vs is not None and not vs.in_air
        return (st is LandingState.LANDED and landed) or (st is LandingState.FALLBACK and landed) or \
            (st is LandingState.IDLE and any(h.prev in (LandingState.LANDED, LandingState.FALLBACK)
                                            for h in self.machine.history))

    async def _begin_teach(self, frame: Frame, vs: VehicleState) -> None:
        """A new teach pass: the store is created and the takeoff point taken at arming, on the ground."""
        await self._chain_settled()
        if self.store is not None:  # the teach of an earlier flight
            self.store.close()
            self.store, self.features = None, {}
        flight = f"{frame.t:.3f}"
        self.store = await asyncio.to_thread(KeyframeStore.create, self.store_path, self.calibration_hash, flight)
        self.teach = TeachSession(self.cfg, self.localizer, self.store)
        self.teach.set_ground(vs.position.north, vs.position.east)
        r = self.range
        if r is not None and r.usable:  # the takeoff plane is the ground the vehicle stands on
            self.ground.anchor(vertical_height(r.metres, vs.attitude.roll, vs.attitude.pitch), vs.position.down)

    async def _teach_step(self, frame: Frame, vs: VehicleState, h: float | None) -> None:
        st = self.machine.state
        if st is not LandingState.ASCEND_RECORD:
            return
        if self.teach is None:  # normally begun at arming already
            await self._begin_teach(frame, vs)
        teach = self.teach
        assert teach is not None
        if self._chain_task is not None:  # the climb is over; the chain is being computed
            return
        if h is None:
            return
        took = await asyncio.to_thread(teach.consider, frame, vs.attitude, h, vs.position.north, vs.position.east,
                                       vs.position.down)
        if took and teach.count % 10 == 1:
            await self._say(Severity.INFO, f"PL teach: {teach.count} keyframes, {h:.1f} m")
        climb_over = teach.count >= 5 and h > 2.0 and abs(vs.velocity.down) < 0.1 and \
            (vs.mode is not FlightMode.AUTO or teach.policy.done)
        if teach.policy.done or climb_over:
            # The chain registration (finish) takes tens of seconds: it runs in the background while the
            # loop goes on. Until it is done the machine holds the unchained keyframes, enough for PASSIVE;
            # a landing that starts before it is done waits for it with the vehicle held (_wait_for_chain).
            summary, self.features = await asyncio.to_thread(teach.provisional)
            self.machine.set_teach(summary)
            self._teach_done = True
            self._chain_task = asyncio.get_running_loop().create_task(self._finish_teach(teach), name="teach-chain")

    async def _finish_teach(self, teach: TeachSession) -> None:
        try:
            summary = await asyncio.to_thread(teach.finish)
        except (CompanionError, ValueError) as e:
            log.error("teach chain failed: %s", e)
            if self.teach is teach:
                self.features = {}
                self.machine.set_teach(None)
            await self._say(Severity.ERROR, f"PL teach failed: {e}")
            return
        if self.teach is not teach:  # cleared meanwhile
            return
        self.machine.set_teach(summary)  # the features from provisional() stand: the chain moves anchors only
        ok = sum(1 for lk in teach.links if lk.ok)
        await self._say(Severity.INFO, f"PL teach done: {teach.count} keyframes, {ok}/{len(teach.links)} chained, "
                                       f"learnability {summary.learnability:.2f}")
        if summary.learnability < self.cfg.teach.learnability_min:
            await self._say(Severity.WARNING, f"PL home hard to learn (score {summary.learnability:.2f}): "
                                              "precision landing may fail")

    def _chain_pending(self) -> bool:
        return self._chain_task is not None and not self._chain_task.done()

    async def _chain_settled(self) -> None:
        """Wait for a chain still being computed (its thread uses the store), then forget the task."""
        task, self._chain_task = self._chain_task, None
        if task is not None:
            with contextlib.suppress(Exception):
                await task

    async def _wait_for_chain(self) -> None:
        """A landing began before the teach chain is done: hold the vehicle (zero velocity) until it is.

        The frame in hand waits with the loop, so in lockstep simulation no simulated time passes
        (the result does not depend on how fast the chain was computed). The hold is re-sent and the
        watchdog kept alive meanwhile; a pilot taking over ends the wait (the machine then sees it)."""
        task = self._chain_task
        assert task is not None
        await self._say(Severity.WARNING, "PL waiting for the teach chain: holding")
        while not task.done():
            vs = self.vehicle.state()
            if vs is None or not vs.armed or vs.mode is not FlightMode.GUIDED:
                return
            try:
                await self._timed(self.vehicle.send_velocity(0.0, 0.0, 0.0, 0.0),
                                  self.cfg.vehicle.command_timeout_s, "setpoint")
            except CompanionError as e:
                log.warning("hold while waiting for the teach chain: %s", e)
                return
            if self.watchdog is not None:
                self.watchdog()
            await asyncio.wait({task}, timeout=0.2)
        await self._say(Severity.INFO, "PL teach chain ready: landing goes on")

    def _height(self, vs: VehicleState) -> float | None:
        """Height above the takeoff plane (None while the rangefinder has no valid reading)."""
        r = self.range
        raw = vertical_height(r.metres, vs.attitude.roll, vs.attitude.pitch) if r is not None and r.usable else None
        reading = self.ground.update(vs.t, raw, vs.position.down)
        if raw is None or reading is None:
            return None
        return reading.height_m

    async def _vision_step(self, frame: Frame, vs: VehicleState, h: float | None) -> tuple[Fix | NoFix | None, float]:
        req = self.machine.vision_request()
        if req is None or h is None or self.machine.teach is None:
            return None, 0.0
        kfs = self.machine.teach.keyframes
        att = vs.attitude
        order = [kfs[p].index for p in req.keyframes]
        self._attempt = {"kfs": order, "pred": list(req.predicted), "att": [att.roll, att.pitch, att.yaw],
                         "h": h, "t": frame.t}

        def work() -> Fix | NoFix:
            return locate_in_order(self.localizer, frame, att, h, order, req.predicted, self.features)

        t0 = time.perf_counter()
        res = await asyncio.to_thread(work)
        ms = (time.perf_counter() - t0) * 1000.0
        self.result.vision_ms.append(ms)
        if isinstance(res, Fix):
            self.result.fixes += 1
        else:
            self.result.nofixes += 1
        return res, ms

    async def _carry_out(self, out: Outputs) -> None:
        tr = out.transition
        if tr is not None:
            self.result.states.append(tr.next.value)
            self.result.transitions.append({"t": tr.t, "from": tr.prev.value, "to": tr.next.value,
                                            "event": tr.event.name, "detail": tr.detail})
            if self.store is not None:
                self.store.set_meta("landing_active", "1" if tr.next in ACTIVE else "0")
            try:
                await self._action(tr.action)
            except CompanionError as e:
                self._fault = f"{tr.action.value} failed: {e}"
        for sev, text in out.messages:
            await self._say(sev, text)
        if out.setpoint is not None:
            sp = out.setpoint
            try:
                await self._timed(self.vehicle.send_velocity(sp.north, sp.east, sp.down, sp.yaw_rate),
                                  self.cfg.vehicle.command_timeout_s, "setpoint")
            except CompanionError as e:
                self._fault = f"setpoint failed: {e}"
        if self.status_hook is not None:
            self.status_hook(dict(out.info))
        if self.ground_link is not None:
            self.ground_link.publish_status({k: v for k, v in out.info.items()})
            if tr is not None:
                self.ground_link.publish_event({"from": tr.prev.value, "to": tr.next.value, "event": tr.event.name,
                                                "detail": tr.detail})

    async def _action(self, action: Action) -> None:
        # mode changes wait for the command's ack and then for HEARTBEAT to show the new mode
        to = 2.0 * self.cfg.vehicle.command_timeout_s + 1.0 + self.cfg.vehicle.offboard_preroll_s
        if action is Action.TAKE_CONTROL:
            await self._timed(self.vehicle.take_control(), to, "take control")
        elif action is Action.RELEASE_FALLBACK:
            await self._timed(self.vehicle.release_control(FlightMode[self.cfg.safety.fallback_mode]), to, "release")
        elif action is Action.RELEASE_TO_PILOT:
            await self._timed(self.vehicle.release_control(None), to, "release")
        elif action is Action.DISARM:
            await self._timed(self.vehicle.disarm(), to, "disarm")

    def _record(self, frame: Frame | None, vs: VehicleState | None, vision: Fix | NoFix | None, out: Outputs,
                vision_ms: float) -> None:
        self.result.frames += 1
        rec: dict[str, Any] = {"t": out.info.get("t", None) or (vs.t if vs else None), "seq": frame.seq if frame else None,
                               "state": out.state.value, **out.info}
        if vs is not None:
            rec["ekf"] = [vs.position.north, vs.position.east, vs.position.down]
        if isinstance(vision, Fix):
            rec["fix"] = {"kf": vision.keyframe, "dx": vision.dx, "dy": vision.dy, "dyaw": vision.dyaw,
                          "inliers": vision.inliers, "matches": vision.matches, "consensus": vision.consensus,
                          "rms_m": vision.rms_m}
        elif isinstance(vision, NoFix):
            rec["nofix"] = {"kf": vision.keyframe, "reason": vision.reason.name, "matches": vision.matches,
                            "consensus": vision.consensus}
        if out.setpoint is not None:
            rec["setpoint"] = [out.setpoint.north, out.setpoint.east, out.setpoint.down]
        if vision:
            rec["vision_ms"] = round(vision_ms, 2)
            rec["attempt"] = self._attempt
            if frame is not None and self._frame_writer is not None:
                rec["image"] = self._frame_writer.save(frame)
        est = self.machine.position_estimate()
        if est is not None:
            rec["est"] = [float(est[0]), float(est[1])]
        if self.frame_hook is not None:
            self.frame_hook(rec)
        if self._records is not None:
            self._records.write(json.dumps(rec, default=_json_default) + "\n")


def _json_default(o: object) -> object:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)
