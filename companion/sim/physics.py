"""The simulated airframe's physics for one step: the velocity loop and the attitude it commands, the
acceleration the tilt produces, drag against the (field) wind, ground effect and recirculation, the
ground contact, and standing on the landing gear with friction. `SimVehicle._step` calls them in a
fixed order (each random process draws from its own generator, in that order)."""

from __future__ import annotations

import math

import numpy as np

from companion.geometry import r_world_body, wrap_pi
from companion.sim.autopilot import F64, Airframe, G
from companion.sim.wind import FieldWind
from companion.types import FlightMode


def attitude_step(veh: Airframe, cmd: F64, dt: float) -> None:
    """Velocity loop -> acceleration command -> roll/pitch (with their lag) and yaw, for one step."""
    p = veh.p
    # horizontal velocity loop on the estimate (the EKF velocity: the truth in the ideal world)
    vel_est = veh.est_velocity()
    tilt_tau = p.tilt_tau_s
    if veh.mode is FlightMode.GUIDED and p.guided_shaping:
        acc_cmd = veh.guided.update(cmd[:2], veh.est_position()[:2], vel_est[:2], dt)
        tilt_tau = p.guided_tilt_tau_s
    else:
        veh.guided.active = False
        err = cmd[:2] - vel_est[:2]
        veh.vel_int = np.clip(veh.vel_int + p.vel_ki * err * dt, -p.accel_max_m_s2, p.accel_max_m_s2)
        acc_cmd = p.vel_kp * err + veh.vel_int
    a = float(np.hypot(*acc_cmd))
    if a > p.accel_max_m_s2:
        acc_cmd *= p.accel_max_m_s2 / a
    c, s = math.cos(veh.yaw), math.sin(veh.yaw)
    a_fwd = c * acc_cmd[0] + s * acc_cmd[1]
    a_right = -s * acc_cmd[0] + c * acc_cmd[1]
    pitch_d = float(np.clip(math.atan2(-a_fwd, G), -p.tilt_max_rad, p.tilt_max_rad))
    roll_d = float(np.clip(math.atan2(a_right * math.cos(pitch_d), G), -p.tilt_max_rad, p.tilt_max_rad))
    if tilt_tau is p.guided_tilt_tau_s and p.guided_angle_tau_s > 0.0:
        # the attitude target is shaped (ATC_INPUT_TC), the angle loop (1 / ATC_ANG_*_P) follows it
        k1 = min(1.0, dt / tilt_tau)
        veh._att_target += (np.array([roll_d, pitch_d]) - veh._att_target) * k1
        roll_d, pitch_d = float(veh._att_target[0]), float(veh._att_target[1])
        tilt_tau = p.guided_angle_tau_s
    else:
        veh._att_target = np.array([veh.roll, veh.pitch])
    k = min(1.0, dt / tilt_tau)
    new_roll = veh.roll + (roll_d - veh.roll) * k
    new_pitch = veh.pitch + (pitch_d - veh.pitch) * k
    yaw_rate = veh.cmd_yaw_rate if veh.mode is FlightMode.GUIDED and \
        veh.t - veh.guided_t <= p.guided_timeout_s else 0.0
    yw = veh.field.yaw
    if yw is not None and veh.mode is FlightMode.AUTO and veh._leg is not None and math.isfinite(veh._leg[1]):
        slew = math.radians(yw.slew_deg_s)  # WP_YAW_BEHAVIOR 2: face the next waypoint (not in RTL)
        yaw_rate = float(np.clip(wrap_pi(veh._leg[1] - veh.yaw) / p.yaw_tau_s, -slew, slew))
    new_yaw = veh.yaw + yaw_rate * dt
    veh.rates = np.array([(new_roll - veh.roll) / dt, (new_pitch - veh.pitch) / dt, yaw_rate])
    veh.roll, veh.pitch, veh.yaw = new_roll, new_pitch, new_yaw


def translate(veh: Airframe, cmd: F64, dt: float) -> None:
    """The acceleration the tilt produces, drag against the air, ground effect; then position and
    the ground contact."""
    p = veh.p
    # acceleration the tilt produces, plus drag against the air
    thrust_dir = r_world_body(veh.roll, veh.pitch, veh.yaw)[:, 2]
    thrust = G / max(math.cos(veh.roll) * math.cos(veh.pitch), 0.5)
    acc = -thrust * thrust_dir[:2]
    acc = acc - p.drag_per_s * (veh.vel[:2] - air(veh, dt))
    hr = rotor_height(veh)
    ge = veh.field.ground_effect
    if ge is not None and veh.recirc is not None:  # downwash recirculating off the ground pushes sideways
        fade = max(0.0, 1.0 - hr / (ge.recirc_radii * ge.rotor_radius_m))
        acc = acc + ge.recirc_accel_m_s2 * fade * veh.recirc.step(dt)
    veh.vel[:2] += acc * dt
    # vertical: first-order tracking of the climb command, and the thrust gained in ground effect
    veh.vel[2] += (cmd[2] - veh.vel[2]) * min(1.0, dt / p.climb_tau_s)
    if ge is not None:
        veh.vel[2] -= G * (ground_effect_gain(hr, ge.rotor_radius_m) - 1.0) * dt
    veh.pos += veh.vel * dt
    gh = veh.ground_height(veh.pos[0], veh.pos[1]) + p.gear_height_m
    if -veh.pos[2] <= gh:
        veh.pos[2] = -gh
        if veh.in_air and veh.vel[2] > -0.05:
            veh.in_air = False
            veh.touchdown = veh.truth()
            if veh.field.gear is None:
                veh.vel[:] = 0.0
            else:  # the legs stop the descent; the vehicle keeps its horizontal speed
                veh.vel[2] = 0.0
    elif -veh.pos[2] > gh + 0.05:
        veh.in_air = True
        veh.touchdown = None


def rotor_height(veh: Airframe) -> float:
    ge = veh.field.ground_effect
    return veh.height_above_ground() + (ge.rotor_above_camera_m if ge is not None else 0.0)


def air(veh: Airframe, dt: float) -> F64:
    """Air velocity (NE) at the vehicle; the field wind is advanced by dt at the vehicle's height."""
    if isinstance(veh.wind, FieldWind):
        rel = float(np.hypot(*(veh.vel[:2] - veh.wind.velocity())))
        return veh.wind.step(dt, max(rotor_height(veh), 0.05), rel)
    return veh.wind.velocity(veh.t)


def on_gear(veh: Airframe, dt: float) -> None:
    """Standing on the landing gear after a touchdown: the thrust winds down toward idle, the legs
    carry the rest of the weight, and Coulomb friction holds the vehicle against the wind's drag
    (or lets it slide). LAND disarms once the land detector has fired."""
    g = veh.field.gear
    assert g is not None
    if veh._ground_since is None:
        veh._ground_since = veh.t
    veh.roll = veh.pitch = 0.0
    veh.rates[:] = 0.0
    veh.vel[2] = 0.0
    f = g.idle_thrust + (1.0 - g.idle_thrust) * math.exp(-(veh.t - veh._ground_since) / g.spool_tau_s)
    normal = G * (1.0 - f)
    force = -veh.p.drag_per_s * (veh.vel[:2] - air(veh, dt))
    v = veh.vel[:2]
    speed = float(np.hypot(*v))
    if speed > 1e-6:
        new = v + (force - g.friction * normal * v / speed) * dt
        veh.vel[:2] = new if float(new @ v) > 0.0 else 0.0
    else:
        fn = float(np.hypot(*force))
        veh.vel[:2] = (force - g.friction * normal * force / fn) * dt if fn > g.friction * g.static_ratio * normal \
            else 0.0
    veh.pos[:2] += veh.vel[:2] * dt
    veh.pos[2] = -(veh.ground_height(veh.pos[0], veh.pos[1]) + veh.p.gear_height_m)
    if veh.mode is FlightMode.LAND and not veh.reported_in_air():
        veh._disarm()  # ArduCopter disarms after landing in LAND


def ground_effect_gain(rotor_height_m: float, radius_m: float) -> float:
    """Cheeseman–Bennett thrust ratio T_IGE / T_OGE = 1 / (1 - (R / 4z)^2) at rotor height z (held at
    its z = R / 2 value below that, where the formula stops applying)."""
    z = max(rotor_height_m, radius_m / 2.0)
    return 1.0 / (1.0 - (radius_m / (4.0 * z)) ** 2)
