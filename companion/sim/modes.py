"""The simulated autopilot's flight modes: the velocity command (NED, m/s, in the estimate frame) each
mode gives at one physics step. GUIDED passes the companion's setpoint on (and stops after
GUID_TIMEOUT); AUTO flies the mission; RTL climbs, returns and descends (or lands); LAND descends,
steered by the autopilot's own precision landing when it has a fresh LANDING_TARGET; anything else holds.

These read and advance the vehicle's mode state (mission index, RTL phase, the mode itself), so
`companion.sim.vehicle.SimVehicle` calls them once per step, in its own order."""

from __future__ import annotations

import math

import numpy as np

from companion.sim.autopilot import F64, Airframe, MissionItem
from companion.types import FlightMode


def goto(v: Airframe, target: F64, speed: float, speed_up: float | None = None) -> F64:
    """Velocity command toward `target` (NED, estimate frame), speed-limited with a slow-down."""
    err = target - v.est_position()
    vh = err[:2] * v.p.pos_kp
    sh = float(np.hypot(*vh))
    if sh > speed:
        vh *= speed / sh
    vz = float(np.clip(err[2] * v.p.pos_kp, -(speed_up or speed), speed_up or speed))
    return np.array([vh[0], vh[1], vz])


def mode_command(v: Airframe) -> F64:
    """The velocity command of the vehicle's current mode (may switch AUTO -> RTL -> LAND on the way)."""
    p = v.p
    assert v.home_est is not None or not v.armed
    home = v.home_est if v.home_est is not None else v.est_position()
    m = v.mode
    if m is FlightMode.GUIDED:
        if v.t - v.guided_t > p.guided_timeout_s:
            return np.zeros(3)
        return v.cmd_vel.copy()
    if m is FlightMode.AUTO and 0 <= v.mission_index < len(v.mission):
        it = v.mission[v.mission_index]
        if it.rtl:
            v.set_mode(FlightMode.RTL)
            return mode_command(v)
        return _auto(v, it, home)
    if m in (FlightMode.RTL, FlightMode.AUTO_RTL, FlightMode.SMART_RTL):
        cmd = _rtl(v, home)
        if cmd is not None:
            return cmd
    if m is FlightMode.LAND:
        return _land(v)
    # LOITER / BRAKE / anything else: hold position
    tgt = v.hold_target if v.hold_target is not None else v.est_position()
    return goto(v, tgt, p.wpnav_speed_m_s)


def _auto(v: Airframe, it: MissionItem, home: F64) -> F64:
    """AUTO: fly to the current item (noting its leg's bearing for WP_YAW_BEHAVIOR), then the next."""
    tgt = home + np.array([it.north, it.east, -it.height_m])
    if v._leg is None or v._leg[0] != v.mission_index:
        d = tgt[:2] - v.est_position()[:2]
        yw = v.field.yaw
        leg = float(np.hypot(*d))
        v._leg = (v.mission_index, math.atan2(d[1], d[0]) if yw is not None and leg > yw.min_leg_m else math.nan)
    if float(np.linalg.norm(tgt - v.est_position())) < 0.3:
        v.mission_index += 1
    return goto(v, tgt, it.speed_m_s, min(it.speed_m_s, v.p.wpnav_speed_up_m_s))


def _rtl(v: Airframe, home: F64) -> F64 | None:
    """RTL by phase: climb to RTL_ALT, return over home, descend to RTL_ALT_FINAL (or LAND when it is
    0). None in a phase RTL does not know (the vehicle then holds)."""
    p = v.p
    est = v.est_position()
    alt = -(est[2] - home[2])
    if v.rtl_phase == "climb":
        target_alt = max(p.rtl_alt_m, alt)
        if alt >= p.rtl_alt_m - 0.3 or alt >= target_alt - 0.3:
            v.rtl_phase = "return"
        return np.array([0.0, 0.0, -p.wpnav_speed_up_m_s * 2])
    if v.rtl_phase == "return":
        tgt = np.array([home[0], home[1], est[2]])
        if float(np.hypot(*(tgt[:2] - est[:2]))) < 0.5:
            v.rtl_phase = "descend"
        return goto(v, tgt, p.wpnav_speed_m_s)
    if v.rtl_phase == "descend":
        final = p.rtl_alt_final_m
        if final <= 0.0:
            v.set_mode(FlightMode.LAND)
            return mode_command(v)
        tgt = np.array([home[0], home[1], home[2] - final])
        return goto(v, tgt, p.wpnav_speed_m_s, 1.0)
    return None


def _land(v: Airframe) -> F64:
    """LAND: descend at LAND_SPEED over the hold point, or over a fresh LANDING_TARGET (precision landing)."""
    p = v.p
    tgt = v.hold_target if v.hold_target is not None else v.est_position()
    if p.plnd_enabled and v._plnd is not None and v.t - v._plnd[0] <= p.plnd_timeout_s:
        tgt = np.array([v._plnd[1][0], v._plnd[1][1], tgt[2]])
        v.hold_target = tgt  # a target lost later: land where the last one was
    cmd = goto(v, np.array([tgt[0], tgt[1], v.est_position()[2]]), 1.0)
    cmd[2] = p.land_speed_m_s
    return cmd
