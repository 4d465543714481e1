"""Metric position and yaw of a live frame relative to a recorded keyframe (thesis §3.3).

Pipeline per live frame: undistort the fisheye image to a virtual pinhole image (precomputed
remap), ORB keypoints and descriptors, Hamming matching against the keyframe's stored descriptors,
ground projection of both point sets with the measured roll, pitch and height, and a 2-D rigid
RANSAC fit. The answer is a `Fix` with its consensus and covariance, or a `NoFix` that says why.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.config import VisionConfig
from companion.geometry import wrap_pi
from companion.types import Attitude, Fix, Frame, NoFix, NoFixReason
from companion.vision.camera import CameraModel
from companion.vision.features import (
    Matches,
    OrbExtractor,
    match_descriptors,
    prediction_gate,
    self_similarity,
)
from companion.vision.ground import ground_points, ground_points_small_angle
from companion.vision.rigid import RigidFit, ransac_rigid
from companion.vision.tilt import refine_tilt
from companion.vision.undistort import Undistorter

#: Attitudes tilted further than this are refused (the flat-ground projection is meaningless).
MAX_TILT_RAD = math.radians(60.0)
#: Grey level counted as saturated.
SATURATED = 250


@dataclass(frozen=True)
class GroundFeatures:
    """What a keyframe stores: its features, computed once when it is recorded.

    px: (N, 2) keypoints in the virtual pinhole image; rays: (N, 3) unit rays in the camera
    frame; ground: (N, 2) ground points (m) in the image's level heading frame (x forward,
    y right, origin at the nadir point); descriptors: (N, 32) ORB. height_m is the vertical height
    above ground, roll and pitch (rad) the attitude the ground points were computed with.
    """

    px: NDArray[np.float32]
    rays: NDArray[np.float32]
    ground: NDArray[np.float64]
    descriptors: NDArray[np.uint8]
    height_m: float
    roll: float
    pitch: float

    @property
    def nbytes(self) -> int:
        """Memory held by the arrays (bytes)."""
        return int(self.px.nbytes + self.rays.nbytes + self.ground.nbytes + self.descriptors.nbytes)

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])


@dataclass(frozen=True)
class LiveFeatures:
    """A live frame reduced to what matching needs (keypoints whose ray meets the ground), with the
    rays and the attitude its ground points were computed from (for the tilt refinement)."""

    px: NDArray[np.float32]
    ground: NDArray[np.float64]
    descriptors: NDArray[np.uint8]
    rays: NDArray[np.float32] | None = None
    roll: float = 0.0
    pitch: float = 0.0

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])


def _attitude_problem(roll: float, pitch: float) -> str:
    if not (math.isfinite(roll) and math.isfinite(pitch)):
        return "roll or pitch is not finite"
    c = math.cos(roll) * math.cos(pitch)
    if c <= math.cos(MAX_TILT_RAD):
        return f"tilt {math.degrees(math.acos(max(-1.0, min(1.0, c)))):.1f} deg beyond 60 deg"
    return ""


def _height_problem(height_m: object) -> str:
    try:
        h = float(height_m)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return f"height {height_m!r} is not a number"
    if not math.isfinite(h):
        return f"height {h!r} is not finite"
    if h <= 0.0:
        return f"height {h:.3f} m is not positive"
    return ""


def _time_of(frame: object) -> float:
    t = getattr(frame, "t", math.nan)
    try:
        return float(t)
    except (TypeError, ValueError):
        return math.nan


def keyframe_problem(kf: object) -> str:
    """Why a keyframe's features cannot be used ('' if they can): types, shapes, finite values."""
    if not isinstance(kf, GroundFeatures):
        return f"keyframe is {type(kf).__name__}, not GroundFeatures"
    d, g = kf.descriptors, kf.ground
    if not (isinstance(d, np.ndarray) and d.dtype == np.uint8 and d.ndim == 2 and d.shape[1] == 32):
        return "keyframe descriptors must be an (N, 32) uint8 array"
    if not (isinstance(g, np.ndarray) and g.ndim == 2 and g.shape == (d.shape[0], 2)):
        return "keyframe ground points must be an (N, 2) array matching the descriptors"
    if not np.all(np.isfinite(g)):
        return "keyframe ground points are not finite"
    if _height_problem(kf.height_m):
        return "keyframe " + _height_problem(kf.height_m)
    return ""


def _prediction(predicted: Sequence[float] | None) -> tuple[float, ...] | None:
    """A usable prediction (dx, dy[, dyaw]) or None (absent, too short, or not finite)."""
    if predicted is None:
        return None
    try:
        vals = tuple(float(v) for v in predicted)
    except (TypeError, ValueError):
        return None
    if len(vals) < 2 or not all(math.isfinite(v) for v in vals[:2]):
        return None
    return vals[:3]


class Localizer:
    """Frame + attitude + height + keyframe -> Fix | NoFix. Builds the undistortion map once."""

    def __init__(self, camera: CameraModel, cfg: VisionConfig) -> None:
        self.camera = camera
        self.cfg = cfg
        self.undistorter = Undistorter(camera, cfg.virtual_width_px, cfg.virtual_height_px, cfg.virtual_fov_deg)
        self.focal_px = float(np.asarray(self.undistorter.K)[0, 0])
        self._principal = np.asarray(self.undistorter.K, dtype=np.float64)[:2, 2]
        mask = self._orb_mask()
        self._orb = OrbExtractor(cfg, mask)
        raw_valid = np.asarray(camera.valid_mask(), dtype=bool)
        self._raw_valid_sub = raw_valid[::8, ::8]
        self._shape = (int(camera.height), int(camera.width))
        self._repetition: dict[int, tuple[weakref.ref[GroundFeatures], float]] = {}

    def _orb_mask(self) -> NDArray[np.uint8] | None:
        valid = getattr(self.undistorter, "valid", None)
        if valid is None:
            return None
        v = np.asarray(valid)
        if v.shape != (self.cfg.virtual_height_px, self.cfg.virtual_width_px):
            return None
        m = v.astype(np.uint8) * 255
        if m.all():
            return None
        # Keep descriptors away from the black edge of the lens circle.
        r = max(self.cfg.orb_patch_px // 2, 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return np.asarray(cv2.erode(m, kernel), dtype=np.uint8)

    # -- features -------------------------------------------------------------------------------

    def image_problem(self, image: object) -> str:
        """Why `image` cannot be used ('' if it can): type, shape, blank or saturated."""
        if not isinstance(image, np.ndarray):
            return f"image is {type(image).__name__}, not a numpy array"
        if image.dtype != np.uint8:
            return f"image dtype {image.dtype}, expected uint8"
        if image.shape != self._shape:
            return f"image shape {image.shape}, expected {self._shape} (mono)"
        sub = image[::8, ::8]
        vals = sub[self._raw_valid_sub] if self._raw_valid_sub.shape == sub.shape else sub.ravel()
        if vals.size == 0:
            return "no valid pixels"
        if float(np.mean(vals >= SATURATED)) > self.cfg.image_max_saturated:
            return "image saturated"
        if float(vals.std()) < self.cfg.image_min_contrast:
            return "image blank (no contrast)"
        return ""

    def features(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
        """ORB keypoints (N, 2) in the virtual pinhole image and descriptors (N, 32) of a raw frame."""
        virtual = self.undistorter.apply(np.ascontiguousarray(image))
        return self._orb.detect(virtual)

    def _ground(self, px: NDArray[np.float32], roll: float, pitch: float,
                height_m: float) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_]]:
        if len(px) == 0:
            return np.zeros((0, 3), np.float32), np.zeros((0, 2)), np.zeros(0, bool)
        rays = np.asarray(self.undistorter.rays(px.astype(np.float64)), dtype=np.float64)
        ground, valid = ground_points(rays, roll, pitch, height_m)
        if self.cfg.projection == "small_angle":  # the thesis' form, on the points the exact one keeps
            ground = np.where(valid[:, None], ground_points_small_angle(
                px.astype(np.float64) - self._principal, self.focal_px, roll, pitch, height_m), np.nan)
        return rays.astype(np.float32), ground, valid

    def describe(self, image: NDArray[np.uint8], roll: float, pitch: float, height_m: float) -> GroundFeatures:
        """Keyframe features of a raw frame taken at (roll, pitch, vertical height).

        Raises ValueError naming the problem if the image, attitude or height is unusable (a
        keyframe must not be recorded from such a frame)."""
        problem = self.image_problem(image) or _attitude_problem(roll, pitch) or _height_problem(height_m)
        if problem:
            raise ValueError(f"cannot describe keyframe: {problem}")
        px, desc = self.features(image)
        rays, ground, valid = self._ground(px, roll, pitch, height_m)
        return GroundFeatures(px=np.ascontiguousarray(px[valid]), rays=np.ascontiguousarray(rays[valid]),
                              ground=np.ascontiguousarray(ground[valid]),
                              descriptors=np.ascontiguousarray(desc[valid]),
                              height_m=float(height_m), roll=float(roll), pitch=float(pitch))

    # -- localisation ---------------------------------------------------------------------------

    def prepare(self, frame: Frame, attitude: Attitude, height_m: float) -> LiveFeatures | NoFix:
        """Checks and features of a live frame, done once however many keyframes it is tried against."""
        t = _time_of(frame)
        problem = self.image_problem(getattr(frame, "image", None))
        if problem:
            return NoFix(t, NoFixReason.IMAGE_INVALID, detail=problem)
        try:
            finite = isinstance(attitude, Attitude) and attitude.is_finite()
        except TypeError:
            finite = False
        if not finite:
            return NoFix(t, NoFixReason.INVALID_ATTITUDE, detail=f"attitude {attitude!r} is not finite")
        problem = _attitude_problem(attitude.roll, attitude.pitch)
        if problem:
            return NoFix(t, NoFixReason.INVALID_ATTITUDE, detail=problem)
        problem = _height_problem(height_m)
        if problem:
            return NoFix(t, NoFixReason.INVALID_HEIGHT, detail=problem)
        px, desc = self.features(frame.image)
        rays, ground, valid = self._ground(px, attitude.roll, attitude.pitch, float(height_m))
        n = int(np.count_nonzero(valid))
        if n < self.cfg.min_features:
            return NoFix(t, NoFixReason.TOO_FEW_FEATURES, detail=f"{n} features in the frame")
        return LiveFeatures(px=px[valid], ground=ground[valid], descriptors=desc[valid], rays=rays[valid],
                            roll=float(attitude.roll), pitch=float(attitude.pitch))

    def threshold_m(self, height_m: float) -> float:
        """RANSAC inlier distance on the ground at this height."""
        return max(self.cfg.ransac_threshold_m_per_m * height_m, self.cfg.ransac_threshold_min_m)

    def match(self, live_ground: NDArray[np.float64], live_desc: NDArray[np.uint8], keyframe: GroundFeatures,
              height_m: float, predicted: Sequence[float] | None = None) -> Matches:
        """Matches (live = query, keyframe = train), gated by `predicted` when given."""
        cfg = self.cfg
        allowed = None
        pred = self._gate_centre(predicted)
        if pred is not None:
            radius = cfg.gate_radius_m_per_m * max(height_m, keyframe.height_m)
            allowed = prediction_gate(live_ground, keyframe.ground, pred, radius,
                                      math.radians(cfg.gate_yaw_tolerance_deg))
        return match_descriptors(live_desc, keyframe.descriptors, cfg.ratio_test, cfg.max_hamming, allowed,
                                 train_points=keyframe.ground, repeat_hamming=cfg.repeat_hamming,
                                 repeat_separation_m=cfg.ambiguity_separation_m_per_m * keyframe.height_m)

    def _gate_centre(self, predicted: Sequence[float] | None) -> tuple[float, ...] | None:
        """The prediction the matches are gated around, or None when they are not gated (no usable
        prediction, or the gate switched off)."""
        pred = _prediction(predicted)
        return pred if pred is not None and self.cfg.gate_radius_m_per_m > 0.0 else None

    def keyframe_repetition(self, keyframe: GroundFeatures) -> float:
        """Share of the keyframe's features with a distant look-alike in the keyframe itself
        (features.self_similarity); computed on first use and cached while the keyframe lives."""
        key = id(keyframe)
        hit = self._repetition.get(key)
        if hit is not None and hit[0]() is keyframe:
            return hit[1]
        value = self_similarity(keyframe.descriptors, keyframe.ground, self.cfg.repeat_hamming,
                                self.cfg.ambiguity_separation_m_per_m * keyframe.height_m)
        cache = self._repetition

        def forget(_ref: weakref.ref[GroundFeatures]) -> None:
            cache.pop(key, None)

        cache[key] = (weakref.ref(keyframe, forget), value)
        return value

    def repetition_problem(self, m: Matches, keyframe: GroundFeatures) -> str:
        """Why the ground looks repetitive ('' if it does not): many features of the keyframe have
        distant look-alikes, or the ratio test threw many matches away for that reason."""
        frac = self.cfg.repetition_fraction
        if m.repeated >= self.cfg.min_matches and m.repeated >= frac * max(m.strong, 1):
            return f"{m.repeated}/{m.strong} strong matches have a distant look-alike"
        rep = self.keyframe_repetition(keyframe)
        if rep >= frac:
            return f"{100 * rep:.0f} % of the keyframe's features have a distant look-alike"
        return ""

    def fit(self, src: NDArray[np.float64], dst: NDArray[np.float64], height_m: float, seed: int) -> RigidFit | None:
        """The rigid RANSAC fit ``dst ≈ R src + t`` with this configuration's parameters."""
        cfg = self.cfg
        return ransac_rigid(
            src, dst, self.threshold_m(height_m), seed=seed, confidence=cfg.ransac_confidence,
            min_inlier_ratio=cfg.ransac_min_inlier_ratio, max_iterations=cfg.ransac_max_iterations,
            sample_size=cfg.ransac_sample_size, separation_m=cfg.ambiguity_separation_m_per_m * height_m,
            sigma_floor_m=0.5 * height_m / self.focal_px,
        )

    def judge(self, fit: RigidFit | None, matches: int, height_m: float, t: float,
              keyframe_index: int, tracking: bool = False) -> Fix | NoFix:
        """Turn a rigid fit into a Fix, or the NoFix that the consensus and ambiguity rules demand.

        tracking: the matches were gated by the estimator's prediction (vision.consensus_floor_tracking
        applies instead of vision.consensus_floor)."""
        cfg = self.cfg
        floor = min(cfg.consensus_floor, cfg.consensus_floor_tracking) if tracking else cfg.consensus_floor
        if fit is None:
            return NoFix(t, NoFixReason.NO_CONSENSUS, keyframe_index, matches, detail="no hypothesis")
        inl = fit.n_inliers
        consensus = inl / matches if matches else 0.0
        if cfg.ambiguity_checks and fit.alt_support >= max(cfg.ambiguity_ratio * fit.best_support, cfg.min_inliers):
            return NoFix(t, NoFixReason.AMBIGUOUS, keyframe_index, matches, inl, consensus,
                         detail=f"runner-up {fit.alt_support} vs {fit.best_support} at "
                                f"{np.linalg.norm(fit.alt_t - fit.t):.2f} m")
        if inl < cfg.min_inliers or consensus < floor:
            return NoFix(t, NoFixReason.NO_CONSENSUS, keyframe_index, matches, inl, consensus,
                         detail=f"{inl}/{matches} inliers")
        return Fix(t=t, keyframe=keyframe_index, dx=float(fit.t[0]), dy=float(fit.t[1]),
                   dyaw=wrap_pi(fit.yaw), inliers=inl, matches=matches, consensus=consensus,
                   rms_m=fit.rms_m, cov=fit.cov, height_m=float(height_m), droll=fit.droll, dpitch=fit.dpitch)

    def solve(self, live: LiveFeatures, frame: Frame, height_m: float, keyframe: GroundFeatures, keyframe_index: int,
              predicted: Sequence[float] | None = None) -> Fix | NoFix:
        """Match a prepared live frame against one keyframe and judge the rigid fit."""
        t = _time_of(frame)
        problem = keyframe_problem(keyframe)
        if problem:
            return NoFix(t, NoFixReason.NO_KEYFRAME, keyframe_index, detail=problem)
        if len(keyframe) < self.cfg.min_features:
            return NoFix(t, NoFixReason.TOO_FEW_FEATURES, keyframe_index,
                         detail=f"{len(keyframe)} features in the keyframe")
        m = self.match(live.ground, live.descriptors, keyframe, height_m, predicted)
        n = len(m)
        if n < self.cfg.min_matches:
            res: Fix | NoFix = NoFix(t, NoFixReason.TOO_FEW_MATCHES, keyframe_index, n, detail=f"{n} matches")
        else:
            seed = ((int(frame.seq) & 0xFFFFFFFF) << 16) ^ (keyframe_index & 0xFFFF)
            fit = self.fit(live.ground[m.query], keyframe.ground[m.train], height_m, seed)
            if fit is not None and self.cfg.tilt_refine and live.rays is not None and \
                    abs(height_m / keyframe.height_m - 1.0) <= self.cfg.tilt_height_ratio:
                fit = refine_tilt(fit, live.rays[m.query], live.roll, live.pitch, height_m, keyframe.ground[m.train],
                                  self.threshold_m(height_m), max_tilt_rad=math.radians(self.cfg.tilt_max_deg),
                                  prior_rad=math.radians(self.cfg.tilt_prior_deg),
                                  sigma_floor_m=0.5 * height_m / self.focal_px)
            res = self.judge(fit, n, height_m, t, keyframe_index, tracking=self._gate_centre(predicted) is not None)
        if self.cfg.ambiguity_checks and isinstance(res, NoFix) and \
                res.reason in (NoFixReason.TOO_FEW_MATCHES, NoFixReason.NO_CONSENSUS):
            why = self.repetition_problem(m, keyframe)
            if why:
                return NoFix(t, NoFixReason.AMBIGUOUS, keyframe_index, n, res.inliers, res.consensus,
                             detail=f"repetitive ground: {why}; {res.detail}")
        return res

    def locate(self, frame: Frame, attitude: Attitude, height_m: float, keyframe: GroundFeatures,
               keyframe_index: int = -1, predicted: Sequence[float] | None = None) -> Fix | NoFix:
        """Position of this frame relative to `keyframe`; never raises on bad input.

        height_m: vertical height above ground (geometry.vertical_height of the slant range).
        predicted: optional expected (dx, dy) or (dx, dy, dyaw) of the Fix; matches whose implied
        offset is far from it are not considered. Fix.dx, dy: the current camera's nadir point
        relative to the keyframe's, in the keyframe's level heading frame; dyaw = current yaw −
        keyframe yaw. Fitted as P_kf = R(dyaw) P_cur + (dx, dy).
        """
        try:
            live = self.prepare(frame, attitude, height_m)
            if isinstance(live, NoFix):
                return live
            return self.solve(live, frame, float(height_m), keyframe, keyframe_index, predicted)
        except cv2.error as e:  # OpenCV refused the image data
            return NoFix(_time_of(frame), NoFixReason.IMAGE_INVALID, keyframe_index, detail=f"OpenCV: {e}")

    def locate_best(self, frame: Frame, attitude: Attitude, height_m: float, keyframes: Sequence[GroundFeatures],
                    predicted: Sequence[float] | None = None, neighbours: int = 2) -> Fix | NoFix:
        """Locate against the keyframe just below the current height; try `neighbours` keyframes on
        either side (nearest first) when it gives no fix. The live frame is processed once.
        Returns the first Fix, or the NoFix of the primary keyframe."""
        t = _time_of(frame)
        if not keyframes:
            return NoFix(t, NoFixReason.NO_KEYFRAME)
        try:
            live = self.prepare(frame, attitude, height_m)
            if isinstance(live, NoFix):
                return live
            first: NoFix | None = None
            heights = [k.height_m if isinstance(k, GroundFeatures) else math.nan for k in keyframes]
            for idx in keyframe_order(heights, float(height_m), neighbours):
                res = self.solve(live, frame, float(height_m), keyframes[idx], idx, predicted)
                if isinstance(res, Fix):
                    return res
                first = first or res
            return first if first is not None else NoFix(t, NoFixReason.NO_KEYFRAME)
        except cv2.error as e:
            return NoFix(t, NoFixReason.IMAGE_INVALID, detail=f"OpenCV: {e}")


def keyframe_order(heights: Sequence[float], height_m: float, neighbours: int = 2) -> list[int]:
    """Keyframe indices to try: the one just below `height_m` (the lowest if all are above), then
    alternately the next above and the next below, up to `neighbours` on each side. Keyframes
    with a non-finite height are never chosen."""
    h = np.asarray(heights, dtype=np.float64).reshape(-1)
    usable = np.flatnonzero(np.isfinite(h))
    if usable.size == 0:
        return []
    order = usable[np.argsort(h[usable], kind="stable")]
    sorted_h = h[order]
    pos = max(int(np.searchsorted(sorted_h, height_m, side="right")) - 1, 0)
    out = [int(order[pos])]
    for k in range(1, neighbours + 1):
        for p in (pos + k, pos - k):
            if 0 <= p < len(order):
                out.append(int(order[p]))
    return out
