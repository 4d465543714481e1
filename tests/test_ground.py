"""Ground projection: exact ray/plane intersection vs the thesis' small-angle form (eqs. 3.2–3.4)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.geometry import R_BODY_CAM, r_level_body, vertical_height
from companion.vision.ground import ground_points, ground_points_small_angle, pinhole_rays

F = 300.0
K = np.array([[F, 0.0, 320.0], [0.0, F, 240.0], [0.0, 0.0, 1.0]])


def _image_of_ground(points_level: np.ndarray, roll: float, pitch: float, height: float) -> np.ndarray:
    """Pinhole pixels of ground points given in the level heading frame (the inverse problem)."""
    p = np.column_stack((points_level, np.full(len(points_level), height)))
    cam = p @ (r_level_body(roll, pitch) @ R_BODY_CAM)  # level -> camera (rows): R^T applied
    uv = cam[:, :2] / cam[:, 2:3]
    return np.column_stack((uv[:, 0] * F + K[0, 2], uv[:, 1] * F + K[1, 2]))


@pytest.mark.parametrize(("roll", "pitch", "height"), [(0.0, 0.0, 3.0), (0.2, -0.1, 5.0), (-0.26, 0.26, 1.2)])
def test_exact_projection_recovers_ground_points(roll: float, pitch: float, height: float) -> None:
    rng = np.random.default_rng(0)
    truth = rng.uniform(-0.6 * height, 0.6 * height, (200, 2))
    px = _image_of_ground(truth, roll, pitch, height)
    pts, valid = ground_points(pinhole_rays(px, K), roll, pitch, height)
    assert valid.all()
    np.testing.assert_allclose(pts, truth, atol=1e-9 * height)


def test_axes_follow_the_level_heading_frame() -> None:
    # Top of the image is the nose: a pixel above the centre sees ground ahead (x > 0); right is right.
    pts, _ = ground_points(pinhole_rays(np.array([[320.0, 140.0], [420.0, 240.0]]), K), 0.0, 0.0, 2.0)
    assert pts[0, 0] > 0 and abs(pts[0, 1]) < 1e-12
    assert pts[1, 1] > 0 and abs(pts[1, 0]) < 1e-12
    # Nose up (positive pitch) turns the belly forward: the image centre sees ground ahead.
    centre, _ = ground_points(np.array([[0.0, 0.0, 1.0]]), 0.0, math.radians(10), 4.0)
    assert centre[0, 0] == pytest.approx(4.0 * math.tan(math.radians(10)))
    # Right wing down turns the belly left.
    centre, _ = ground_points(np.array([[0.0, 0.0, 1.0]]), math.radians(10), 0.0, 4.0)
    assert centre[0, 1] == pytest.approx(-4.0 * math.tan(math.radians(10)))


def test_rays_that_miss_the_ground_are_flagged() -> None:
    rays = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 1.0]])
    pts, valid = ground_points(rays, 0.0, 0.0, 2.0)
    assert valid.tolist() == [True, False, False, False]
    assert np.isnan(pts[1:]).all()


def test_small_angle_form_agrees_level_and_diverges_with_tilt() -> None:
    h = 5.0
    rng = np.random.default_rng(1)
    truth = rng.uniform(-0.4 * h, 0.4 * h, (300, 2))

    def worst_error(roll: float, pitch: float, truth_pts: np.ndarray) -> float:
        px = _image_of_ground(truth_pts, roll, pitch, h)
        approx = ground_points_small_angle(px - K[:2, 2], F, roll, pitch, h)
        exact, _ = ground_points(pinhole_rays(px, K), roll, pitch, h)
        np.testing.assert_allclose(exact, truth_pts, atol=1e-9)
        return float(np.max(np.linalg.norm(approx - truth_pts, axis=1)))

    # Level: identical to the exact projection for a pinhole camera.
    assert worst_error(0.0, 0.0, truth) < 1e-9
    # Near nadir, at 2°, the reference is good to a fraction of a percent of height ...
    near = rng.uniform(-0.05 * h, 0.05 * h, (100, 2))
    assert worst_error(math.radians(2), math.radians(-2), near) < 0.004 * h
    # ... but at the tilts of a real flight it is off by far more than the 1 %-of-height budget,
    # and it gets worse with tilt and with distance from the optical axis.
    errs = [worst_error(math.radians(a), math.radians(a), truth) for a in (2, 5, 10, 15)]
    assert all(b > a for a, b in itertools.pairwise(errs))
    assert errs[-1] > 0.05 * h
    assert worst_error(math.radians(10), 0.0, truth) > worst_error(math.radians(10), 0.0, near)


def test_body_fixed_rangefinder_conversion_gives_the_plane_distance() -> None:
    # A rangefinder along body z measures the slant range; the vertical height is what ground_points takes.
    roll, pitch, h = math.radians(12), math.radians(-8), 3.0
    axis = r_level_body(roll, pitch) @ np.array([0.0, 0.0, 1.0])
    slant = h / axis[2]
    assert vertical_height(slant, roll, pitch) == pytest.approx(h)
    pts, valid = ground_points((R_BODY_CAM.T @ np.array([0.0, 0.0, 1.0]))[None, :] * slant, roll, pitch,
                               vertical_height(slant, roll, pitch))
    assert valid[0]
    np.testing.assert_allclose(pts[0], axis[:2] * slant, atol=1e-12)
