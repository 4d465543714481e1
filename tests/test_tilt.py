"""The tilt refinement of the rigid fit: an attitude error of the live frame (bias, timing, a tilted camera
mount seen from another heading) costs consensus and position in a rigid fit, and not in the refined one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import VisionConfig
from companion.geometry import R_BODY_CAM, r_level_body, r_world_body
from companion.sim.field import Mount, euler_zyx
from companion.sim.render import Renderer, SensorEffects
from companion.sim.world import World
from companion.types import Attitude, Fix, Frame
from companion.vision.camera import load_camera
from companion.vision.ground import ground_points
from companion.vision.localizer import Localizer
from companion.vision.rigid import ransac_rigid
from companion.vision.tilt import refine_tilt

H = 6.0


def _scene(roll_err: float, n: int = 400, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Keyframe ground points, and the live camera's rays of the same points seen from (0.3, 0.2) m, yaw
    0.4 rad, level; the live ground points as computed with a roll `roll_err` off."""
    rng = np.random.default_rng(seed)
    ground = rng.uniform(-1.5 * H, 1.5 * H, (n, 2))  # keyframe frame: camera at the origin, yaw 0
    cam, yaw = np.array([0.3, 0.2]), 0.4
    c, s = math.cos(yaw), math.sin(yaw)
    rel = (ground - cam) @ np.array([[c, -s], [s, c]])  # into the live camera's heading frame
    level = np.column_stack([rel, np.full(n, H)])
    rays = level @ (r_level_body(0.0, 0.0) @ R_BODY_CAM)  # level = rays @ rot.T
    live, valid = ground_points(rays, roll_err, 0.0, H)
    assert valid.all()
    return ground, rays, live, yaw


def test_refinement_recovers_consensus_and_position_under_a_roll_error() -> None:
    ground, rays, live, _ = _scene(math.radians(1.5))
    thr = 0.012 * H
    rigid = ransac_rigid(live, ground, thr, seed=3)
    assert rigid is not None
    refined = refine_tilt(rigid, rays, math.radians(1.5), 0.0, H, ground, thr, max_tilt_rad=math.radians(4.0),
                          prior_rad=math.radians(2.0))
    true_t = np.array([0.3, 0.2])
    assert rigid.n_inliers < 0.75 * len(ground)  # the rigid fit loses the wide-angle points ...
    assert np.linalg.norm(rigid.t - true_t) > 0.1  # ... and is h·δ ≈ 16 cm off
    assert refined.n_inliers >= 0.98 * len(ground)
    assert np.linalg.norm(refined.t - true_t) < 0.005
    assert math.degrees(refined.droll) == pytest.approx(-1.5, abs=0.05)


def test_refinement_leaves_an_exact_fit_alone_and_gives_up_beyond_its_bound() -> None:
    ground, rays, live, _ = _scene(0.0)
    thr = 0.012 * H
    rigid = ransac_rigid(live, ground, thr, seed=3)
    assert rigid is not None
    refined = refine_tilt(rigid, rays, 0.0, 0.0, H, ground, thr, max_tilt_rad=math.radians(4.0),
                          prior_rad=math.radians(2.0))
    assert np.linalg.norm(refined.t - rigid.t) < 1e-3 and abs(refined.droll) < 1e-4
    ground, rays, live, _ = _scene(math.radians(1.5))
    rigid = ransac_rigid(live, ground, thr, seed=3)
    assert rigid is not None
    bounded = refine_tilt(rigid, rays, math.radians(1.5), 0.0, H, ground, thr, max_tilt_rad=math.radians(0.5),
                          prior_rad=math.radians(2.0))
    assert bounded is rigid


def test_random_matches_gain_nothing() -> None:
    ground, rays, live, _ = _scene(0.0)
    rng = np.random.default_rng(9)
    shuffled = ground[rng.permutation(len(ground))]
    thr = 0.012 * H
    rigid = ransac_rigid(live, shuffled, thr, seed=3)
    if rigid is None:
        return
    refined = refine_tilt(rigid, rays, 0.0, 0.0, H, shuffled, thr, max_tilt_rad=math.radians(4.0),
                          prior_rad=math.radians(2.0))
    assert refined.n_inliers < 0.05 * len(ground)


@pytest.mark.parametrize("tilt_refine, limit_m", [(True, 0.04), (False, None)])
def test_a_tilted_mount_seen_from_the_reversed_heading(tilt_refine: bool, limit_m: float | None) -> None:
    """Rendered: a camera mounted 2° off the body axis, a keyframe taken at heading 0 and a live frame
    at heading 180° (the heading of a vehicle that comes home facing along its last leg, before the
    landing turns it), 0.3 m beside it, 6 m up. Rigid only, the fix is 2·h·tan 2° ≈ 0.42 m off; refined,
    within 4 cm (2.7 cm here; the heading alignment removes the rest before the vehicle is low)."""
    cam = load_camera("fisheye")
    loc = Localizer(cam, VisionConfig(tilt_refine=tilt_refine))
    world = World.default()
    mount = Mount(tilt_deg=2.0, azimuth_deg=60.0).rotation()
    r = Renderer(cam, world, SensorEffects(), seed=3)

    def image(pos: list[float], yaw: float) -> np.ndarray:
        return r.render(pos, *euler_zyx(r_world_body(0.0, 0.0, yaw) @ mount))

    kf = loc.describe(image([0.0, 0.0, -H], 0.0), 0.0, 0.0, H)
    live_img = image([0.3, 0.2, -H - 0.05], math.pi)
    res = loc.locate(Frame(1.0, live_img, 1), Attitude(1.0, 0.0, 0.0, math.pi), H + 0.05, kf)
    assert isinstance(res, Fix)
    err = math.hypot(res.dx - 0.3, res.dy - 0.2)
    if limit_m is not None:
        assert err <= limit_m
    else:
        assert err > 0.2  # 2·h·tan 2° ≈ 0.42 m: the effect the refinement removes
