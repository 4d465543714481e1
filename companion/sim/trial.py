"""One simulated precision landing through the real application, and its baseline."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from companion.app import App
from companion.config import Config
from companion.sim.harness import RealtimeSim, Scenario, SimHarness, baseline_error
from companion.vision.camera import calibration_hash
from companion.vision.localizer import Localizer


def run_trial(sc: Scenario, cfg: Config | None = None, out_dir: Path | None = None, realtime: bool = False,
              report: bool = True, baseline: bool = True, ground_link: Any = None,
              on_frame: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Fly one scenario; returns the landing error, the plain-RTL baseline error and the states visited."""
    cfg = cfg or Config()
    t_wall = time.perf_counter()
    h = SimHarness(sc, fps=cfg.camera.fps)
    out_dir = out_dir or Path("runs/sim")
    out_dir.mkdir(parents=True, exist_ok=True)
    store = out_dir / "teach.sqlite"
    for suffix in ("", "-wal", "-shm"):
        Path(str(store) + suffix).unlink(missing_ok=True)
    (out_dir / "frames.jsonl").unlink(missing_ok=True)
    loc = Localizer(h.camera, cfg.vision)
    records: list[dict[str, Any]] = []

    def hook(rec: dict[str, Any]) -> None:
        v = h.vehicle
        rec["truth"] = [float(v.pos[0]), float(v.pos[1]), v.height_above_ground()]
        rec["sim_t"] = v.t
        h.app_state = str(rec["state"])
        records.append(rec)
        if on_frame is not None:
            on_frame(rec)

    src: Any = RealtimeSim(h) if realtime else h
    kills = [f for f in sc.faults if f.kind in ("kill_app", "corrupt_store")]
    lives: list[App] = []

    def make_app() -> App:
        return App(cfg, vehicle=h.vehicle, frames=src, rangefinder=h, localizer=loc, store_path=store,
                   calibration_hash=calibration_hash(h.camera), clock=(lambda: h.vehicle.t), record_dir=out_dir,
                   exit_when_done=True, frame_hook=hook, max_duration_s=sc.time_limit_s, ground_link=ground_link)

    def watch_kill(rec: dict[str, Any]) -> None:
        hook(rec)
        for f in kills:
            if id(f) in killed or rec["state"] != f.state:
                continue
            if f.below_m is not None and h.vehicle.height_above_ground() > f.below_m:
                continue
            killed[id(f)] = f
            h.fault_log.append(f"{f.kind}@{h.vehicle.t:.1f}")
            lives[-1].stop()

    killed: dict[int, Any] = {}

    async def main() -> None:
        while True:
            app = make_app()
            app.frame_hook = watch_kill
            lives.append(app)
            n_killed = len(killed)
            if realtime:
                async with asyncio.TaskGroup() as tg:
                    sim_task = tg.create_task(src.run())
                    await app.run()
                    sim_task.cancel()
            else:
                await app.run()
            if len(killed) == n_killed or h.vehicle.t >= sc.time_limit_s:
                return
            f = list(killed.values())[-1]
            t_end = h.vehicle.t + f.duration_s  # the companion is down: the autopilot is on its own
            while h.vehicle.t < t_end:
                h.advance()
            if f.kind == "corrupt_store":
                data = bytearray(store.read_bytes())
                mid = len(data) // 2
                data[mid:mid + 4096] = bytes(4096)
                store.write_bytes(bytes(data))

    try:
        asyncio.run(main())
    except* asyncio.CancelledError:
        pass

    states = ["IDLE"]
    for a in lives:
        states += a.result.states
    transitions = [t for a in lives for t in a.result.transitions]
    err = h.landing_error()
    base = baseline_error(sc, h.world, h.camera, cfg.camera.fps) if baseline else math.nan
    fallback = "FALLBACK" in states
    res: dict[str, Any] = {
        "landing_error_m": None if err is None else round(err, 4),
        "baseline_error_m": None if not math.isfinite(base) else round(base, 4),
        "success": bool(err is not None and err <= 0.5 and not fallback and "LANDED" in states),
        "states": states,
        "transitions": transitions, "restarts": len(lives) - 1,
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
    }
    (out_dir / "landing.json").write_text(json.dumps(res | {"scenario": _scenario_dict(sc)}, indent=2))
    if report:
        from companion.report.landing_report import write_report
        write_report(out_dir / "landing.png", records, res, h.world)
    return res


def _median(xs: list[float]) -> float | None:
    if not xs:
        return None
    s = sorted(xs)
    return round(s[len(s) // 2], 2)


def _scenario_dict(sc: Scenario) -> dict[str, Any]:
    d = asdict(sc)
    return d
