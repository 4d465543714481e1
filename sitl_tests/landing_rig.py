"""What the SITL landing tests share: one SITL vehicle, the test's ground-station link, the camera
bridge, and the companion application run with its real adapters. `Rig` flies ArduCopter SITL;
px4_rig.Px4Rig flies PX4 SIH with the same companion lives, clock, truth and flight steps (the
autopilot-specific parts are the hooks it overrides: launch, mission, modes, drift, speed).

- SITL's SERIAL0 belongs to the companion (MavsdkVehicle + MavlinkRangefinder inside `App`); SERIAL1 is
  the test's pymavlink ground station (gcs_link.py): parameters, mission, arming, "pilot" mode changes,
  the GPS glitch ramp and SITL's ground truth (SIM_STATE).
- The camera bridge renders from SIM_STATE and is the app's FrameSource; it lives outside the
  companion, like a real camera, so killing the companion leaves it running.
- Time: the app, its vehicle adapter and the camera bridge all run on SITL's clock (`SimClock`:
  the autopilot's time_boot_ms, extrapolated between messages), as the built-in simulator runs the app
  on its own clock. SITL's speed can then change at run time (SIM_SPEEDUP) without changing what the
  app sees: while the app uses its camera (takeoff teach, landing) a governor holds SITL at the speed
  at which the app still gets ~12 frames per simulated second (rendering ~25 ms and vision ~15-50 ms
  of CPU per frame share two cores with SITL and whatever else runs), never above `vision_speedup`;
  the rest (EKF settling, the mission's cruise) runs at `cruise_speedup`.
- Landing error: the true touchdown point (SIM_STATE) against the true takeoff point (SIM_STATE at
  arming), never the drifting EKF.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import sqlite3
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.app import App, RunResult
from companion.config import CameraConfig, Config, LandingConfig, RangefinderConfig, VehicleConfig
from companion.io.mavlink_rangefinder import MavlinkRangefinder
from companion.io.mavsdk_vehicle import MavsdkVehicle
from companion.sim.render import Renderer, SensorEffects
from companion.sim.world import World
from companion.teach.store import KeyframeStore
from companion.vision.camera import calibration_hash, load_camera
from companion.vision.localizer import Localizer
from sitl_tests.camera_bridge import SIM_STATE, SitlCamera, TruthMessage
from sitl_tests.gcs_link import MAV, GcsLink, MissionItem, offset_latlon
from sitl_tests.launcher import DEFAULT_PARAMS, HERE, SitlProcess, free_udp_port, sim_name
from sitl_tests.px4_launcher import Px4Process

log = logging.getLogger("sitl_tests.rig")

LANDING_PARAMS = HERE / "landing.parm"
MSG_GLOBAL_POSITION_INT = 33
MSG_MISSION_CURRENT = 42
METRES_PER_DEG_LAT = 6378137.0 * math.pi / 180.0
#: mission: take off to this height (m), fly out to waypoints this far (m), come back with an RTL item
MISSION_ALT_M = 10.0
FLY_OUT_M = 30.0
RTL_SEQ = 4


#: the governor keeps the app's frame rate (frames per SITL second) in this band ...
GOVERNOR_FPS = (11.0, 14.0)
#: ... within these speedups; below ~0.4 MAVSDK's own 3 s heartbeat timeout (wall clock) would trip
GOVERNOR_SPEEDUP = (0.4, 1.0)
GOVERNOR_PERIOD_S = 2.0


class SimClock:
    """SITL's time in seconds since boot: the newest time_boot_ms on the test link plus the wall time
    since it arrived times the current speedup (at most `max_ahead_s`), never going backwards."""

    def __init__(self, gcs: GcsLink, speedup: Callable[[], float], max_ahead_s: float = 0.25) -> None:
        self._gcs = gcs
        self._speedup = speedup
        self._max_ahead = max_ahead_s
        self._last = 0.0

    def __call__(self) -> float:
        bt = self._gcs.boot_time
        if bt is not None:
            boot_s, wall = bt
            t = boot_s + min((time.monotonic() - wall) * self._speedup(), self._max_ahead)
            if t > self._last:
                self._last = t
        return self._last


@dataclass(frozen=True, slots=True)
class Weather:
    """Wind (SIM_WIND_*, constant with height) and the slow GPS drift ramped in during the cruise."""

    wind_m_s: float = 3.0
    wind_from_deg: float = 60.0
    turbulence: float = 0.5
    drift_north_m: float = 1.6
    drift_east_m: float = -1.3
    drift_ramp_s: float = 12.0  # SITL seconds

    def params(self) -> dict[str, float]:
        return {"SIM_WIND_SPD": self.wind_m_s, "SIM_WIND_DIR": self.wind_from_deg, "SIM_WIND_T": 1,
                "SIM_WIND_TURB": self.turbulence}

    @property
    def drift_m(self) -> float:
        return math.hypot(self.drift_north_m, self.drift_east_m)


def landing_config(url: str, fps: float, autopilot: str = "ardupilot", mode: str = "guided") -> Config:
    """The app's configuration for SITL: defaults (the control gains too, the same as on the built-in
    simulator), plus the autopilot, the link, DISTANCE_SENSOR, the camera rate and the landing mode."""
    return Config(vehicle=VehicleConfig(autopilot=autopilot, url=url, connect_timeout_s=60.0,  # type: ignore[arg-type]
                                        command_timeout_s=3.0),
                  rangefinder=RangefinderConfig(kind="mavlink"), camera=CameraConfig(fps=fps),
                  landing=LandingConfig(mode=mode))  # type: ignore[arg-type]


@dataclass
class Life:
    """One run of the companion process: its own MAVSDK link, rangefinder and App, as a task."""

    app: App
    vehicle: MavsdkVehicle
    task: asyncio.Task[RunResult]
    records: list[dict[str, Any]] = field(default_factory=list)
    killed: bool = False

    @property
    def states(self) -> list[str]:
        """Landing states visited, starting with IDLE."""
        return ["IDLE", *self.app.result.states]

    @property
    def state(self) -> str:
        return self.app.machine.state.value


def landing_states(states: list[str]) -> list[str]:
    """States with recovery climbs folded: DESCEND_MATCH -> RECOVERY_CLIMB -> DESCEND_MATCH is one descent."""
    out: list[str] = []
    for s in states:
        if s != "RECOVERY_CLIMB" and (not out or out[-1] != s):
            out.append(s)
    return out


def transition(life: Life, to: str) -> dict[str, Any]:
    """The first transition of a companion life into state `to` (fails naming all of them if none)."""
    found = [t for t in life.app.result.transitions if t["to"] == to]
    assert found, f"no transition to {to}: {life.app.result.transitions}"
    return found[0]


class Rig:
    """One SITL vehicle with a ground-station link and the camera bridge; starts companion lives."""

    #: the mission's RTL item, the mode the test's LAND is, the mode the takeoff is armed in
    rtl_seq = RTL_SEQ
    land_mode = "LAND"
    arm_mode = "GUIDED"
    #: (message id, rate Hz, name) asked for on the test link
    streams: tuple[tuple[int, float, str], ...] = ((MSG_GLOBAL_POSITION_INT, 10.0, "GLOBAL_POSITION_INT"),
                                                   (MSG_MISSION_CURRENT, 4.0, "MISSION_CURRENT"))

    def __init__(self, proc: SitlProcess | Px4Process, gcs: GcsLink, camera: SitlCamera, workdir: Path,
                 cfg: Config, vision_speedup: float, cruise_speedup: float) -> None:
        self.proc = proc
        self.gcs = gcs
        self.camera = camera
        self.workdir = workdir
        self.cfg = cfg
        self.vision_speedup = vision_speedup
        self.cruise_speedup = cruise_speedup
        self.store_path = workdir / "teach.sqlite"
        self.lives: list[Life] = []
        self.takeoff_truth: tuple[float, float] | None = None
        self.speedup = proc.config.speedup
        self.clock = SimClock(gcs, lambda: self.speedup)
        self._lens = load_camera(cfg.camera.calibration)
        self.t0 = time.monotonic()
        self._governor: asyncio.Task[None] | None = None
        self._vision_speed = min(vision_speedup, 1.0)
        #: (SITL time, speedup, frames per SITL second) at each governor step, for the report
        self.speed_log: list[tuple[float, float, float]] = []

    # ---- set-up ----------------------------------------------------------------------------------
    @classmethod
    async def start(cls, sitl: Callable[..., SitlProcess], workdir: Path, params: dict[str, float], *,
                    vision_speedup: float, cruise_speedup: float, fps: float = 15.0,
                    with_camera: bool = True, mode: str = "guided") -> Rig:
        gcs_port = free_udp_port()
        proc = sitl(speedup=cruise_speedup, param_files=[DEFAULT_PARAMS, LANDING_PARAMS], params=params,
                    serials={1: f"udpclient:127.0.0.1:{gcs_port}"})
        gcs = GcsLink(gcs_port)
        cfg = landing_config(proc.config.url, fps, mode=mode)
        return await cls.assemble(proc, gcs, workdir, cfg, SIM_STATE, vision_speedup=vision_speedup,
                                  cruise_speedup=cruise_speedup, with_camera=with_camera)

    @classmethod
    async def assemble(cls, proc: SitlProcess | Px4Process, gcs: GcsLink, workdir: Path, cfg: Config,
                       truth: TruthMessage, *, vision_speedup: float, cruise_speedup: float,
                       with_camera: bool, ground_fps: float = 0.0) -> Rig:
        """The rig around a started autopilot and the test's link to it: renderer, camera bridge on the
        simulator's truth message, clock; waits for the truth and the position on the test link."""
        fps = cfg.camera.fps
        lens = load_camera(cfg.camera.calibration)
        # SITL's body rates are tiny: motion blur (half the render time) is left out, the other effects stay
        renderer = Renderer(lens, World.default(), SensorEffects(motion_blur_exposure_s=0.0)) if with_camera \
            else _NoRenderer()
        camera = SitlCamera(gcs, renderer, proc.config.home, fps=fps, pose_rate_hz=50.0, min_height_m=0.15,
                            ground_from_first_pose=True, truth=truth, ground_fps=ground_fps)
        rig = cls(proc, gcs, camera, workdir, cfg, vision_speedup, cruise_speedup)
        camera.set_clock(rig.clock)
        try:
            if with_camera:  # the first renders build the renderer's caches (~1 s): not during the takeoff
                for h in (0.3, 8.0):
                    await asyncio.to_thread(renderer.render, np.array([0.0, 0.0, -h]), 0.0, 0.0, 0.0)
            await gcs.wait_heartbeat(60.0)
            await camera.start(render=with_camera)
            for message_id, rate_hz, name in cls.streams:
                await gcs.set_message_rate(message_id, rate_hz, name)
            await rig.until(lambda: camera.truth is not None and "GLOBAL_POSITION_INT" in gcs.latest, 30.0,
                            f"{truth.name} and GLOBAL_POSITION_INT on the test link")
        except BaseException:
            await rig.close()
            raise
        return rig

    def sim_param(self, name: str) -> str:
        """A SITL parameter under the name this build knows (launcher.SIM_RENAMED)."""
        return sim_name(name, getattr(self.proc.config, "known_params", None))

    async def close(self) -> None:
        await self._stop_governor()
        for life in self.lives:
            if not life.task.done():
                life.task.cancel()
            await asyncio.gather(life.task, return_exceptions=True)
            await life.vehicle.close()
        await self.camera.close()
        self.gcs.close()

    # ---- the companion ---------------------------------------------------------------------------
    async def start_companion(self, max_duration_s: float = 600.0) -> Life:
        """A new companion process: new MAVSDK link on SERIAL0, new App, the same keyframe store."""
        vehicle = MavsdkVehicle(self.cfg.vehicle, clock=self.clock)
        rangefinder = MavlinkRangefinder(vehicle, self.cfg.rangefinder)
        records: list[dict[str, Any]] = []

        def hook(rec: dict[str, Any]) -> None:
            truth = self.camera.truth
            if truth is not None:
                rec["truth"] = [truth.north, truth.east, -truth.down]
                rec["truth_att"] = [truth.roll, truth.pitch, truth.yaw]
            rec["wall_t"] = time.monotonic() - self.t0
            rec["speedup"] = self.speedup
            records.append(rec)

        app = App(self.cfg, vehicle=vehicle, frames=self.camera, rangefinder=rangefinder,
                  localizer=Localizer(self._lens, self.cfg.vision), store_path=self.store_path,
                  calibration_hash=calibration_hash(self._lens), clock=self.clock,
                  record_dir=self.workdir / f"life{len(self.lives)}",
                  exit_when_done=True, frame_hook=hook, max_duration_s=max_duration_s)
        task = asyncio.get_running_loop().create_task(app.run(), name=f"companion{len(self.lives)}")
        life = Life(app, vehicle, task, records)
        self.lives.append(life)
        await self.until(lambda: vehicle.state() is not None or task.done(), 90.0, "the companion connected")
        if task.done():
            task.result()  # raises what stopped it
        return life

    async def kill(self, life: Life) -> None:
        """The companion process dies: its tasks stop and its link goes silent (no setpoints)."""
        life.killed = True
        life.task.cancel()
        await asyncio.gather(life.task, return_exceptions=True)
        await life.vehicle.close()

    async def finish(self, life: Life, timeout_s: float) -> RunResult:
        """Wait for the app to end by itself (exit_when_done), then close its link."""
        try:
            async with asyncio.timeout(timeout_s):
                result = await asyncio.shield(life.task)
        except TimeoutError:
            pytest.fail(f"the companion did not finish within {timeout_s:.0f} s; states {life.states}, "
                        f"now {life.state}; {self.describe()}")
        await life.vehicle.close()
        return result

    async def stop(self, life: Life) -> None:
        life.app.stop()
        await asyncio.gather(life.task, return_exceptions=True)
        await life.vehicle.close()

    # ---- the vehicle, seen by the test ------------------------------------------------------------
    def truth_ne(self) -> tuple[float, float]:
        t = self.camera.truth
        assert t is not None
        return t.north, t.east

    def true_height(self) -> float:
        t = self.camera.truth
        assert t is not None
        return -t.down

    def true_error(self) -> float:
        """Horizontal distance of the vehicle from the true takeoff point (m)."""
        assert self.takeoff_truth is not None
        n, e = self.truth_ne()
        return math.hypot(n - self.takeoff_truth[0], e - self.takeoff_truth[1])

    def ekf_error(self) -> float:
        """Horizontal distance between where the EKF puts the vehicle and where it is (m)."""
        gp = self.gcs.latest["GLOBAL_POSITION_INT"]
        home = [float(x) for x in self.proc.config.home.split(",")]
        n = (gp.lat * 1e-7 - home[0]) * METRES_PER_DEG_LAT
        e = (gp.lon * 1e-7 - home[1]) * METRES_PER_DEG_LAT * math.cos(math.radians(home[0]))
        tn, te = self.truth_ne()
        return math.hypot(n - tn, e - te)

    def sim_time(self) -> float:
        """SITL's own clock (s since boot)."""
        return self.clock()

    def mission_seq(self) -> int:
        mc = self.gcs.latest.get("MISSION_CURRENT")
        return -1 if mc is None else int(mc.seq)

    def horizontal_speed(self) -> float:
        gp = self.gcs.latest["GLOBAL_POSITION_INT"]
        return math.hypot(gp.vx, gp.vy) / 100.0

    def describe(self) -> str:
        t = self.camera.truth
        where = "no truth" if t is None else f"true N {t.north:.2f} E {t.east:.2f} h {-t.down:.2f}"
        return f"mode {self.gcs.mode}, armed {self.gcs.armed}, {where}, mission item {self.mission_seq()}"

    async def until(self, pred: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Wait (wall seconds) for a condition; fails the test with the vehicle's state on timeout."""
        t0 = time.monotonic()
        while not pred():
            if time.monotonic() - t0 > timeout_s:
                pytest.fail(f"{what}: not within {timeout_s:.0f} s ({self.describe()})")
            await asyncio.sleep(0.05)
        return time.monotonic() - t0

    async def sim_sleep(self, seconds: float) -> None:
        """Sleep for `seconds` of SITL time."""
        end = self.sim_time() + seconds
        while self.sim_time() < end:
            await asyncio.sleep(0.02)

    async def set_speedup(self, speedup: float) -> None:
        if speedup != self.speedup:
            await self.gcs.set_param("SIM_SPEEDUP", speedup)
            self.speedup = speedup

    async def vision_phase(self) -> None:
        """The app uses its camera from now on: the governor sets SITL's speed."""
        if isinstance(self.camera.renderer, _NoRenderer):
            await self.set_speedup(self.vision_speedup)
            return
        await self.set_speedup(self._vision_speed)
        if self._governor is None:
            self._governor = asyncio.get_running_loop().create_task(self._govern(), name="sitl.governor")

    async def cruise_phase(self) -> None:
        """The app only watches: SITL runs fast."""
        await self._stop_governor()
        await self.set_speedup(self.cruise_speedup)

    async def _stop_governor(self) -> None:
        task, self._governor = self._governor, None
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    async def _govern(self) -> None:
        lo_fps, hi_fps = GOVERNOR_FPS
        lo, hi = GOVERNOR_SPEEDUP[0], min(GOVERNOR_SPEEDUP[1], self.vision_speedup)
        n0, t0 = self.camera.frames_served, self.clock()
        while True:
            await asyncio.sleep(GOVERNOR_PERIOD_S)
            n, t = self.camera.frames_served, self.clock()
            if t - t0 < 0.2:
                continue
            fps = (n - n0) / (t - t0)
            n0, t0 = n, t
            if not self.camera.images_wanted:
                continue
            new = self.speedup
            if fps < lo_fps:
                new = max(lo, round(self.speedup * max(0.6, fps / lo_fps), 2))
            elif fps > hi_fps:
                new = min(hi, round(self.speedup * 1.2, 2))
            self.speed_log.append((t, self.speedup, fps))
            if new != self.speedup:
                log.info("SITL speedup %.2f -> %.2f (app at %.1f frames per SITL second)", self.speedup, new, fps)
                self._vision_speed = new
                await self.set_speedup(new)

    # ---- flying ---------------------------------------------------------------------------------
    def mission(self) -> list[MissionItem]:
        """Item 0 is home; take off to MISSION_ALT_M, a waypoint FLY_OUT_M north, a loiter (unlimited)
        FLY_OUT_M north and 10 m east, RTL (seq RTL_SEQ). The test moves the mission on from the loiter
        once the drift is in (`continue_mission`): the teach may take long on a loaded machine, and the
        mission must not reach its RTL item before the app has finished it."""
        lat, lon, *_ = (float(x) for x in self.proc.config.home.split(","))
        return [
            MissionItem(MAV.MAV_CMD_NAV_WAYPOINT, lat, lon, 0.0, frame=MAV.MAV_FRAME_GLOBAL),
            MissionItem(MAV.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, MISSION_ALT_M),
            MissionItem(MAV.MAV_CMD_NAV_WAYPOINT, *offset_latlon(lat, lon, FLY_OUT_M, 0.0), MISSION_ALT_M),
            MissionItem(MAV.MAV_CMD_NAV_LOITER_UNLIM, *offset_latlon(lat, lon, FLY_OUT_M, 10.0), MISSION_ALT_M),
            MissionItem(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH),
        ]

    async def continue_mission(self, seq: int) -> None:
        await self.gcs.command(MAV.MAV_CMD_DO_SET_MISSION_CURRENT, seq, what=f"mission item {seq}")

    async def arm_for_takeoff(self) -> None:
        """GUIDED, arm (waits out the EKF's settling), then real time for the teach; records the true takeoff point."""
        await self.gcs.arm(self.arm_mode)
        self.takeoff_truth = self.truth_ne()
        await self.vision_phase()

    async def upload_mission(self) -> None:
        await self.gcs.upload_mission(self.mission())

    async def start_mission(self) -> None:
        """Arm in GUIDED and start the uploaded mission in AUTO (takeoff item first)."""
        await self.arm_for_takeoff()
        await self.gcs.set_mode("AUTO")
        await self.gcs.command(MAV.MAV_CMD_MISSION_START, 0, 0, what="mission start")

    async def guided_takeoff(self, alt_m: float) -> None:
        await self.arm_for_takeoff()
        await self.gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m, what="takeoff")

    async def ramp_drift(self, weather: Weather) -> None:
        """ArduPilot: ramp SIM_GPS1_GLTCH_X/Y (degrees) to the weather's drift over drift_ramp_s of SITL time,
        slowly enough that the EKF follows the GPS instead of rejecting it as a glitch."""
        steps = max(1, round(weather.drift_ramp_s / 0.5))
        lat = float(self.proc.config.home.split(",")[0])
        for k in range(1, steps + 1):
            f = k / steps
            await self.gcs.set_param(self.sim_param("SIM_GPS1_GLTCH_X"), f * weather.drift_north_m / METRES_PER_DEG_LAT)
            await self.gcs.set_param(self.sim_param("SIM_GPS1_GLTCH_Y"), f * weather.drift_east_m /
                                     (METRES_PER_DEG_LAT * math.cos(math.radians(lat))))
            await self.sim_sleep(weather.drift_ramp_s / steps)

    async def cruise_then_return(self, weather: Weather, timeout_s: float) -> None:
        """After the teach: cruise fast to the loiter, ramp the drift in there, then on to the RTL item,
        back to vision speed as it starts."""
        await self.cruise_phase()
        await self.until(lambda: self.mission_seq() == self.rtl_seq - 1, timeout_s, "the mission's loiter item")
        await self.until(lambda: self.horizontal_speed() < 0.5 and self.true_height() > MISSION_ALT_M - 1.0,
                         timeout_s, "loitering")
        await self.ramp_drift(weather)
        await self.sim_sleep(3.0)  # the EKF settles on the drifted GPS
        await self.trigger_return()
        await self.vision_phase()

    async def teach_and_return(self, life: Life, weather: Weather, timeout_s: float) -> None:
        """The mission with the app's teach on the takeoff, then the cruise with the drift ramped in and
        the return."""
        await self.start_mission()
        await self.until(lambda: life.state not in ("IDLE", "ASCEND_RECORD"), 300, "the teach finished (PASSIVE)")
        await self.cruise_then_return(weather, timeout_s)

    async def trigger_return(self) -> None:
        """From the loiter home: on to the mission's RTL item."""
        await self.continue_mission(self.rtl_seq)
        await self.until(lambda: self.mission_seq() >= self.rtl_seq, 10.0, "the mission's RTL item")

    async def land_and_disarm(self, timeout_s: float) -> None:
        """The test ends the flight: the autopilot's LAND, fast, until disarmed."""
        if self.gcs.armed:
            if self.gcs.mode != self.land_mode:
                await self.gcs.set_mode(self.land_mode)
            await self.cruise_phase()
            await self.until(lambda: not self.gcs.armed, timeout_s, "landed and disarmed")


def store_count(path: Path) -> int:
    """Keyframes in the store right now (read beside the app's own connection; SQLite WAL)."""
    with contextlib.closing(sqlite3.connect(path)) as conn:
        return int(conn.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0])


def store_complete(path: Path) -> bool:
    store = KeyframeStore.open(path)
    try:
        return store.complete
    finally:
        store.close()


def store_keyframes(path: Path) -> list[Any]:
    """The keyframes on disk (what a restarted companion would load)."""
    store = KeyframeStore.open(path)
    try:
        return store.load()
    finally:
        store.close()


class _NoRenderer:
    """The plain-RTL flights need SITL's truth but no images."""

    def render(self, *args: Any, **kwargs: Any) -> Any:
        raise AssertionError("no camera in this flight")
