"""The landing state machine (docs/design.md, "The landing"): pure, clocked by the inputs' timestamps.

`LandingMachine.step(inputs) -> Outputs` is the whole interface: no awaits, no I/O, no wall clock.
Each state has one handler that looks at the inputs and returns an event (or none); the table
TRANSITIONS maps (state, event) to the next state and the action the app must carry out; one method,
`_switch`, changes state, stamps the entry time and emits the transition and its GCS message.
"""

from __future__ import annotations

import math
import os
from collections import deque

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.errors import UnhandledEvent
from companion.geometry import vertical_height, wrap_pi
from companion.landing.control import PositionController, height_hold
from companion.landing.estimator import BiasEstimator, GateResult, Judgement
from companion.landing.keyframes import keyframe_order
from companion.landing.sighting import RATE_MAX_M_S
from companion.landing.steps import Inputs, Outputs, Setpoint, Transition, VisionRequest
from companion.landing.table import (
    _TABLE,
    ACTIVE,
    FAULTS,
    LOCATING,
    RTL_MODES,
    STEERED,
    TRANSITIONS,
    Action,
    Command,
    Event,
    LandingState,
    Row,
    S,
    table_markdown,
)
from companion.landing.touchdown import Touchdown
from companion.teach.model import KeyframeInfo, TeachSummary
from companion.types import FlightMode, LandingTarget, Severity

F64 = NDArray[np.float64]

#: the landing's vocabulary, importable from here as before the table and the step types had modules of their own
__all__ = ["ACTIVE", "FAULTS", "LOCATING", "RTL_MODES", "STEERED", "TRANSITIONS", "Action", "Command", "Event",
           "Inputs", "LandingMachine", "LandingState", "Outputs", "Row", "S", "Setpoint", "Transition",
           "VisionRequest", "keyframe_order", "table_markdown"]

#: the autopilot has this long to show GUIDED after the take-over request before CONTROL_REFUSED (s)
CONTROL_CONFIRM_S = 3.0
#: the landing starts from RTL at most this far above the landing-start height (m)
LANDING_START_BAND_M = 1.5
#: ... and when the vehicle moves slower than this horizontally (m/s)
LANDING_START_SPEED_M_S = 0.5
#: until a second fix confirms the first (or before any), the fix timeout is longer by this much: the first
#: match is the hardest (highest, the GPS offset still unknown), and a weak first fix that the next ones
#: outvote (companion.landing.estimator) needs their number to arrive (s)
FIRST_FIX_GRACE_S = 5.0
#: environment variable that makes every machine strict (set by the test suite)
STRICT_ENV = "COMPANION_STRICT_TABLE"


class LandingMachine(Touchdown):
    """Pure precision-landing logic. Feed it `Inputs`; carry out what `Outputs` says."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        #: an event the table has no row for raises UnhandledEvent (the tests); in flight it is reported
        self.strict = os.environ.get(STRICT_ENV) == "1"
        self.state = S.IDLE
        self.entered_at = 0.0
        self.teach: TeachSummary | None = None
        self.bias = BiasEstimator(gate_sigma=cfg.safety.gate_sigma, gate_min_m=cfg.safety.gate_min_m,
                                  reject_limit=cfg.safety.gate_reject_limit,
                                  drift_m_per_sqrt_s=cfg.safety.ekf_drift_m_per_sqrt_s,
                                  filtered=cfg.safety.fix_filter == "kalman",
                                  rate_window_s=cfg.control.ekf_velocity_window_s,
                                  rate_max_m_s=RATE_MAX_M_S)
        self.pc = PositionController(cfg.control)
        self.history: list[Transition] = []
        self._reset_landing()
        self._now = 0.0
        self._height: float | None = None
        self._final_t: float | None = None  # last final-descent step, its wait at the gate so far (gusts)
        self._gate_wait_s = 0.0
        self._dropping = False  # the touchdown gate opened: going down to the ground
        self._contact_since: float | None = None  # the app's own touchdown evidence holds since
        self._ekf_ne: F64 | None = None
        self._ekf_prev: tuple[float, F64, F64] | None = None  # last EKF position: time, NE, velocity NE
        self._ekf_track: deque[tuple[float, F64, F64]] = deque()  # the EKF's recent positions (velocity error)
        self._mode: FlightMode | None = None  # the newest telemetry's mode

    def _reset_landing(self) -> None:
        self.takeover_at: float | None = None
        self.takeover_mode: FlightMode | None = None  # the autopilot's mode when the take-over was asked for
        self.guided_seen = False
        self.bad_frames = 0
        self.aligned_frames = 0
        self.recovery_attempts = 0
        self.stale_since: float | None = None
        self.rtl_armed = False
        self.last_gate: GateResult | None = None
        self.last_vision_kf = -1
        self._target_kf: KeyframeInfo | None = None  # the keyframe of the newest accepted fix
        self.last_consensus = 0.0
        self.fresh_fix = False
        self.kf_misses: dict[int, int] = {}  # keyframe index -> frames in a row it was tried and failed
        self._asked: tuple[int, ...] = ()  # keyframe indices of the newest vision request, in order
        self.pc.reset()

    # ---- configuration inputs -------------------------------------------------------------------
    def set_teach(self, teach: TeachSummary | None) -> None:
        """Attach the completed teach pass (None: no precision landing possible)."""
        self.teach = teach if teach is not None and teach.keyframes else None

    # ---- the step ---------------------------------------------------------------------------------
    def step(self, inp: Inputs) -> Outputs:
        self._now = inp.now
        v = inp.vehicle
        out = Outputs(state=self.state)
        if v is not None:
            self._mode = v.mode
            self._ekf_jump(v, out)
            self._ekf_ne = np.array([v.position.north, v.position.east])
            if inp.height_m is not None:
                self._height = inp.height_m
            elif inp.range is not None and inp.range.usable:
                self._height = vertical_height(inp.range.metres, v.attitude.roll, v.attitude.pitch)
        self.fresh_fix = False
        if inp.vision is not None:
            self._fold_vision(inp, out)
        event, detail = self._faults(inp) if self.state in ACTIVE else (None, "")
        if event is None:
            event, detail = _HANDLERS[self.state](self, inp, out)
        if event is not None:
            self._switch(event, detail, inp.now, out)
        out.state = self.state
        if self.state not in ACTIVE:
            out.setpoint = None
        elif out.setpoint is not None:
            out.setpoint = self._with_heading(inp, out.setpoint)
        pos = self.position_estimate()
        tgt = self.target()
        out.info.update({
            "state": self.state.value, "height_m": self._height,
            "error_m": None if pos is None else float(np.hypot(*(tgt - pos))),
            "rel_ne": None if pos is None else [round(float(x), 4) for x in pos - tgt],
            "judgement": self.bias.judgement(inp.now, self.cfg.safety.recently_lost_s,
                                             self.cfg.safety.fix_timeout_s).value,
            "consensus": self.last_consensus, "keyframe": self.last_vision_kf,
        })
        if self.state in ACTIVE and (stale := self._stale(inp)):
            out.info["stale"] = stale  # the stream a hold setpoint waits for
        return out

    def _switch(self, event: Event, detail: str, now: float, out: Outputs) -> None:
        row = _TABLE.get((self.state, event))
        if row is None:
            text = f"{self.state.value} has no transition on {event.name}"
            if self.strict:
                raise UnhandledEvent(text)
            out.info["unhandled"] = text  # flown on: the state keeps doing what it did
            return
        tr = Transition(now, self.state, row.next, event, row.action, detail)
        self.state, self.entered_at = row.next, now
        if row.next is S.FINAL_DESCENT:
            self._final_t, self._gate_wait_s, self._dropping = None, 0.0, False
            self._contact_since = None
        self.history.append(tr)
        out.transition = tr
        sev = Severity.WARNING if row.next is S.FALLBACK else Severity.INFO
        text = f"PL {row.next.value}: {event.value}" + (f" ({detail})" if detail else "")
        out.messages.append((sev, text))
        if row.action is Action.TAKE_CONTROL:
            self.takeover_at = now
            self.takeover_mode = self._mode
        if row.next is S.RECOVERY_CLIMB:
            self.recovery_attempts += 1
        if row.next in (S.DESCEND_MATCH, S.HOLD_1M):
            self.bad_frames = 0
            self.aligned_frames = 0
        if row.next is S.IDLE:
            self._reset_landing()
        if row.next is S.ASCEND_RECORD:
            self.teach = None

    # ---- perception -------------------------------------------------------------------------------
    # ---- faults (any active state) -----------------------------------------------------------------
    def _faults(self, inp: Inputs) -> tuple[Event | None, str]:
        sf = self.cfg.safety
        v, now = inp.vehicle, inp.now
        if inp.command is Command.ABORT:
            return Event.ABORT_COMMAND, ""
        if v is not None:  # before pipeline faults: a setpoint refused because the pilot took over is his
            if v.mode is FlightMode.GUIDED:
                self.guided_seen = True
            elif self.guided_seen or (self.takeover_mode is not None and
                                      v.mode not in (self.takeover_mode, FlightMode.UNKNOWN)):
                # a mode other than GUIDED and other than the one the take-over began in is someone else's
                return Event.PILOT_OVERRIDE, v.mode.value
            elif self.takeover_at is not None and now - self.takeover_at > CONTROL_CONFIRM_S:
                return Event.CONTROL_REFUSED, v.mode.value
            if not v.armed:
                return Event.PILOT_OVERRIDE, "disarmed"
        if inp.fault:
            return Event.PIPELINE_ERROR, inp.fault
        if self.takeover_at is not None and now - self.takeover_at > sf.landing_timeout_s:
            return Event.LANDING_TIMEOUT, f"{now - self.takeover_at:.0f} s"
        stale = self._stale(inp)
        if stale:
            if self.stale_since is None:
                self.stale_since = now
            if now - self.stale_since > sf.stale_fallback_s:
                return Event.STALE_SENSOR, stale
        else:
            self.stale_since = None
        if self.state not in (S.FINAL_DESCENT, S.RECOVERY_CLIMB):
            ref = self.bias.t_fix if self.bias.t_fix is not None and self.takeover_at is not None and \
                self.bias.t_fix >= self.takeover_at else self.takeover_at
            if ref is not None and now - ref > sf.fix_timeout_s + (FIRST_FIX_GRACE_S if self.bias.support <= 1 else 0.0):
                return Event.FIX_TIMEOUT, f"{now - ref:.1f} s"
        if self.teach is not None and self._ekf_ne is not None:
            d = min(float(np.hypot(k.north - self._ekf_ne[0], k.east - self._ekf_ne[1]))
                    for k in self.teach.keyframes)
            if d > sf.geofence_radius_m:
                return Event.GEOFENCE, f"{d:.1f} m"
        return None, ""

    def _stale(self, inp: Inputs) -> str:
        sf, now = self.cfg.safety, inp.now
        v = inp.vehicle
        if v is None or now - v.t > sf.telemetry_timeout_s:
            return "telemetry"
        # each stream on its own clock: HEARTBEATs alone renew v.t
        if now - v.position.t > sf.position_timeout_s:
            return "position"
        if now - v.velocity.t > sf.velocity_timeout_s:
            return "velocity"
        if now - v.attitude.t > sf.attitude_timeout_s:
            return "attitude"
        if inp.range is None or now - inp.range.t > sf.rangefinder_timeout_s:
            return "rangefinder"  # silent
        if not inp.range.usable and not self._near_ground(inp) and not self._beyond_reach(inp.range):
            return "rangefinder"  # no return where it should see the ground (below its minimum at touchdown is fine)
        if self.state is not S.FINAL_DESCENT and (inp.frame_t is None or now - inp.frame_t > sf.camera_timeout_s):
            return "camera"
        return ""

    # ---- per-state handlers -------------------------------------------------------------------------
    def _hold_setpoint(self) -> Setpoint:
        return Setpoint(0.0, 0.0, 0.0)

    def _guide(self, inp: Inputs, down: float) -> Setpoint:
        """PI on the visual position estimate; hover if it is unknown or the data is stale."""
        pos = self.position_estimate()
        if pos is None or self._height is None or self._stale(inp):
            return self._hold_setpoint()
        v = self.pc.update(inp.now, self.target() - pos, self._height, self._velocity(inp),
                           self.ekf_velocity_error(inp.now))
        return Setpoint(float(v[0]), float(v[1]), down)

    def _idle(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        v = inp.vehicle
        if v is None or not v.armed:
            return None, ""
        if v.in_air:  # a restart in flight: never teach from the air
            return Event.RESUMED, "no usable teach" if self.teach is None else f"{len(self.teach.keyframes)} keyframes"
        return Event.ARMED, ""  # armed on the ground: every flight teaches its own takeoff

    def _ascend(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        v = inp.vehicle
        if v is not None and not v.armed:
            return Event.DISARMED, ""
        if inp.teach_done:
            n = 0 if self.teach is None else len(self.teach.keyframes)
            if self.teach is not None and self.teach.learnability < self.cfg.teach.learnability_min:
                out.messages.append((Severity.WARNING,
                                     f"PL home hard to learn (score {self.teach.learnability:.2f}): "
                                     "precision landing may fail"))
            return Event.TEACH_DONE, f"{n} keyframes"
        return None, ""

    def _passive(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        v = inp.vehicle
        if v is None:
            return None, ""
        if not v.armed:
            return Event.DISARMED, ""
        rtl = v.mode in RTL_MODES or v.mission_item_is_rtl
        if rtl and not self.rtl_armed and self.teach is None:
            self.rtl_armed = True
            out.messages.append((Severity.WARNING, "PL no usable teach: the autopilot will land by itself"))
        elif rtl and not self.rtl_armed:
            self.rtl_armed = True
            out.messages.append((Severity.INFO, "PL armed: waiting for RTL to reach home"))
        home = v.home
        hn, he = (home.north, home.east) if home is not None else (0.0, 0.0)
        near = math.hypot(v.position.north - hn, v.position.east - he) < self.cfg.safety.takeover_radius_m
        if self.cfg.landing.mode == "landing_target":
            return self._passive_target(inp, out, rtl or v.mode is FlightMode.LAND, near)
        if inp.command in (Command.START, Command.RESUME):
            resumed = inp.command is Command.RESUME and v.mode is FlightMode.GUIDED
            if near and self.teach is not None and (rtl or resumed):
                return Event.START_COMMAND, "resumed" if resumed else ""
            out.messages.append((Severity.WARNING, "PL start refused: " + (
                "no usable teach" if self.teach is None else "not returning (RTL)" if not rtl else "not near home")))
        if self.rtl_armed and rtl and near and self._height is not None:
            h_ok = self._height <= self.cfg.control.landing_start_height_m + LANDING_START_BAND_M
            slow = math.hypot(v.velocity.north, v.velocity.east) < LANDING_START_SPEED_M_S
            if h_ok and slow and v.in_air:
                if self.teach is None:
                    return Event.NO_TEACH_AT_HOME, ""
                return Event.RTL_NEAR_HOME, f"{math.hypot(v.position.north - hn, v.position.east - he):.1f} m"
        return None, ""

    def _passive_target(self, inp: Inputs, out: Outputs, returning: bool, near: bool) -> tuple[Event | None, str]:
        """landing_target mode: the autopilot lands; the companion starts streaming when it returns."""
        v = inp.vehicle
        assert v is not None
        if inp.command is Command.START:
            out.messages.append((Severity.WARNING, "PL start refused: landing_target mode, the autopilot lands"))
        h = self._height
        if returning and near and v.in_air and self.teach is not None and h is not None and \
                h <= self.cfg.landing.target_max_height_m:
            return Event.TARGET_START, f"{h:.1f} m"
        return None, ""

    def _target(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        """The autopilot flies; each accepted fix becomes one LANDING_TARGET (none without a fix)."""
        v = inp.vehicle
        if v is None:
            return None, ""
        if not v.in_air:  # first: LAND disarms in the same moment it lands
            return Event.TOUCHDOWN, ""
        if not v.armed:
            return Event.DISARMED, ""
        if not (v.mode in RTL_MODES or v.mode is FlightMode.LAND or v.mission_item_is_rtl):
            return Event.TARGET_LEFT, v.mode.value
        pos = self.position_estimate()
        if self.fresh_fix_now() and pos is not None and self._height is not None and inp.vision is not None:
            off = self.target() - pos
            att = v.attitude
            # the absolute position (PX4) in the EKF's frame as it is now: the estimate `pos` is now's EKF
            # position less the bias, so the target is that EKF position plus the offset (the EKF's position
            # at the frame's time would add the vehicle's movement since then)
            out.target = LandingTarget(inp.vision.t, float(off[0]), float(off[1]), self._height,
                                       v.position.north + float(off[0]), v.position.east + float(off[1]),
                                       v.position.down + self._height, att.roll, att.pitch, att.yaw)
        return None, ""

    def _return(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        if self.fresh_fix_now():
            return Event.FIX_ACQUIRED, f"kf {self.last_vision_kf}"
        assert self.teach is not None
        top = self.teach.keyframes[-1]
        c = self.cfg.control
        if self._ekf_ne is None or self._height is None or self._stale(inp):
            out.setpoint = self._hold_setpoint()
            return None, ""
        err = np.array([top.north, top.east]) - self._ekf_ne
        d = float(np.hypot(*err))
        vel = err * min(1.0, c.return_speed_m_s / max(d, 1e-6)) if d > c.return_arrive_m else err * c.kp
        down = height_hold(c.landing_start_height_m, self._height, c.height_kp, c.descent_speed_m_s)
        out.setpoint = Setpoint(float(vel[0]), float(vel[1]), down)
        return None, ""

    def fresh_fix_now(self) -> bool:
        """True when this step's frame gave a fix that passed the innovation gate."""
        return self.fresh_fix

    def _lost(self) -> tuple[Event | None, str]:
        """View lost: N frames in a row without consensus AND no accepted fix for recently_lost_s.
        Brief dropouts on hard ground while the estimate is fresh do not make the vehicle climb."""
        sf = self.cfg.safety
        fresh = sf.recovery_hold_fresh and \
            self.bias.judgement(self._now, sf.recently_lost_s, sf.fix_timeout_s) is Judgement.FOUND
        if self.bad_frames >= sf.recovery_frames and not fresh:
            if self.recovery_attempts < self.cfg.safety.recovery_max_attempts:
                return Event.CONSENSUS_LOST, f"{self.bad_frames} frames"
            return Event.RECOVERY_EXHAUSTED, f"{self.recovery_attempts} attempts used"
        return None, ""

    def _descend(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        c = self.cfg.control
        ev = self._lost()
        if ev[0] is not None:
            return ev
        if self._height is not None and self._height <= c.hold_height_m + 0.02:
            return Event.HOLD_HEIGHT_REACHED, f"{self._height:.2f} m"
        pos = self.position_estimate()
        down = 0.0
        if pos is not None and self._height is not None:
            err = float(np.hypot(*(self.target() - pos)))
            judged = self.bias.judgement(inp.now, self.cfg.safety.recently_lost_s, self.cfg.safety.fix_timeout_s)
            if judged is Judgement.FOUND and err < c.descent_cone * self._height + c.descent_cone_min_m:
                down = c.descent_speed_m_s
        out.setpoint = self._guide(inp, down)
        return None, ""

    def _recovery(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        sf = self.cfg.safety
        if self.fresh_fix_now():
            return Event.FIX_REGAINED, f"kf {self.last_vision_kf}"
        if self._height is not None and self._height >= sf.recovery_ceiling_m:
            return Event.RECOVERY_EXHAUSTED, f"ceiling {sf.recovery_ceiling_m:.0f} m"
        if inp.now - self.entered_at > sf.recovery_timeout_s:
            return Event.RECOVERY_EXHAUSTED, f"{sf.recovery_timeout_s:.0f} s"
        sp = self._guide(inp, -sf.recovery_climb_m_s)
        out.setpoint = sp if not self._stale(inp) else self._hold_setpoint()
        return None, ""

    def _hold(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        c = self.cfg.control
        ev = self._lost()
        if ev[0] is not None:
            return ev
        pos = self.position_estimate()
        if self.fresh_fix_now() and pos is not None:
            err = float(np.hypot(*(self.target() - pos)))
            # in gusts perfect alignment may never last N frames: the threshold relaxes with time, bounded
            relax = 1.0 + max(0.0, inp.now - self.entered_at) / c.align_relax_s
            thr = min(c.align_threshold_m * relax, max(c.align_threshold_max_m, c.align_threshold_m))
            self.aligned_frames = self.aligned_frames + 1 if err < thr else 0
        if self.aligned_frames >= c.align_frames:
            return Event.ALIGNED, f"{self.aligned_frames} frames"
        down = 0.0 if self._height is None else height_hold(c.hold_height_m, self._height, c.height_kp,
                                                             c.descent_speed_m_s)
        out.setpoint = self._guide(inp, down)
        return None, ""

    def _with_heading(self, inp: Inputs, sp: Setpoint) -> Setpoint:
        """The setpoint with a yaw rate that turns the vehicle to its keyframes' heading (control.yaw_kp):
        the keyframe being matched, else the lowest one. Not on the ground's last centimetres (a turn
        there scrubs the legs and delays the land detector) and not without an attitude."""
        c = self.cfg.control
        v = inp.vehicle
        if c.yaw_kp <= 0.0 or v is None or self.teach is None or not self.teach.keyframes or self._near_ground(inp) \
                or self.state not in STEERED or not math.isfinite(v.attitude.yaw):
            return sp
        kfs = self.teach.keyframes
        kf = next((k for k in kfs if k.index == self.last_vision_kf), kfs[0])
        limit = math.radians(c.yaw_rate_max_dps)
        rate = float(np.clip(c.yaw_kp * wrap_pi(kf.yaw - v.attitude.yaw), -limit, limit))
        return Setpoint(sp.north, sp.east, sp.down, rate)

    def _terminal(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        v = inp.vehicle
        if v is not None and not v.armed:
            return Event.DISARMED, ""
        return None, ""


_HANDLERS = {
    S.IDLE: LandingMachine._idle,
    S.ASCEND_RECORD: LandingMachine._ascend,
    S.PASSIVE: LandingMachine._passive,
    S.RETURN: LandingMachine._return,
    S.DESCEND_MATCH: LandingMachine._descend,
    S.RECOVERY_CLIMB: LandingMachine._recovery,
    S.HOLD_1M: LandingMachine._hold,
    S.FINAL_DESCENT: LandingMachine._final,
    S.LANDED: LandingMachine._terminal,
    S.FALLBACK: LandingMachine._terminal,
    S.TARGET: LandingMachine._target,
}
