"""What the teach pass leaves for the landing: keyframe metadata and the landing target."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class KeyframeInfo:
    """One keyframe as the landing logic sees it (features live in the store / localizer).

    anchor_n, anchor_e: the keyframe camera's nadir point relative to the ground anchor keyframe's
    nadir point (m, NED), from chained visual registrations (or the autopilot estimate where those failed).
    """

    index: int
    height_m: float
    roll: float
    pitch: float
    yaw: float
    north: float
    east: float
    down: float
    t: float
    anchor_n: float = 0.0
    anchor_e: float = 0.0
    chained: bool = False
    #: taken during the landing (teach.descent_keyframes), anchored by its fix; never stored
    landing: bool = False


@dataclass(frozen=True, slots=True)
class TeachSummary:
    """The completed teach pass. Keyframes are sorted by height; index 0 is the ground anchor.

    target_n, target_e: the takeoff point relative to the anchor's nadir (m, NED).
    """

    keyframes: tuple[KeyframeInfo, ...]
    target_n: float
    target_e: float
    learnability: float = 1.0

    def below(self, height_m: float) -> int:
        """Position (in `keyframes`) of the keyframe just below `height_m` (the lowest if none is)."""
        best = 0
        for i, k in enumerate(self.keyframes):
            if k.height_m <= height_m:
                best = i
        return best
