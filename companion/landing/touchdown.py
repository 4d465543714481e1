"""The landing machine's final descent: down to the touchdown gate under visual control, the wait there
for a moment on the spot, the drop, and the app's own evidence of ground contact. A part of
`LandingMachine` (companion.landing.machine), which sets every attribute declared here."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.landing.control import PositionController, height_hold
from companion.landing.estimator import Judgement
from companion.landing.sighting import Sighting
from companion.landing.steps import Inputs, Outputs, Setpoint
from companion.landing.table import Event, S
from companion.types import Range, Severity

F64 = NDArray[np.float64]

#: the final descent counts as at the touchdown gate height within this margin above it (m)
GATE_BAND_M = 0.05
#: the vehicle counts as standing when its height is within this of the takeoff keyframe's height (m)
GROUND_CONTACT_MARGIN_M = 0.08
#: ... and its EKF vertical speed is below this (m/s)
GROUND_CONTACT_SPEED_M_S = 0.15
#: within this fraction of its maximum a rangefinder may lose the ground (long range, dark or wet ground)
RANGE_REACH_FRACTION = 0.9
#: height gain of the approach to the touchdown gate height (1/s): it tapers the descent so that the
#: vehicle's vertical lag does not carry it through the gate into the blind zone below
GATE_APPROACH_KP = 2.0


class Touchdown(Sighting):
    """The last metre: the touchdown gate and the ground contact."""

    pc: PositionController
    _final_t: float | None
    _gate_wait_s: float
    _dropping: bool
    _contact_since: float | None

    @staticmethod
    def _velocity(inp: Inputs) -> F64 | None:
        v = inp.vehicle
        return None if v is None else np.array([v.velocity.north, v.velocity.east])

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
        vel = self.pc.update(inp.now, err, max(h, 0.0), self._velocity(inp), self.ekf_velocity_error(inp.now))
        dt = 0.0 if self._final_t is None else max(0.0, inp.now - self._final_t)
        self._final_t = inp.now
        gate_h = c.touchdown_gate_height_m
        if gate_h > 0.0 and not self._dropping:
            # aim with the height the vehicle will have sunk to while the autopilot answers (its response
            # delay and lag): PX4 SIH, answering in ~1 s, overshot the gate into the blind zone otherwise
            sink = 0.0 if v is None else max(v.velocity.down, 0.0) * (c.response_delay_s + c.response_tau_s)
            down = height_hold(gate_h, h - sink, GATE_APPROACH_KP, c.final_descent_speed_m_s)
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
        if v is not None:  # the vehicle's own velocity: the EKF's, less its error
            v = v - self.ekf_velocity_error(inp.now)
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

    def _near_ground(self, inp: Inputs) -> bool:
        """Final descent below the last visual height, or inside the rangefinder's dead zone near the ground."""
        if self.state is not S.FINAL_DESCENT or self._height is None:
            return False
        low = self.cfg.control.final_visual_min_m
        dead_zone = inp.range is not None and not inp.range.usable and self._height < 2.0 * low
        return dead_zone or self._height < low
