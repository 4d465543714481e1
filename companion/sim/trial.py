"""One simulated precision landing through the real application, and its baseline."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import math
import os
import signal
import statistics
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import IO, Any, cast

import numpy as np

from companion.app import App
from companion.app.recorder import open_file
from companion.config import Config
from companion.ground_commands import AbortCommand, GroundCommand, StartCommand
from companion.landing.machine import Command
from companion.ports import FrameSlot
from companion.sim.field import Timing
from companion.sim.harness import SimHarness
from companion.sim.scenario import Scenario
from companion.sim.world import World
from companion.types import Frame
from companion.vision.camera import CameraModel, calibration_hash
from companion.vision.localizer import Localizer


def with_camera_latency(cfg: Config, h: SimHarness) -> Config:
    """The app configured for the simulated camera as a user configures a real one: camera.latency_s
    from the camera's documentation (field: Timing.NOMINAL_CAMERA_LATENCY_S, not the drawn true value;
    ideal: 0, its frames show the pose of their time stamp). A latency set in `cfg` is kept."""
    if "latency_s" in cfg.camera.model_fields_set:
        return cfg
    nominal = 0.0 if h.field.timing is None else Timing.NOMINAL_CAMERA_LATENCY_S
    return cfg.model_copy(update={"camera": cfg.camera.model_copy(update={"latency_s": nominal})})


class RealtimeSim:
    """Real-time FrameSource: physics and camera on the wall clock in a background task."""

    def __init__(self, harness: SimHarness) -> None:
        self.h = harness
        self._slot = FrameSlot()
        self._wanted = True

    def want_images(self, wanted: bool) -> None:
        self._wanted = wanted

    async def run(self) -> None:
        period = 1.0 / self.h.fps
        nxt = time.monotonic()
        while True:
            kinds = self.h.advance()
            if "camera_stall" not in kinds and self._wanted:
                self._slot.put(await asyncio.to_thread(self.h.render_frame))
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    async def next_frame(self, timeout_s: float) -> Frame | None:
        return await self._slot.next_frame(timeout_s)


def baseline_error(sc: Scenario, world: World, camera: CameraModel, fps: float = 15.0) -> float:
    """Plain RTL in the same conditions: the autopilot lands on its believed home. Physics only."""
    base = Scenario(**{**sc.__dict__, "rtl_alt_final_m": 0.0, "faults": []})
    h = SimHarness(base, fps, world=world, camera=camera)
    while h.vehicle.t < base.time_limit_s:
        h.advance()
        if h.vehicle.arm_t is not None and not h.vehicle.armed:
            break
    err = h.final_error()
    return math.nan if err is None else err


def run_trial(sc: Scenario, cfg: Config | None = None, out_dir: Path | None = None, realtime: bool = False,
              report: bool = True, baseline: bool = True, ground_link: Any = None,
              on_frame: Callable[[dict[str, Any]], None] | None = None,
              handle_signals: bool = False) -> dict[str, Any]:
    """Fly one scenario; returns the landing error, the plain-RTL baseline error and the states visited.

    With `handle_signals`, SIGTERM/SIGINT stop the flight the way they stop the service (the landing is
    handed to LAND) and landing.json says `"interrupted": true`."""
    cfg = cfg or Config()
    if cfg.landing.mode == "landing_target":  # RTL lands by itself, steered by the autopilot's precision landing
        sc = replace(sc, rtl_alt_final_m=0.0, autopilot_precland=True)
    t_wall = time.perf_counter()
    h = SimHarness(sc, fps=cfg.camera.fps, range_min_m=cfg.rangefinder.min_m)
    cfg = with_camera_latency(cfg, h)
    out_dir = out_dir or Path("runs/sim")
    out_dir.mkdir(parents=True, exist_ok=True)
    store = out_dir / "teach.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(str(store) + suffix).unlink(missing_ok=True)
    (out_dir / "frames.jsonl").unlink(missing_ok=True)
    flight = _Flight(sc, cfg, h, out_dir, store, realtime, ground_link, on_frame)
    try:
        asyncio.run(flight.fly(handle_signals))
    except* asyncio.CancelledError:
        pass
    res = _result(sc, cfg, h, flight.lives, flight.interrupted, baseline, t_wall, flight.records)
    (out_dir / "landing.json").write_text(json.dumps(res | {"scenario": _scenario_dict(sc)}, indent=2))
    if report:
        from companion.report.landing_report import write_report
        write_report(out_dir / "landing.png", flight.records, res, h.world)
    return res


class _Flight:
    """The app's lives over one scenario: started again after a kill fault (the autopilot flies on
    alone meanwhile), with the trial's one-shot faults (abort, sigterm, command flood) fired on cue."""

    def __init__(self, sc: Scenario, cfg: Config, h: SimHarness, out_dir: Path, store: Path, realtime: bool,
                 ground_link: Any, on_frame: Callable[[dict[str, Any]], None] | None) -> None:
        self.sc, self.cfg, self.h, self.out_dir, self.store, self.realtime = sc, cfg, h, out_dir, store, realtime
        self.on_frame = on_frame
        self.loc = Localizer(h.camera, cfg.vision)
        self.records: list[dict[str, Any]] = []
        self.src: Any = RealtimeSim(h) if realtime else h
        self.kills = [f for f in sc.faults if f.kind in ("kill_app", "corrupt_store")]
        self.once = [f for f in sc.faults if f.kind in ("abort", "sigterm", "command_flood")]
        self.lives: list[App] = []
        self.link = ground_link if ground_link is not None else (
            FloodLink() if any(f.kind == "command_flood" for f in sc.faults) else None)
        self.killed: dict[int, Any] = {}
        self.fired: set[int] = set()
        self.interrupted = False

    def hook(self, rec: dict[str, Any]) -> None:
        h = self.h
        v = h.vehicle
        rec["truth"] = [float(v.pos[0]), float(v.pos[1]), v.height_above_ground()]
        rec["sim_t"] = v.t
        et = h.exposure_truth
        if et is not None and rec.get("seq") is not None:  # the true pose of this step's frame at its exposure
            rec["truth_exposure"] = [round(float(et.position[0]), 4), round(float(et.position[1]), 4), round(et.t, 4)]
        h.app_state = str(rec["state"])
        self.records.append(rec)
        if self.on_frame is not None:
            self.on_frame(rec)

    def opener(self, path: Path, mode: str) -> IO[Any]:
        """Records on a disk that the scenario's faults fill up or make read-only."""
        return cast(IO[Any], FaultyFile(open_file(path, mode), self.h))

    def make_app(self) -> App:
        h = self.h
        return App(self.cfg, vehicle=h.vehicle, frames=self.src, rangefinder=h, localizer=self.loc,
                   store_path=self.store, calibration_hash=calibration_hash(h.camera), clock=(lambda: h.vehicle.t),
                   record_dir=self.out_dir, exit_when_done=True, frame_hook=self.hook,
                   max_duration_s=self.sc.time_limit_s, ground_link=self.link, record_opener=self.opener)

    def due(self, f: Any, rec: dict[str, Any]) -> bool:
        if rec["state"] != f.state:
            return False
        return f.below_m is None or self.h.vehicle.height_above_ground() <= f.below_m

    def watch_kill(self, rec: dict[str, Any]) -> None:
        h, lives = self.h, self.lives
        self.hook(rec)
        for f in self.kills:
            if id(f) in self.killed or not self.due(f, rec):
                continue
            self.killed[id(f)] = f
            h.fault_log.append(f"{f.kind}@{h.vehicle.t:.1f}")
            lives[-1].stop()
        for f in self.once:
            if id(f) in self.fired or not self.due(f, rec):
                continue
            self.fired.add(id(f))
            h.fault_log.append(f"{f.kind}@{h.vehicle.t:.1f}")
            if f.kind == "abort":
                lives[-1].commands.put_nowait(Command.ABORT)
            elif f.kind == "sigterm":
                lives[-1].request_stop()
            elif isinstance(self.link, FloodLink):
                self.link.flood()

    def on_term(self) -> None:
        self.interrupted = True
        if self.lives:
            self.lives[-1].request_stop()

    async def fly(self, handle_signals: bool) -> None:
        """Run the app until it ends (or the time limit); after a kill, the down time, then a new life."""
        h, sc = self.h, self.sc
        loop = asyncio.get_running_loop()
        if handle_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.add_signal_handler(sig, self.on_term)
        while True:
            app = self.make_app()
            app.frame_hook = self.watch_kill
            self.lives.append(app)
            n_killed = len(self.killed)
            if self.realtime:
                async with asyncio.TaskGroup() as tg:
                    sim_task = tg.create_task(self.src.run())
                    await app.run()
                    sim_task.cancel()
            else:
                await app.run()
            if app.result.interrupted and not self.interrupted:
                _fly_out(h, sc)  # a stopped companion (sigterm fault): the autopilot finishes alone
                return
            if len(self.killed) == n_killed or h.vehicle.t >= sc.time_limit_s or self.interrupted:
                return
            f = list(self.killed.values())[-1]
            t_end = h.vehicle.t + f.duration_s  # the companion is down: the autopilot is on its own
            while h.vehicle.t < t_end:
                h.advance()
            if f.kind == "corrupt_store":
                data = bytearray(self.store.read_bytes())
                mid = len(data) // 2
                data[mid:mid + 4096] = bytes(4096)
                self.store.write_bytes(bytes(data))


def _result(sc: Scenario, cfg: Config, h: SimHarness, lives: list[App], interrupted: bool, baseline: bool,
            t_wall: float, records: list[dict[str, Any]]) -> dict[str, Any]:
    """What landing.json says of one flight (the baseline flown now, unless interrupted or not asked)."""
    states = ["IDLE"]
    for a in lives:
        states += a.result.states
    transitions = [t for a in lives for t in a.result.transitions]
    err = h.final_error()  # the ideal world: first contact; the field: where it stood at disarm
    base = baseline_error(sc, h.world, h.camera, cfg.camera.fps) if baseline and not interrupted else math.nan
    fallback = "FALLBACK" in states
    handoffs = [ho for a in lives for ho in a.result.handoffs]
    disarm_err = h.disarm_error()
    fix_errs = accepted_fix_errors(records, h.takeoff_point())
    res: dict[str, Any] = {
        "landing_error_m": None if err is None else round(err, 4),
        "baseline_error_m": None if not math.isfinite(base) else round(base, 4),
        "success": bool(err is not None and err <= 0.5 and not fallback and "LANDED" in states),
        "states": states,
        "transitions": transitions, "restarts": len(lives) - 1,
        "profile": sc.profile, "field_off": list(sc.field_off), "field": h.field.as_dict(),
        "seed": sc.seed, "path": sc.path, "lens": sc.lens, "wind_m_s": sc.wind_m_s, "gust_m_s": sc.gust_m_s,
        "surface": sc.surface or sc.ground or sc.world or "default",
        "sim_time_s": round(h.vehicle.t, 2), "wall_time_s": round(time.perf_counter() - t_wall, 2),
        "frames": sum(a.result.frames for a in lives), "fixes": sum(a.result.fixes for a in lives),
        "nofixes": sum(a.result.nofixes for a in lives),
        "vision_ms_median": _median([m for a in lives for m in a.result.vision_ms]), "render_ms_median": _median(h.render_ms),
        "faults": h.fault_log, "gcs": [t for _, _, t in h.vehicle.log.texts],
        "modes": [m for _, m in h.vehicle.log.modes],
        "touchdown": None if h.vehicle.touchdown is None else [float(x) for x in h.vehicle.touchdown.position[:2]],
        "takeoff": [float(x) for x in h.takeoff_point()],
        "landing_error_at_disarm_m": None if disarm_err is None else round(disarm_err, 4),
        "touchdown_t": None if h.vehicle.touchdown is None else round(h.vehicle.touchdown.t, 3),
        "first_contact_error_m": None if h.landing_error() is None else round(float(h.landing_error() or 0.0), 4),
        "busy_ms_median": _median([1000.0 * b for b in h.busy_s]),
        "handoffs": handoffs,
        "final_mode": h.vehicle.mode.value, "armed": h.vehicle.armed, "in_air": h.vehicle.in_air,
        "guided_silence_max_s": round(h.vehicle.guided_silence_max_s, 2),
        "record_failures": sum(a.result.record_failures for a in lives),
        "gcs_texts_dropped": sum(a.result.texts_dropped for a in lives),
        "interrupted": interrupted,
        "landing_mode": cfg.landing.mode, "landing_targets": h.vehicle.landing_targets,
        "fixes_accepted": len(fix_errs),
        "wrong_fixes_accepted": sum(1 for e in fix_errs if e > WRONG_FIX_M),
        "accepted_fix_error_median_m": None if not fix_errs else round(float(np.median(fix_errs)), 4),
        "accepted_fix_error_p95_m": None if not fix_errs else round(float(np.percentile(fix_errs, 95)), 4),
    }
    return res


def summarise_trials(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, spread and worst landing error, success rate and the plain-RTL mean over a set of trials."""
    errs = [r["landing_error_m"] for r in results if r["landing_error_m"] is not None]
    base = [r["baseline_error_m"] for r in results if r["baseline_error_m"] is not None]
    nan = math.nan
    return {
        "trials": len(results),
        "mean_error_m": round(statistics.fmean(errs), 4) if errs else nan,
        "std_error_m": round(statistics.pstdev(errs), 4) if len(errs) > 1 else 0.0 if errs else nan,
        "max_error_m": round(max(errs), 4) if errs else nan,
        "success_rate": round(sum(r["success"] for r in results) / max(1, len(results)), 4),
        "baseline_mean_error_m": round(statistics.fmean(base), 4) if base else nan,
        "landed": len(errs),
        "fallbacks": sum("FALLBACK" in r["states"] for r in results),
    }


#: an accepted fix further than this from the truth is a wrong fix (the landing acceptance counts them)
WRONG_FIX_M = 0.5


def accepted_fix_errors(records: list[dict[str, Any]], takeoff: Any) -> list[float]:
    """Distance (m) between each fix the estimator accepted (the vehicle's position relative to the
    takeoff point it implies) and the truth at that frame's exposure."""
    t0 = np.asarray(takeoff, dtype=float)[:2]
    out = []
    for r in records:
        rel, tr = r.get("fix_rel_ne"), r.get("truth_exposure")
        if "fix" not in r or r.get("gated_out") != "no" or rel is None or tr is None:
            continue
        out.append(float(np.hypot(rel[0] - (tr[0] - t0[0]), rel[1] - (tr[1] - t0[1]))))
    return out


def _median(xs: list[float]) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return round(s[len(s) // 2], 2)


def _scenario_dict(sc: Scenario) -> dict[str, Any]:
    d = asdict(sc)
    return d


def _fly_out(h: SimHarness, sc: Scenario) -> None:
    """Physics only, after the companion has stopped: until the autopilot has landed and disarmed."""
    while h.vehicle.t < sc.time_limit_s and (h.vehicle.armed or h.vehicle.in_air):
        h.advance()


class FaultyFile:
    """A record file on a disk that fills up or turns read-only while the faults `disk_full` /
    `read_only` are active (the write raises ENOSPC / EROFS as the kernel would)."""

    def __init__(self, f: IO[Any], h: SimHarness) -> None:
        self._f, self._h = f, h

    def _check(self) -> None:
        kinds = self._h.active_kinds_all()
        if "disk_full" in kinds:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if "read_only" in kinds:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    def write(self, data: Any) -> int:
        self._check()
        return self._f.write(data)

    def flush(self) -> None:
        self._check()
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> FaultyFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FloodLink:
    """A ground link that, when told to, delivers a flood of 1000 `start` commands with one `abort`
    in the middle: the abort must still be acted on."""

    def __init__(self) -> None:
        self._q: asyncio.Queue[GroundCommand] = asyncio.Queue()

    def flood(self) -> None:
        for i in range(1000):
            self._q.put_nowait(AbortCommand(cmd="abort") if i == 500 else StartCommand(cmd="start"))

    def publish_status(self, status: dict[str, Any]) -> None:
        return None

    def publish_event(self, event: dict[str, Any]) -> None:
        return None

    async def commands(self) -> AsyncIterator[GroundCommand]:
        while True:
            yield await self._q.get()

    async def run(self) -> None:
        await asyncio.Event().wait()
