"""MavsdkVehicle against ArduCopter SITL: connect, arm, take off in GUIDED, rangefinder, the camera
bridge, velocity setpoints and their watchdog, mode changes, status text to a ground station, LAND to
touchdown."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from companion.config import RangefinderConfig, VehicleConfig
from companion.io.mavlink_rangefinder import MavlinkRangefinder
from companion.io.mavsdk_vehicle import MavsdkVehicle
from companion.ports import VehicleError
from companion.sim.render import Renderer
from companion.sim.world import World
from companion.types import FlightMode, Severity, VehicleState
from companion.vision.camera import load_camera
from sitl_tests.camera_bridge import SitlCamera
from sitl_tests.launcher import SitlProcess, free_udp_port

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.timeout(300)]

SPEEDUP = 5.0


class GroundStation:
    """A pymavlink ground station on SITL's SERIAL1: what a GCS receives through the autopilot."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190)
        self.received: list[Any] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last_hb > 0.5:  # ArduPilot forwards to a link only once it hears a GCS there
                last_hb = time.monotonic()
                self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, 0)
            msg = self.conn.recv_match(type=["STATUSTEXT", "NAMED_VALUE_FLOAT"], blocking=True, timeout=0.1)
            if msg is not None:
                self.received.append(msg)

    def texts(self) -> list[str]:
        return [m.text for m in list(self.received) if m.get_type() == "STATUSTEXT"]

    def named(self, name: str) -> list[float]:
        return [m.value for m in list(self.received) if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


async def until(pred: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Wait for a closed-loop condition; returns the seconds it took, fails the test on timeout."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"{what}: not reached within {timeout_s:.0f} s")
        await asyncio.sleep(0.05)
    return time.monotonic() - t0


def st(v: MavsdkVehicle) -> VehicleState:
    s = v.state()
    assert s is not None
    return s


async def test_connect_arm_takeoff_guided_velocity_land(sitl: Callable[..., SitlProcess]) -> None:
    gcs_port = free_udp_port()
    proc = sitl(speedup=SPEEDUP, serials={1: f"udpclient:127.0.0.1:{gcs_port}"})
    gcs = GroundStation(gcs_port)
    v = MavsdkVehicle(VehicleConfig(url=proc.config.url, connect_timeout_s=90.0, command_timeout_s=3.0,
                                    telemetry_rate_hz=10.0, rangefinder_rate_hz=10.0))
    modes_seen: list[FlightMode] = []

    async def record_modes() -> None:
        async for s in v.states():
            if not modes_seen or modes_seen[-1] is not s.mode:
                modes_seen.append(s.mode)

    try:
        t0 = time.monotonic()
        await v.connect()
        timings = {"connect": time.monotonic() - t0}
        recorder = asyncio.get_running_loop().create_task(record_modes())
        assert st(v).mode is FlightMode.STABILIZE and not st(v).armed and not st(v).in_air

        await v.set_mode(FlightMode.GUIDED)
        t = time.monotonic()
        while True:  # pre-arm checks pass once the EKF uses GPS
            try:
                await v.arm()
                break
            except VehicleError:
                if time.monotonic() - t > 60:
                    raise
                await asyncio.sleep(1.0)
        assert st(v).armed
        await v.takeoff(5.0)
        timings["takeoff"] = await until(lambda: st(v).position.down < -4.7, 60, "5 m after takeoff")
        await until(lambda: st(v).in_air, 10, "in_air")

        # the simulated rangefinder (RNGFND1_TYPE=100) through DISTANCE_SENSOR
        rf = MavlinkRangefinder(v, RangefinderConfig(kind="mavlink"))
        r = await asyncio.wait_for(anext(rf.ranges()), 5.0)
        assert r.valid and abs(r.metres - (-st(v).position.down)) < 0.5
        await rf.close()

        # the camera bridge: a frame rendered from SITL's true pose, which agrees with the EKF here
        cam = SitlCamera(v, Renderer(load_camera("fisheye"), World.default()), proc.config.home, fps=5.0)
        await cam.start()
        frame = await asyncio.wait_for(anext(cam.frames()), 30.0)
        truth = cam.truth
        assert truth is not None
        assert np.linalg.norm(truth.position() - st(v).position.as_array()) < 1.0
        assert frame.image.dtype == np.uint8 and frame.image.ndim == 2 and float(frame.image.std()) > 5.0
        await cam.close()

        # velocity setpoints in GUIDED
        await v.take_control()
        assert st(v).mode is FlightMode.GUIDED and v.in_control
        start_n = st(v).position.north
        t = time.monotonic()
        while time.monotonic() - t < 8.0 / SPEEDUP * 2:
            await v.send_velocity(1.0, 0.0, 0.0, 0.0)
            await asyncio.sleep(0.1)
        vel = st(v).velocity
        assert abs(vel.north - 1.0) < 0.15 and abs(vel.east) < 0.15 and abs(vel.down) < 0.15
        assert st(v).position.north - start_n > 1.5
        # the core goes silent: the watchdog's zero velocity stops the vehicle, altitude held
        timings["watchdog_stop"] = await until(lambda: abs(st(v).velocity.north) < 0.1, 20,
                                               "stop on zero velocity")
        assert v.stats.watchdog_trips == 1
        assert abs(st(v).position.down + 5.0) < 0.5

        # a mode MAVSDK's own enum cannot tell apart (LOITER reads as HOLD there), then back
        await v.release_control(FlightMode.LOITER)
        assert st(v).mode is FlightMode.LOITER and v.mode_name == "LOITER"
        await v.take_control()
        await v.status_text("companion sitl test: status text reaches the ground station", Severity.NOTICE)
        await v.send_named_float("pl_err", 0.25)
        await v.release_control(FlightMode.LAND)
        assert st(v).mode is FlightMode.LAND
        timings["land"] = await until(lambda: not st(v).armed and not st(v).in_air, 120, "landed and disarmed")
        assert abs(st(v).position.down) < 0.3

        await until(lambda: bool(gcs.named("pl_err")), 5, "NAMED_VALUE_FLOAT at the ground station")
        joined = " ".join(gcs.texts())
        assert "companion sitl test: status text reaches the ground station" in joined
        assert gcs.named("pl_err")[-1] == pytest.approx(0.25)
        recorder.cancel()
        order = [m for m in modes_seen if m in (FlightMode.GUIDED, FlightMode.LOITER, FlightMode.LAND)]
        assert order == [FlightMode.GUIDED, FlightMode.LOITER, FlightMode.GUIDED, FlightMode.LAND]
        figures = ", ".join(f"{k} {x:.1f}" for k, x in timings.items())
        print(f"SITL basic timings (wall s, speedup {SPEEDUP:g}): {figures}")
    finally:
        await v.close()
        gcs.close()
