"""Height of the camera above the takeoff ground plane, held across steps in the ground below.

The method assumes one ground plane: the one the vehicle took off from. The rangefinder measures the
height above whatever is below it, so a deck, a kerb or a van under the vehicle makes it jump by the
object's height, and keyframes recorded there carry the wrong height (the thesis' first failure case:
the takeoff ladder breaks and the landing has nothing to match). The autopilot's vertical position
(baro/EKF) does not jump. Here the rangefinder is trusted while it agrees with the EKF height plus a
reference offset (taken on the ground and tracked slowly, for baro drift); when the two disagree by
more than a step, the ground below is not the takeoff plane and the EKF height plus the offset is used
instead, until the rangefinder agrees again. A disagreement that lasts longer than `hold_s` is taken
as the new truth (the EKF's own height has drifted), so a wrong reference cannot last a whole landing.

A step is an edge: the rangefinder jumps between two readings (the ground below changes under a beam a
few centimetres wide). When the disagreement grows while the rangefinder reading goes on smoothly (its
change from the last reading is what its own rate predicted), it is the EKF's height that moved, not
the ground: some EKFs (PX4's, with noisy accelerometers) wander by half a metre within seconds, or reset
their height by that much at once. Then the reference follows the rangefinder at once instead of holding
the wandering EKF height as if there were a step below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.config import RangefinderConfig

#: readings further apart than this (s) are not compared for an edge (a dropout: the old rule decides)
EDGE_GAP_S = 1.0


@dataclass(frozen=True)
class HeightReading:
    """One estimate: height above the takeoff plane, and whether the rangefinder saw that plane."""

    height_m: float
    on_plane: bool  #: False: the rangefinder sees something else below (a step); the height is EKF-held
    step_m: float  #: rangefinder height minus the estimate (the step's height, 0 when on the plane)


class GroundHeight:
    """Step-aware height above the takeoff ground plane (see the module docstring)."""

    def __init__(self, step_m: float = 0.3, step_fraction: float = 0.05, drift_tau_s: float = 10.0,
                 hold_s: float = 15.0) -> None:
        for name, v in (("step_m", step_m), ("step_fraction", step_fraction), ("drift_tau_s", drift_tau_s),
                        ("hold_s", hold_s)):
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"GroundHeight.{name} must be finite and > 0, got {v}")
        self.step_m = step_m
        self.step_fraction = step_fraction
        self.drift_tau_s = drift_tau_s
        self.hold_s = hold_s
        self._ref: float | None = None  # rangefinder height minus EKF height over the takeoff plane
        self._t: float | None = None
        self._off_since: float | None = None
        #: the last valid rangefinder height, its time and rate (m/s), for telling an edge from EKF motion
        self._range: tuple[float, float, float] | None = None
        self.steps = 0  #: how many times the ground below left the takeoff plane
        self.last: HeightReading | None = None

    @property
    def anchored(self) -> bool:
        return self._ref is not None

    def anchor(self, range_height_m: float, ekf_down_m: float) -> None:
        """Take the reference on the takeoff plane (on the ground, or over the takeoff point)."""
        if not (math.isfinite(range_height_m) and math.isfinite(ekf_down_m)):
            raise ValueError("GroundHeight.anchor: readings must be finite")
        self._ref = range_height_m + ekf_down_m
        self._off_since = None

    def update(self, t: float, range_height_m: float | None, ekf_down_m: float) -> HeightReading | None:
        """The estimate at time t from the rangefinder's vertical height (None: no valid reading) and the
        EKF's down position; None until there has been one valid reading."""
        if not math.isfinite(ekf_down_m) or not math.isfinite(t):
            return None
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        ekf_up = -ekf_down_m
        if range_height_m is None or not math.isfinite(range_height_m):
            self.last = None if self._ref is None else HeightReading(ekf_up + self._ref, False, 0.0)
            return self.last
        if self._ref is None:
            self.anchor(range_height_m, ekf_down_m)
        assert self._ref is not None
        held = ekf_up + self._ref
        d = range_height_m - held
        threshold = max(self.step_m, self.step_fraction * held)
        edge = self._edge(t, range_height_m, threshold)
        if abs(d) <= threshold:
            self._ref += d * min(1.0, dt / self.drift_tau_s)  # slow: follows baro drift, not terrain
            self._off_since = None
            self.last = HeightReading(range_height_m, True, 0.0)
            return self.last
        if self._off_since is None and edge is False:  # no edge below: the EKF's height moved
            self.anchor(range_height_m, ekf_down_m)
            self.last = HeightReading(range_height_m, True, 0.0)
            return self.last
        if self._off_since is None:
            self._off_since = t
            self.steps += 1
        if t - self._off_since >= self.hold_s:  # too long to be an object passing below: re-anchor
            self.anchor(range_height_m, ekf_down_m)
            self.last = HeightReading(range_height_m, True, 0.0)
            return self.last
        self.last = HeightReading(max(held, 0.0), False, d)
        return self.last

    def _edge(self, t: float, range_height_m: float, threshold: float) -> bool | None:
        """Whether the rangefinder jumped since its last reading by more than `threshold` beyond what its
        own rate predicted (an edge below); None without a recent reading to compare with."""
        prev, self._range = self._range, None
        if prev is None or not 0.0 < t - prev[1] <= EDGE_GAP_S:
            self._range = (range_height_m, t, 0.0)
            return None
        r0, t0, rate = prev
        jump = range_height_m - (r0 + rate * (t - t0))
        if abs(jump) > threshold:
            self._range = (range_height_m, t, rate)  # the rate across an edge is not the vehicle's
            return True
        self._range = (range_height_m, t, (range_height_m - r0) / (t - t0))
        return False


def ground_height_from_config(cfg: RangefinderConfig) -> GroundHeight:
    """A GroundHeight with the configured step threshold, hold time and drift time constant."""
    return GroundHeight(step_m=cfg.step_m, step_fraction=cfg.step_fraction, drift_tau_s=cfg.drift_tau_s,
                        hold_s=cfg.step_hold_s)
