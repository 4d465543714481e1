"""The simulated autopilot's own parts: its constants (`VehicleParams`, ArduCopter's defaults), AUTO
mission items, the EKF's errors as processes in time, and ArduCopter's GUIDED velocity control
(AC_PosControl's command shaping, position P and velocity PID). companion.sim.vehicle flies them."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from companion.sim.field import Estimator, FieldProfile, GaussMarkov
from companion.sim.wind import FieldWind, Wind
from companion.types import FlightMode

F64 = NDArray[np.float64]
G = 9.80665


@dataclass
class VehicleParams:
    """Airframe and autopilot constants of the simulated vehicle."""

    drag_per_s: float = 0.3  # linear drag: acceleration per m/s of air-relative speed
    accel_max_m_s2: float = G * math.tan(math.radians(30.0))  # ArduCopter ANGLE_MAX 30°
    vel_kp: float = 2.5
    vel_ki: float = 1.0
    tilt_tau_s: float = 0.08
    tilt_max_rad: float = math.radians(30.0)
    climb_tau_s: float = 0.25
    yaw_tau_s: float = 0.3
    pos_kp: float = 1.0
    wpnav_speed_m_s: float = 5.0
    wpnav_speed_up_m_s: float = 1.0
    land_speed_m_s: float = 0.5
    rtl_alt_m: float = 12.0
    rtl_alt_final_m: float = 0.0  # 0: RTL lands (plain RTL); > 0: RTL descends to it and loiters
    guided_timeout_s: float = 3.0
    gear_height_m: float = 0.2  # camera height above ground when standing
    imu_noise_rad: float = math.radians(0.15)
    yaw_bias_rad: float = math.radians(1.0)
    baro_offset_m: float = 0.1
    # GUIDED velocity control as ArduCopter 4.x does it (parameter defaults of ArduCopter 4.6/4.7)
    guided_shaping: bool = True  # False: GUIDED setpoints go straight to the PI velocity loop
    setpoint_latency_s: float = 0.02  # link and scheduling delay of a setpoint
    wp_accel_m_s2: float = 2.5  # WP_ACC: acceleration limit of the command shaping
    psc_jerk_m_s3: float = 5.0  # PSC_JERK_NE: jerk limit of the command shaping
    psc_pos_p: float = 1.0  # PSC_NE_POS_P
    psc_vel_p: float = 2.0  # PSC_NE_VEL_P
    psc_vel_i: float = 1.0  # PSC_NE_VEL_I
    psc_vel_d: float = 0.25  # PSC_NE_VEL_D
    psc_vel_filt_hz: float = 5.0  # PSC_NE_VEL_FLTE / FLTD
    guided_tilt_tau_s: float = 0.15  # ATC_INPUT_TC: shaping of the attitude target
    guided_angle_tau_s: float = 0.2  # lag of the angle loop behind its target (1 / ATC_ANG_RLL_P 4.5)
    # the autopilot's own precision landing (ArduCopter PLND_ENABLED 1, PLND_TYPE 1; PX4 RTL_PLD_MD): LAND,
    # and RTL's land phase, steer to the newest LANDING_TARGET younger than plnd_timeout_s (AC_PrecLand's
    # 1 s validity), else land where they are
    plnd_enabled: bool = False
    plnd_timeout_s: float = 1.0


@dataclass
class MissionItem:
    """AUTO mission item: fly to (north, east, height above home) in the autopilot's frame, or RTL."""

    north: float = 0.0
    east: float = 0.0
    height_m: float = 0.0
    speed_m_s: float = 1.0
    rtl: bool = False


@dataclass
class Truth:
    t: float
    position: F64  # NED, camera centre
    velocity: F64
    roll: float
    pitch: float
    yaw: float
    rates: F64  # p, q, r (rad/s)
    in_air: bool


class EkfErrors:
    """The EKF's errors as processes in time (see companion.sim.field.Estimator)."""

    def __init__(self, p: Estimator, rng: np.random.Generator, baro_offset_m: float) -> None:
        self.p = p
        self.rng = rng
        self.baro = baro_offset_m
        # the smoothing (first-order low-pass) keeps tau / (tau + smooth) of the variance: the process
        # driving it is scaled up so that the EKF's error has the configured RMS
        gain = math.sqrt((p.pos_tau_s + p.pos_smooth_s) / p.pos_tau_s)
        self.pos = GaussMarkov(gain * p.pos_sigma_m / math.sqrt(2.0), p.pos_tau_s, 2, rng)
        self.pos_smooth = self.pos.x / gain
        self.vel_bias = GaussMarkov(p.vel_bias_m_s, p.vel_bias_tau_s, 3, rng)
        self.vel_noise = GaussMarkov(p.vel_noise_m_s, p.vel_noise_tau_s, 3, rng)
        self.att_bias = GaussMarkov(math.radians(p.att_bias_deg), p.att_bias_tau_s, 2, rng)
        self.yaw_const = math.radians(p.yaw_error_deg) * float(rng.choice([-1.0, 1.0]))
        self.yaw_drift = GaussMarkov(math.radians(p.yaw_drift_deg), p.yaw_tau_s, 1, rng)
        self.jumps: list[tuple[float, F64]] = []  #: (time since start, step) of every position step
        self.t = 0.0

    def step(self, dt: float) -> None:
        """Advance every error process by dt; a position step happens at the configured rate."""
        self.t += dt
        self.pos.step(dt)
        if self.rng.random() < self.p.jump_rate_per_s * dt:
            a = self.rng.uniform(0, 2 * math.pi)
            jump = self.rng.uniform(self.p.jump_min_m, self.p.jump_max_m) * np.array([math.cos(a), math.sin(a)])
            self.pos.x = self.pos.x + jump
            self.jumps.append((self.t, jump))
        k = 1.0 - math.exp(-dt / max(self.p.pos_smooth_s, 1e-6))
        self.pos_smooth = self.pos_smooth + (self.pos.x - self.pos_smooth) * k
        self.vel_bias.step(dt)
        self.vel_noise.step(dt)
        self.att_bias.step(dt)
        self.yaw_drift.step(dt)

    def pos_err(self) -> F64:
        """EKF position minus truth (NED, m): the horizontal process and the baro offset."""
        return np.array([self.pos_smooth[0], self.pos_smooth[1], self.baro])

    def vel_err(self) -> F64:
        """EKF velocity minus truth (NED, m/s)."""
        return self.vel_bias.x + self.vel_noise.x

    def att_err(self) -> F64:
        """Reported minus true roll, pitch, yaw (rad), without the per-message IMU noise."""
        return np.array([self.att_bias.x[0], self.att_bias.x[1], self.yaw_const + self.yaw_drift.x[0]])


def sqrt_controller(error: F64, p: float, second_ord_lim: float, dt: float) -> F64:
    """AP_Math's sqrt_controller (vector form): linear (gain p) near zero, square root beyond
    second_ord_lim / p² so that the correction's own rate stays within second_ord_lim; never
    overshoots the error within one step."""
    length = float(np.hypot(*error))
    if length <= 0.0:
        return np.zeros(2)
    if second_ord_lim <= 0.0:
        corr = length * p
    else:
        linear = second_ord_lim / (p * p)
        corr = math.sqrt(2.0 * second_ord_lim * (length - linear / 2.0)) if length > linear else length * p
    if dt > 0.0:
        corr = min(corr, length / dt)
    return error * (corr / length)


def _limit(v: F64, max_len: float) -> F64:
    n = float(np.hypot(*v))
    return v * (max_len / n) if n > max_len > 0.0 else v


class GuidedVelocityControl:
    """ArduCopter's horizontal GUIDED velocity control (AC_PosControl input_vel_accel_NE and
    update_NE_controller): jerk- and acceleration-limited command shaping into a desired velocity,
    acceleration and a moving position target, then position P and velocity PID with feed-forward."""

    def __init__(self, p: VehicleParams) -> None:
        self.p = p
        self.active = False
        self.des_vel = np.zeros(2)
        self.des_acc = np.zeros(2)
        self.pos_target = np.zeros(2)
        self._i = np.zeros(2)
        self._err = np.zeros(2)
        self._d = np.zeros(2)

    def update(self, cmd_ne: F64, pos_ne: F64, vel_ne: F64, dt: float) -> F64:
        """Acceleration command (NE, m/s²) for velocity setpoint cmd_ne, from position and velocity."""
        p = self.p
        if not self.active:  # init_NE_controller: start from where the vehicle is and how it moves
            self.active = True
            self.des_vel, self.des_acc, self.pos_target = vel_ne.copy(), np.zeros(2), pos_ne.copy()
            self._i, self._err, self._d = np.zeros(2), np.zeros(2), np.zeros(2)
        # update_pos_vel_accel, then shape_vel_accel toward the command
        self.pos_target = self.pos_target + self.des_vel * dt + 0.5 * self.des_acc * dt * dt
        self.des_vel = self.des_vel + self.des_acc * dt
        kpa = p.psc_jerk_m_s3 / p.wp_accel_m_s2
        acc_t = _limit(sqrt_controller(cmd_ne - self.des_vel, kpa, p.psc_jerk_m_s3, dt), p.wp_accel_m_s2)
        self.des_acc = self.des_acc + _limit(acc_t - self.des_acc, p.psc_jerk_m_s3 * dt)
        # position P (square-root, acceleration-limited) with the desired velocity as feed-forward
        vel_target = self.des_vel + sqrt_controller(self.pos_target - pos_ne, p.psc_pos_p, p.wp_accel_m_s2, dt)
        # velocity PID on the filtered error, desired acceleration as feed-forward
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * p.psc_vel_filt_hz))
        prev = self._err
        self._err = self._err + alpha * (vel_target - vel_ne - self._err)
        self._d = self._d + alpha * ((self._err - prev) / dt - self._d)
        self._i = _limit(self._i + p.psc_vel_i * self._err * dt, p.accel_max_m_s2)
        return self.des_acc + p.psc_vel_p * self._err + self._i + p.psc_vel_d * self._d


class Airframe(Protocol):
    """What the flight modes (companion.sim.modes) and the step physics (companion.sim.physics) read and
    write of the simulated vehicle: SimVehicle is one. Named here so that neither needs the vehicle's
    module (which calls them)."""

    p: VehicleParams
    field: FieldProfile
    wind: Wind | FieldWind
    recirc: GaussMarkov | None
    guided: GuidedVelocityControl
    ground_height: Callable[[float, float], float]
    t: float
    pos: F64
    vel: F64
    roll: float
    pitch: float
    yaw: float
    rates: F64
    in_air: bool
    armed: bool
    mode: FlightMode
    touchdown: Truth | None
    home_est: F64 | None
    hold_target: F64 | None
    mission: list[MissionItem]
    mission_index: int
    rtl_phase: str
    cmd_vel: F64
    cmd_yaw_rate: float
    guided_t: float
    vel_int: F64
    _att_target: F64
    _ground_since: float | None
    _leg: tuple[int, float] | None
    _plnd: tuple[float, F64] | None

    def est_position(self) -> F64: ...

    def est_velocity(self) -> F64: ...

    def height_above_ground(self) -> float: ...

    def reported_in_air(self) -> bool: ...

    def truth(self) -> Truth: ...

    def set_mode(self, mode: FlightMode) -> None: ...

    def _disarm(self) -> None: ...
