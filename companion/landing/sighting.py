"""The landing machine's sight of the takeoff point: which keyframes to match, folding each fix into the
visual-EKF bias estimate, the EKF's own jumps, and the landing keyframes (teach.descent_keyframes).
A part of `LandingMachine` (companion.landing.machine), which sets every attribute declared here."""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np
from numpy.typing import NDArray

from companion.config import Config
from companion.geometry import rot_2d, wrap_pi
from companion.landing.estimator import BiasEstimator, GateResult, Judgement, slope_sums
from companion.landing.keyframes import coverage_score, keyframe_order
from companion.landing.steps import Inputs, Outputs, VisionRequest
from companion.landing.table import LOCATING, LandingState, S
from companion.teach.model import KeyframeInfo, TeachSummary
from companion.types import Fix, NoFix, Severity, VehicleState

F64 = NDArray[np.float64]

#: the EKF's velocity error needs at least this many of its positions in the window
EKF_TRACK_MIN = 4
#: a larger velocity error is taken for a fault of the measurement and not used (m/s)
RATE_MAX_M_S = 0.5


class Sighting:
    """Where the machine believes the vehicle is, from the keyframes' fixes and the EKF."""

    cfg: Config
    state: LandingState
    teach: TeachSummary | None
    bias: BiasEstimator
    last_gate: GateResult | None
    last_vision_kf: int
    last_consensus: float
    bad_frames: int
    fresh_fix: bool
    kf_misses: dict[int, int]
    _asked: tuple[int, ...]
    _now: float
    _height: float | None
    _ekf_ne: F64 | None
    _ekf_prev: tuple[float, F64, F64] | None
    _ekf_track: deque[tuple[float, F64, F64]]
    _target_kf: KeyframeInfo | None

    def target(self) -> F64:
        """Where the landing steers (relative to the anchor, NED, m): the takeoff point, or with
        control.target = keyframe the nadir point of the keyframe the last accepted fix matched (the
        takeoff point before)."""
        t = self.teach
        if t is None:
            return np.zeros(2)
        kf = self._target_kf
        if self.cfg.control.target == "keyframe" and kf is not None:
            return np.array([kf.anchor_n, kf.anchor_e])
        return np.array([t.target_n, t.target_e])

    def position_estimate(self) -> F64 | None:
        """Estimated position relative to the anchor (NED, m), or None before a fix."""
        return None if self._ekf_ne is None else self.bias.position(self._ekf_ne, self._now)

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
        order = keyframe_order(kfs, h, pos if pos is not None else self.target(), self.teach.below(h),
                               misses=self.kf_misses) \
            if self.cfg.vision.keyframe_choice == "overlap" else [self.teach.below(h)]
        self._asked = tuple(kfs[j].index for j in order)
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

    def _ekf_jump(self, v: VehicleState, out: Outputs) -> None:
        """A jump of the EKF position that its velocity does not explain (a GPS glitch, an EKF reset, a
        switch of GPS) is not a movement of the vehicle: the bias takes it, the estimate stays put."""
        ne = np.array([v.position.north, v.position.east])
        vel = np.array([v.velocity.north, v.velocity.east])
        prev, self._ekf_prev = self._ekf_prev, (v.position.t, ne, vel)
        self._track_ekf(v.position.t, ne, vel)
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
            self._ekf_track.clear()
            out.messages.append((Severity.WARNING, f"PL EKF position jumped {size:.1f} m: estimate held"))

    def _track_ekf(self, t: float, ne: F64, vel: F64) -> None:
        """The EKF's positions and velocities of the last control.ekf_velocity_window_s."""
        window = self.cfg.control.ekf_velocity_window_s
        if window <= 0.0 or (self._ekf_track and t <= self._ekf_track[-1][0]):
            return
        self._ekf_track.append((t, ne, vel))
        while self._ekf_track[0][0] < t - window:
            self._ekf_track.popleft()

    def ekf_velocity_error(self, now: float) -> F64:
        """How much faster than the vehicle the EKF says it moves (north, east; m/s), over the last
        control.ekf_velocity_window_s: the EKF's mean velocity less the rate of its own position (an EKF
        whose velocity runs off while the GPS holds its position), plus the rate at which the fixes move
        the EKF-minus-visual bias (its position running off the vehicle's). The autopilot's velocity loop
        flies on the EKF's velocity: sent a setpoint, the vehicle moves at the setpoint less this.
        Zero without enough of either, or beyond RATE_MAX_M_S (not a velocity error)."""
        track = self._ekf_track
        window = self.cfg.control.ekf_velocity_window_s
        if window <= 0.0 or len(track) < EKF_TRACK_MIN or now - track[-1][0] > window or \
                track[-1][0] - track[0][0] < 0.5 * window:
            return np.zeros(2)
        sxx, sxp = slope_sums(np.array([t for t, _, _ in track]), np.array([p for _, p, _ in track]))
        inconsistency = np.array([v for _, _, v in track]).mean(axis=0) - sxp / sxx
        err = inconsistency + self.bias.rate(now)
        return err if float(np.hypot(*err)) <= RATE_MAX_M_S else np.zeros(2)

    def _fold_vision(self, inp: Inputs, out: Outputs) -> None:
        res = inp.vision
        self.fresh_fix = False
        if res is None or self.teach is None:
            return
        self.last_vision_kf = res.keyframe
        self._count_misses(res)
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
        self.last_gate = self.bias.update(res.t, np.array(ekf), visual, max(var, floor), res.consensus,
                                          res.keyframe)
        self.fresh_fix = self.last_gate.accepted
        self._descent_keyframe(res, kf, visual, out)
        if self.fresh_fix:
            self._target_kf = kf
        out.info["innovation_m"] = self.last_gate.innovation_m
        out.info["fix_rel_ne"] = [round(float(x), 4) for x in visual - self.target()]
        out.info["gated_out"] = "no" if self.last_gate.accepted else "yes"

    def _count_misses(self, res: Fix | NoFix) -> None:
        """Remember which keyframes of the request failed on this frame (all of them on a NoFix, those
        tried before the one that fixed otherwise): keyframe_order tries a keyframe that keeps failing
        after the others, so a landing is not stuck on a keyframe the coverage model favours but the
        matcher cannot use (a scale step the ORB pyramid does not bridge, a view across relief)."""
        asked, self._asked = self._asked, ()
        for idx in asked:
            if isinstance(res, Fix) and idx == res.keyframe:
                self.kf_misses.pop(idx, None)
                return
            self.kf_misses[idx] = self.kf_misses.get(idx, 0) + 1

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
