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

from companion.errors import VehicleError
from companion.sim.autopilot import (
    F64,
    EkfErrors,
    GuidedVelocityControl,
    MissionItem,
    Truth,
    VehicleParams,
)
from companion.sim.field import FieldProfile, GaussMarkov, StreamClock, effect_rng
from companion.sim.modes import mode_command
from companion.sim.physics import attitude_step, ground_effect_gain, on_gear, translate  # noqa: F401 (re-exported)
from companion.sim.wind import FieldWind, GpsDrift, Wind
from companion.types import Attitude, FlightMode, LandingTarget, Ned, Severity, VehicleState

#: a land detector that missed the touchdown still fires this long after it in LAND (throttle at minimum)
LAND_DETECT_S = 2.0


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
        self._field_processes(seed)
        #: the truth and the estimates at each physics step, newest last (for streams sampled in the past)
        self.history: deque[F64] = deque(maxlen=400)
        #: called when a setpoint is sent: how long the companion computed before sending it (s)
        self.compute_delay: Callable[[], float] | None = None
        self._leg: tuple[int, float] | None = None  # mission item and the bearing of its leg (AUTO yaw)
        self._last_arrival = -math.inf
        self.rng = np.random.default_rng(seed + 104729)
        self.ground_height = ground_height or (lambda n, e: 0.0)
        self._flight_state(start_ne, start_yaw_deg)
        self._was_armed = False
        self.log = SimLog()
        self.link_up = True
        self._faults_and_links()

    def _field_processes(self, seed: int) -> None:
        """The field profile's processes, each with its own seeded generator: EKF errors, stream clocks,
        the ground effect's recirculation."""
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

    def _flight_state(self, start_ne: tuple[float, float], start_yaw_deg: float) -> None:
        """Standing disarmed in LOITER at `start_ne` on the ground, no mission."""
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

    def _faults_and_links(self) -> None:
        """Fault switches (off), the setpoint path and the counters the harness reads."""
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
    def _mode_command(self) -> F64:
        return mode_command(self)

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
        """One physics step: setpoints that arrived, the mode's command, then the ground or the air."""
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
        if not self.in_air and cmd[2] >= -0.05:
            self._on_ground(dt)
            return
        self._ground_since = None
        attitude_step(self, cmd, dt)
        translate(self, cmd, dt)

    def _on_ground(self, dt: float) -> None:
        """On the ground with no climb commanded: standing on the gear (field) or at rest."""
        if self.field.gear is not None and self.touchdown is not None:
            on_gear(self, dt)
            return
        self.vel[:] = 0.0
        self.roll = self.pitch = 0.0
        self.rates[:] = 0.0
        if self._ground_since is None:
            self._ground_since = self.t
        if self.mode is FlightMode.LAND and not self.reported_in_air():
            self._disarm()  # ArduCopter disarms after landing in LAND
