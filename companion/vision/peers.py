"""Peer estimators for the localisation bench: what one would use instead of the rigid 2-D fit.

Each takes the same matched keypoints as the Localizer and answers in the Localizer's terms:
(dx, dy, dyaw) of the current camera relative to the keyframe, in the keyframe's level heading
frame (companion/types.py Fix). Convention inside: camera 1 is the keyframe, camera 2 the current
frame, and OpenCV's relative pose maps X2 = R X1 + t.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_BODY_CAM, r_level_body

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class PeerInput:
    """One matched pair of frames: pixels in the virtual pinhole image and ground points (m)."""

    px_cur: F64
    px_kf: F64
    ground_cur: F64
    ground_kf: F64
    k: F64
    roll_cur: float
    pitch_cur: float
    roll_kf: float
    pitch_kf: float
    height_kf_m: float
    threshold_m: float


@dataclass(frozen=True)
class PeerResult:
    dx: float
    dy: float
    dyaw: float
    inliers: int


def _level_from_cam(roll: float, pitch: float) -> F64:
    return r_level_body(roll, pitch) @ R_BODY_CAM


def _pose_to_fix(rot: F64, t_metric: F64, m: PeerInput) -> tuple[float, float, float]:
    """Relative camera pose (X2 = R X1 + t, metres) to (dx, dy, dyaw) in the keyframe's level frame."""
    m1 = _level_from_cam(m.roll_kf, m.pitch_kf)
    m2 = _level_from_cam(m.roll_cur, m.pitch_cur)
    centre = m1 @ (-rot.T @ t_metric.reshape(3))
    a = m1 @ rot.T @ m2.T
    return float(centre[0]), float(centre[1]), math.atan2(a[1, 0], a[0, 0])


def _pixel_threshold(m: PeerInput) -> float:
    return max(1.0, m.threshold_m / m.height_kf_m * float(m.k[0, 0]))


def affine_partial(m: PeerInput) -> PeerResult | None:
    """cv2.estimateAffinePartial2D (rotation, translation and a free scale) on the ground points."""
    if len(m.ground_cur) < 3:
        return None
    a, inl = cv2.estimateAffinePartial2D(m.ground_cur.astype(np.float64), m.ground_kf.astype(np.float64),
                                         method=cv2.RANSAC, ransacReprojThreshold=m.threshold_m,
                                         maxIters=2000, confidence=0.999, refineIters=10)
    if a is None:
        return None
    return PeerResult(float(a[0, 2]), float(a[1, 2]), math.atan2(a[1, 0], a[0, 0]), int(np.count_nonzero(inl)))


def homography(m: PeerInput) -> PeerResult | None:
    """Plane homography between the pinhole images, decomposed; the solution whose plane normal is
    nearest the measured ground normal is kept and scaled by the keyframe height."""
    if len(m.px_cur) < 4:
        return None
    h, inl = cv2.findHomography(m.px_kf.astype(np.float64), m.px_cur.astype(np.float64), cv2.RANSAC,
                                _pixel_threshold(m), maxIters=2000, confidence=0.999)
    if h is None:
        return None
    _, rots, trans, normals = cv2.decomposeHomographyMat(h, m.k)
    n_exp = _level_from_cam(m.roll_kf, m.pitch_kf).T @ np.array([0.0, 0.0, 1.0])
    best = max(range(len(rots)), key=lambda i: float(np.asarray(normals[i]).reshape(3) @ n_exp))
    t_metric: F64 = np.asarray(trans[best], dtype=np.float64).reshape(3) * m.height_kf_m
    dx, dy, dyaw = _pose_to_fix(np.asarray(rots[best], dtype=np.float64), t_metric, m)
    return PeerResult(dx, dy, dyaw, int(np.count_nonzero(inl)))


def essential(m: PeerInput) -> PeerResult | None:
    """Essential matrix + recoverPose; the unknown scale is set so that the triangulated inliers
    lie at the measured keyframe height below the keyframe camera."""
    if len(m.px_cur) < 6:
        return None
    p1 = m.px_kf.astype(np.float64)
    p2 = m.px_cur.astype(np.float64)
    e_all, mask = cv2.findEssentialMat(p1, p2, m.k, cv2.RANSAC, 0.999, _pixel_threshold(m))
    if e_all is None or e_all.shape[0] < 3 or e_all.shape[0] % 3:
        return None
    # the five-point solver may return several stacked candidates: keep the one most points agree with
    best: tuple[int, F64, F64, NDArray[np.uint8], F64] | None = None
    for k in range(e_all.shape[0] // 3):
        n, rot, t, mask2, pts4 = cv2.recoverPose(e_all[3 * k:3 * k + 3], p1, p2, m.k, distanceThresh=1e4,
                                                 mask=mask.copy())
        if best is None or n > best[0]:
            best = (int(n), np.asarray(rot, np.float64), np.asarray(t, np.float64), np.asarray(mask2, np.uint8),
                    np.asarray(pts4, np.float64))
    assert best is not None
    n, rot, t, mask2, pts4 = best
    good = mask2.ravel() > 0
    if n < 5 or not good.any():
        return None
    x = pts4[:3, good] / pts4[3, good]
    n_exp = _level_from_cam(m.roll_kf, m.pitch_kf).T @ np.array([0.0, 0.0, 1.0])
    depth = n_exp @ x
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if depth.size == 0:
        return None
    scale = m.height_kf_m / float(np.median(depth))
    t_metric: F64 = np.asarray(t, dtype=np.float64).reshape(3) * scale
    dx, dy, dyaw = _pose_to_fix(np.asarray(rot, dtype=np.float64), t_metric, m)
    return PeerResult(dx, dy, dyaw, int(n))


def _guarded(fn: Callable[[PeerInput], PeerResult | None]) -> Callable[[PeerInput], PeerResult | None]:
    """A peer that answers None where OpenCV refuses the data (degenerate point sets)."""
    def run(m: PeerInput) -> PeerResult | None:
        try:
            return fn(m)
        except cv2.error:
            return None
    run.__name__ = fn.__name__
    run.__doc__ = fn.__doc__
    return run


PEERS: dict[str, Callable[[PeerInput], PeerResult | None]] = {
    "affine_partial": _guarded(affine_partial), "homography": _guarded(homography), "essential": _guarded(essential)}
