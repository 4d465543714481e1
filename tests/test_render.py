"""Renderer and world: exact geometry, determinism, objects, sensor effects, world files, texture."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.geometry import r_world_cam
from companion.sim.mipatlas import MipAtlas
from companion.sim.render import Renderer, SensorEffects, pixel_rays
from companion.sim.texture import bake_surface
from companion.sim.world import SKY_GREY, World
from companion.sim.worldspec import LayerSpec, WorldError, WorldSpec, parse_world
from companion.vision.camera import load_camera
from companion.vision.undistort import Undistorter

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="module")
def fisheye():
    return load_camera("fisheye")


@pytest.fixture(scope="module")
def default_world() -> World:
    return World.default()


def _dot_world(h: float, point_ne: tuple[float, float], sigma_m: float) -> World:
    """Black ground with one Gaussian dot at a known world position (no detail layer)."""
    gsd = h / 374.0
    size = 2048
    img = np.zeros((size, size), np.float32)
    origin = (size / 2 - 0.5, size / 2 - 0.5)
    col = origin[0] + point_ne[1] / gsd
    row = origin[1] - point_ne[0] / gsd
    yy, xx = np.mgrid[0:size, 0:size]
    img = 250.0 * np.exp(-((xx - col) ** 2 + (yy - row) ** 2) / (2 * (sigma_m / gsd) ** 2))
    spec = WorldSpec(site=LayerSpec("dot", gsd, origin_px=origin), surface=None)
    return World(spec, site_image=np.clip(np.rint(img), 0, 255).astype(np.uint8))


@pytest.mark.slow
@pytest.mark.parametrize("h", [0.3, 1.0, 3.0, 12.0])
def test_marked_ground_point_appears_where_the_model_predicts(fisheye, h: float) -> None:
    rng = np.random.default_rng(int(h * 10))
    errors = []
    for _ in range(3):
        roll, pitch = np.radians(rng.uniform(-20, 20, 2))
        yaw = rng.uniform(-math.pi, math.pi)
        # a ground point seen up to ~60 deg off the optical axis
        off = rng.uniform(0.0, 1.5 * h)
        ang = rng.uniform(-math.pi, math.pi)
        pos = np.array([0.07 * h, -0.05 * h, -h])
        point = np.array([pos[0] + off * math.cos(ang), pos[1] + off * math.sin(ang), 0.0])
        r = math.hypot(off, h)
        sigma = 3.0 * (r / 374.0) * (r / h)  # ~3 pixel footprints, so the dot spans several pixels
        world = _dot_world(h, (point[0], point[1]), sigma)
        ren = Renderer(fisheye, world, SensorEffects.none())
        p_cam = (point - pos) @ r_world_cam(roll, pitch, yaw)
        uv, ok = fisheye.project(p_cam.reshape(1, 3))
        if not ok[0]:
            continue
        img = ren.render(pos, roll, pitch, yaw).astype(np.float64)
        u0, v0 = uv[0]
        rad = 25
        r0, r1 = int(v0) - rad, int(v0) + rad + 1
        c0, c1 = int(u0) - rad, int(u0) + rad + 1
        win = img[max(r0, 0):r1, max(c0, 0):c1]
        win = np.where(win > 0.05 * win.max(), win, 0.0)
        vv, uu = np.mgrid[max(r0, 0):r1, max(c0, 0):c1]
        assert win.sum() > 0, "the dot is not in the image"
        cu, cv = (win * uu).sum() / win.sum(), (win * vv).sum() / win.sum()
        errors.append(math.hypot(cu - u0, cv - v0))
    assert errors, "no test point was inside the field of view"
    assert max(errors) < 0.5, errors


def test_render_is_deterministic_and_seeded(fisheye, default_world) -> None:
    poses = [([0.0, 0.0, -2.0], 0.02, -0.01, 0.3), ([0.3, -0.2, -1.5], -0.05, 0.04, 1.0)]
    a = Renderer(fisheye, default_world, seed=3)
    b = Renderer(fisheye, default_world, seed=3)
    c = Renderer(fisheye, default_world, seed=4)
    ia = [a.render(*p) for p in poses]
    ib = [b.render(*p) for p in poses]
    ic = [c.render(*p) for p in poses]
    for x, y in zip(ia, ib, strict=True):
        assert np.array_equal(x, y)
    assert not np.array_equal(ia[0], ic[0])
    # noise differs from frame to frame (not a fixed pattern)
    assert not np.array_equal(a.render(*poses[0]), ia[0])


def test_effects_on_by_default_and_none_is_exact(fisheye, default_world) -> None:
    pose = ([0.0, 0.0, -2.0], 0.0, 0.0, 0.0)
    clean = Renderer(fisheye, default_world, SensorEffects.none())
    noisy = Renderer(fisheye, default_world)
    i0, i1 = clean.render(*pose), clean.render(*pose)
    assert np.array_equal(i0, i1)
    n = noisy.render(*pose).astype(np.float64)
    mask = fisheye.valid_mask()
    centre = np.zeros_like(mask)
    centre[450:650, 450:650] = True
    diff = n[centre] - i0[centre]
    assert 1.0 < diff.std() < 12.0  # Gaussian + shot noise of a few grey levels
    # vignetting darkens the rim relative to the centre
    ring = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((60, 60), np.uint8)).astype(bool)
    assert (n[ring].mean() / n[centre].mean()) < (i0[ring].mean() / i0[centre].mean())
    # pixels outside the lens circle are black
    assert (n[~mask] == 0).all() and (i0[~mask] == 0).all()
    # exposure scales brightness
    bright = clean.render(*pose, exposure=1.5).astype(np.float64)
    assert bright[centre].mean() > 1.3 * i0[centre].mean()


def test_motion_blur_from_body_rates(fisheye, default_world) -> None:
    r = Renderer(fisheye, default_world, SensorEffects(noise_sigma=0, shot_noise=0, vignetting=0,
                                                        exposure_jitter=0, illumination_drift=0,
                                                        motion_blur_exposure_s=0.01))
    still = r.render([0, 0, -1.0], 0, 0, 0).astype(np.float64)
    moving = r.render([0, 0, -1.0], 0, 0, 0, body_rates=(0.0, 0.0, 2.0)).astype(np.float64)  # yaw 115 deg/s
    def sharp(im: np.ndarray) -> float:
        return float(np.abs(cv2.Laplacian(im[300:800, 300:800], cv2.CV_64F)).mean())
    assert sharp(moving) < 0.8 * sharp(still)


def test_box_objects_and_height(fisheye, default_world) -> None:
    w = default_world
    van = w.boxes["van"]
    assert w.height_at(van.north, van.east) == pytest.approx(2.0)
    assert w.height_at(van.north + 10, van.east) == 0.0
    r = Renderer(fisheye, w, SensorEffects.none())
    above = [van.north, van.east, -6.0]
    with_van = r.render(above, 0, 0, 0)
    w.move_object("van", van.north + 30.0, van.east, 0.0)
    try:
        without = r.render(above, 0, 0, 0)
        assert w.height_at(van.north, van.east) == 0.0
    finally:
        w.move_object("van", van.north, van.east, math.radians(van.yaw_deg))
    # the van fills the centre of the view: the image changed there, and not far away from it
    c = slice(500, 600)
    assert np.abs(with_van[c, c].astype(int) - without[c, c]).mean() > 10
    # box tops are seen; the predicted pixel of the van's roof centre lies on the box
    uv, ok = r.ground_point_pixel([van.north, van.east, -2.0], above, 0, 0, 0)
    assert ok
    u, v = np.rint(uv).astype(int)
    assert with_van[v, u] != without[v, u]
    with pytest.raises(KeyError):
        w.move_object("nothing", 0, 0, 0)


def test_ground_pipeline_matches_per_point_sampling(fisheye) -> None:
    # the packed float32 pipeline against the world's own float64 sampler at the rays' ground points
    w = World.default()
    w.remove_object("van")
    r = Renderer(fisheye, w, SensorEffects.none())
    rng = np.random.default_rng(7)
    vv, uu = np.nonzero(fisheye.valid_mask())
    for pos, roll, pitch, yaw in (([0.3, -0.2, -0.5], 0.05, -0.1, 0.4), ([12.0, 40.0, -3.0], -0.2, 0.15, 2.5),
                                  ([-150.0, 75.0, -11.0], 0.1, 0.3, -1.2)):
        img = r.render(pos, roll, pitch, yaw)
        pick = rng.choice(vv.size, 4000, replace=False)
        px = np.stack([uu[pick], vv[pick]], 1).astype(np.float64)
        rays, alpha = pixel_rays(fisheye, px)
        d = rays @ r_world_cam(roll, pitch, yaw).T
        ok = d[:, 2] > 0.2  # ground well below the horizon
        h = -pos[2]
        t = h / d[ok, 2]
        ground = np.asarray(pos[:2]) + d[ok, :2] * t[:, None]
        want = w.sample_ground(ground[:, 0], ground[:, 1], alpha[ok] * h / d[ok, 2] ** 2).astype(int)
        got = img[vv[pick][ok], uu[pick][ok]].astype(int)
        close = np.abs(got - want) <= 1  # rounding; a level boundary a hair away may flip a pixel
        assert close.mean() > 0.995, (pos, close.mean())


def test_rays_that_miss_the_ground_see_the_sky(fisheye) -> None:
    # tilted 17°, the 185° lens sees past the horizon: rays pointing up show the sky grey exactly, rays
    # a hair below the horizon show ground (the sky is chosen per pixel, not per region)
    w = World.default()
    w.remove_object("van")
    r = Renderer(fisheye, w, SensorEffects.none())
    roll, pitch, yaw = 0.0, 0.3, 0.7
    img = r.render([3.0, -2.0, -4.0], roll, pitch, yaw)
    vv, uu = np.nonzero(fisheye.valid_mask())
    rays, _ = fisheye.unproject(np.stack([uu, vv], 1).astype(np.float64))
    dz = (rays @ r_world_cam(roll, pitch, yaw).T)[:, 2]
    got = img[vv, uu]
    up, near_ground = dz < -1e-4, (dz > 1e-3) & (dz < 0.2)
    assert up.sum() > 5000 and near_ground.sum() > 5000
    assert np.all(got[up] == SKY_GREY)
    assert (got[near_ground] == SKY_GREY).mean() < 0.02


def test_mip_levels_keep_features_in_place() -> None:
    # a blob seen through every level of the atlas stays where it is on the ground (a half-texel slip
    # of level 3 would move it by 3.5 level-0 texels), and the limit point reads the limit value
    size, x0, y0, sigma = 256, 100.3, 57.8, 8.0
    yy, xx = np.mgrid[0:size, 0:size]
    img = 40.0 + 200.0 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * sigma**2))
    atlas = MipAtlas(np.clip(np.rint(img), 0, 255).astype(np.uint8), limit_value=201)
    assert atlas.max_level >= 3
    gy, gx = np.mgrid[-40:40.01:0.5, -40:40.01:0.5]
    fx, fy = ((x0 + gx) / size).ravel(), ((y0 + gy) / size).ravel()
    for level in range(atlas.max_level + 1):
        v = atlas.sample(fx, fy, np.full(fx.size, level)).astype(np.float64) - 40.0
        v = np.where(v > 5.0, v, 0.0)
        cx, cy = (v * gx.ravel()).sum() / v.sum(), (v * gy.ravel()).sum() / v.sum()
        assert math.hypot(cx, cy) < 0.1 + 0.1 * 2**level, (level, cx, cy)  # a slip is 0.5·2^L − 0.5
    assert cv2.remap(atlas.atlas, np.float32([[1e-20]]), np.float32([[1e-20]]), cv2.INTER_LINEAR)[0, 0] == 201


def test_box_is_painted_where_rays_hit_it(fisheye) -> None:
    # low beside the van, which reaches past the edge of the field of view: every lens pixel whose ray
    # meets the box (exact float64 slab test) shows it, and no other pixel does
    w = World.default()
    van = w.boxes["van"]
    r = Renderer(fisheye, w, SensorEffects.none())
    pos = np.array([van.north - 3.5, van.east + 2.5, -1.2])
    with_van = r.render(pos, 0.05, -0.03, 0.8)
    w.move_object("van", van.north + 500.0, van.east, 0.0)
    try:
        without = r.render(pos, 0.05, -0.03, 0.8)
    finally:
        w.move_object("van", van.north, van.east, math.radians(van.yaw_deg))
    mask = fisheye.valid_mask()
    vv, uu = np.nonzero(mask)
    rays, _ = fisheye.unproject(np.stack([uu, vv], 1).astype(np.float64))
    c, s = math.cos(math.radians(van.yaw_deg)), math.sin(math.radians(van.yaw_deg))
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    d = rays @ (rot @ r_world_cam(0.05, -0.03, 0.8)).T
    o = rot @ (pos - [van.north, van.east, 0.0])
    lo = np.array([-van.length_m / 2, -van.width_m / 2, -van.height_m])
    hi = np.array([van.length_m / 2, van.width_m / 2, 0.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    t_near, t_far = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
    hits = (t_near <= t_far) & (t_near > 0)
    changed = with_van[vv, uu] != without[vv, uu]
    rim = cv2.erode(mask.astype(np.uint8), np.ones((21, 21), np.uint8))[vv, uu] == 0
    assert hits.sum() > 20000 and (hits & rim).sum() > 200  # the van is large and is cut by the lens edge
    assert (hits & ~changed).sum() < 0.01 * hits.sum()  # a van texel may equal the ground behind it
    assert (changed & ~hits).sum() < 0.002 * hits.sum()  # at most its outline, a pixel wide


def test_renderers_sharing_precomputation_render_alike(fisheye, default_world) -> None:
    a = Renderer(fisheye, default_world, SensorEffects(), seed=5)
    b = a.with_effects(SensorEffects.none())
    c = Renderer(fisheye, default_world, SensorEffects.none(), seed=5)
    pose = ([0.2, 0.1, -2.5], 0.04, -0.02, 1.1)
    assert np.array_equal(b.render(*pose), c.render(*pose))
    assert not np.array_equal(a.render(*pose), c.render(*pose))


@pytest.mark.slow
def test_patches_change_height_and_image(fisheye) -> None:
    w = World.from_file(ROOT / "config" / "worlds" / "patio.toml")
    step, pit = w.patches["step"], w.patches["pit"]
    assert w.height_at(step.north, step.east) == pytest.approx(0.15)
    assert w.height_at(pit.north, pit.east) == pytest.approx(-0.3)
    r = Renderer(fisheye, w, SensorEffects.none())
    pos = [pit.north, pit.east, -1.0]
    img = r.render(pos, 0, 0, 0)
    w.remove_object("pit")
    flat = r.render(pos, 0, 0, 0)
    assert np.abs(img[500:600, 500:600].astype(int) - flat[500:600, 500:600]).mean() > 5


def test_orb_finds_enough_features_on_undistorted_views(fisheye, default_world) -> None:
    r = Renderer(fisheye, default_world)
    und = Undistorter(fisheye, 480, 480, 120.0)
    orb = cv2.ORB_create(1000)
    for h in (0.5, 2.0, 10.0):
        view = und.apply(r.render([0.0, 0.0, -h], 0.03, -0.02, 0.4))
        kps = orb.detect(view, None)
        assert len(kps) >= 500, (h, len(kps))


def test_world_files_are_validated(tmp_path: Path) -> None:
    base = {"site": {"image": "textures/site_park_brighton_DJI_0027_2000.jpg", "gsd_m_per_px": 0.0342}}
    parse_world(base)
    with pytest.raises(WorldError, match="'site'"):
        parse_world({})
    with pytest.raises(WorldError, match="'colour'"):
        parse_world({**base, "colour": 1})
    with pytest.raises(WorldError, match="'gsd_m_per_px'"):
        parse_world({"site": {"image": "x.jpg", "gsd_m_per_px": float("nan")}})
    with pytest.raises(WorldError, match="'height_m'"):
        parse_world({**base, "box": [{"name": "b", "north": 0, "east": 0, "height_m": -1}]})
    with pytest.raises(WorldError, match="'north'"):
        parse_world({**base, "patch": [{"name": "p", "east": 0}]})
    with pytest.raises(WorldError, match="duplicate"):
        parse_world({**base, "box": [{"name": "b", "north": 0, "east": 0}, {"name": "b", "north": 1, "east": 0}]})
    bad = tmp_path / "w.toml"
    bad.write_text('[site]\nimage = "nope.png"\ngsd_m_per_px = 0.01\n')
    with pytest.raises(WorldError, match=r"nope\.png"):
        World.from_file(bad)
    bad.write_text("[site\n")
    with pytest.raises(WorldError, match="cannot read"):
        World.from_file(bad)


def test_shipped_worlds_load_and_match_config() -> None:
    pkg = ROOT / "companion" / "assets" / "worlds"
    names = sorted(p.name for p in (ROOT / "config" / "worlds").glob("*.toml"))
    assert "default.toml" in names and len(names) >= 4
    for n in names:
        assert (pkg / n).read_text() == (ROOT / "config" / "worlds" / n).read_text()
        parse_world(__import__("tomllib").loads((pkg / n).read_text()))


def test_assets_are_small_and_licensed() -> None:
    assets = ROOT / "companion" / "assets"
    total = sum(p.stat().st_size for p in assets.rglob("*") if p.is_file())
    assert total <= 10 * 1024 * 1024
    lic = (assets / "LICENSES.md").read_text()
    for p in (assets / "textures").iterdir():
        assert p.name in lic, f"{p.name} has no licence note"
    assert "BSD" in lic and "CC BY 3.0" in lic and "Piero Toffanin" in lic


def test_baked_surface_does_not_repeat_the_tile() -> None:
    rng = np.random.default_rng(0)
    tile = cv2.GaussianBlur((rng.random((256, 256)) * 255).astype(np.float32), (0, 0), 2)
    tile = cv2.normalize(tile, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    canvas = bake_surface(tile, 0.002, 0.002, 1024, seed=1, patch_m=0.3)
    assert canvas.shape == (1024, 1024)
    # the canvas is seamless (periodic) and is not a translate of the source tile anywhere
    a = canvas.astype(np.float32)
    assert np.abs(a[0] - a[-1]).mean() < 3 * np.abs(a[0] - a[1]).mean() + 1
    res = cv2.matchTemplate(a, tile[64:192, 64:192].astype(np.float32), cv2.TM_CCOEFF_NORMED)
    assert res.max() < 0.9
    assert np.array_equal(canvas, bake_surface(tile, 0.002, 0.002, 1024, seed=1, patch_m=0.3))


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data not present")
def test_orb_on_surfaces_from_shared_data(fisheye) -> None:
    und = Undistorter(fisheye, 480, 480, 120.0)
    orb = cv2.ORB_create(1000)
    for name, gsd in (("gravel_dirt-trail_polyhaven-rocky_trail_1k.jpg", 0.0012),
                      ("soil_mud-pebbles_polyhaven-brown_mud_rocks_01_1k.jpg", 0.001)):
        w = World.from_surface(SHARED / name, gsd, seed=1)
        r = Renderer(fisheye, w)
        for h in (0.5, 2.0, 10.0):
            n = len(orb.detect(und.apply(r.render([0, 0, -h], 0.02, 0.01, 0.2)), None))
            assert n >= 500, (name, h, n)
