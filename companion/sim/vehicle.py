"""Simulated multirotor: the Vehicle port (companion/ports.py), with ArduCopter-like modes.

Translational dynamics: the autopilot's velocity loop (PI on its own velocity estimate, with an
acceleration limit) commands an acceleration; roll/pitch follow it with a first-order lag; the tilt
produces the horizontal acceleration, and linear drag couples the airframe to the wind. The autopilot
navigates on its estimate, which carries a drifting GPS error (GpsDrift), so its RTL lands where it
*believes* home is. GUIDED accepts velocity setpoints and stops the vehicle 3 s after the last one, as
ArduCopter's GUID_TIMEOUT does.

GUIDED velocity setpoints go through what ArduCopter 4.x does with them (AC_PosControl
input_vel_accel_NE, update_NE_controller): each arrives after `setpoint_latency_s`; the command is shaped
into a desired velocity and acceleration with an acceleration limit (WP_ACC) and a jerk limit
(PSC_JERK_NE) by the square-root controller of AP_Math/control.cpp; a position target moves with the
desired velocity, its error adds a correction (PSC_NE_POS_P); the velocity PID (PSC_NE_VEL_P/I/D) plus
the desired acceleration as feed-forward give the acceleration command, and the attitude follows it with
the lag of ATC_INPUT_TC shaping and the rate loops (`guided_tilt_tau_s`). The result matches
ArduCopter SITL's step response (sitl_tests/step_response.py): ~0.3 s before the velocity moves, ~10 %
overshoot. Other modes keep the simpler PI velocity loop.

The `field` world profile (companion.sim.field) adds, each switchable: telemetry streams with their own
rate, latency and jitter, stamped on arrival (`state()` builds each field from the newest message that
has arrived); EKF errors (a Gauss–Markov position error with steps, velocity noise and bias that the
autopilot's own loops fly on, attitude and yaw errors); WP_YAW_BEHAVIOR's yaw in AUTO; a wind with a height
profile and Dryden turbulence (companion.sim.wind.FieldWind); ground effect and recirculation; landing
gear with friction; and the land detector's delay.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.errors import VehicleError
from companion.geometry import r_world_body, wrap_pi
from companion.sim.field import Estimator, FieldProfile, GaussMarkov, StreamClock, effect_rng
from companion.sim.wind import FieldWind, GpsDrift, Wind
from companion.types import Attitude, FlightMode, LandingTarget, Ned, Severity, VehicleState

F64 = NDArray[np.float64]
G = 9.80665
#: a land detector that missed the touchdown still fires this long after it in LAND (throttle at minimum)
LAND_DETECT_S = 2.0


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


@dataclass
class SimLog:
    texts: list[tuple[float, int, str]] = field(default_factory=list)
    modes: list[tuple[float, str]] = field(default_factory=list)


class SimVehicle:
    """Vehicle port on the built-in simulator. `advance(dt)` moves simulated time forward."""

    def __init__(self, *, wind: Wind | FieldWind, drift: GpsDrift, params: VehicleParams | None = None, seed: int = 0,
                 start_ne: tuple[float, float] = (0.0, 0.0), start_yaw_deg: float = 0.0,
                 ground_height: Callable[[float, float], float] | None = None,
                 field_profile: FieldProfile | None = None) -> None:
        self.p = params or VehicleParams()
        self.wind, self.drift = wind, drift
        self.field = field_profile or FieldProfile()
        f = self.field
        self.ekf = EkfErrors(f.estimator, effect_rng(seed, "estimator"), self.p.baro_offset_m) \
            if f.estimator is not None else None
        tm = f.timing
        self.clocks: dict[str, StreamClock] = {} if tm is None else {
            "position": StreamClock(tm.position_hz, tm.position_latency_s, tm.position_jitter_s,
                                    effect_rng(seed, "timing", 1)),
            "attitude": StreamClock(tm.attitude_hz, tm.attitude_latency_s, tm.attitude_jitter_s,
                                    effect_rng(seed, "timing", 2)),
        }
        ge = f.ground_effect
        self.recirc = GaussMarkov(1.0, ge.recirc_tau_s, 2, effect_rng(seed, "ground_effect")) if ge is not None else None
        #: the truth and the estimates at each physics step, newest last (for streams sampled in the past)
        self.history: deque[F64] = deque(maxlen=400)
        #: called when a setpoint is sent: how long the companion computed before sending it (s)
        self.compute_delay: Callable[[], float] | None = None
        self._leg: tuple[int, float] | None = None  # mission item and the bearing of its leg (AUTO yaw)
        self._last_arrival = -math.inf
        self.rng = np.random.default_rng(seed + 104729)
        self.ground_height = ground_height or (lambda n, e: 0.0)
        g0 = self.ground_height(*start_ne)
        self.t = 0.0
        self.pos = np.array([start_ne[0], start_ne[1], -(g0 + self.p.gear_height_m)])
        self.vel = np.zeros(3)
        self.roll = self.pitch = 0.0
        self.yaw = math.radians(start_yaw_deg)
        self.rates = np.zeros(3)
        self.in_air = False
        self.armed = False
        self.mode = FlightMode.LOITER
        self.arm_t: float | None = None
        self.home_est: F64 | None = None
        self.takeoff_truth: F64 | None = None
        self.vel_int = np.zeros(2)
        self.cmd_vel = np.zeros(3)
        self.cmd_yaw_rate = 0.0
        self.guided_t = -1e9
        self.mission: list[MissionItem] = []
        self.mission_index = -1
        self.rtl_phase = ""
        self.hold_target: F64 | None = None
        self.touchdown: Truth | None = None  # the first ground contact of the last descent
        self.disarm_truth: Truth | None = None  # where the vehicle stood when it was disarmed
        self._was_armed = False
        self.log = SimLog()
        self.link_up = True
        # faults (companion.sim.harness sets them): mode requests refused, streams frozen while HEARTBEATs
        # go on, an EKF position jump, a land detector that does not see the touchdown
        self.refuse_modes = False
        self.frozen: set[str] = set()  # "position", "attitude"
        self._frozen_state: VehicleState | None = None
        self.ekf_jump = np.zeros(3)
        self.land_detector_blind = False
        self._plnd: tuple[float, F64] | None = None  # newest LANDING_TARGET: arrival time, NE in the estimate frame
        self.landing_targets = 0
        self._ground_since: float | None = None
        #: longest time armed in GUIDED with the link up and no setpoint arriving (s), and when it ended
        self.guided_silence_max_s = 0.0
        self._silence_from = 0.0
        self._event = asyncio.Event()
        self._imu_noise = np.zeros(3)
        self._in_flight: list[tuple[float, F64, float]] = []  # setpoints on their way: (arrival, vel, yaw rate)
        self.guided = GuidedVelocityControl(self.p)
        self._att_target = np.zeros(2)  # roll, pitch target of the shaped attitude input (GUIDED)

    # ---- estimates ------------------------------------------------------------------------------------
    def _est_err(self) -> F64:
        if self.ekf is not None:
            return self.ekf.pos_err() + self.ekf_jump
        if self.arm_t is None:
            return np.zeros(3)
        e = self.drift.error(self.t - self.arm_t)
        return np.array([e[0], e[1], self.p.baro_offset_m]) + self.ekf_jump

    def est_position(self) -> F64:
        return self.pos + self._est_err()

    def reset_estimate(self, jump: F64) -> None:
        """The position estimate steps by `jump` (an EKF reset, a GPS switch). Like ArduCopter
        (AC_PosControl::handle_ekf_xy_reset, AC_WPNav), the autopilot moves its own position targets with
        it, so the vehicle itself does not move; what it reports jumps."""
        self.ekf_jump = self.ekf_jump + jump
        if self.hold_target is not None:
            self.hold_target = self.hold_target + jump
        self.guided.pos_target = self.guided.pos_target + jump[:2]

    def est_velocity(self) -> F64:
        """The EKF's velocity: the truth in the ideal world, with noise and bias in the field."""
        return self.vel + self.ekf.vel_err() if self.ekf is not None else self.vel.copy()

    def _att_err(self) -> F64:
        """Roll, pitch, yaw error of the reported attitude (without the per-message IMU noise)."""
        if self.ekf is not None:
            return self.ekf.att_err()
        return np.array([0.0, 0.0, self.p.yaw_bias_rad])

    def _record(self) -> None:
        self.history.append(np.concatenate((
            [self.t], self.pos, self.vel, [self.roll, self.pitch, self.yaw], self.rates,
            self.est_position(), self.est_velocity(), self._att_err())))

    def sample(self, t: float) -> F64:
        """The history row at time t, linearly interpolated (the oldest or newest one outside it):
        t, pos(3), vel(3), roll, pitch, yaw, rates(3), est_pos(3), est_vel(3), att_err(3)."""
        if not self.history:
            self._record()
        h = self.history
        if t >= h[-1][0]:
            return h[-1]
        for i in range(len(h) - 1, 0, -1):
            a = h[i - 1]
            if a[0] <= t:
                b = h[i]
                w = (t - a[0]) / max(b[0] - a[0], 1e-12)
                return a + (b - a) * w
        return h[0]

    def truth_at(self, t: float) -> Truth:
        """The true state at a past time t (within the kept history)."""
        r = self.sample(t)
        return Truth(float(r[0]), r[1:4].copy(), r[4:7].copy(), float(r[7]), float(r[8]), float(r[9]),
                     r[10:13].copy(), self.in_air)

    def truth(self) -> Truth:
        return Truth(self.t, self.pos.copy(), self.vel.copy(), self.roll, self.pitch, self.yaw, self.rates.copy(),
                     self.in_air)

    def height_above_ground(self) -> float:
        return float(-self.pos[2] - self.ground_height(self.pos[0], self.pos[1]))

    # ---- Vehicle port -------------------------------------------------------------------------------
    async def connect(self) -> None:
        if not self.link_up:
            raise VehicleError("simulated link down")

    def reported_in_air(self) -> bool:
        """The autopilot's landed state. A blind land detector (fault) keeps reporting in the air, but
        in LAND (throttle at its minimum) it fires LAND_DETECT_S after the touchdown. In the field the
        detector reports a touchdown only `delay_s` after it."""
        ld = self.field.land_detector
        if ld is not None and not self.land_detector_blind and not self.in_air and self.armed:
            if self.touchdown is None:  # standing since arming
                return False
            return self._ground_since is None or self.t - self._ground_since < ld.delay_s
        if not self.land_detector_blind or self.in_air or not self.armed:
            return self.in_air
        return not (self.mode is FlightMode.LAND and self._ground_since is not None and
                    self.t - self._ground_since >= LAND_DETECT_S)

    def state(self) -> VehicleState | None:
        if not self.link_up:
            return None
        if self.clocks:
            pos, vel, att = self._streamed()
        else:
            est = self.est_position()
            n = self._imu_noise
            e = self._att_err()
            att = Attitude(self.t, self.roll + e[0] + n[0], self.pitch + e[1] + n[1], self.yaw + e[2] + n[2],
                           float(self.rates[0]), float(self.rates[1]), float(self.rates[2]))
            pos, vel = Ned(self.t, *est), Ned(self.t, *self.est_velocity())
        home = None if self.home_est is None else Ned(self.t, *self.home_est)
        rtl_item = 0 <= self.mission_index < len(self.mission) and self.mission[self.mission_index].rtl
        old = self._frozen_state
        if old is not None and "position" in self.frozen:
            pos, vel = old.position, old.velocity
        if old is not None and "attitude" in self.frozen:
            att = old.attitude
        st = VehicleState(max(pos.t, att.t), self.armed, self.reported_in_air(), self.mode, pos, vel, att, home,
                          self.mission_index, rtl_item)
        if not self.frozen:
            self._frozen_state = st
        return st

    def _streamed(self) -> tuple[Ned, Ned, Attitude]:
        """Position, velocity and attitude from the newest message of each stream that has arrived by now,
        each stamped with its arrival time and holding the value of its sample time."""
        out: dict[str, tuple[float, F64, F64]] = {}
        for name, clk in self.clocks.items():
            i = clk.newest(self.t)
            if i is None:
                out[name] = (0.0, self.sample(0.0), np.zeros(3))
            else:
                out[name] = (clk.arrival(i), self.sample(clk.sample_time(i)), clk.values[i % len(clk.values)])
        ta, ra, na = out["attitude"]
        tp, rp, _ = out["position"]
        n = na * self.p.imu_noise_rad
        att = Attitude(ta, float(ra[7] + ra[19] + n[0]), float(ra[8] + ra[20] + n[1]), float(ra[9] + ra[21] + n[2]),
                       float(ra[10]), float(ra[11]), float(ra[12]))
        return Ned(tp, *rp[13:16]), Ned(tp, *rp[16:19]), att

    async def states(self) -> AsyncIterator[VehicleState]:
        while True:
            await self._event.wait()
            self._event.clear()
            s = self.state()
            if s is not None:
                yield s

    async def take_control(self) -> None:
        self._require_link()
        if self.refuse_modes and self.mode is not FlightMode.GUIDED:
            raise VehicleError("set mode GUIDED: refused (DENIED)")
        if not self.armed:
            raise VehicleError("not armed")
        self.set_mode(FlightMode.GUIDED)

    async def send_velocity(self, north: float, east: float, down: float, yaw_rate: float) -> None:
        self._require_link()
        if not all(math.isfinite(x) for x in (north, east, down, yaw_rate)):
            raise VehicleError("non-finite setpoint")
        self.command_velocity(north, east, down, yaw_rate)

    def command_velocity(self, north: float, east: float, down: float, yaw_rate: float) -> None:
        """A GUIDED velocity setpoint (NED m/s, rad/s); it takes effect after setpoint_latency_s."""
        if self.mode is FlightMode.GUIDED:
            delay = self.compute_delay() if self.compute_delay is not None else 0.0
            arrival = max(self.t + self.p.setpoint_latency_s + delay, self._last_arrival)
            self._last_arrival = arrival
            self._in_flight.append((arrival, np.array([north, east, down]), yaw_rate))

    async def release_control(self, mode: FlightMode | None) -> None:
        if mode is None:
            return
        self._require_link()
        if self.refuse_modes:
            raise VehicleError(f"set mode {mode.value}: refused (DENIED)")
        self.set_mode(mode)

    async def land(self) -> None:
        self._require_link()
        if self.refuse_modes:
            raise VehicleError("land: refused (DENIED)")
        self.set_mode(FlightMode.LAND)

    async def disarm(self) -> None:
        self._require_link()
        if self.reported_in_air():
            raise VehicleError("disarm: refused (the autopilot reports the vehicle in the air)")
        self._disarm()

    async def status_text(self, text: str, severity: Severity = Severity.INFO) -> None:
        self.log.texts.append((self.t, int(severity), text))

    async def send_landing_target(self, target: LandingTarget) -> None:
        """The autopilot's precision landing takes the target's position in its own frame (the estimate
        frame here), as PX4's LOCAL_NED and ArduCopter's body vector rotated at the frame's attitude give."""
        self._require_link()
        if not all(math.isfinite(x) for x in (target.target_n, target.target_e)):
            raise VehicleError("non-finite landing target")
        self.landing_targets += 1
        self._plnd = (self.t, np.array([target.target_n, target.target_e]))

    async def close(self) -> None:
        return None

    def _require_link(self) -> None:
        if not self.link_up:
            raise VehicleError("simulated link down")

    # ---- pilot / mission side (what the autopilot and its pilot do) ----------------------------------
    def arm(self) -> None:
        self.armed = True
        self.arm_t = self.t
        self.home_est = self.est_position()
        self.takeoff_truth = self.pos.copy()

    def _disarm(self) -> None:
        """Disarm, noting where the vehicle stands (the landing error is measured there)."""
        if self.armed:
            self.armed = False
            self.disarm_truth = self.truth()

    def set_mode(self, mode: FlightMode) -> None:
        if mode is not self.mode:
            self.log.modes.append((self.t, mode.value))
        self.mode = mode
        self.hold_target = self.est_position()
        self.vel_int[:] = 0.0 if mode is FlightMode.LAND else self.vel_int
        if mode in (FlightMode.RTL, FlightMode.AUTO_RTL):
            self.rtl_phase = "climb"
        if mode is FlightMode.GUIDED:
            self.guided_t = self.t
            self.cmd_vel = np.zeros(3)
        self._in_flight.clear()
        self.guided.active = False

    def start_mission(self, items: list[MissionItem]) -> None:
        self.mission = list(items)
        self.mission_index = 0
        self.set_mode(FlightMode.AUTO)

    # ---- physics --------------------------------------------------------------------------------------
    def _goto(self, target: F64, speed: float, speed_up: float | None = None) -> F64:
        """Velocity command toward `target` (NED, estimate frame), speed-limited with a slow-down."""
        err = target - self.est_position()
        vh = err[:2] * self.p.pos_kp
        sh = float(np.hypot(*vh))
        if sh > speed:
            vh *= speed / sh
        vz = float(np.clip(err[2] * self.p.pos_kp, -(speed_up or speed), speed_up or speed))
        return np.array([vh[0], vh[1], vz])

    def _mode_command(self) -> F64:
        p = self.p
        assert self.home_est is not None or not self.armed
        home = self.home_est if self.home_est is not None else self.est_position()
        m = self.mode
        if m is FlightMode.GUIDED:
            if self.t - self.guided_t > p.guided_timeout_s:
                return np.zeros(3)
            return self.cmd_vel.copy()
        if m is FlightMode.AUTO and 0 <= self.mission_index < len(self.mission):
            it = self.mission[self.mission_index]
            if it.rtl:
                self.set_mode(FlightMode.RTL)
                return self._mode_command()
            tgt = home + np.array([it.north, it.east, -it.height_m])
            if self._leg is None or self._leg[0] != self.mission_index:
                d = tgt[:2] - self.est_position()[:2]
                yw = self.field.yaw
                leg = float(np.hypot(*d))
                self._leg = (self.mission_index, math.atan2(d[1], d[0]) if yw is not None and leg > yw.min_leg_m
                             else math.nan)
            if float(np.linalg.norm(tgt - self.est_position())) < 0.3:
                self.mission_index += 1
            return self._goto(tgt, it.speed_m_s, min(it.speed_m_s, p.wpnav_speed_up_m_s))
        if m in (FlightMode.RTL, FlightMode.AUTO_RTL, FlightMode.SMART_RTL):
            est = self.est_position()
            alt = -(est[2] - home[2])
            if self.rtl_phase == "climb":
                target_alt = max(p.rtl_alt_m, alt)
                if alt >= p.rtl_alt_m - 0.3 or alt >= target_alt - 0.3:
                    self.rtl_phase = "return"
                return np.array([0.0, 0.0, -p.wpnav_speed_up_m_s * 2])
            if self.rtl_phase == "return":
                tgt = np.array([home[0], home[1], est[2]])
                if float(np.hypot(*(tgt[:2] - est[:2]))) < 0.5:
                    self.rtl_phase = "descend"
                return self._goto(tgt, p.wpnav_speed_m_s)
            if self.rtl_phase == "descend":
                final = p.rtl_alt_final_m
                if final <= 0.0:
                    self.set_mode(FlightMode.LAND)
                    return self._mode_command()
                tgt = np.array([home[0], home[1], home[2] - final])
                return self._goto(tgt, p.wpnav_speed_m_s, 1.0)
        if m is FlightMode.LAND:
            tgt = self.hold_target if self.hold_target is not None else self.est_position()
            if p.plnd_enabled and self._plnd is not None and self.t - self._plnd[0] <= p.plnd_timeout_s:
                tgt = np.array([self._plnd[1][0], self._plnd[1][1], tgt[2]])
                self.hold_target = tgt  # a target lost later: land where the last one was
            v = self._goto(np.array([tgt[0], tgt[1], self.est_position()[2]]), 1.0)
            v[2] = p.land_speed_m_s
            return v
        # LOITER / BRAKE / anything else: hold position
        tgt = self.hold_target if self.hold_target is not None else self.est_position()
        return self._goto(tgt, p.wpnav_speed_m_s)

    def advance(self, dt: float, substep: float = 0.01) -> None:
        """Move simulated time forward by `dt` seconds."""
        n = max(1, math.ceil(dt / substep - 1e-9))
        h = dt / n
        for _ in range(n):
            self._step(h)
            if self.ekf is not None:
                self.ekf.step(h)
            self._record()
        self._imu_noise = self.rng.normal(0.0, self.p.imu_noise_rad, 3)
        self._event.set()

    def _step(self, dt: float) -> None:
        p = self.p
        self.t += dt
        if self._was_armed and not self.armed:
            self.disarm_truth = self.truth()
        self._was_armed = self.armed
        if not self.armed:
            self.vel[:] = 0.0
            return
        while self._in_flight and self._in_flight[0][0] <= self.t + 1e-9:
            _, self.cmd_vel, self.cmd_yaw_rate = self._in_flight.pop(0)
            self.guided_t = self.t
        if self.mode is FlightMode.GUIDED and self.link_up:
            self.guided_silence_max_s = max(self.guided_silence_max_s,
                                            self.t - max(self.guided_t, self._silence_from))
        else:
            self._silence_from = self.t  # a link outage: nothing from the companion can arrive
        cmd = self._mode_command()
        if not self.in_air and cmd[2] >= -0.05 and self.field.gear is not None and self.touchdown is not None:
            self._on_gear(dt)
            return
        if not self.in_air and cmd[2] >= -0.05:
            self.vel[:] = 0.0
            self.roll = self.pitch = 0.0
            self.rates[:] = 0.0
            if self._ground_since is None:
                self._ground_since = self.t
            if self.mode is FlightMode.LAND and not self.reported_in_air():
                self._disarm()  # ArduCopter disarms after landing in LAND
            return
        self._ground_since = None
        # horizontal velocity loop on the estimate (the EKF velocity: the truth in the ideal world)
        vel_est = self.est_velocity()
        tilt_tau = p.tilt_tau_s
        if self.mode is FlightMode.GUIDED and p.guided_shaping:
            acc_cmd = self.guided.update(cmd[:2], self.est_position()[:2], vel_est[:2], dt)
            tilt_tau = p.guided_tilt_tau_s
        else:
            self.guided.active = False
            err = cmd[:2] - vel_est[:2]
            self.vel_int = np.clip(self.vel_int + p.vel_ki * err * dt, -p.accel_max_m_s2, p.accel_max_m_s2)
            acc_cmd = p.vel_kp * err + self.vel_int
        a = float(np.hypot(*acc_cmd))
        if a > p.accel_max_m_s2:
            acc_cmd *= p.accel_max_m_s2 / a
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        a_fwd = c * acc_cmd[0] + s * acc_cmd[1]
        a_right = -s * acc_cmd[0] + c * acc_cmd[1]
        pitch_d = float(np.clip(math.atan2(-a_fwd, G), -p.tilt_max_rad, p.tilt_max_rad))
        roll_d = float(np.clip(math.atan2(a_right * math.cos(pitch_d), G), -p.tilt_max_rad, p.tilt_max_rad))
        if tilt_tau is p.guided_tilt_tau_s and p.guided_angle_tau_s > 0.0:
            # the attitude target is shaped (ATC_INPUT_TC), the angle loop (1 / ATC_ANG_*_P) follows it
            k1 = min(1.0, dt / tilt_tau)
            self._att_target += (np.array([roll_d, pitch_d]) - self._att_target) * k1
            roll_d, pitch_d = float(self._att_target[0]), float(self._att_target[1])
            tilt_tau = p.guided_angle_tau_s
        else:
            self._att_target = np.array([self.roll, self.pitch])
        k = min(1.0, dt / tilt_tau)
        new_roll = self.roll + (roll_d - self.roll) * k
        new_pitch = self.pitch + (pitch_d - self.pitch) * k
        yaw_rate = self.cmd_yaw_rate if self.mode is FlightMode.GUIDED and \
            self.t - self.guided_t <= p.guided_timeout_s else 0.0
        yw = self.field.yaw
        if yw is not None and self.mode is FlightMode.AUTO and self._leg is not None and math.isfinite(self._leg[1]):
            slew = math.radians(yw.slew_deg_s)  # WP_YAW_BEHAVIOR 2: face the next waypoint (not in RTL)
            yaw_rate = float(np.clip(wrap_pi(self._leg[1] - self.yaw) / p.yaw_tau_s, -slew, slew))
        new_yaw = self.yaw + yaw_rate * dt
        self.rates = np.array([(new_roll - self.roll) / dt, (new_pitch - self.pitch) / dt, yaw_rate])
        self.roll, self.pitch, self.yaw = new_roll, new_pitch, new_yaw
        # acceleration the tilt produces, plus drag against the air
        thrust_dir = r_world_body(self.roll, self.pitch, self.yaw)[:, 2]
        thrust = G / max(math.cos(self.roll) * math.cos(self.pitch), 0.5)
        acc = -thrust * thrust_dir[:2]
        acc = acc - p.drag_per_s * (self.vel[:2] - self._air(dt))
        hr = self._rotor_height()
        ge = self.field.ground_effect
        if ge is not None and self.recirc is not None:  # downwash recirculating off the ground pushes sideways
            fade = max(0.0, 1.0 - hr / (ge.recirc_radii * ge.rotor_radius_m))
            acc = acc + ge.recirc_accel_m_s2 * fade * self.recirc.step(dt)
        self.vel[:2] += acc * dt
        # vertical: first-order tracking of the climb command, and the thrust gained in ground effect
        self.vel[2] += (cmd[2] - self.vel[2]) * min(1.0, dt / p.climb_tau_s)
        if ge is not None:
            self.vel[2] -= G * (ground_effect_gain(hr, ge.rotor_radius_m) - 1.0) * dt
        self.pos += self.vel * dt
        gh = self.ground_height(self.pos[0], self.pos[1]) + p.gear_height_m
        if -self.pos[2] <= gh:
            self.pos[2] = -gh
            if self.in_air and self.vel[2] > -0.05:
                self.in_air = False
                self.touchdown = self.truth()
                if self.field.gear is None:
                    self.vel[:] = 0.0
                else:  # the legs stop the descent; the vehicle keeps its horizontal speed
                    self.vel[2] = 0.0
        elif -self.pos[2] > gh + 0.05:
            self.in_air = True
            self.touchdown = None

    # ---- field effects ----------------------------------------------------------------------------------
    def _rotor_height(self) -> float:
        ge = self.field.ground_effect
        return self.height_above_ground() + (ge.rotor_above_camera_m if ge is not None else 0.0)

    def _air(self, dt: float) -> F64:
        """Air velocity (NE) at the vehicle; the field wind is advanced by dt at the vehicle's height."""
        if isinstance(self.wind, FieldWind):
            rel = float(np.hypot(*(self.vel[:2] - self.wind.velocity())))
            return self.wind.step(dt, max(self._rotor_height(), 0.05), rel)
        return self.wind.velocity(self.t)

    def _on_gear(self, dt: float) -> None:
        """Standing on the landing gear after a touchdown: the thrust winds down toward idle, the legs
        carry the rest of the weight, and Coulomb friction holds the vehicle against the wind's drag
        (or lets it slide). LAND disarms once the land detector has fired."""
        g = self.field.gear
        assert g is not None
        if self._ground_since is None:
            self._ground_since = self.t
        self.roll = self.pitch = 0.0
        self.rates[:] = 0.0
        self.vel[2] = 0.0
        f = g.idle_thrust + (1.0 - g.idle_thrust) * math.exp(-(self.t - self._ground_since) / g.spool_tau_s)
        normal = G * (1.0 - f)
        force = -self.p.drag_per_s * (self.vel[:2] - self._air(dt))
        v = self.vel[:2]
        speed = float(np.hypot(*v))
        if speed > 1e-6:
            new = v + (force - g.friction * normal * v / speed) * dt
            self.vel[:2] = new if float(new @ v) > 0.0 else 0.0
        else:
            fn = float(np.hypot(*force))
            self.vel[:2] = (force - g.friction * normal * force / fn) * dt if fn > g.friction * g.static_ratio * normal \
                else 0.0
        self.pos[:2] += self.vel[:2] * dt
        self.pos[2] = -(self.ground_height(self.pos[0], self.pos[1]) + self.p.gear_height_m)
        if self.mode is FlightMode.LAND and not self.reported_in_air():
            self._disarm()  # ArduCopter disarms after landing in LAND


def ground_effect_gain(rotor_height_m: float, radius_m: float) -> float:
    """Cheeseman–Bennett thrust ratio T_IGE / T_OGE = 1 / (1 - (R / 4z)^2) at rotor height z (held at
    its z = R / 2 value below that, where the formula stops applying)."""
    z = max(rotor_height_m, radius_m / 2.0)
    return 1.0 / (1.0 - (radius_m / (4.0 * z)) ** 2)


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
