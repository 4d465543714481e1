"""Which keyframes a frame should be matched against: the share of its view they cover."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from companion.teach.model import KeyframeInfo

F64 = NDArray[np.float64]


def _disk_overlap(r1: float, r2: float, d: float) -> float:
    """Area of the intersection of two disks of radii r1, r2 whose centres are d apart."""
    if d >= r1 + r2:
        return 0.0
    if d <= abs(r1 - r2):
        return math.pi * min(r1, r2) ** 2
    a1 = r1 * r1 * math.acos((d * d + r1 * r1 - r2 * r2) / (2 * d * r1))
    a2 = r2 * r2 * math.acos((d * d + r2 * r2 - r1 * r1) / (2 * d * r2))
    k = 0.5 * math.sqrt(max(0.0, (-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)))
    return a1 + a2 - k


def keyframe_order(kfs: tuple[KeyframeInfo, ...], height_m: float, position: F64, below: int,
                   n: int = 3, misses: Mapping[int, int] | None = None) -> list[int]:
    """The keyframes (positions in `kfs`) most likely to match a frame at `height_m` over `position`
    (relative to the anchor), best first.

    A keyframe is scored by the share of the live frame's central view (the ground within 45° of the
    nadir: a disk of radius = height) that the keyframe's central view covers, times a mild penalty
    for the scale ratio. On a vertical climb that is the keyframe nearest in height (as in the thesis);
    on a sideways climb the keyframes at the live height were taken a metre or more to the side, and
    a higher one that still covers the spot below matches better (measured: at a 1 m hold over the
    takeoff point after a diagonal climb, keyframes at 0.6-1.2 m failed on every frame, those at
    1.3-1.9 m matched).

    misses: keyframe index -> frames in a row the keyframe was tried and failed; each miss discounts
    its score by MISS_DISCOUNT (at most MISS_CAP times), so the next candidates get their turn. Measured
    in the field world: at 2.1 m after a diagonal climb the model ranked keyframes at 4.5-5 m first (they
    cover the spot, but 2.4x the scale) and every frame failed on them, while those at 1.0-2.5 m gave
    fixes; the vehicle climbed three times and fell back to LAND."""
    h = max(height_m, 0.05)
    cands = [j for j, kf in enumerate(kfs) if h / 2.5 <= kf.height_m <= 2.5 * h]
    if not cands:
        return [below] + [j for j in (below - 1, below + 1) if 0 <= j < len(kfs)]

    missed = misses or {}

    def score(j: int) -> float:  # a landing keyframe only where the takeoff's own cover the spot half as well
        kf = kfs[j]
        return coverage_score(kf, h, position) * (LANDING_KEYFRAME_WEIGHT if kf.landing else 1.0) * \
            MISS_DISCOUNT ** min(missed.get(kf.index, 0), MISS_CAP)

    return sorted(cands, key=lambda j: (-score(j), abs(kfs[j].height_m - h)))[:n]


#: a landing keyframe carries its anchoring fix's error: it is chosen only where it covers the spot twice as well
LANDING_KEYFRAME_WEIGHT = 0.5
#: score factor per frame in a row a keyframe was tried and failed, and the most misses counted: after
#: three misses (0.34) a keyframe covering the spot half as well goes first; one fix restores it
MISS_DISCOUNT = 0.7
MISS_CAP = 6


def coverage_score(kf: KeyframeInfo, height_m: float, position: F64) -> float:
    """How well `kf` sees the central view (a disk of radius = height) of a frame at `height_m` over
    `position`: the covered share, times a mild penalty for the scale ratio (keyframe_order)."""
    h = max(height_m, 0.05)
    r = max(kf.height_m, 0.05)
    d = math.hypot(float(position[0]) - kf.anchor_n, float(position[1]) - kf.anchor_e)
    return _disk_overlap(h, r, d) / (math.pi * h * h) * math.exp(-0.75 * abs(math.log(r / h)))
