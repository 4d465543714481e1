"""Frame conventions shared by every module, and the rotations between them.

World / local frame: NED (north, east, down) in metres; flat ground is down = 0 in the simulator,
so a vehicle 5 m up has down = -5.
Body frame: FRD (forward, right, down). Attitude is ZYX Euler: R_world_body = Rz(yaw) @ Ry(pitch) @ Rx(roll).
Camera frame: OpenCV (x right, y down, z along the optical axis). The camera looks straight down with
the top of the image towards the vehicle's nose: camera x = body right, camera y = body backward,
camera z = body down (R_BODY_CAM below).
"Level heading frame" of an image: origin at the camera centre's nadir point on the ground, x forward
along the vehicle heading, y to the right, both horizontal (roll and pitch removed, yaw kept).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: Columns are the camera axes expressed in the body frame.
R_BODY_CAM: F64 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> F64:
    """Rotation about x by `a` radians (active, right-handed)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> F64:
    """Rotation about y by `a` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> F64:
    """Rotation about z by `a` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_2d(a: float) -> F64:
    """2-D rotation by `a` radians."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def r_world_body(roll: float, pitch: float, yaw: float) -> F64:
    """Body-to-world (NED) rotation for ZYX Euler angles in radians."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def r_level_body(roll: float, pitch: float) -> F64:
    """Body-to-level-heading rotation: roll and pitch removed, yaw kept as the frame's heading."""
    return rot_y(pitch) @ rot_x(roll)


def r_world_cam(roll: float, pitch: float, yaw: float) -> F64:
    """Camera-to-world (NED) rotation of the downward camera."""
    return r_world_body(roll, pitch, yaw) @ R_BODY_CAM


def wrap_pi(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def vertical_height(slant_m: float, roll: float, pitch: float) -> float:
    """Height above flat ground from a body-fixed downward rangefinder's slant range."""
    return slant_m * math.cos(roll) * math.cos(pitch)
