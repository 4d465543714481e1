"""When to take a keyframe during takeoff (thesis §3.2 schedule plus its future-work gates)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.config import TeachConfig


def schedule(cfg: TeachConfig) -> list[float]:
    """Keyframe heights above the anchor: fine steps up to fine_until_m, coarse steps up to top_m."""
    levels: list[float] = []
    h = cfg.min_height_m + cfg.fine_step_m
    while h <= cfg.fine_until_m + 1e-9:
        levels.append(round(h, 6))
        h += cfg.fine_step_m
    h = (levels[-1] if levels else cfg.min_height_m) + cfg.coarse_step_m
    while h <= cfg.top_m + 1e-9:
        levels.append(round(h, 6))
        h += cfg.coarse_step_m
    return levels


@dataclass(frozen=True, slots=True)
class Decision:
    take: bool
    reason: str


class KeyframePolicy:
    """Decides, frame by frame, whether this frame becomes a keyframe.

    The first usable frame at or above min_height_m anchors the takeoff point. After that a keyframe
    is due when the height passes the next scheduled level, or when the view has slid sideways by
    fov_shift_fraction of its footprint since the last keyframe. Frames at high body rate (blur) or
    large tilt are skipped — but never at the price of a hole in the ladder: once the climb has gone
    two steps past the last keyframe, the next frame is taken whatever its rate or tilt (counted in
    `forced`), because a blurred keyframe matches better than one several scale steps away.
    """

    def __init__(self, cfg: TeachConfig, half_fov_deg: float = 60.0) -> None:
        self.cfg = cfg
        self.levels = schedule(cfg)
        self.next_level = 0
        self.tan_half_fov = math.tan(math.radians(half_fov_deg))
        self.last_ne: tuple[float, float] | None = None
        self.last_h = cfg.min_height_m
        self.count = 0
        self.skipped_blur = 0
        self.skipped_tilt = 0
        self.forced = 0

    @property
    def done(self) -> bool:
        return self.count > 0 and self.next_level >= len(self.levels)

    def consider(self, height_m: float, roll: float, pitch: float, body_rate_rad_s: float,
                 north: float, east: float) -> Decision:
        c = self.cfg
        if not all(math.isfinite(x) for x in (height_m, roll, pitch, body_rate_rad_s, north, east)):
            return Decision(False, "non-finite input")
        gap = self.next_level < len(self.levels) and height_m > self.last_h + 2.0 * self._step()
        due = self.count == 0 or (self.next_level < len(self.levels) and height_m >= self.levels[self.next_level])
        if due and gap and height_m >= c.min_height_m:
            self.forced += 1
            return self._take(height_m, north, east, "forced: the ladder would have a hole")
        if math.degrees(body_rate_rad_s) > c.max_body_rate_dps:
            self.skipped_blur += 1
            return Decision(False, "body rate")
        if math.degrees(math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch))))) > c.max_tilt_deg:
            self.skipped_tilt += 1
            return Decision(False, "tilt")
        if self.count == 0:
            if height_m >= c.min_height_m - 0.05:
                return self._take(height_m, north, east, "anchor")
            return Decision(False, "below the lowest height")
        if self.next_level < len(self.levels) and height_m >= self.levels[self.next_level]:
            return self._take(height_m, north, east, f"level {self.levels[self.next_level]:.2f} m")
        if c.fov_shift_fraction > 0.0 and self.last_ne is not None and height_m > c.min_height_m:
            footprint = max(height_m, 0.1) * self.tan_half_fov
            shift = math.hypot(north - self.last_ne[0], east - self.last_ne[1])
            if shift > c.fov_shift_fraction * footprint:
                return self._take(height_m, north, east, f"view shifted {shift:.2f} m")
        return Decision(False, "")

    def _step(self) -> float:
        lvl = self.levels[min(self.next_level, len(self.levels) - 1)]
        return self.cfg.fine_step_m if lvl <= self.cfg.fine_until_m + 1e-9 else self.cfg.coarse_step_m

    def _take(self, h: float, n: float, e: float, reason: str) -> Decision:
        self.count += 1
        self.last_ne, self.last_h = (n, e), h
        while self.next_level < len(self.levels) and self.levels[self.next_level] <= h + 1e-9:
            self.next_level += 1
        return Decision(True, reason)
