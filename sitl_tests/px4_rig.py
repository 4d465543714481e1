"""The landing rig for PX4 SIH: the same companion lives, clock, camera bridge and flight steps as
landing_rig.Rig (ArduCopter), with PX4's launch, link, mission, modes, drift and speed.

- PX4's API/offboard link belongs to the companion (MavsdkVehicle + MavlinkRangefinder inside `App`,
  `vehicle.autopilot = "px4"`; Offboard is the app's GUIDED). PX4's GCS link is the test's pymavlink
  ground station (parameters, mission, arming, the pilot's mode changes and joystick, the GPS offset
  ramp, and SIH's ground truth HIL_STATE_QUATERNION for the camera bridge and the landing error).
- Mission (PX4 has no home item): takeoff to MISSION_ALT_M over home, a waypoint FLY_OUT_M north, an
  unlimited loiter FLY_OUT_M north and 10 m east, RTL (seq PX4_RTL_SEQ). The return is triggered either
  by that RTL item or by switching the vehicle to Return (AUTO.RTL) from the loiter.
- GPS error: SIH's simulated GPS has only ~3 cm of noise and no bias parameter, so the error is made
  where a real one is often made: the GPS antenna position (SENS_GPS0_OFFX/OFFY, metres, body frame,
  read live by PX4) is ramped, after the teach, to the value that puts the EKF the weather's drift
  (north/east, m) away from the truth at the takeoff heading, the heading PX4's RTL lands with. The EKF
  then places the vehicle that far from where it is, as a GPS offset would.
- Wind: SIH_WIND_N/E (m/s, the wind *from* north / east, constant; SIH has no turbulence).
- Speed: PX4_SIM_SPEED_FACTOR is fixed at start (SIH cannot change it in flight), so there is no
  governor: one speed for the whole flight.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

from sitl_tests.camera_bridge import HIL_STATE_QUATERNION
from sitl_tests.gcs_link import MAV, PX4_MODES, GcsError, GcsLink, MissionItem, offset_latlon
from sitl_tests.landing_rig import (
    FLY_OUT_M,
    MISSION_ALT_M,
    MSG_GLOBAL_POSITION_INT,
    Rig,
    Weather,
    landing_config,
)
from sitl_tests.px4_launcher import Px4Process

#: the mission's RTL item (PX4 numbers missions from 0 without a home item)
PX4_RTL_SEQ = 3

#: parameter changes in flight at least this far apart (s, simulated): see Px4Rig.ramp_drift
PARAM_STEP_S = 3.0

#: frames per second on the ground: the app takes the takeoff point from a frame at arming (in wind SIH's
#: vehicle slides half a metre or more before the camera is 0.25 m up, where the teach's keyframes begin)
GROUND_FPS = 2.0

#: PX4 parameters of the landing tests (units in docs/install.md), on top of the airframe's defaults
PX4_LANDING_PARAMS: dict[str, float] = {
    # Return: climb to 11 m (above the 10 m mission), back home, descend to 8 m and hover there for
    # ever: the companion takes over there (the plain-RTL comparison sets RTL_LAND_DELAY 0: it lands)
    "RTL_RETURN_ALT": 11.0,
    "RTL_DESCEND_ALT": 8.0,
    "RTL_LAND_DELAY": -1.0,
    # Offboard: setpoints missing for 1 s (simulated time) is a lost companion; then Land, the plain
    # landing (a test may choose Return instead)
    "COM_OF_LOSS_T": 1.0,
    "COM_OBL_RC_ACT": 4,
    # Teach climb at 0.5 m/s (keyframes every 0.1 m below 2 m); cruise at PX4's default 5 m/s
    "MPC_TKO_SPEED": 0.5,
    "MPC_Z_V_AUTO_UP": 0.5,
    # SIH's airframe drag (N per m/s of airspeed; default 1.0): 1.0 on SIH's 1 kg quad tilts it 17 deg in
    # 3 m/s of wind and blows it ~0.7 m sideways while it lifts off, before PX4 controls its position;
    # 0.25 gives ~4 deg, about what a small quad shows
    "SIH_KDV": 0.25,
    # EKF height aided by the rangefinder all the time (default 1: only low and slow): after arming SIH's
    # noisy accelerometers lift the EKF's height by 0.2-0.7 m on the ground, the app's takeoff plane is
    # anchored there, and it then reads the rangefinder as a ground step and teaches on the EKF's height
    "EKF2_RNG_CTRL": 2,
    # EKF2's IMU noise set to what SIH simulates once armed (accelerometer 0.5/1.7/1.4 m/s², gyro
    # 0.14/0.07/0.03 rad/s per axis; EKF2's defaults 0.35 and 0.015 are 3-10 times smaller): with the
    # defaults the EKF trusts the IMU too much and its attitude is 1-2 deg off (8 deg of yaw in the
    # climb), its position wanders 0.3-0.5 m within seconds, it misses a third of the liftoff's drift
    # and its height jumps by half a metre; with these it stays within 5 cm of the truth before the
    # GPS offset and 1 deg in attitude (the largest values PX4 allows)
    "EKF2_ACC_NOISE": 1.0,
    "EKF2_GYR_NOISE": 0.1,
}


def sih_wind(weather: Weather) -> dict[str, float]:
    """SIH's wind for the weather: the wind from `wind_from_deg` at `wind_m_s` (no turbulence in SIH)."""
    d = math.radians(weather.wind_from_deg)
    return {"SIH_WIND_N": round(weather.wind_m_s * math.cos(d), 3),
            "SIH_WIND_E": round(weather.wind_m_s * math.sin(d), 3)}


def antenna_offset(drift_north_m: float, drift_east_m: float, yaw_rad: float) -> tuple[float, float]:
    """SENS_GPS0_OFFX/OFFY (body frame, m) that move the EKF's position by (north, east) at heading yaw:
    PX4 takes the vehicle to be at the GPS fix minus the rotated antenna offset."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return -(c * drift_north_m + s * drift_east_m), s * drift_north_m - c * drift_east_m


class Px4Rig(Rig):
    """One PX4 SIH vehicle with the test's ground station and the camera bridge; starts companion lives."""

    rtl_seq = PX4_RTL_SEQ
    #: PX4 sends MISSION_CURRENT when it changes (and slowly besides) and refuses an interval for it
    streams = ((MSG_GLOBAL_POSITION_INT, 10.0, "GLOBAL_POSITION_INT"),)
    land_mode = "AUTO.LAND"
    arm_mode = "AUTO.LOITER"  # PX4's Hold: arm, then Mission takes off

    #: "mission": the RTL item; "mode": Return (AUTO.RTL) from the loiter
    return_by = "mission"
    takeoff_yaw: float = 0.0

    @classmethod
    async def start_px4(cls, px4: Callable[..., Px4Process], workdir: Path, params: dict[str, float], *,
                        speed_factor: float, fps: float = 15.0, with_camera: bool = True,
                        mode: str = "guided") -> Px4Rig:
        # PX4's working folder (its log, px4.log, and its flight log, log/<date>/*.ulg) beside the app's
        # records of the same flight, kept with the test's folder
        (workdir / "px4").mkdir(parents=True, exist_ok=True)
        proc = px4(params={**PX4_LANDING_PARAMS, **params}, speed_factor=speed_factor, workdir=workdir / "px4")
        gcs = GcsLink(0, target_system=proc.config.system_id, url=proc.config.gcs_url, mode_table=PX4_MODES)
        cfg = landing_config(proc.config.url, fps, autopilot="px4", mode=mode)
        rig = await cls.assemble(proc, gcs, workdir, cfg, HIL_STATE_QUATERNION, vision_speedup=speed_factor,
                                 cruise_speedup=speed_factor, with_camera=with_camera, ground_fps=GROUND_FPS)
        assert isinstance(rig, Px4Rig)
        return rig

    # ---- speed: fixed at start --------------------------------------------------------------------
    async def set_speedup(self, speedup: float) -> None:
        """SIH runs at the speed it was started with."""

    async def vision_phase(self) -> None:
        """No governor: SIH's speed cannot change in flight."""

    async def cruise_phase(self) -> None:
        """No governor: SIH's speed cannot change in flight."""

    # ---- flying -----------------------------------------------------------------------------------
    def mission(self) -> list[MissionItem]:
        lat, lon, *_ = (float(x) for x in self.proc.config.home.split(","))
        return [
            MissionItem(MAV.MAV_CMD_NAV_TAKEOFF, lat, lon, MISSION_ALT_M),
            MissionItem(MAV.MAV_CMD_NAV_WAYPOINT, *offset_latlon(lat, lon, FLY_OUT_M, 0.0), MISSION_ALT_M),
            MissionItem(MAV.MAV_CMD_NAV_LOITER_UNLIM, *offset_latlon(lat, lon, FLY_OUT_M, 10.0), MISSION_ALT_M),
            MissionItem(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=MAV.MAV_FRAME_MISSION),
        ]

    async def arm_for_takeoff(self) -> None:
        await super().arm_for_takeoff()
        t = self.camera.truth
        assert t is not None
        self.takeoff_yaw = t.yaw

    async def start_mission(self) -> None:
        """Arm in Hold and switch to Mission: PX4 takes off with the mission's takeoff item."""
        await self.arm_for_takeoff()
        await self.gcs.set_mode("AUTO.MISSION")

    async def continue_mission(self, seq: int) -> None:
        """MISSION_SET_CURRENT (PX4 refuses MAV_CMD_DO_SET_MISSION_CURRENT), confirmed by MISSION_CURRENT."""
        for _ in range(3):
            self.gcs.send("mission_set_current", self.gcs.target_system, 1, seq)
            try:
                await self.gcs.wait_for("MISSION_CURRENT", lambda m: m.seq == seq, 3.0, f"mission item {seq}")
                return
            except GcsError:
                continue
        raise GcsError(f"mission item {seq}: MISSION_CURRENT does not show it")

    async def trigger_return(self) -> None:
        if self.return_by == "mode":
            await self.gcs.set_mode("AUTO.RTL")
        else:
            await super().trigger_return()
            await self.until(lambda: self.gcs.mode == "AUTO.RTL", 10.0, "Return after the mission's RTL item")

    async def ramp_drift(self, weather: Weather) -> None:
        """Ramp the GPS antenna offset (SENS_GPS0_OFFX/OFFY) to the weather's drift at the takeoff heading,
        over drift_ramp_s of simulated time, in steps small enough that the EKF follows the GPS.

        The steps are PARAM_STEP_S apart: PX4 saves its parameters 0.3 s after a change (at most every 2 s)
        and a change during that save fails its verification ("invalid BSON value"), after which this
        SITL build was seen to stop its simulation clock for good."""
        x, y = antenna_offset(weather.drift_north_m, weather.drift_east_m, self.takeoff_yaw)
        steps = max(1, round(weather.drift_ramp_s / PARAM_STEP_S))
        for k in range(1, steps + 1):
            f = k / steps
            await self.gcs.set_param("SENS_GPS0_OFFX", round(f * x, 4))
            await self.gcs.set_param("SENS_GPS0_OFFY", round(f * y, 4))
            await self.sim_sleep(weather.drift_ramp_s / steps)
