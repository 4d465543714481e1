"""The app's teach and restart paths on the simulated vehicle, without rendering: a fixed textured
image stands for the camera, the simulator's height for the rangefinder, frame by frame in lockstep.

- the anchor keyframe is the frame seen at arming, on the ground, even when the climb starts at once;
- the chain registration (TeachSession.finish) runs beside the control loop, which keeps running;
  a landing begun before it is done holds the vehicle until it is;
- a restart mid-landing (store marked landing_active) resumes: the START it issues survives IDLE.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.app import App
from companion.config import Config
from companion.landing.machine import Command, LandingState
from companion.sim.vehicle import MissionItem, SimVehicle
from companion.sim.wind import GpsDrift, Wind
from companion.teach.model import KeyframeInfo
from companion.teach.session import TeachSession
from companion.teach.store import KeyframeStore, StoredKeyframe
from companion.types import FlightMode, Frame, Range
from companion.vision.camera import calibration_hash, load_camera
from companion.vision.localizer import Localizer

pytestmark = pytest.mark.timeout(120)

FPS = 15.0


def texture(width: int, height: int, seed: int = 3) -> np.ndarray:
    """A blurred random texture: plenty of ORB corners at any height."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (height // 8, width // 8), dtype=np.uint8)
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.asarray(cv2.GaussianBlur(img, (3, 3), 0), dtype=np.uint8)


class Lockstep:
    """FrameSource and Rangefinder over a SimVehicle: each frame moves simulated time on by 1/FPS
    after `pilot(vehicle)` has had its say."""

    def __init__(self, vehicle: SimVehicle, image: np.ndarray, pilot: Callable[[SimVehicle], None]) -> None:
        self.v = vehicle
        self.image = image
        self.pilot = pilot
        self.seq = 0
        self.range: Range | None = None
        self._tick = asyncio.Event()
        self.frames_at_arming: Frame | None = None

    async def next_frame(self, timeout_s: float) -> Frame | None:
        was_armed = self.v.armed
        self.pilot(self.v)
        self.v.advance(1.0 / FPS)
        self.range = Range(self.v.t, self.v.height_above_ground(), True)
        self._tick.set()
        self.seq += 1
        frame = Frame(self.v.t, self.image, self.seq)
        if self.v.armed and not was_armed and self.frames_at_arming is None:
            self.frames_at_arming = frame
        await asyncio.sleep(0)
        return frame

    def want_images(self, wanted: bool) -> None:
        return None

    async def ranges(self) -> AsyncIterator[Range]:
        while True:
            await self._tick.wait()
            self._tick.clear()
            if self.range is not None:
                yield self.range


def sim_vehicle() -> SimVehicle:
    v = SimVehicle(wind=Wind(0.0, 0.0, 0.0, 0), drift=GpsDrift(0.0, 45.0, 0), seed=0)
    v.p.imu_noise_rad = 0.0
    return v


def make_app(tmp_path: Path, v: SimVehicle, pilot: Callable[[SimVehicle], None],
             cfg: Config | None = None) -> tuple[App, Lockstep]:
    cfg = cfg or Config()
    lens = load_camera(cfg.camera.calibration)
    src = Lockstep(v, texture(lens.width, lens.height), pilot)
    app = App(cfg, vehicle=v, frames=src, rangefinder=src, localizer=Localizer(lens, cfg.vision),
              store_path=tmp_path / "teach.sqlite", calibration_hash=calibration_hash(lens), clock=lambda: v.t,
              max_duration_s=600.0)
    return app, src


async def until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"{what}: not within {timeout_s:g} s")
        await asyncio.sleep(0.005)


def climb_then_loiter(arm_at: float, top_m: float) -> Callable[[SimVehicle], None]:
    """Arm at `arm_at` s and climb in AUTO at once (no pause on the ground); LOITER at `top_m`."""
    def pilot(v: SimVehicle) -> None:
        if not v.armed and v.arm_t is None and v.t >= arm_at:
            v.arm()
            v.start_mission([MissionItem(0.0, 0.0, top_m + 1.0, 1.0)])
        if v.mode is FlightMode.AUTO and v.height_above_ground() > top_m:
            v.set_mode(FlightMode.LOITER)
    return pilot


@pytest.mark.slow
async def test_anchor_is_the_frame_at_arming_and_the_chain_does_not_block_the_loop(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    released = threading.Event()
    chaining = threading.Event()
    real_finish = TeachSession.finish

    def gated_finish(self: TeachSession) -> object:  # the chain registration, made to last until released
        chaining.set()
        assert released.wait(60.0)
        return real_finish(self)

    monkeypatch.setattr(TeachSession, "finish", gated_finish)
    v = sim_vehicle()
    app, src = make_app(tmp_path, v, climb_then_loiter(0.3, 2.6))
    run = asyncio.get_running_loop().create_task(app.run())
    try:
        await until(lambda: chaining.is_set() or run.done(), 60.0, "the teach chain started")
        assert not run.done()
        # (d) the anchor: the frame of the arming step, taken on the ground
        assert app.store is not None and src.frames_at_arming is not None
        anchor = app.store.load()[0].info
        assert anchor.t == pytest.approx(src.frames_at_arming.t)
        assert anchor.height_m == pytest.approx(v.p.gear_height_m, abs=0.01)
        # (c) the loop goes on while the chain is computed: PASSIVE with the unchained keyframes
        frames = app.result.frames
        await until(lambda: app.result.frames >= frames + 30, 10.0, "30 more frames while the chain is computed")
        assert app.machine.state is LandingState.PASSIVE
        assert app.machine.teach is not None and not any(k.chained for k in app.machine.teach.keyframes)
        assert not any(t.startswith("PL teach done") for _, _, t in v.log.texts)
        # a landing asked for now takes control and holds until the chain is done; in lockstep the
        # frame waits with it, so no simulated time passes (the result cannot depend on the chain's speed)
        v.set_mode(FlightMode.RTL)  # `start` is acted on only when returning (docs/mqtt.md)
        app.commands.put_nowait(Command.START)
        await until(lambda: any("waiting for the teach chain" in t for _, _, t in v.log.texts), 10.0, "the wait")
        assert app.machine.state is LandingState.RETURN and v.mode is FlightMode.GUIDED
        t_wait, sent = v.t, len(v._in_flight)
        await asyncio.sleep(0.5)
        assert v.t == t_wait and app.machine.state is LandingState.RETURN
        assert len(v._in_flight) > sent and all(np.allclose(c, 0.0) for _, c, _ in v._in_flight)  # holding
        released.set()
        await until(lambda: any(t.startswith("PL teach done") for _, _, t in v.log.texts), 60.0, "teach done")
        assert app.store.complete
        # the landing goes on with the chained teach: the RETURN leg climbs toward the landing start
        await until(lambda: v.cmd_vel[2] < -0.1 or app.machine.state is not LandingState.RETURN, 10.0,
                    "RETURN flying again")
        assert app.machine.teach is not None and app.machine.teach.keyframes[0].chained
    finally:
        released.set()
        app.stop()
        await asyncio.wait_for(run, 60.0)


def _kf(i: int, h: float) -> StoredKeyframe:
    rng = np.random.default_rng(i)
    n = 50
    return StoredKeyframe(KeyframeInfo(i, h, 0.0, 0.0, 0.0, 0.0, 0.0, -h, 1.0 + i, chained=True),
                          rng.integers(0, 255, (60, 80), dtype=np.uint8),
                          rng.random((n, 2), dtype=np.float32), rng.random((n, 3), dtype=np.float32),
                          rng.random((n, 2)), rng.integers(0, 255, (n, 32), dtype=np.uint8))


async def test_restart_mid_landing_resumes_with_start(tmp_path: Path) -> None:
    lens = load_camera(Config().camera.calibration)
    store = KeyframeStore.create(tmp_path / "teach.sqlite", calibration_hash(lens), "1.000")
    for i in range(6):
        store.add(_kf(i, 0.2 + 0.5 * i))
    store.set_meta("ground", "0.0,0.0")
    store.set_meta("complete", "1")
    store.set_meta("landing_active", "1")  # the companion died mid-landing
    store.close()
    # the vehicle: in the air over home in GUIDED, no RTL item (the GUIDED timeout holds it)
    v = sim_vehicle()
    v.arm()
    v.set_mode(FlightMode.GUIDED)
    for _ in range(100):
        v.cmd_vel, v.guided_t = np.array([0.0, 0.0, -1.0]), v.t
        v.advance(0.05)
    v.advance(4.0)
    assert v.in_air and v.height_above_ground() > 3.0

    app, _ = make_app(tmp_path, v, lambda _v: None)
    run = asyncio.get_running_loop().create_task(app.run())
    try:
        await until(lambda: app.machine.state is LandingState.RETURN or app.result.frames > 60 or run.done(), 30.0,
                    "the restarted app stepped")
        assert [t["to"] for t in app.result.transitions[:2]] == ["PASSIVE", "RETURN"], app.result.transitions
        assert app.result.transitions[0]["event"] == "RESUMED"
        assert app.result.transitions[1]["event"] == "START_COMMAND"
    finally:
        app.stop()
        await asyncio.wait_for(run, 30.0)


class BlindOnTheGround(Lockstep):
    """A rangefinder that reads nothing below `min_m` (PX4 SIH's reads 0 on the ground)."""

    min_m = 0.25

    async def next_frame(self, timeout_s: float) -> Frame | None:
        self.pilot(self.v)
        self.v.advance(1.0 / FPS)
        h = self.v.height_above_ground()
        self.range = Range(self.v.t, h if h >= self.min_m else 0.0, h >= self.min_m)
        self._tick.set()
        self.seq += 1
        await asyncio.sleep(0)
        return Frame(self.v.t, self.image, self.seq)


async def test_the_takeoff_point_is_the_ekf_position_last_seen_standing(tmp_path: Path) -> None:
    """No keyframe at arming (the rangefinder is blind on the ground) and the EKF wanders while the vehicle
    stands: the takeoff point is where the EKF put it just before liftoff, not at arming."""
    v = SimVehicle(wind=Wind(0.0, 0.0, 0.0, 0), drift=GpsDrift(0.6, 3.0, 0, jitter_m=0.0), seed=0)
    v.p.imu_noise_rad = 0.0
    standing: list[tuple[float, float]] = []

    def pilot(v: SimVehicle) -> None:
        if not v.armed and v.arm_t is None and v.t >= 0.3:
            v.arm()
        if v.armed and not v.mission and v.arm_t is not None and v.t >= v.arm_t + 4.0:
            v.start_mission([MissionItem(0.0, 0.0, 3.0, 1.0)])
        if v.armed and not v.reported_in_air():
            p = v.est_position()
            standing.append((float(p[0]), float(p[1])))
        if v.mode is FlightMode.AUTO and v.height_above_ground() > 2.5:
            v.set_mode(FlightMode.LOITER)

    cfg = Config()
    lens = load_camera(cfg.camera.calibration)
    src = BlindOnTheGround(v, texture(lens.width, lens.height), pilot)
    app = App(cfg, vehicle=v, frames=src, rangefinder=src, localizer=Localizer(lens, cfg.vision),
              store_path=tmp_path / "teach.sqlite", calibration_hash=calibration_hash(lens), clock=lambda: v.t,
              max_duration_s=600.0)
    run = asyncio.get_running_loop().create_task(app.run())
    try:
        await until(lambda: app.keeper.teach is not None and app.keeper.teach.count > 0, 60.0, "the first keyframe")
        assert app.store is not None
        north, east = (float(x) for x in (app.store.meta("ground") or "").split(","))
        assert math.hypot(standing[0][0] - standing[-1][0], standing[0][1] - standing[-1][1]) > 0.3  # it wandered
        assert math.hypot(north - standing[-1][0], east - standing[-1][1]) < 0.02
    finally:
        app.stop()
        await asyncio.wait_for(run, 60.0)
