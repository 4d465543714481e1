"""The renderer's shortcuts give what the long way gives: the blur bound, the ray-cone culling of
objects, and the field pass's combined light-and-downwash lookup."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.geometry import R_BODY_CAM, r_world_cam
from companion.sim.render import Renderer, SensorEffects
from companion.sim.render.objects import _object_frame
from companion.sim.scene import FieldScene
from companion.sim.world import World
from companion.sim.worldspec import Box
from companion.vision.camera import load_camera


@pytest.fixture(scope="module")
def fisheye():
    return load_camera("fisheye")


@pytest.fixture(scope="module")
def renderer(fisheye) -> Renderer:
    return Renderer(fisheye, World.default(), SensorEffects.none(), seed=1)


def _largest_motion(ren: Renderer, rates: np.ndarray, exposure_s: float) -> float:
    """The largest image motion of any packed pixel, from the full flow field (the long way)."""
    w = R_BODY_CAM.T @ rates * exposure_s
    fx, fy, fz, _ = ren._unit_flows()
    return float(np.abs(w[0] * fx.astype(np.float64) + w[1] * fy + w[2] * fz).max())


def test_blur_is_skipped_exactly_when_no_pixel_moves_half_a_pixel(renderer) -> None:
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(6):
        d = rng.normal(0.0, 1.0, 3)
        d /= np.linalg.norm(d)
        unit = _largest_motion(renderer, d, 0.004)
        for target in (0.45, 0.499, 0.502, 0.6):  # rates scaled so the largest motion is `target` px
            rates = d * (target / unit)
            flow = renderer._blur_flow((float(rates[0]), float(rates[1]), float(rates[2])), 0.004)
            assert (flow is None) == (target < 0.5), (d, target)
            if flow is not None:
                assert float(np.abs(flow).max()) == pytest.approx(target, rel=1e-4)
            checked += 1
    assert checked == 24


def test_object_culling_keeps_every_tile_a_box_is_seen_in(fisheye) -> None:
    """Brute force: every packed pixel whose ray meets a box (slab test in float64 on the exact rays)
    lies in a tile that the cone test keeps; the culling also leaves most tiles out."""
    world = World.default()
    ren = Renderer(fisheye, world, SensorEffects.none(), seed=1)
    pre = ren._pre
    rays = pre["rays_t"].astype(np.float64)  # (3, N) camera axes
    rng = np.random.default_rng(7)
    for i in range(8):
        world.add_box(Box(f"b{i}", north=float(rng.uniform(-6, 6)), east=float(rng.uniform(-6, 6)),
                          yaw_deg=float(rng.uniform(0, 180)), length_m=float(rng.uniform(0.2, 4.0)),
                          width_m=float(rng.uniform(0.2, 2.0)), height_m=float(rng.uniform(0.05, 2.0))))
    for k in range(6):
        pos = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -rng.uniform(0.5, 8.0)])
        roll, pitch, yaw = math.radians(rng.uniform(-8, 8)), math.radians(rng.uniform(-8, 8)), rng.uniform(-3, 3)
        R = r_world_cam(roll, pitch, yaw)
        for b in world.boxes.values():
            rot, origin = world.object_frame(b)
            o = rot @ (pos - origin)
            lo = np.array([-b.length_m / 2, -b.width_m / 2, -b.height_m])
            hi = np.array([b.length_m / 2, b.width_m / 2, 0.0])
            d = (rot @ R) @ rays
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo[:, None] - o[:, None]) / d, (hi[:, None] - o[:, None]) / d
            t_near = np.nanmax(np.minimum(t1, t2), axis=0)
            t_far = np.nanmin(np.maximum(t1, t2), axis=0)
            seen = np.flatnonzero((t_near <= t_far) & (t_far > 0) & (pre["valid"].ravel() > 0))
            kept = set(ren._candidates(_object_frame(world, b, pos), R).tolist())
            missing = set((seen // 256).tolist()) - kept
            assert not missing, (k, b.name, sorted(missing)[:5])
            assert len(kept) < 0.5 * pre["rows"] * 4


def test_downwash_lookup_brings_the_same_light_as_the_plain_one(fisheye) -> None:
    """Low over the lawn every chunk near the vehicle takes light and displacement from one 4-channel
    lookup. With the displacement held at zero (its region still marked) the frame must equal, to the
    bit, the one of a scene without downwash, whose chunks take the light alone."""
    frames = []
    for zero_downwash in (True, False):
        world = World.default()
        scene = FieldScene.from_seed(2, world)
        assert scene.downwash is not None and world.vegetation > 0
        if zero_downwash:
            real = scene.downwash.fields

            def zero(lm, ne, height, veg, dt, out_e, out_n, real=real):  # type: ignore[no-untyped-def]
                roi = real(lm, ne, height, veg, dt, out_e, out_n)
                assert roi is not None  # low over grass: a displaced region
                x0, y0, x1, y1 = roi
                out_e[y0:y1, x0:x1] = 0.0
                out_n[y0:y1, x0:x1] = 0.0
                return roi

            scene.downwash.fields = zero  # type: ignore[method-assign]
        else:
            scene.downwash = None
        ren = Renderer(fisheye, world, SensorEffects.none(), seed=1, scene=scene)
        out = []
        for i, h in enumerate((0.4, 0.8, 1.5)):
            pos = [0.1, -0.2, -(h + world.plane_height(0.1, -0.2))]
            out.append(ren.render(pos, math.radians(2), math.radians(-3), math.radians(20), t=i / 15.0))
            if zero_downwash:
                assert ren.last_frame is not None and ren.last_frame.displacement is not None
        frames.append(out)
    for a, b in zip(*frames, strict=True):
        assert np.array_equal(a, b)
