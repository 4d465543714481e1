"""The built-in simulator as a set of adapters (vehicle, camera, rangefinder) plus a scripted pilot.

`SimHarness` builds the world, the renderer and the simulated vehicle for a `Scenario`, flies the pilot's
part (arm, takeoff path, fly out, RTL) and serves frames to the app either in lockstep (each frame
advances simulated time by one camera period; deterministic and faster than real time) or in real time
(physics and camera run on the wall clock, so the app's compute latency delays its commands as on the
drone).

`Scenario.profile` picks the world: "ideal" (the default of the dataclass: exact streams, a lens equal to
its calibration, an EKF whose velocity is the truth, instant touchdowns) or "field" (companion.sim.field:
every effect of docs/world.md, each switchable by name through `Scenario.field_off`). In the field the
camera runs free at its frame rate; a frame shows the pose of its exposure and is stamped on arrival
(Frame.t), and in lockstep the app's processing time, scaled to the target computer, is charged to
simulated time: frames that arrive while the app is busy are dropped for newer ones and its setpoints
reach the autopilot that much later. The landing error is then measured where the vehicle stood when it
was disarmed.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from dataclasses import replace

import numpy as np

from companion.errors import SensorError
from companion.geometry import r_world_body
from companion.sim.autopilot import MissionItem, Truth, VehicleParams
from companion.sim.field import FieldProfile, StreamClock, effect_rng, euler_zyx
from companion.sim.render import Renderer
from companion.sim.scenario import (
    LOGGED_HERE,
    PILOT_LANDS_AFTER_S,
    SCENE_EFFECTS,
    SCENE_FAULTS,
    Fault,
    Scenario,
    build_world,
    scene_effects,
    sensor_effects,
    takeoff_path,
    vegetated,
)
from companion.sim.true_lens import LensCamera
from companion.sim.vehicle import SimVehicle
from companion.sim.wind import FieldWind, GpsDrift, Wind
from companion.sim.world import World
from companion.types import FlightMode, Frame, Range
from companion.vision.camera import CameraModel, load_camera


class SimHarness:
    """World + vehicle + sensors for one scenario."""

    def __init__(self, sc: Scenario, fps: float = 15.0, world: World | None = None,
                 camera: CameraModel | None = None, range_min_m: float = 0.2,
                 field_profile: FieldProfile | None = None) -> None:
        """`field_profile` replaces the effects sc.profile would draw (tests, studies of one parameter)."""
        self.sc = sc
        self.fps = fps
        r = sc.rng()
        self.field = field_profile if field_profile is not None else \
            FieldProfile.for_profile(sc.profile, sc.seed, sc.field_off, SCENE_EFFECTS).with_values(sc.field_set)
        self._build_scene(sc, world, camera, field_profile)
        self._build_vehicle(sc, r, field_profile)
        self._build_sensors(sc, fps, range_min_m)
        self._reset_faults(sc)

    def _build_scene(self, sc: Scenario, world: World | None, camera: CameraModel | None,
                     field_profile: FieldProfile | None) -> None:
        """The world, the calibration the app loads, the true lens and the renderer."""
        f = self.field
        scene = scene_effects(sc)
        self.world = world or build_world(sc, scene)
        #: the calibration the app loads; the renderer sees the true lens (field: another one)
        self.camera = camera or load_camera(sc.lens)
        self.true_camera: CameraModel = self.camera if f.lens is None else \
            LensCamera(self.camera, f.lens, effect_rng(sc.seed, "lens"))
        render_kw = dict(scene.renderer)
        if sc.profile == "field" and world is None and field_profile is None:  # light, relief, people, downwash
            from companion.sim.scene import FieldScene

            off = set(sc.field_off)
            render_kw["scene"] = FieldScene.from_seed(sc.seed, self.world, **{k: k not in off for k in SCENE_EFFECTS})
        self.renderer = Renderer(self.true_camera, self.world, sensor_effects(sc), seed=sc.seed, **render_kw)

    def _build_vehicle(self, sc: Scenario, r: np.random.Generator, field_profile: FieldProfile | None) -> None:
        """The simulated vehicle in its wind; the scenario's draws (wind direction, GPS offset, fly-out,
        start heading) come from `r` in this order."""
        f = self.field
        wind_from = sc.wind_from_deg if sc.wind_from_deg is not None else float(r.uniform(0, 360))
        offset = sc.offset_m if sc.offset_m is not None else float(r.uniform(1.0, 3.0))
        self.fly_out = sc.fly_out_m if sc.fly_out_m is not None else float(r.uniform(20.0, 50.0))
        bearing = float(r.uniform(0, 2 * math.pi))  # (drawn in any case: the later draws stay the same)
        self.fly_bearing = bearing if sc.fly_bearing_deg is None else math.radians(sc.fly_bearing_deg)
        if f.estimator is not None and sc.offset_m is not None and field_profile is None:  # the GPS error's size
            f = self.field = replace(f, estimator=replace(f.estimator, pos_sigma_m=sc.offset_m))
        wind: Wind | FieldWind = Wind(sc.wind_m_s, sc.gust_m_s, wind_from, sc.seed) if f.wind is None else \
            FieldWind(sc.wind_m_s, wind_from, sc.seed, f.wind.roughness_m, f.wind.ref_height_m, f.wind.intensity_scale)
        self.vehicle = SimVehicle(wind=wind, drift=GpsDrift(offset, 45.0, sc.seed),
                                  params=VehicleParams(rtl_alt_final_m=sc.rtl_alt_final_m, rtl_alt_m=sc.climb_to_m,
                                                      plnd_enabled=sc.autopilot_precland),
                                  seed=sc.seed, start_yaw_deg=_given(sc.start_yaw_deg, float(r.uniform(0, 360))),
                                  ground_height=self.world.height_at, field_profile=f)

    def _build_sensors(self, sc: Scenario, fps: float, range_min_m: float) -> None:
        """The rangefinder's and camera's streams and generators, and the compute charge."""
        f = self.field
        tm = f.timing
        self.range_clock = None if tm is None else \
            StreamClock(tm.range_hz, tm.range_latency_s, tm.range_jitter_s, effect_rng(sc.seed, "timing", 3))
        self._cam_rng = effect_rng(sc.seed, "timing", 4)
        self._vib_rng = effect_rng(sc.seed, "vibration")
        self._rf_rng = effect_rng(sc.seed, "rangefinder")
        self.range_min_m = range_min_m if f.rangefinder is None else max(range_min_m, f.rangefinder.min_m)
        self.vegetated = vegetated(sc)
        self._mount = None if f.mount is None else f.mount.rotation()
        self._dt = 1.0 / fps  # simulated time of the current advance
        self._frame_n = 0  # index of the newest camera frame handed out (frame n arrives at n / fps)
        self._handed_cpu: float | None = None  # process CPU time when the last frame was handed out
        self.busy_s: list[float] = []  #: the app's charged processing time per step (field compute)
        if f.compute is not None:
            self.vehicle.compute_delay = self.charged_s

    def _reset_faults(self, sc: Scenario) -> None:
        """No fault active yet; the logs and counters a trial reads."""
        self.seq = 0
        self._wanted = True
        self._range: Range | None = None
        self._tick = asyncio.Event()
        self.path: list[tuple[float, float, float, float]] = []  # t, north, east, height (truth)
        self.app_state = "IDLE"
        self.fault_log: list[str] = []
        self._rng = np.random.default_rng(sc.seed + 31337)
        self.render_ms: list[float] = []
        self._wobble = (0.0, 0.0)  # roll, pitch offsets (rad) currently added by a "wobble" fault
        self._moved: set[int] = set()
        self._kinds: set[str] = set()
        self._seen_kinds: set[str] = set()
        self._jumped: set[int] = set()
        self._camera_failed: set[int] = set()
        self._pilot_lands_at: float | None = None
        self.exposure_truth: Truth | None = None

    # ---- the pilot ----------------------------------------------------------------------------------
    def mission(self) -> list[MissionItem]:
        items = takeoff_path(self.sc)
        top = items[-1]
        far = MissionItem(top.north + self.fly_out * math.cos(self.fly_bearing),
                          top.east + self.fly_out * math.sin(self.fly_bearing), self.sc.climb_to_m, 5.0)
        return [*items, far, MissionItem(rtl=True)]

    def pilot(self) -> None:
        v = self.vehicle
        if self._pilot_lands_at is not None and v.t >= self._pilot_lands_at and v.mode is FlightMode.LOITER:
            v.set_mode(FlightMode.LAND)  # the pilot who took over brings the vehicle down
            self._pilot_lands_at = None
        if not v.armed and v.arm_t is None and v.t >= 1.0:
            v.arm()
        if v.armed and v.mission_index < 0 and v.arm_t is not None and v.t >= v.arm_t + 1.0:
            v.start_mission(self.mission())

    def _active_faults(self, faults: list[Fault] | None = None) -> list[Fault]:
        out = []
        h = self.vehicle.height_above_ground()
        for f in self.sc.faults if faults is None else faults:
            if f.t is not None and not (f.t <= self.vehicle.t < f.t + f.duration_s):
                continue
            if f.state is not None:
                key = f"armed:{id(f)}"
                if not hasattr(self, key):
                    if self.app_state != f.state or (f.below_m is not None and h > f.below_m):
                        continue
                    setattr(self, key, self.vehicle.t)
                if self.vehicle.t > getattr(self, key) + f.duration_s:
                    continue
            out.append(f)
        return out

    def active_kinds(self) -> set[str]:
        """The harness' fault kinds active now (as of the last advance)."""
        return self._kinds

    def active_kinds_all(self) -> set[str]:
        """Every fault kind active now, the trial's own included (disk_full, read_only, ...)."""
        return {f.kind for f in self._active_faults()}

    def _apply_faults(self, dt: float | None = None) -> set[str]:
        self._dt = dt if dt is not None else 1.0 / self.fps
        kinds = set()
        v = self.vehicle
        for f in self._active_faults():
            kinds.add(f.kind)
            tag = f"{f.kind}@{self.vehicle.t:.3f}"
            if f.kind not in self._seen_kinds:
                self._seen_kinds.add(f.kind)
                if f.kind in LOGGED_HERE:
                    self.fault_log.append(tag)
            if f.kind == "ekf_jump" and id(f) not in self._jumped:  # a step of `value` m that stays
                self._jumped.add(id(f))
                ang = float(np.random.default_rng(self.sc.seed + 7).uniform(0, 2 * math.pi))
                v.reset_estimate(np.array([math.cos(ang), math.sin(ang), 0.0]) * (f.value or 4.0))
            if f.kind == "pilot_mode" and self.vehicle.mode is FlightMode.GUIDED:
                self.vehicle.set_mode(FlightMode.LOITER)
                self.fault_log.append(tag)
                self._pilot_lands_at = self.vehicle.t + PILOT_LANDS_AFTER_S
            elif f.kind == "gust":  # an external push of `value` m/s² from a seeded direction
                ang = float(np.random.default_rng(self.sc.seed + 5).uniform(0, 2 * math.pi))
                self.vehicle.vel[:2] += np.array([math.cos(ang), math.sin(ang)]) * f.value * self._dt
                if not self.fault_log or not self.fault_log[-1].startswith("gust"):
                    self.fault_log.append(tag)
        v.link_up = "link_loss" not in kinds
        v.refuse_modes = "refuse_mode" in kinds
        v.frozen = {k.removeprefix("freeze_") for k in kinds if k.startswith("freeze_")}
        v.land_detector_blind = v.land_detector_blind or "no_land_detect" in kinds  # stays blind
        self._kinds = kinds
        return kinds

    # ---- scene faults (experiments: scene change, aggressive takeoff) ------------------------------------
    def _scene_faults(self) -> None:
        """Faults that change the world or the airframe's attitude, applied after each physics step.

        move_box: the box `name` is moved to (north, east) once (e.g. the van driven away after takeoff).
        wobble: roll and pitch rocked by ±`value` deg at `hz` (pitch at 1.3 × hz), body rates to match;
        seen by the camera, the IMU and the rangefinder but not fed back into the translational physics
        (a few-hertz wobble moves a multirotor by about a centimetre).
        """
        v = self.vehicle
        scene = [f for f in self.sc.faults if f.kind in SCENE_FAULTS]
        if not scene:
            return
        for f in self._active_faults(scene):
            if f.kind == "move_box" and id(f) not in self._moved:
                self._moved.add(id(f))
                self.world.move_object(f.name, f.north, f.east)
                self.fault_log.append(f"move_box@{v.t:.1f}")
            elif f.kind == "wobble" and v.in_air and self._wobble == (0.0, 0.0):
                a, w = math.radians(f.value), 2 * math.pi * f.hz
                dr, dp = a * math.sin(w * v.t), a * math.sin(1.3 * w * v.t + 1.0)
                self._wobble = (dr, dp)
                v.roll += dr
                v.pitch += dp
                v.rates = v.rates + np.array([a * w * math.cos(w * v.t), 1.3 * a * w * math.cos(1.3 * w * v.t + 1.0),
                                              0.0])
                if not self.fault_log or not self.fault_log[-1].startswith("wobble"):
                    self.fault_log.append(f"wobble@{v.t:.1f}")

    def _unwobble(self) -> None:
        """Take the wobble offsets out again before the physics step."""
        if self._wobble != (0.0, 0.0):
            self.vehicle.roll -= self._wobble[0]
            self.vehicle.pitch -= self._wobble[1]
            self._wobble = (0.0, 0.0)

    # ---- sensors ----------------------------------------------------------------------------------------
    def _measure_range(self) -> Range:
        if self.range_clock is not None or self.field.rangefinder is not None:
            return self._measure_range_field()
        v = self.vehicle
        d = r_world_body(v.roll, v.pitch, v.yaw)[:, 2]
        if d[2] < 0.2:
            return Range(v.t, math.nan, False)
        s = v.height_above_ground() / d[2]
        for _ in range(3):  # follow the beam onto raised or sunken ground
            hit = v.pos + s * d
            s = float((-v.pos[2] - self.world.height_at(hit[0], hit[1])) / d[2])
        s += float(self._rng.normal(0.0, 0.005 + 0.002 * s))
        kinds = self._kinds
        if "range_spike" in kinds and self._rng.random() < 0.3:  # a wrong return: a leaf, dust, a multipath
            s = float(self._rng.uniform(0.1, 2.0 * s + 1.0))
        reach = self.sc.range_max_m
        ok = 0.1 <= s <= reach and math.isfinite(s) and "range_dropout" not in kinds
        return Range(v.t, s if ok else math.nan, ok, reach)

    def _slant(self, pos: np.ndarray, d: np.ndarray) -> tuple[float, float]:
        """Slant range along unit beam d from pos to the ground (raised or sunken), and the ground
        height where it hits."""
        if d[2] < 0.2:
            return math.nan, 0.0
        s = float((-pos[2] - self.world.height_at(pos[0], pos[1])) / d[2])
        gh = 0.0
        for _ in range(3):  # follow the beam onto raised or sunken ground
            hit = pos + s * d
            gh = self.world.height_at(hit[0], hit[1])
            s = float((-pos[2] - gh) / d[2])
        return s, gh

    def _measure_range_field(self) -> Range:
        """The rangefinder in the field (companion.sim.field.RangefinderErrors): the newest reading that
        has arrived (its own rate and latency, stamped on arrival), from the pose of its sample time; a
        footprint that straddles an edge gives a mixed return, grass reads short by its tops, oblique
        incidence adds noise and dropouts, and readings below the minimum range are invalid."""
        v = self.vehicle
        reach = self.sc.range_max_m
        t_arr, t_smp = v.t, v.t
        if self.range_clock is not None:
            i = self.range_clock.newest(v.t)
            if i is None:
                return Range(v.t, math.nan, False, reach)
            t_arr, t_smp = self.range_clock.arrival(i), self.range_clock.sample_time(i)
        tr = v.truth_at(t_smp)
        rb = r_world_body(tr.roll, tr.pitch, tr.yaw)
        d = rb[:, 2]
        rf = self.field.rangefinder
        rng = self._rng if rf is None else self._rf_rng
        s, gh = self._slant(tr.position, d)
        if not math.isfinite(s):
            return Range(t_arr, math.nan, False, reach)
        cos_i = float(d[2])
        if rf is not None:
            radius = s * math.tan(math.radians(rf.divergence_deg) / 2.0) / cos_i
            ring = [self._slant(tr.position, _tilted(d, rb, radius / max(s, 1e-6), k))[0] for k in range(4)]
            ring = [x for x in ring if math.isfinite(x)]
            if ring and max(ring) - min(ring) > 0.02:  # the footprint straddles an edge: a mixed return
                w = rng.dirichlet(np.ones(len(ring) + 1))
                s = float(w[0] * s + w[1:] @ np.array(ring))
            if self.vegetated and gh <= 0.0:  # the beam returns partly from the blade tops
                s -= max(0.0, rf.grass_bias_m + float(rng.normal(0.0, rf.grass_sigma_m))) / cos_i
        s += float(rng.normal(0.0, (0.005 + 0.002 * s) / cos_i))
        kinds = self._kinds
        if "range_spike" in kinds and self._rng.random() < 0.3:
            s = float(self._rng.uniform(0.1, 2.0 * s + 1.0))
        ok = self.range_min_m <= s <= reach and "range_dropout" not in kinds
        if rf is not None:
            sin2 = 1.0 - cos_i * cos_i
            ok = ok and rng.random() >= rf.dropout + rf.oblique_dropout * sin2 / 0.25
        return Range(t_arr, s if ok else math.nan, ok, reach)

    async def ranges(self) -> AsyncIterator[Range]:
        while True:
            await self._tick.wait()
            self._tick.clear()
            if self._range is not None:
                yield self._range

    def want_images(self, wanted: bool) -> None:
        self._wanted = wanted

    def render_frame(self, arrival: float | None = None) -> Frame:
        """The camera's frame that arrives at `arrival` (default: now), stamped with it. In the field it
        shows the pose of its exposure, camera_latency earlier, through a tilted mount, blurred by the
        body rates plus vibration."""
        v = self.vehicle
        t_arr = v.t if arrival is None else arrival
        f = self.field
        tr = v.truth() if f.timing is None else \
            v.truth_at(t_arr - f.timing.camera_latency_s - abs(float(self._cam_rng.normal(0.0, f.timing.camera_jitter_s))))
        self.exposure_truth = tr  #: the true state at the newest frame's exposure (records, diagnosis)
        if tr.t >= v.t - 1e-9:  # now: the current pose, which carries the scene faults' wobble
            roll, pitch, yaw, rates = v.roll, v.pitch, v.yaw, v.rates.copy()
        else:  # the history holds the physics' attitude: the wobble (of now) added on top
            roll, pitch, yaw, rates = tr.roll + self._wobble[0], tr.pitch + self._wobble[1], tr.yaw, tr.rates.copy()
        if self._mount is not None:
            roll, pitch, yaw = euler_zyx(r_world_body(roll, pitch, yaw) @ self._mount)
        if f.vibration is not None:
            rates += self._vib_rng.normal(0.0, math.radians(f.vibration.rate_rms_deg_s), 3)
        t0 = time.perf_counter()
        img = self.renderer.render(tr.position, roll, pitch, yaw, body_rates=(float(rates[0]), float(rates[1]),
                                                                            float(rates[2])), t=tr.t)
        self.render_ms.append((time.perf_counter() - t0) * 1000)
        self.seq += 1
        return Frame(t_arr, img, self.seq)

    def charged_s(self) -> float:
        """The app's processing time since the last frame was handed out, as the target computer would
        take it (field compute; 0 before the first frame)."""
        c = self.field.compute
        if c is None or self._handed_cpu is None:
            return 0.0
        if c.fixed_s > 0.0:
            return c.fixed_s
        return max(0.0, time.process_time() - self._handed_cpu) * c.factor

    def _handed(self) -> None:
        self._handed_cpu = time.process_time()

    def _next_frame_time(self) -> tuple[float, int]:
        """When the app takes its next frame and which one: the next one on the camera's grid, or, when
        the app was busy past it, the newest one that arrived meanwhile (taken when the app is ready)."""
        period = 1.0 / self.fps
        nxt = self._frame_n + 1
        busy = 0.0
        if self.field.compute is not None:
            busy = self.charged_s()
            self.busy_s.append(busy)
        ready = self.vehicle.t + busy  # (the vehicle may also have flown on without the app: kill_app)
        m = math.floor(ready / period + 1e-9)
        if m >= nxt:
            return ready, m
        return nxt * period, nxt

    def advance(self, dt: float | None = None) -> set[str]:
        """`dt` of simulated time (one camera period by default); returns the faults active now."""
        dt = 1.0 / self.fps if dt is None else dt
        self.pilot()
        kinds = self._apply_faults(dt)
        self._unwobble()
        if dt > 0.0:
            self.vehicle.advance(dt)
        self._scene_faults()
        v = self.vehicle
        self.path.append((v.t, float(v.pos[0]), float(v.pos[1]), v.height_above_ground()))
        if "range_stall" not in kinds:
            self._range = self._measure_range()
            self._tick.set()
        return kinds

    # ---- lockstep FrameSource -------------------------------------------------------------------------------
    async def next_frame(self, timeout_s: float) -> Frame | None:
        if self.field.compute is None and self.field.timing is None:
            kinds = self.advance()
            self._frame_n += 1
            arrival = None
        else:
            t_take, n = self._next_frame_time()
            kinds = self.advance(t_take - self.vehicle.t)
            self._frame_n = n
            arrival = n / self.fps
        try:
            return self._deliver(kinds, arrival)
        finally:
            self._handed()

    def _deliver(self, kinds: set[str], arrival: float | None) -> Frame | None:
        if "camera_exception" in kinds:
            f = next(f for f in self._active_faults() if f.kind == "camera_exception")
            if id(f) not in self._camera_failed:  # the driver fails once, then delivers nothing while active
                self._camera_failed.add(id(f))
                raise SensorError("simulated camera driver failure")
            return None
        if "camera_stall" in kinds or not self._wanted:
            return None
        if "garbage_frames" in kinds:
            return self.garbage_frame()
        return self.render_frame(arrival)

    def garbage_frame(self) -> Frame:
        """What a failing camera or capture card delivers: noise, a black or saturated frame, a torn
        frame of the wrong size."""
        self.seq += 1
        v = self.vehicle
        kind = self.seq % 4
        hw = (self.camera.height, self.camera.width)
        if kind == 0:
            img = self._rng.integers(0, 256, hw, dtype=np.uint8)
        elif kind == 1:
            img = np.zeros(hw, np.uint8)
        elif kind == 2:
            img = np.full(hw, 255, np.uint8)
        else:
            img = self._rng.integers(0, 256, (hw[0] // 3, hw[1] + 7), dtype=np.uint8)
        return Frame(v.t, img, self.seq)

    async def close(self) -> None:
        return None

    def takeoff_point(self) -> np.ndarray:
        tp = self.vehicle.takeoff_truth
        return np.zeros(2) if tp is None else tp[:2].copy()

    def landing_error(self) -> float | None:
        """Horizontal distance of the first ground contact from the takeoff point (None: in the air)."""
        td = self.vehicle.touchdown
        if td is None or self.vehicle.in_air:
            return None
        return float(np.hypot(*(td.position[:2] - self.takeoff_point())))

    def disarm_error(self) -> float | None:
        """... and of where the vehicle stood when it was disarmed (None: not disarmed after landing)."""
        d = self.vehicle.disarm_truth
        if d is None or self.vehicle.armed:
            return None
        return float(np.hypot(*(d.position[:2] - self.takeoff_point())))

    def final_error(self) -> float | None:
        """The landing error as the profile measures it: the first ground contact in the ideal world;
        in the field, where the vehicle stood when disarmed (where it stands now if it landed and is still
        armed). None: in the air."""
        if self.sc.profile == "ideal":
            return self.landing_error()
        err = self.disarm_error()
        if err is not None or self.vehicle.in_air or self.vehicle.touchdown is None:
            return err
        return float(np.hypot(*(self.vehicle.pos[:2] - self.takeoff_point())))


def _tilted(d: np.ndarray, rb: np.ndarray, tan_a: float, k: int) -> np.ndarray:
    """Beam direction d tilted by angle atan(tan_a) toward body axis k of four (the edge of the footprint)."""
    side = rb[:, 0] if k % 2 == 0 else rb[:, 1]
    out = d + (1.0 if k < 2 else -1.0) * tan_a * side
    return np.asarray(out / np.linalg.norm(out), np.float64)


def _given(value: float | None, drawn: float) -> float:
    return drawn if value is None else value
