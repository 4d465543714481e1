"""Refine a rigid ground fit with the live frame's roll and pitch error (a 5-parameter fit).

The ground points of a frame are its rays rotated by the measured roll and pitch and cut with the
plane the rangefinder's height below. A wrong attitude (an autopilot's attitude bias, an attitude
sample from another instant than the exposure, a camera mount that is not exactly level) moves those
points, and not uniformly: a tilt error δ shifts the point under the camera by h·δ but a point seen
at an angle θ off the nadir by h·δ/cos²θ. A rigid 2-D fit cannot absorb that, so at 1° of error
half of the correct matches of a wide view fall outside the inlier threshold (consensus drops from
0.85 to 0.5 at 6 m) and the position comes out h·δ off.

This refinement keeps the RANSAC hypothesis and solves, by Gauss-Newton on the matches near it, for
the rigid transform together with a small roll/pitch correction of the live frame (bounded, and
pulled towards zero by a prior of a few degrees). The corrected fit is kept only when it explains at
least as many matches as the rigid one. Its position is then the camera's true nadir (to the
keyframe's own attitude error, which the teach chain carries).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from companion.vision.ground import ground_points
from companion.vision.rigid import RigidFit

F64 = NDArray[np.float64]
#: step (rad) of the numerical derivative of the ground points by roll and pitch
_EPS = 1e-4
#: Gauss-Newton iterations; the first ones take matches within LOOSE × threshold (the rigid fit's
#: inliers lose the wide-angle matches the correction is meant to bring back)
_ITERATIONS = 6
_LOOSE = 2.0


def _rot(yaw: float) -> F64:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _points(rays: F64, roll: float, pitch: float, height_m: float) -> F64:
    return ground_points(rays, roll, pitch, height_m)[0]


def refine_tilt(fit: RigidFit, rays: NDArray[np.floating], roll: float, pitch: float, height_m: float,
                dst: NDArray[np.floating], threshold_m: float, *, max_tilt_rad: float, prior_rad: float,
                sigma_floor_m: float = 0.0) -> RigidFit:
    """`fit` (``dst ≈ R src + t``, src = the live rays' ground points at (roll, pitch)) refined with a
    roll/pitch correction of the live frame; `fit` itself when the correction does not explain more
    matches, would exceed `max_tilt_rad`, or the problem is degenerate."""
    rays64 = np.asarray(rays, dtype=np.float64)
    dst64 = np.asarray(dst, dtype=np.float64)
    n = rays64.shape[0]
    if n < 6 or dst64.shape != (n, 2) or not (threshold_m > 0.0 and height_m > 0.0):
        return fit
    p = np.array([float(fit.t[0]), float(fit.t[1]), fit.yaw, 0.0, 0.0])  # tx, ty, yaw, droll, dpitch
    sigma = 0.5 * threshold_m  # whitening of the match rows; the prior rows are in units of prior_rad
    for it in range(_ITERATIONS):
        g = _points(rays64, roll + p[3], pitch + p[4], height_m)
        r = _rot(p[2])
        e = g @ r.T + p[:2] - dst64
        res = np.hypot(e[:, 0], e[:, 1])
        use = np.isfinite(res) & (res < threshold_m * (_LOOSE if it < _ITERATIONS - 1 else 1.0))
        if np.count_nonzero(use) < 6:
            return fit
        gr = (_points(rays64, roll + p[3] + _EPS, pitch + p[4], height_m) - g) / _EPS
        gp = (_points(rays64, roll + p[3], pitch + p[4] + _EPS, height_m) - g) / _EPS
        m = int(np.count_nonzero(use))
        jac = np.zeros((2 * m + 2, 5))
        jac[0:2 * m:2, 0] = 1.0
        jac[1:2 * m:2, 1] = 1.0
        dyaw = g[use] @ np.array([[0.0, -1.0], [1.0, 0.0]]).T @ r.T  # d(R g)/dyaw = R J g
        jac[0:2 * m, 2] = dyaw.reshape(-1)
        jac[0:2 * m, 3] = (gr[use] @ r.T).reshape(-1)
        jac[0:2 * m, 4] = (gp[use] @ r.T).reshape(-1)
        jac[:2 * m] /= sigma
        jac[2 * m, 3] = jac[2 * m + 1, 4] = 1.0 / prior_rad
        rhs = np.concatenate([e[use].reshape(-1) / sigma, p[3:5] / prior_rad])
        if not np.all(np.isfinite(jac)):
            return fit
        step, *_ = np.linalg.lstsq(jac, -rhs, rcond=None)
        p = p + step
        if math.hypot(p[3], p[4]) > max_tilt_rad:
            return fit
    g = _points(rays64, roll + p[3], pitch + p[4], height_m)
    e = g @ _rot(p[2]).T + p[:2] - dst64
    residuals = np.hypot(e[:, 0], e[:, 1])
    inliers = np.isfinite(residuals) & (residuals < threshold_m)
    if np.count_nonzero(inliers) < max(fit.n_inliers, 6):
        return fit
    residuals = np.where(np.isfinite(residuals), residuals, np.inf)
    r_in = residuals[inliers]
    dof = max(2 * r_in.size - 5, 1)
    sigma2 = max(float((r_in ** 2).sum()) / dof, sigma_floor_m ** 2)
    cov5 = _normal_inverse(jac, sigma, sigma2)
    if cov5 is None:
        return fit
    cov = cov5[:3, :3]  # (tx, ty, yaw), as the rigid fit reports it
    return dataclasses.replace(fit, yaw=float(p[2]), t=p[:2].copy(), inliers=inliers, residuals=residuals,
                               rms_m=float(np.sqrt(np.mean(r_in ** 2))), cov=cov,
                               droll=float(p[3]), dpitch=float(p[4]))


def _normal_inverse(jac: F64, sigma: float, sigma2: float) -> F64 | None:
    """Covariance of the parameters: the whitened normal matrix's inverse, rescaled from the whitening
    sigma to the residuals' own variance (the prior rows keep their weight)."""
    a = jac.T @ jac
    try:
        inv = np.linalg.inv(a)
    except np.linalg.LinAlgError:
        return None
    cov: F64 = np.asarray(inv * (sigma2 / (sigma * sigma)), dtype=np.float64)
    return cov if np.all(np.isfinite(cov)) else None
