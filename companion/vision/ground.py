"""Ground projection: camera rays to metric points on the flat ground (thesis §3.3, eqs. 3.2–3.4).

The output frame is the image's level heading frame (companion/geometry.py): origin at the camera
centre's nadir point, x forward along the heading, y right, metres. Each ray is rotated exactly by
the measured roll and pitch and intersected with the plane `height_m` below the camera; the
small-angle form of the thesis is kept as a reference to show where it stops being good enough.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_BODY_CAM, r_level_body

#: Rays flatter than this (cosine of the angle to straight down) never reach usable ground.
MIN_DOWN_COMPONENT = 1e-3


def level_rays(rays_cam: NDArray[np.floating], roll: float, pitch: float) -> NDArray[np.float64]:
    """Camera-frame rays expressed in the level heading frame (x fwd, y right, z down)."""
    rot = r_level_body(roll, pitch) @ R_BODY_CAM
    return np.asarray(rays_cam, dtype=np.float64) @ rot.T


def ground_points(rays_cam: NDArray[np.floating], roll: float, pitch: float,
                  height_m: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Intersect camera rays with the ground plane `height_m` (vertical) below the camera.

    rays_cam: (N, 3) directions in the camera frame (need not be unit length). Returns the (N, 2)
    ground points (x forward, y right, m) in the level heading frame and a mask that is False where
    the rotated ray does not point down (those points are set to NaN).
    """
    v = level_rays(np.reshape(rays_cam, (-1, 3)), roll, pitch)
    norm = np.linalg.norm(v, axis=1)
    norm[norm == 0.0] = 1.0
    vz = v[:, 2] / norm
    valid = np.isfinite(vz) & (vz > MIN_DOWN_COMPONENT)
    out = np.full((v.shape[0], 2), np.nan)
    scale = height_m / v[valid, 2]
    out[valid] = v[valid, :2] * scale[:, None]
    return out, valid


def ground_points_small_angle(px_pinhole: NDArray[np.floating], f: float, roll: float, pitch: float,
                              height_m: float) -> NDArray[np.float64]:
    """The thesis' small-angle projection (eqs. 3.2–3.4), written in this project's axes.

    px_pinhole: (N, 2) pixel offsets (u right, v down) from the principal point of a pinhole image
    with focal length f (px). With Z the slant range, eq. 3.2 gives P_z = Z cos(roll) cos(pitch),
    which is `height_m` here. Eqs. 3.3/3.4 shift each pixel by f·sin(angle) and scale by P_z / f:
        x_fwd   = (−v + f sin(pitch)) · P_z / f
        y_right = ( u − f sin(roll))  · P_z / f
    (the thesis' image axes and angle signs differ from ours; the form is the same). It ignores
    perspective foreshortening of the tilted view, so it diverges from `ground_points` as tilt
    and the angle off the optical axis grow.
    """
    p = np.asarray(px_pinhole, dtype=np.float64).reshape(-1, 2)
    x = (-p[:, 1] + f * math.sin(pitch)) * height_m / f
    y = (p[:, 0] - f * math.sin(roll)) * height_m / f
    return np.column_stack((x, y))


def pinhole_rays(px: NDArray[np.floating], k: NDArray[np.floating]) -> NDArray[np.float64]:
    """Unit camera-frame rays of pixels in a pinhole image with intrinsic matrix k."""
    p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    kk = np.asarray(k, dtype=np.float64)
    x = (p[:, 0] - kk[0, 2]) / kk[0, 0]
    y = (p[:, 1] - kk[1, 2]) / kk[1, 1]
    r = np.column_stack((x, y, np.ones_like(x)))
    return r / np.linalg.norm(r, axis=1, keepdims=True)
