"""Position of the vehicle relative to the landing target, from visual fixes and the autopilot's estimate.

The autopilot's local position (EKF) is smooth but carries a slowly drifting GPS error of metres;
a visual fix is exact but intermittent. Like ArduPilot's precision landing, we estimate the EKF's
offset from the visual frame: bias = ekf_position - visual_position. Between fixes the bias is held,
so the position estimate (ekf - bias) follows the vehicle at telemetry rate; a fix updates the bias
through a small Kalman filter after an innovation gate, so one wrong fix never moves the vehicle.
The rate at which the accepted fixes move the bias is the EKF's velocity error (`rate`): the autopilot
flies its velocity loop on the EKF, so the vehicle really moves at the EKF's velocity minus that rate.
All positions are horizontal NED (north, east) in metres relative to the ground anchor keyframe.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: the EKF's velocity error is measured from at least this many accepted fixes ...
RATE_MIN_FIXES = 4
#: ... spread over at least this fraction of the window (as a uniform spread would be)
RATE_MIN_SPAN = 0.4


def slope_sums(ts: F64, xs: F64) -> tuple[float, F64]:
    """The least-squares slope of xs (rows) over ts as its two sums, sum(dt^2) and sum(dt * dx) about the
    means: pooled over groups, sums add up; slope = second / first."""
    dt = ts - ts.mean()
    return float(dt @ dt), dt @ (xs - xs.mean(axis=0))


class Judgement(enum.Enum):
    """What perception amounts to, so the state machine never reasons about raw inliers."""

    NEVER_SEEN = "never seen"
    FOUND = "found"
    RECENTLY_LOST = "recently lost"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class GateResult:
    accepted: bool
    innovation_m: float
    gate_m: float
    reinitialised: bool


class BiasEstimator:
    """Kalman filter on the 2-D EKF-minus-visual bias, with an innovation gate. `filtered=False`: every
    fix replaces the bias, ungated (the position estimate is then the newest fix carried by the EKF)."""

    def __init__(self, *, drift_m_per_sqrt_s: float = 0.05, gate_sigma: float = 4.0, gate_min_m: float = 0.15,
                 reject_limit: int = 6, reinit_consensus: float = 0.5, filtered: bool = True,
                 rate_window_s: float = 0.0, rate_max_m_s: float = 0.5) -> None:
        self.filtered = filtered
        self.rate_window_s = rate_window_s
        self.rate_max_m_s = rate_max_m_s
        self.drift_m_per_sqrt_s = drift_m_per_sqrt_s
        self.gate_sigma = gate_sigma
        self.gate_min_m = gate_min_m
        self.reject_limit = reject_limit
        self.reinit_consensus = reinit_consensus
        self.bias: F64 | None = None
        self.var_m2 = 0.0
        self.t_update: float | None = None
        self.t_fix: float | None = None
        self.rejects = 0
        self.support = 0  # fixes accepted since the filter (re)started
        self._rejected: deque[F64] = deque(maxlen=reject_limit)  # the latest consecutive gated-out fixes
        self._accepted: deque[tuple[float, F64, int]] = deque()  # (time, EKF minus visual, keyframe) of recent fixes

    def _predict(self, t: float) -> None:
        if self.t_update is not None and t > self.t_update:
            self.var_m2 += self.drift_m_per_sqrt_s**2 * (t - self.t_update)
            self.t_update = t

    def update(self, t: float, ekf_ne: F64, visual_ne: F64, meas_var_m2: float, consensus: float,
               keyframe: int = 0) -> GateResult:
        """Fold in one visual position (relative to the anchor, matched on `keyframe`) taken when the EKF
        read `ekf_ne`."""
        z = np.asarray(ekf_ne, dtype=float) - np.asarray(visual_ne, dtype=float)
        res = self._update(t, z, max(meas_var_m2, 1e-6), consensus)
        if res.reinitialised:
            self._accepted.clear()
        if res.accepted and self.rate_window_s > 0.0:
            self._accepted.append((t, z, keyframe))
            while self._accepted and self._accepted[0][0] < t - self.rate_window_s:
                self._accepted.popleft()
        return res

    def _update(self, t: float, z: F64, meas_var_m2: float, consensus: float) -> GateResult:
        if self.bias is None or not self.filtered:
            innov_m = 0.0 if self.bias is None else float(np.hypot(*(z - self.bias)))
            first = self.bias is None
            self.bias, self.var_m2, self.t_update, self.t_fix, self.rejects = z, meas_var_m2, t, t, 0
            self.support = 1
            return GateResult(True, innov_m, math.inf, first)
        self._predict(t)
        innov = z - self.bias
        dist = float(np.hypot(innov[0], innov[1]))
        gate = max(self.gate_min_m, self.gate_sigma * math.sqrt(self.var_m2 + meas_var_m2))
        if dist > gate:
            self.rejects += 1
            self._rejected.append(z)
            if self.rejects >= self.reject_limit and (consensus >= self.reinit_consensus or self._outvoted(gate)):
                # The filter has been wrong for a while and a strong fix disagrees, or more fixes agree
                # among themselves against it than it rests on (a weak first fix): start again from this one.
                self.bias, self.var_m2, self.t_fix, self.rejects = z, meas_var_m2, t, 0
                self.support = 1
                self._rejected.clear()
                return GateResult(True, dist, gate, True)
            return GateResult(False, dist, gate, False)
        gain = self.var_m2 / (self.var_m2 + meas_var_m2)
        self.bias = self.bias + gain * innov
        self.var_m2 = (1.0 - gain) * self.var_m2
        self.t_fix, self.rejects = t, 0
        self.support += 1
        self._rejected.clear()
        return GateResult(True, dist, gate, False)

    def _outvoted(self, gate_m: float) -> bool:
        """The latest reject_limit gated-out fixes agree with each other (all within the gate of their
        median) and outnumber the fixes the filter has accepted since it started: the filter, not they,
        is wrong (it started on one weak fix, 0.6 m off, and gated out every good fix after it)."""
        if len(self._rejected) < self.reject_limit or self.support >= len(self._rejected):
            return False
        pts = np.array(self._rejected)
        spread = np.hypot(*(pts - np.median(pts, axis=0)).T)
        return bool(np.all(spread <= gate_m))

    def shift(self, jump_ne: F64) -> None:
        """The EKF position jumped by `jump_ne` (a GPS glitch or an EKF reset): move the bias with it, so
        the estimate of where the vehicle is relative to the target does not jump."""
        if self.bias is not None:
            self.bias = self.bias + np.asarray(jump_ne, dtype=float)
            self._accepted = deque((t, z + np.asarray(jump_ne, dtype=float), k) for t, z, k in self._accepted)

    def rate(self, now: float) -> F64:
        """The EKF's velocity error (north, east; m/s): how fast the accepted fixes of the last
        rate_window_s move the bias, each keyframe's fixes on their own (a change of keyframe moves the
        fixes by the teach's chaining error, not in time). Zero with fewer than RATE_MIN_FIXES fixes in
        the window, when the newest is older than the window, or beyond rate_max_m_s (not a velocity)."""
        if self.rate_window_s <= 0.0 or len(self._accepted) < RATE_MIN_FIXES or \
                now - self._accepted[-1][0] > self.rate_window_s:
            return np.zeros(2)
        sxx, sxz = 0.0, np.zeros(2)
        for k in {k for _, _, k in self._accepted}:
            xx, xz = slope_sums(np.array([t for t, _, j in self._accepted if j == k]),
                                np.array([z for _, z, j in self._accepted if j == k]))
            sxx, sxz = sxx + xx, sxz + xz
        if sxx < (RATE_MIN_SPAN * self.rate_window_s) ** 2 / 12.0 * RATE_MIN_FIXES:
            return np.zeros(2)  # too short a spread in time for a slope
        r = sxz / sxx
        return r if float(np.hypot(*r)) <= self.rate_max_m_s else np.zeros(2)

    def position(self, ekf_ne: F64, now: float | None = None) -> F64 | None:
        """Estimated position relative to the anchor, or None before the first accepted fix. With `now`,
        the bias is carried on from the newest fix (its frame's time) at the EKF's velocity error, for at
        most rate_window_s: the vehicle moved at that error while the frame was processed."""
        if self.bias is None:
            return None
        bias = self.bias
        if now is not None and self.t_fix is not None and self._accepted:
            bias = bias + self.rate(self.t_fix) * min(max(now - self.t_fix, 0.0), self.rate_window_s)
        return np.asarray(ekf_ne, dtype=float) - bias

    def fix_age(self, now: float) -> float:
        return math.inf if self.t_fix is None else now - self.t_fix

    def judgement(self, now: float, recently_lost_s: float, lost_s: float) -> Judgement:
        if self.t_fix is None:
            return Judgement.NEVER_SEEN
        age = now - self.t_fix
        if age <= recently_lost_s:
            return Judgement.FOUND
        if age <= lost_s:
            return Judgement.RECENTLY_LOST
        return Judgement.LOST
