"""Field effects (companion.sim.scene, companion.sim.light): each one shows that it acts."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from companion.geometry import r_world_cam
from companion.sim.downwash import Downwash
from companion.sim.light import AutoExposure, CloudShadows, SunPath, solar_position
from companion.sim.render import Renderer, SensorEffects, pixel_rays
from companion.sim.scene import FieldScene, Lighting, People, Walker
from companion.sim.texture import bake_pattern
from companion.sim.world import World
from companion.sim.worldspec import LayerSpec, WorldSpec
from companion.vision.camera import load_camera
from companion.vision.undistort import Undistorter


@pytest.fixture(scope="module")
def fisheye():
    return load_camera("fisheye")


def _lawn() -> World:
    w = World.default()
    w.remove_object("van")
    return w


def _centre(img: np.ndarray, r: int = 150) -> np.ndarray:
    c = img.shape[0] // 2
    return img[c - r:c + r, c - r:c + r].astype(np.float64)


def _light_only(clouds: CloudShadows | None, exposure: AutoExposure | None, *, sun: SunPath | None = None,
                sun_to_shade: float = 4.0, shadows: bool = False) -> FieldScene:
    return FieldScene(lighting=Lighting(sun=sun or SunPath(moving=False), sun_to_shade=sun_to_shade, clouds=clouds,
                                        exposure=exposure, box_shadows=shadows, vehicle_shadow=shadows),
                      downwash=None)


def test_cloud_shadow_changes_brightness_by_the_sun_to_shade_ratio(fisheye) -> None:
    clouds = CloudShadows(cover=0.5, size_m=300.0, edge_m=30.0, seed=4)
    sunny = clouds.shadow_time(0.0, 0.0, shaded=False)
    shaded = clouds.shadow_time(0.0, 0.0, shaded=True)
    for ratio in (3.0, 5.0):
        r = Renderer(fisheye, _lawn(), SensorEffects.none(), scene=_light_only(clouds, None, sun_to_shade=ratio))
        a = _centre(r.render([0.0, 0.0, -2.0], 0, 0, 0, t=sunny)).mean()
        b = _centre(r.render([0.0, 0.0, -2.0], 0, 0, 0, t=shaded)).mean()
        assert a / b == pytest.approx(ratio, rel=0.06), (ratio, a, b)


def test_auto_exposure_recovers_with_its_time_constant(fisheye) -> None:
    clouds = CloudShadows(cover=0.5, size_m=300.0, edge_m=30.0, seed=4)
    shaded = clouds.shadow_time(0.0, 0.0, shaded=True)
    ae = AutoExposure(time_constant_s=0.3, settle_at_start=False)  # E = 1: converged in open sun
    scene = _light_only(clouds, ae, sun_to_shade=4.0)
    r = Renderer(fisheye, _lawn(), SensorEffects.none(), scene=scene)
    means, exposures = [], []
    lens = fisheye.valid_mask()
    for k in range(46):  # 3 s at 15 Hz inside the shadow
        img = r.render([0.0, 0.0, -2.0], 0, 0, 0, t=shaded + k / 15.0)
        means.append(float(img[lens].mean()))
        exposures.append(r.last_frame.exposure_s)  # type: ignore[union-attr]
    assert means[0] < 0.45 * means[-1]  # the first frame in the shadow is dark ...
    assert means[-1] == pytest.approx(ae.target_grey, rel=0.05)  # ... until the loop is back on its target
    # one time constant (0.3 s, 4.5 frames) in, about 1 − 1/e of the way (in log exposure)
    progress = math.log(exposures[5] / exposures[0]) / math.log(exposures[-1] / exposures[0])
    assert 0.55 < progress < 0.8, progress
    assert 2.5 < exposures[-1] / exposures[0] < 5.0  # the shade is 4x darker, the sky ring stays bright
    assert ae.exposure_s <= ae.max_exposure_s and r.last_frame.gain == 1.0  # type: ignore[union-attr]


def test_gain_beyond_the_exposure_budget_is_noisy_and_highlights_clip(fisheye) -> None:
    ae = AutoExposure(max_exposure_s=0.002)  # a short blur budget: the rest of a dark scene is gain
    scene = _light_only(None, ae, sun_to_shade=5.0)
    scene.lighting.sun = SunPath(latitude_deg=50, day_of_year=172, start_hour=20.2, moving=False)  # sun very low
    r = Renderer(fisheye, _lawn(), SensorEffects(), scene=scene)
    for k in range(40):
        img = r.render([0.0, 0.0, -2.0], 0, 0, 0, t=k / 15.0)
    fr = r.last_frame
    assert fr is not None and fr.exposure_s == pytest.approx(0.002) and fr.gain > 1.5
    img2 = r.render([0.0, 0.0, -2.0], 0, 0, 0, t=40 / 15.0)
    quiet = Renderer(fisheye, _lawn(), SensorEffects(), scene=_light_only(None, AutoExposure(), sun_to_shade=5.0))
    ref, ref2 = (quiet.render([0.0, 0.0, -2.0], 0, 0, 0, t=k / 15.0) for k in range(2))
    noise = [float(np.std(_centre(a) - _centre(b))) for a, b in ((img, img2), (ref, ref2))]
    assert noise[0] > 1.3 * noise[1], noise  # the same scene, the same mean grey: more noise at more gain
    # an exposure far above the scene's clips it
    bright = Renderer(fisheye, _lawn(), SensorEffects.none(), scene=_light_only(None, None))
    bright.scene.lighting.exposure = None  # type: ignore[union-attr]
    over = bright.render([0.0, 0.0, -2.0], 0, 0, 0, exposure=3.0)
    assert (_centre(over) >= 254).mean() > 0.3


def test_vehicle_shadow_appears_under_the_camera_with_the_sun_high(fisheye) -> None:
    sun = SunPath(latitude_deg=10.0, day_of_year=172.0, start_hour=12.3, moving=False)  # ~77° up
    az, el = sun.at(0.0)
    assert el > 75
    imgs = {}
    for on in (True, False):
        scene = _light_only(None, None, sun=sun, shadows=on)
        r = Renderer(fisheye, _lawn(), SensorEffects.none(), scene=scene)
        imgs[on] = r.render([0.0, 0.0, -1.0], 0, 0, 0).astype(np.float64)
    # where the shadow of the vehicle's centre falls: 1 m below, away from the sun
    d = 1.0 / math.tan(math.radians(el))
    foot = np.array([-d * math.cos(math.radians(az)), -d * math.sin(math.radians(az)), 0.0])
    uv, ok = r.ground_point_pixel(foot, [0.0, 0.0, -1.0], 0, 0, 0)
    assert ok
    u, v = np.rint(uv).astype(int)
    win = (slice(v - 25, v + 26), slice(u - 25, u + 26))
    ratio = imgs[True][win].mean() / imgs[False][win].mean()
    assert ratio < 0.6  # the body is there: shade
    far = (slice(200, 260), slice(200, 260))
    assert imgs[True][far].mean() == pytest.approx(imgs[False][far].mean(), rel=0.01)  # elsewhere nothing changed


def test_boxes_and_people_cast_shadows_and_people_walk(fisheye) -> None:
    w = _lawn()
    walker = Walker("walker", centre=(0.0, 3.0), heading_deg=0.0, speed_m_s=1.3, length_m=20.0)
    scene = FieldScene(lighting=Lighting(sun=SunPath(latitude_deg=50, day_of_year=172, start_hour=15.0, moving=False),
                                         exposure=None, vehicle_shadow=False),
                       people=People(pilot_ne=(-4.0, 0.0), walkers=[walker]), downwash=None)
    scene.install(w)
    r = Renderer(fisheye, w, SensorEffects.none(), scene=scene)
    a = r.render([0.0, 0.0, -6.0], 0, 0, 0, t=0.0)
    pos_a = (w.boxes["walker"].north, w.boxes["walker"].east)
    b = r.render([0.0, 0.0, -6.0], 0, 0, 0, t=2.0)
    pos_b = (w.boxes["walker"].north, w.boxes["walker"].east)
    assert math.dist(pos_a, pos_b) == pytest.approx(2.6, abs=0.01)  # 1.3 m/s for 2 s
    assert np.abs(a.astype(int) - b).mean() > 0.1
    # the pilot's shadow: on the far side from the sun, darker than the lawn around it
    az, el = scene.lighting.sun.at(0.0)  # type: ignore[union-attr]
    p = w.boxes["pilot"]
    L = 0.5 * p.height_m / math.tan(math.radians(el))
    spot = np.array([p.north - L * math.cos(math.radians(az)), p.east - L * math.sin(math.radians(az)), 0.0])
    uv, ok = r.ground_point_pixel(spot, [0.0, 0.0, -6.0], 0, 0, 0)
    assert ok
    u, v = np.rint(uv).astype(int)
    plain = Renderer(fisheye, _lawn(), SensorEffects.none()).render([0.0, 0.0, -6.0], 0, 0, 0)
    assert a[v - 1:v + 2, u - 1:u + 2].mean() < 0.5 * plain[v - 1:v + 2, u - 1:u + 2].mean()


def test_sun_moves_over_a_long_flight() -> None:
    az, el = solar_position(50.0, 172.0, 12.0)
    assert el == pytest.approx(90 - 50 + 23.44, abs=0.5) and az == pytest.approx(180.0, abs=1.0)  # due south
    sun = SunPath(latitude_deg=50.0, day_of_year=172.0, start_hour=10.0)
    (a0, e0), (a1, e1) = sun.at(0.0), sun.at(30 * 60.0)
    assert abs(a1 - a0) > 5 and abs(e1 - e0) > 2  # 30 min: the shadows turn and shorten
    held = SunPath(latitude_deg=50.0, day_of_year=172.0, start_hour=10.0, moving=False)
    assert held.at(1800.0) == held.at(0.0)


def test_relief_changes_height_at_and_objects_stand_on_the_slope() -> None:
    w = _lawn()
    scene = FieldScene.from_seed(3, w, light=False, objects=False, people=False, downwash=False)
    assert scene.relief is not None and 2.0 <= scene.relief.slope_deg <= 8.0
    kerb = w.boxes["kerb"]
    assert 0.05 <= kerb.height_m <= 0.20
    beside = (kerb.north + 0.5 * math.cos(math.radians(kerb.yaw_deg + 90)),
              kerb.east + 0.5 * math.sin(math.radians(kerb.yaw_deg + 90)))
    step_up = w.height_at(kerb.north, kerb.east) - w.height_at(*beside)
    slope_part = w.plane_height(kerb.north, kerb.east) - w.plane_height(*beside)
    assert step_up - slope_part == pytest.approx(kerb.height_m, abs=1e-9)
    g = math.tan(math.radians(scene.relief.slope_deg))
    b = math.radians(scene.relief.toward_deg)
    assert w.height_at(10 * math.cos(b), 10 * math.sin(b)) == pytest.approx(10 * g, rel=1e-6)
    assert w.height_at(0.0, 0.0) == 0.0  # the takeoff point stays at the datum
    rot, origin = w.object_frame(kerb)
    assert origin[2] == pytest.approx(-w.plane_height(kerb.north, kerb.east))
    assert rot[2] @ np.array([0, 0, 1.0]) == pytest.approx(math.cos(math.radians(scene.relief.slope_deg)))


def test_slope_rendering_matches_per_point_sampling(fisheye) -> None:
    w = _lawn()
    w.set_slope(6.0, 40.0)
    r = Renderer(fisheye, w, SensorEffects.none())
    pos = np.array([1.0, -0.5, -(1.5 + w.plane_height(1.0, -0.5))])
    img = r.render(pos, 0.03, -0.02, 0.3)
    vv, uu = np.nonzero(fisheye.valid_mask())
    pick = np.random.default_rng(1).choice(vv.size, 3000, replace=False)
    rays, alpha = pixel_rays(fisheye, np.stack([uu[pick], vv[pick]], 1).astype(np.float64))
    d = rays @ r_world_cam(0.03, -0.02, 0.3).T
    m = np.array([w.gradient[0], w.gradient[1], 1.0])
    md = d @ m
    ok = md > 0.3
    t = -(pos @ m) / md[ok]
    hit = pos + d[ok] * t[:, None]
    assert np.allclose(hit[:, 2], -(w.gradient[0] * hit[:, 0] + w.gradient[1] * hit[:, 1]))
    want = w.sample_ground(hit[:, 0], hit[:, 1], alpha[ok] * t / md[ok]).astype(int)
    got = img[vv[pick][ok], uu[pick][ok]].astype(int)
    assert (np.abs(got - want) <= 2).mean() > 0.97


def test_patterns_keep_their_true_period_and_orientation(fisheye) -> None:
    # a synthetic paver course: dark joints every 0.2 m along x, seamless 1.0 m tile
    n = 500
    tile = np.full((n, n), 170, np.uint8)
    for k in range(5):
        tile[:, k * 100:k * 100 + 6] = 60
    canvas, gsd = bake_pattern(tile, 0.002, 0.0043, 4096)
    assert canvas.shape[0] % 256 == 0 and gsd * 256 == pytest.approx(1.0)  # 256 texels = the true 1.0 m
    for yaw in (0.0, 30.0):
        # across the courses the joints repeat every 0.2 m (the tile's x axis turned by yaw from east)
        a = math.radians(yaw)
        s = np.arange(0.0, 2.0, 0.002)
        north = -s * math.sin(a)
        east = s * math.cos(a)
        ww = _pattern_world(tile, yaw)
        v = ww.sample_ground(north, east, np.full(s.size, 0.0005)).astype(np.float64)
        spec_ = np.abs(np.fft.rfft(v - v.mean()))
        freq = np.fft.rfftfreq(s.size, 0.002)
        assert freq[np.argmax(spec_)] == pytest.approx(5.0, rel=0.02)  # 1 / 0.2 m
        # along the joints nothing repeats at 0.2 m
        along = ww.sample_ground(s * math.cos(a), s * math.sin(a), np.full(s.size, 0.0005)).astype(np.float64)
        assert along.std() < 0.3 * v.std()
        # and the renderer's packed pipeline agrees with the per-point sampler on the rotated layer
        r = Renderer(fisheye, ww, SensorEffects.none())
        img = r.render([0.2, 0.1, -0.8], 0.02, 0.01, 0.4)
        vv, uu = np.nonzero(fisheye.valid_mask())
        pick = np.random.default_rng(2).choice(vv.size, 3000, replace=False)
        rays, alpha = pixel_rays(fisheye, np.stack([uu[pick], vv[pick]], 1).astype(np.float64))
        d = rays @ r_world_cam(0.02, 0.01, 0.4).T
        ok = d[:, 2] > 0.3
        t = 0.8 / d[ok, 2]
        g = np.array([0.2, 0.1]) + d[ok, :2] * t[:, None]
        want = ww.sample_ground(g[:, 0], g[:, 1], alpha[ok] * 0.8 / d[ok, 2] ** 2).astype(int)
        got = img[vv[pick][ok], uu[pick][ok]].astype(int)
        assert (np.abs(got - want) <= 1).mean() > 0.99, yaw


def _pattern_world(tile: np.ndarray, yaw: float, tmp: list[str] = []) -> World:  # noqa: B006
    """A world whose detail layer is the synthetic pattern tile (written to a temporary file)."""
    import tempfile
    from pathlib import Path

    if not tmp:
        d = Path(tempfile.mkdtemp())
        cv2.imwrite(str(d / "paving_test.png"), tile)
        cv2.imwrite(str(d / "flat.png"), np.full((512, 512), 128, np.uint8))
        tmp.append(str(d))
    d = Path(tmp[0])
    spec = WorldSpec(site=LayerSpec(str(d / "flat.png"), 0.0342), surface=LayerSpec(str(d / "paving_test.png"), 0.002,
                                                                                   pattern=True, yaw_deg=yaw), seed=1)
    return World(spec)


def _consensus(a: np.ndarray, b: np.ndarray, und: Undistorter) -> float:
    """Share of ORB matches between two views that agree on one homography (RANSAC, 3 px)."""
    orb = cv2.ORB_create(1000)
    ka, da = orb.detectAndCompute(und.apply(a), None)
    kb, db = orb.detectAndCompute(und.apply(b), None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    pa = np.float32([ka[m.queryIdx].pt for m in matches])
    pb = np.float32([kb[m.trainIdx].pt for m in matches])
    _, inl = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
    return float(inl.sum()) / 1000.0


def test_downwash_lowers_orb_consensus_on_grass_not_on_asphalt(fisheye) -> None:
    und = Undistorter(fisheye, 480, 480, 120.0)
    pose = ([0.1, 0.05, -0.5], 0.01, -0.01, 0.3)
    out = {}
    for name in ("default", "asphalt"):
        for dw in (True, False):
            w = World.default() if name == "default" else World.from_file(name)
            if name == "default":
                w.remove_object("van")
            scene = FieldScene(lighting=None, downwash=Downwash(seed=5) if dw else None)
            r = Renderer(fisheye, w, SensorEffects(), seed=2, scene=scene)
            frames = [r.render(*pose, t=k / 15.0) for k in range(3)]
            out[(name, dw)] = np.mean([_consensus(frames[k], frames[k + 1], und) for k in range(2)])
    grass_drop = out[("default", False)] - out[("default", True)]
    assert out[("default", False)] > 0.5
    assert grass_drop > 0.2, out  # the lawn's fine texture re-arranges from frame to frame
    assert out[("asphalt", True)] == pytest.approx(out[("asphalt", False)], abs=1e-9), out  # hard ground stays


def test_downwash_follows_the_induced_velocity_and_height() -> None:
    dw = Downwash()
    assert 5.0 <= dw.induced_velocity() <= 6.0  # 1.5 kg on four 10-inch propellers
    assert dw.ground_speed(0.3) == pytest.approx(dw.induced_velocity())
    assert dw.amplitude(0.5) > 3 * dw.amplitude(3.0) > 0
    assert dw.frame_correlation(0.3, 1 / 15) < 0.01  # flutter far faster than the frame rate
    assert World.default().vegetation == 1.0 and World.from_file("asphalt").vegetation == 0.0


def test_field_scene_is_seeded_and_switchable(fisheye) -> None:
    imgs = []
    for seed in (7, 7, 8):
        w = World.default()
        r = Renderer(fisheye, w, SensorEffects(), seed=1, scene=FieldScene.from_seed(seed, w))
        imgs.append([r.render([0.2, 0.1, -(2.0 + w.plane_height(0.2, 0.1))], 0.02, 0.0, 0.4, t=k / 15.0)
                     for k in range(2)])
    assert all(np.array_equal(a, b) for a, b in zip(imgs[0], imgs[1], strict=True))
    assert not np.array_equal(imgs[0][0], imgs[2][0])
    w = World.default()
    boxes = set(w.boxes)
    s = FieldScene.from_seed(7, w, light=False, relief=False, objects=False, people=False, downwash=False)
    assert s.lighting is None and s.downwash is None and set(w.boxes) == boxes and w.gradient == (0.0, 0.0)
    w2 = World.default()
    FieldScene.from_seed(7, w2)
    assert {"pilot", "car", "bench", "kerb", "step"} <= set(w2.boxes)
    pn, pe = w2.boxes["pilot"].north, w2.boxes["pilot"].east
    assert 3.0 <= math.hypot(pn, pe) <= 10.0 + 0.05


def test_stones_stand_out_of_the_ground_by_their_height() -> None:
    w = _lawn()
    FieldScene.from_seed(7, w, light=False, objects=False, people=False, downwash=False)
    stones = [b for name, b in w.boxes.items() if name.startswith("stone-")]
    assert 1 <= len(stones) <= 2
    for s in stones:
        assert 0.08 <= s.length_m <= 0.3 and 0.03 <= s.height_m <= 0.10
        assert 0.8 <= math.hypot(s.north, s.east) <= 6.0
        on = w.height_at(s.north, s.east) - w.plane_height(s.north, s.east)
        assert on == pytest.approx(s.height_m, abs=1e-9)  # the rangefinder over a stone reads it short


def test_objects_stand_in_3d_and_the_pilot_sways_facing_the_vehicle() -> None:
    w = _lawn()
    FieldScene.from_seed(8, w, light=False, relief=False, people=False, downwash=False)
    car, bench = w.boxes["car"], w.boxes["bench"]
    assert 7.0 <= math.hypot(car.north, car.east) <= 15.0 and 1.4 <= car.height_m <= 1.6
    assert w.height_at(car.north, car.east) == pytest.approx(car.height_m)  # solid, not painted on
    assert 3.5 <= math.hypot(bench.north, bench.east) <= 10.0
    w2 = _lawn()
    ppl = People(pilot_ne=(5.0, 0.0), walkers=[])
    ppl.install(w2)
    ppl.move(w2, 0.0, (0.0, 0.0))
    p0 = (w2.boxes["pilot"].north, w2.boxes["pilot"].east)
    ppl.move(w2, 1.0, (0.0, 0.0))  # a quarter of the 0.25 Hz sway: 2 cm toward the vehicle
    p1 = (w2.boxes["pilot"].north, w2.boxes["pilot"].east)
    assert p0 == pytest.approx((5.0, 0.0)) and w2.boxes["pilot"].yaw_deg == pytest.approx(180.0)
    assert p1 == pytest.approx((5.0 - 0.02, 0.0), abs=1e-9)
    ppl.move(w2, 0.0, (5.0, 5.0))  # the vehicle moved: the pilot turns to face it
    assert w2.boxes["pilot"].yaw_deg == pytest.approx(90.0)
