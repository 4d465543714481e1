"""ORB features on the undistorted image and Hamming matching (thesis §3.3).

Keyframe features are extracted once, when the keyframe is recorded; a live frame is extracted
once per frame. Matching is a brute-force Hamming k=2 search with Lowe's ratio test and an absolute
distance cap, optionally restricted to candidates that agree with a predicted offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.config import VisionConfig


class OrbExtractor:
    """ORB keypoints and descriptors with the parameters of a VisionConfig."""

    def __init__(self, cfg: VisionConfig, mask: NDArray[np.uint8] | None = None) -> None:
        self.cfg = cfg
        self.mask = mask
        self._orb = cv2.ORB.create(
            nfeatures=cfg.orb_features,
            scaleFactor=cfg.orb_scale_factor,
            nlevels=cfg.orb_levels,
            edgeThreshold=cfg.orb_patch_px,
            patchSize=cfg.orb_patch_px,
            fastThreshold=cfg.orb_fast_threshold,
        )

    def detect(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """Keypoints (N, 2) as float32 pixel coordinates and descriptors (N, 32) uint8."""
        mask = self.mask if self.mask is not None and self.mask.shape == image.shape[:2] else None
        kps, desc = self._orb.detectAndCompute(image, mask)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        px = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        return px, np.ascontiguousarray(desc, dtype=np.uint8)


_MATCHER = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)


@dataclass(frozen=True)
class Matches:
    """Accepted matches and what the ratio test saw.

    query, train, distance: the accepted matches. strong: query features whose best candidate is
    within `repeat_hamming`. repeated: of those, the ones rejected by the ratio test because a
    second, equally strong candidate sits far (more than `repeat_separation_m`) from the first in
    the train image: the signature of repetitive ground, where a feature has look-alikes all over.
    """

    query: NDArray[np.intp]
    train: NDArray[np.intp]
    distance: NDArray[np.float32]
    strong: int = 0
    repeated: int = 0

    def __len__(self) -> int:
        return int(self.query.shape[0])


def match_descriptors(
    desc_query: NDArray[np.uint8],
    desc_train: NDArray[np.uint8],
    ratio: float,
    max_hamming: int,
    allowed: NDArray[np.uint8] | None = None,
    train_points: NDArray[np.float64] | None = None,
    repeat_hamming: int = 0,
    repeat_separation_m: float = math.inf,
) -> Matches:
    """Nearest-neighbour matches that pass Lowe's ratio test and the distance cap.

    allowed: optional (Nq, Nt) uint8 mask; only candidates with a non-zero entry are considered
    (the ratio test is then between the two best allowed candidates, and a lone allowed candidate
    passes on the distance cap alone). train_points, repeat_hamming and repeat_separation_m feed
    the repetition count (see Matches); without train_points it stays 0.
    """
    if len(desc_query) == 0 or len(desc_train) == 0:
        return Matches(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, np.float32))
    if allowed is None:
        knn = _MATCHER.knnMatch(desc_query, desc_train, k=2)
    else:
        knn = _MATCHER.knnMatch(desc_query, desc_train, k=2, mask=allowed)
    qi: list[int] = []
    ti: list[int] = []
    dd: list[float] = []
    rep_a: list[int] = []
    rep_b: list[int] = []
    strong = 0
    for m in knn:
        if not m:
            continue
        best = m[0]
        d1 = best.distance
        if d1 <= repeat_hamming:
            strong += 1
        if d1 > max_hamming:
            continue
        if len(m) > 1:
            d2 = m[1].distance
            if d1 >= ratio * d2:
                if d2 <= repeat_hamming:
                    rep_a.append(best.trainIdx)
                    rep_b.append(m[1].trainIdx)
                continue
        elif allowed is None:
            continue
        qi.append(best.queryIdx)
        ti.append(best.trainIdx)
        dd.append(d1)
    repeated = 0
    if rep_a and train_points is not None:
        tp = np.asarray(train_points)
        sep = np.linalg.norm(tp[rep_a] - tp[rep_b], axis=1)
        repeated = int(np.count_nonzero(sep > repeat_separation_m))
    return Matches(np.array(qi, np.intp), np.array(ti, np.intp), np.array(dd, np.float32), strong, repeated)


def self_similarity(descriptors: NDArray[np.uint8], points: NDArray[np.float64], hamming: int,
                    separation_m: float) -> float:
    """Share of features that have a look-alike elsewhere in the same image.

    A look-alike is another descriptor within `hamming` bits whose ground point is more than
    `separation_m` away (the same corner found at another pyramid level does not count). Natural
    ground gives a few per cent; a tiled or strongly periodic surface gives tens of per cent.
    """
    n = len(descriptors)
    if n < 2:
        return 0.0
    knn = _MATCHER.knnMatch(descriptors, descriptors, k=min(4, n))
    pts = np.asarray(points, dtype=np.float64)
    twins = 0
    for i, ms in enumerate(knn):
        for m in ms:
            if m.trainIdx == i:
                continue
            if m.distance > hamming:
                break
            if float(np.hypot(*(pts[m.trainIdx] - pts[i]))) > separation_m:
                twins += 1
                break
    return twins / n


def prediction_gate(
    ground_query: NDArray[np.float64],
    ground_train: NDArray[np.float64],
    predicted: tuple[float, ...],
    radius_m: float,
    yaw_tolerance_rad: float = math.radians(10.0),
) -> NDArray[np.uint8]:
    """(Nq, Nt) mask of candidate pairs whose implied offset agrees with a prediction.

    Model: train = R(dyaw) query + T. With only the translation predicted (dx, dy), a true pair
    satisfies | |train − T| − |query| | ≤ radius (a ring: rotation-free). With (dx, dy, dyaw) the
    pair must land within radius + |query|·sin(yaw tolerance) of its predicted position (a disc).
    """
    t = np.array(predicted[:2], dtype=np.float64)
    q = np.asarray(ground_query, dtype=np.float64)
    tr = np.asarray(ground_train, dtype=np.float64) - t
    if len(predicted) >= 3 and math.isfinite(predicted[2]):
        c, s = math.cos(predicted[2]), math.sin(predicted[2])
        qx = c * q[:, 0] - s * q[:, 1]
        qy = s * q[:, 0] + c * q[:, 1]
        r = radius_m + np.hypot(q[:, 0], q[:, 1]) * math.sin(min(yaw_tolerance_rad, math.pi / 2))
        dx = tr[None, :, 0] - qx[:, None]
        dy = tr[None, :, 1] - qy[:, None]
        ok = dx * dx + dy * dy <= (r * r)[:, None]
    else:
        a = np.hypot(q[:, 0], q[:, 1])
        b = np.hypot(tr[:, 0], tr[:, 1])
        ok = np.abs(a[:, None] - b[None, :]) <= radius_m
    return ok.astype(np.uint8)
