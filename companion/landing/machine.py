"""The landing state machine (docs/design.md, "The landing"): pure, clocked by the inputs' timestamps.

`LandingMachine.step(inputs) -> Outputs` is the whole interface: no awaits, no I/O, no wall clock.
Each state has one handler that looks at the inputs and returns an event (or none); the table
TRANSITIONS maps (state, event) to the next state and the action the app must carry out; one method,
`_switch`, changes state, stamps the entry time and emits the transition and its GCS message.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.geometry import rot_2d, vertical_height, wrap_pi
from companion.landing.control import PositionController, height_hold
from companion.landing.estimator import BiasEstimator, GateResult, Judgement
from companion.landing.keyframes import coverage_score, keyframe_order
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
from companion.teach.model import KeyframeInfo, TeachSummary
from companion.types import Fix, FlightMode, LandingTarget, NoFix, Range, Severity, VehicleState

F64 = NDArray[np.float64]

#: the landing's vocabulary, importable from here as before the table and the step types had modules of their own
__all__ = ["ACTIVE", "FAULTS", "LOCATING", "RTL_MODES", "STEERED", "TRANSITIONS", "Action", "Command", "Event",
           "Inputs", "LandingMachine", "LandingState", "Outputs", "Row", "S", "Setpoint", "Transition",
           "VisionRequest", "keyframe_order", "table_markdown"]

#: the final descent counts as at the touchdown gate height within this margin above it (m)
GATE_BAND_M = 0.05
#: the vehicle counts as standing when its height is within this of the takeoff keyframe's height (m)
GROUND_CONTACT_MARGIN_M = 0.08
#: ... and its EKF vertical speed is below this (m/s)
GROUND_CONTACT_SPEED_M_S = 0.15
#: the autopilot has this long to show GUIDED after the take-over request before CONTROL_REFUSED (s)
CONTROL_CONFIRM_S = 3.0
#: the landing starts from RTL at most this far above the landing-start height (m)
LANDING_START_BAND_M = 1.5
#: ... and when the vehicle moves slower than this horizontally (m/s)
LANDING_START_SPEED_M_S = 0.5
#: before the first fix of a landing, the fix timeout is longer by this much (the first match is the
#: hardest: highest, with the GPS offset still unknown) (s)
FIRST_FIX_GRACE_S = 5.0
#: within this fraction of its maximum a rangefinder may lose the ground (long range, dark or wet ground)
RANGE_REACH_FRACTION = 0.9
#: height gain of the approach to the touchdown gate height (1/s): it tapers the descent so that the
#: vehicle's vertical lag does not carry it through the gate into the blind zone below
GATE_APPROACH_KP = 2.0


class LandingMachine:
    """Pure precision-landing logic. Feed it `Inputs`; carry out what `Outputs` says."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.state = S.IDLE
        self.entered_at = 0.0
        self.teach: TeachSummary | None = None
        self.bias = BiasEstimator(gate_sigma=cfg.safety.gate_sigma, gate_min_m=cfg.safety.gate_min_m,
                                  reject_limit=cfg.safety.gate_reject_limit,
                                  filtered=cfg.safety.fix_filter == "kalman")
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
        self.pc.reset()

    # ---- configuration inputs -------------------------------------------------------------------
    def set_teach(self, teach: TeachSummary | None) -> None:
        """Attach the completed teach pass (None: no precision landing possible)."""
        self.teach = teach if teach is not None and teach.keyframes else None

    # ---- queries --------------------------------------------------------------------------------
    def target(self) -> F64:
        """Where the landing steers (relative to the anchor): the takeoff point, or with control.target =
        keyframe the nadir point of the keyframe the last accepted fix matched (the takeoff point before)."""
        t = self.teach
        if t is None:
            return np.zeros(2)
        kf = self._target_kf
        if self.cfg.control.target == "keyframe" and kf is not None:
            return np.array([kf.anchor_n, kf.anchor_e])
        return np.array([t.target_n, t.target_e])

    def position_estimate(self) -> F64 | None:
        """Estimated position relative to the anchor (NED, m), or None before a fix."""
        return None if self._ekf_ne is None else self.bias.position(self._ekf_ne)

    def vision_request(self) -> VisionRequest | None:
        """Keyframes to match the next frame against, or None when no vision is needed."""
        if self.teach is None or self.state not in LOCATING or self._height is None:
            return None
        h = self._height
        if self.state is S.FINAL_DESCENT and (not self.cfg.control.visual_below_hold
                                              or h < self.cfg.control.final_visual_min_m):
            return None
        kfs = self.teach.keyframes
        pos = self.position_estimate()
        order = keyframe_order(kfs, h, pos if pos is not None else self.target(), self.teach.below(h)) \
            if self.cfg.vision.keyframe_choice == "overlap" else [self.teach.below(h)]
        fresh = self.bias.judgement(self._now, self.cfg.safety.recently_lost_s, self.cfg.safety.fix_timeout_s)
        preds: list[tuple[float, float] | None] = []
        for j in order:
            if pos is None or fresh is not Judgement.FOUND:
                preds.append(None)
                continue
            kf = kfs[j]
            rel = rot_2d(-kf.yaw) @ (pos - np.array([kf.anchor_n, kf.anchor_e]))
            preds.append((float(rel[0]), float(rel[1])))
        return VisionRequest(tuple(order), tuple(preds))

    # ---- the step ---------------------------------------------------------------------------------
    def _ekf_jump(self, v: VehicleState, out: Outputs) -> None:
        """A jump of the EKF position that its velocity does not explain (a GPS glitch, an EKF reset, a
        switch of GPS) is not a movement of the vehicle: the bias takes it, the estimate stays put."""
        ne = np.array([v.position.north, v.position.east])
        vel = np.array([v.velocity.north, v.velocity.east])
        prev, self._ekf_prev = self._ekf_prev, (v.position.t, ne, vel)
        if prev is None:
            return
        t0, p0, v0 = prev
        dt = v.position.t - t0
        if not 0.0 < dt <= 1.0:
            return
        jump = ne - (p0 + 0.5 * (v0 + vel) * dt)
        size = float(np.hypot(*jump))
        if 0.0 < self.cfg.safety.ekf_jump_m < size:
            self.bias.shift(jump)
            out.messages.append((Severity.WARNING, f"PL EKF position jumped {size:.1f} m: estimate held"))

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
            return  # not an event this state reacts to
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
    def _fold_vision(self, inp: Inputs, out: Outputs) -> None:
        res = inp.vision
        self.fresh_fix = False
        if res is None or self.teach is None:
            return
        self.last_vision_kf = res.keyframe
        if isinstance(res, NoFix):
            self.bad_frames += 1
            self.last_consensus = res.consensus
            return
        self.bad_frames = 0
        self.last_consensus = res.consensus
        kf = next((k for k in self.teach.keyframes if k.index == res.keyframe), None)
        ekf = inp.vision_ekf_ne if inp.vision_ekf_ne is not None else (
            None if self._ekf_ne is None else (float(self._ekf_ne[0]), float(self._ekf_ne[1])))
        if kf is None or ekf is None:
            return
        rel = rot_2d(kf.yaw) @ np.array([res.dx, res.dy])
        visual = np.array([kf.anchor_n, kf.anchor_e]) + rel
        cov = np.asarray(res.cov, dtype=float)
        var = float(np.trace(cov[:2, :2]) / 2.0) if cov.shape[0] >= 2 and np.all(np.isfinite(cov)) else 1.0
        floor = (0.005 + 0.004 * max(res.height_m, 0.0)) ** 2
        self.last_gate = self.bias.update(res.t, np.array(ekf), visual, max(var, floor), res.consensus)
        self.fresh_fix = self.last_gate.accepted
        self._descent_keyframe(res, kf, visual, out)
        if self.fresh_fix:
            self._target_kf = kf
        out.info["innovation_m"] = self.last_gate.innovation_m
        out.info["fix_rel_ne"] = [round(float(x), 4) for x in visual - self.target()]
        out.info["gated_out"] = "no" if self.last_gate.accepted else "yes"

    def _descent_keyframe(self, res: Fix, parent: KeyframeInfo, visual: F64, out: Outputs) -> None:
        """Ask the app to keep this frame as a landing keyframe (teach.descent_keyframes): descending, on a
        strong accepted fix, at least descent_keyframe_min_m up, well below the last one, and where no
        teach keyframe covers the spot. Its heading is the parent's plus the fix's measured turn."""
        tc, t = self.cfg.teach, self.teach
        if not tc.descent_keyframes or t is None or self.state is not S.DESCEND_MATCH or not self.fresh_fix:
            return
        h = res.height_m
        if not tc.descent_keyframe_min_m <= h <= t.keyframes[-1].height_m or res.consensus < tc.descent_keyframe_consensus:
            return
        landing = [k.height_m for k in t.keyframes if k.landing]
        if landing and h > tc.descent_keyframe_ratio * min(landing):
            return
        if max((coverage_score(k, h, visual) for k in t.keyframes if not k.landing), default=0.0) \
                >= tc.descent_keyframe_coverage:
            return
        out.descent_keyframe = (float(visual[0]), float(visual[1]), wrap_pi(parent.yaw + res.dyaw))

    def add_keyframe(self, info: KeyframeInfo) -> None:
        """A landing keyframe the app has described: matched from the next frame on (the anchor stays first)."""
        t = self.teach
        if t is None:
            return
        first = t.keyframes[0].index
        kfs = sorted((*t.keyframes, info), key=lambda k: (k.index != first, k.height_m))
        self.teach = dataclasses.replace(t, keyframes=tuple(kfs))

    def next_keyframe_index(self) -> int:
        """An index no keyframe of the teach has."""
        return 1 + max((k.index for k in self.teach.keyframes), default=-1) if self.teach else 0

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
            if ref is not None and now - ref > sf.fix_timeout_s + (FIRST_FIX_GRACE_S if self.bias.t_fix is None else 0.0):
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
        v = self.pc.update(inp.now, self.target() - pos, self._height, self._velocity(inp))
        return Setpoint(float(v[0]), float(v[1]), down)

    @staticmethod
    def _velocity(inp: Inputs) -> F64 | None:
        v = inp.vehicle
        return None if v is None else np.array([v.velocity.north, v.velocity.east])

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
            ekf = inp.vision_ekf_ne if inp.vision_ekf_ne is not None else (v.position.north, v.position.east)
            off = self.target() - pos
            att = v.attitude
            out.target = LandingTarget(inp.vision.t, float(off[0]), float(off[1]), self._height,
                                       ekf[0] + float(off[0]), ekf[1] + float(off[1]), v.position.down + self._height,
                                       att.roll, att.pitch, att.yaw)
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

    def _final(self, inp: Inputs, out: Outputs) -> tuple[Event | None, str]:
        v = inp.vehicle
        if v is not None and not v.in_air:
            return Event.TOUCHDOWN, ""
        if self._on_ground(inp):
            if self._contact_since is None:
                self._contact_since = inp.now
            elif inp.now - self._contact_since >= self.cfg.safety.ground_contact_s:
                return Event.GROUND_CONTACT, f"{inp.now - self._contact_since:.1f} s"
        else:
            self._contact_since = None
        c = self.cfg.control
        pos = self.position_estimate()
        if pos is None or self._ekf_ne is None:
            out.setpoint = Setpoint(0.0, 0.0, c.final_descent_speed_m_s)
            return None, ""
        h = self._height if self._height is not None else 0.0
        down = c.touchdown_speed_m_s if self._dropping else c.final_descent_speed_m_s
        if self._near_ground(inp):
            # The last centimetres straight down: a horizontal command into the ground (integral and
            # disturbance terms grow while the vehicle cannot move) keeps ArduCopter's land detector
            # from ever seeing the touchdown, and the vehicle would sit armed with its motors running.
            self.pc.reset()
            out.setpoint = Setpoint(0.0, 0.0, down)
            return None, ""
        if c.final_descent_hold == "none":
            out.setpoint = Setpoint(0.0, 0.0, down)  # straight down on the autopilot's velocity loop
            return None, ""
        err = self.target() - pos
        vel = self.pc.update(inp.now, err, max(h, 0.0), self._velocity(inp))
        dt = 0.0 if self._final_t is None else max(0.0, inp.now - self._final_t)
        self._final_t = inp.now
        gate_h = c.touchdown_gate_height_m
        if gate_h > 0.0 and not self._dropping:
            down = height_hold(gate_h, h, GATE_APPROACH_KP, c.final_descent_speed_m_s)
            if h <= gate_h + GATE_BAND_M:
                opened, why = self._touchdown_gate(inp, err, h)
                if opened:
                    self._dropping, down = True, c.touchdown_speed_m_s
                    out.messages.append((Severity.INFO, f"PL touchdown: {why}"))
                else:
                    self._gate_wait_s += dt  # wait at the gate height for a lull, still under visual control
        out.setpoint = Setpoint(float(vel[0]), float(vel[1]), down)
        return None, ""

    def _touchdown_gate(self, inp: Inputs, err: F64, h: float) -> tuple[bool, str]:
        """Open the gate when the vehicle is on the spot and will still be there at touchdown: the error,
        and the error predicted from the velocity over the drop (plus the autopilot's response delay),
        both below touchdown_gate_m (growing with the wait, as the alignment threshold does), on a recent
        fix. In gusts the hold swings back and forth across the spot; dropping on any moment lands
        wherever the swing is, dropping on a lull lands on the spot."""
        c = self.cfg.control
        if self._gate_wait_s >= c.touchdown_wait_max_s:
            return True, f"no lull in {self._gate_wait_s:.1f} s, landing anyway (error {float(np.hypot(*err)):.2f} m)"
        sf = self.cfg.safety
        judged = self.bias.judgement(inp.now, sf.recently_lost_s, sf.fix_timeout_s)
        if judged is Judgement.LOST or inp.frame_t is None or inp.now - inp.frame_t > sf.camera_timeout_s:
            return True, "no view at the gate, landing now"  # never hover blind near the ground
        if judged is not Judgement.FOUND:
            return False, ""
        ground = self.teach.keyframes[0].height_m if self.teach is not None else 0.0
        v = self._velocity(inp)
        tau = max(h - ground, 0.0) / c.touchdown_speed_m_s + c.response_delay_s
        miss = -err + (v * tau if v is not None else 0.0)
        e, m = float(np.hypot(*err)), float(np.hypot(*miss))
        thr = c.touchdown_gate_m * (1.0 + self._gate_wait_s / c.align_relax_s)  # no lull: take the best there is
        if e < thr and m < thr:
            return True, f"on the spot after {self._gate_wait_s:.1f} s (error {e:.2f} m, predicted {m:.2f} m)"
        return False, ""

    def _beyond_reach(self, r: Range) -> bool:
        """The held height (EKF, companion.landing.height) is above what the rangefinder can measure:
        no return there is expected, not a fault."""
        reach = min(r.max_m, self.cfg.rangefinder.max_m)
        return self._height is not None and math.isfinite(reach) and self._height > RANGE_REACH_FRACTION * reach

    def _on_ground(self, inp: Inputs) -> bool:
        """The app's own evidence of touchdown: the height of the takeoff keyframe (or the rangefinder
        inside its dead zone at the bottom of the descent) and no vertical motion in the EKF."""
        v = inp.vehicle
        if v is None or self._height is None or abs(v.velocity.down) > GROUND_CONTACT_SPEED_M_S:
            return False
        ground = self.teach.keyframes[0].height_m if self.teach is not None else 0.0
        usable = inp.range is not None and inp.range.usable
        return (usable and self._height <= ground + GROUND_CONTACT_MARGIN_M) or \
            (not usable and self._near_ground(inp))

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

    def _near_ground(self, inp: Inputs) -> bool:
        """Final descent below the last visual height, or inside the rangefinder's dead zone near the ground."""
        if self.state is not S.FINAL_DESCENT or self._height is None:
            return False
        low = self.cfg.control.final_visual_min_m
        dead_zone = inp.range is not None and not inp.range.usable and self._height < 2.0 * low
        return dead_zone or self._height < low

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
