"""Localizer on rendered fisheye frames: accuracy against ground truth, every NoFix reason, and no
confident wrong fix on a different place or on repetitive ground."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from companion.config import VisionConfig
from companion.sim.render import Renderer, SensorEffects
from companion.sim.world import World
from companion.sim.worldspec import DEFAULT_SITE, DEFAULT_SITE_GSD, LayerSpec, WorldSpec, resolve_path
from companion.types import Attitude, Fix, Frame, NoFix, NoFixReason
from companion.vision.camera import load_camera
from companion.vision.features import self_similarity
from companion.vision.localizer import GroundFeatures, LiveFeatures, Localizer, keyframe_order
from companion.vision.rigid import RigidFit, ransac_rigid

#: Shipped surface textures (companion/assets) with their ground sample distance, m/px.
SURFACES = {
    "grass": ("textures/grass_lawn_gazebo-cloverleaf.jpg", 0.0025),
    "gravel": ("textures/gravel_stones-on-grass_polyhaven-aerial_rocks_01.jpg", 0.004),
    "flagstones": ("textures/paving_flagstones-in-grass_polyhaven-rocky_terrain.jpg", 0.0025),
}


def _world(surface: str, seed: int = 0) -> World:
    path, gsd = SURFACES[surface]
    site = LayerSpec(DEFAULT_SITE, DEFAULT_SITE_GSD, contrast=0.5, origin_px=(1200.0, 660.0))
    return World(WorldSpec(site=site, surface=LayerSpec(path, gsd), seed=seed, detail_size_px=1024))


@pytest.fixture(scope="module")
def camera():  # type: ignore[no-untyped-def]
    return load_camera("fisheye")


@pytest.fixture(scope="module")
def loc(camera) -> Localizer:  # type: ignore[no-untyped-def]
    return Localizer(camera, VisionConfig())


@pytest.fixture(scope="module")
def renderers(camera) -> dict[str, Renderer]:  # type: ignore[no-untyped-def]
    return {name: Renderer(camera, _world(name, i), SensorEffects(), seed=i) for i, name in enumerate(SURFACES)}


def _render(r: Renderer, north: float, east: float, h: float, roll: float, pitch: float, yaw: float) -> np.ndarray:
    return r.render((north, east, -h), roll, pitch, yaw)


def _truth(kf: tuple[float, ...], cur: tuple[float, ...]) -> tuple[float, float, float]:
    """(dx, dy, dyaw) of `cur` relative to `kf`, each (north, east, h, roll, pitch, yaw)."""
    dn, de = cur[0] - kf[0], cur[1] - kf[1]
    c, s = math.cos(kf[5]), math.sin(kf[5])
    return c * dn + s * de, -s * dn + c * de, math.remainder(cur[5] - kf[5], 2 * math.pi)


def _pair(loc: Localizer, r: Renderer, kf: tuple[float, ...], cur: tuple[float, ...],
          seq: int = 1) -> tuple[GroundFeatures, Frame, Attitude]:
    feats = loc.describe(_render(r, *kf), kf[3], kf[4], kf[2])
    frame = Frame(float(seq), _render(r, *cur), seq)
    return feats, frame, Attitude(float(seq), cur[3], cur[4], cur[5])


#: (keyframe pose, live pose): heights 1–8 m, offsets up to 40 % of the 120° footprint (2·h·tan 60°),
#: yaw differences up to 45°, roll/pitch up to 15° on either frame, height mismatch up to one step.
CASES = [
    ((0.0, 0.0, 1.2, 0.05, -0.1, 0.3), (0.35, -0.4, 1.28, -0.2, 0.15, 0.3 + math.radians(40))),
    ((1.0, 2.0, 3.5, 0.2, 0.1, -1.0), (2.6, 3.1, 3.7, -0.1, -0.25, -1.0 - math.radians(30))),
    ((-2.0, 1.0, 7.0, -0.26, 0.0, 2.5), (-5.0, 4.0, 7.25, 0.1, 0.26, 2.5 + math.radians(45))),
]


#: A pair with a wide overlap (hundreds of matches) for the tests that manipulate matches.
EASY = ((0.5, 0.5, 4.0, 0.1, -0.05, 0.7), (1.4, -0.2, 4.1, -0.08, 0.1, 0.9))


def _bound_ok(err: float, h: float) -> bool:
    return err <= 0.03 * h


@pytest.mark.slow
def test_rendered_pairs_are_located_within_the_error_budget(loc: Localizer, renderers: dict[str, Renderer]) -> None:
    errs, yaw_errs, rel = [], [], []
    for name, r in renderers.items():
        for i, (kf, cur) in enumerate(CASES):
            feats, frame, att = _pair(loc, r, kf, cur, seq=i)
            res = loc.locate(frame, att, cur[2], feats, keyframe_index=7)
            assert isinstance(res, Fix), f"{name} case {i}: {res}"
            tx, ty, tyaw = _truth(kf, cur)
            e = math.hypot(res.dx - tx, res.dy - ty)
            assert _bound_ok(e, cur[2]), f"{name} case {i}: error {e:.3f} m at {cur[2]} m"
            errs.append(e)
            rel.append(e - (0.01 * cur[2] + 0.01))
            yaw_errs.append(abs(math.degrees(math.remainder(res.dyaw - tyaw, 2 * math.pi))))
            # the Fix is complete and self-consistent
            assert res.keyframe == 7 and res.t == frame.t and res.height_m == cur[2]
            assert res.inliers >= loc.cfg.min_inliers and 0.3 <= res.consensus <= 1.0
            assert res.consensus == pytest.approx(res.inliers / res.matches)
            assert res.cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(res.cov) > 0)
            assert 0.0 < res.rms_m < loc.threshold_m(cur[2])
    # median translation error <= 1 % of height + 1 cm, median yaw error <= 0.5 deg
    assert float(np.median(rel)) <= 0.0
    assert float(np.median(yaw_errs)) <= 0.5


def test_covariance_is_of_the_size_of_the_error(loc: Localizer, renderers: dict[str, Renderer]) -> None:
    kf, cur = CASES[1]
    feats, frame, att = _pair(loc, renderers["gravel"], kf, cur)
    res = loc.locate(frame, att, cur[2], feats)
    assert isinstance(res, Fix)
    sigma = math.sqrt(res.cov[0, 0] + res.cov[1, 1])
    tx, ty, _ = _truth(kf, cur)
    err = math.hypot(res.dx - tx, res.dy - ty)
    # a 1-sigma figure of millimetres to a few centimetres, not orders of magnitude off the real error
    assert 1e-4 < sigma < 0.05
    assert err < 20 * sigma + 0.01


def test_seventy_percent_outliers_stay_within_bounds(loc: Localizer, renderers: dict[str, Renderer]) -> None:
    kf, cur = EASY
    feats, frame, att = _pair(loc, renderers["grass"], kf, cur)
    live = loc.prepare(frame, att, cur[2])
    assert isinstance(live, LiveFeatures)
    m = loc.match(live.ground, live.descriptors, feats, cur[2])
    assert len(m) >= 100
    src, dst = live.ground[m.query], feats.ground[m.train].copy()
    rng = np.random.default_rng(3)
    bad = rng.permutation(len(dst))[: int(0.7 * len(dst))]
    dst[bad] = feats.ground[rng.integers(0, len(feats), len(bad))]
    fit = loc.fit(src, dst, cur[2], seed=5)
    assert fit is not None
    tx, ty, tyaw = _truth(kf, cur)
    err = math.hypot(fit.t[0] - tx, fit.t[1] - ty)
    assert err <= 0.01 * cur[2] + 0.01
    assert abs(math.degrees(math.remainder(fit.yaw - tyaw, 2 * math.pi))) <= 0.5
    # the thesis' consensus floor refuses such a frame, as it should: the fix is right but rare
    assert fit.n_inliers / len(src) < 0.35


def test_a_different_place_gives_no_fix(loc: Localizer, renderers: dict[str, Renderer]) -> None:
    r = renderers["flagstones"]
    for i, (dn, de, h) in enumerate([(30.0, 25.0, 2.0), (-40.0, 12.0, 5.5), (22.0, -31.0, 7.5)]):
        feats = loc.describe(_render(r, 0.0, 0.0, h, 0.0, 0.0, 0.4), 0.0, 0.0, h)
        frame = Frame(0.0, _render(r, dn, de, h + 0.1, 0.05, -0.05, 1.0), i)
        res = loc.locate(frame, Attitude(0.0, 0.05, -0.05, 1.0), h + 0.1, feats)
        assert isinstance(res, NoFix), res
        assert res.reason in (NoFixReason.NO_CONSENSUS, NoFixReason.TOO_FEW_MATCHES, NoFixReason.AMBIGUOUS)
        assert res.consensus < 0.3


def test_a_different_place_gives_no_fix_under_a_prediction(loc: Localizer, renderers: dict[str, Renderer]) -> None:
    """The lower floor of a tracked fit (vision.consensus_floor_tracking) must not let a frame of another
    place through: the prediction gate leaves only matches near the predicted offset, and those are
    random for another place."""
    assert loc.cfg.consensus_floor_tracking < loc.cfg.consensus_floor
    r = renderers["flagstones"]
    for i, (dn, de, h) in enumerate([(30.0, 25.0, 2.0), (-40.0, 12.0, 5.5), (22.0, -31.0, 7.5)]):
        feats = loc.describe(_render(r, 0.0, 0.0, h, 0.0, 0.0, 0.4), 0.0, 0.0, h)
        frame = Frame(0.0, _render(r, dn, de, h + 0.1, 0.05, -0.05, 1.0), i)
        for pred in ((0.0, 0.0), (0.3, -0.2, 0.6)):
            res = loc.locate(frame, Attitude(0.0, 0.05, -0.05, 1.0), h + 0.1, feats, predicted=pred)
            assert isinstance(res, NoFix), (res, pred)


def test_the_tracking_floor_applies_only_to_a_gated_fit(loc: Localizer) -> None:
    """A fit with 25 % consensus: no fix on its own (consensus_floor 0.30), a fix when its matches were
    gated by the estimator's prediction (consensus_floor_tracking 0.20)."""
    n, k = 100, 25
    inl = np.zeros(n, bool)
    inl[:k] = True
    fit = RigidFit(yaw=0.1, t=np.array([0.2, -0.1]), inliers=inl, residuals=np.zeros(n), rms_m=0.01,
                   cov=np.eye(3) * 1e-4, hypotheses=50, best_support=k, alt_support=0, alt_t=np.zeros(2))
    alone = loc.judge(fit, n, 3.0, 1.0, 4)
    assert isinstance(alone, NoFix) and alone.reason is NoFixReason.NO_CONSENSUS
    tracked = loc.judge(fit, n, 3.0, 1.0, 4, tracking=True)
    assert isinstance(tracked, Fix) and tracked.inliers == k
    strict = Localizer(loc.camera, loc.cfg.model_copy(update={"consensus_floor_tracking": 0.3}))
    assert isinstance(strict.judge(fit, n, 3.0, 1.0, 4, tracking=True), NoFix)


@pytest.fixture(scope="module")
def sample(loc: Localizer, renderers: dict[str, Renderer]) -> tuple[GroundFeatures, Frame, Attitude, float]:
    kf, cur = EASY
    feats, frame, att = _pair(loc, renderers["gravel"], kf, cur, seq=9)
    return feats, frame, att, cur[2]


def test_bad_images_are_refused(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    img = frame.image
    lens = loc.camera.valid_mask()
    grey = np.where(lens, 120, 0).astype(np.uint8)
    white = np.where(lens, 255, 0).astype(np.uint8)
    for bad in (grey, white, np.zeros_like(img), img[:, :-1], img.astype(np.float32), img[..., None].repeat(3, 2),
                None, "image"):
        res = loc.locate(Frame(1.0, bad, 1), att, h, feats)  # type: ignore[arg-type]
        assert isinstance(res, NoFix) and res.reason is NoFixReason.IMAGE_INVALID, (res, getattr(bad, "shape", bad))
        assert res.detail


def test_bad_attitude_and_height_are_refused(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    for bad_att in (replace(att, roll=math.nan), replace(att, yaw=math.inf), replace(att, r=math.nan),
                    replace(att, pitch=math.radians(70)), replace(att, roll=math.radians(45), pitch=math.radians(45))):
        res = loc.locate(frame, bad_att, h, feats)
        assert isinstance(res, NoFix) and res.reason is NoFixReason.INVALID_ATTITUDE, res
    for bad_h in (0.0, -1.0, math.nan, math.inf, -math.inf):
        res = loc.locate(frame, att, bad_h, feats)
        assert isinstance(res, NoFix) and res.reason is NoFixReason.INVALID_HEIGHT, res
    with pytest.raises(ValueError, match="height"):
        loc.describe(frame.image, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="tilt"):
        loc.describe(frame.image, 1.2, 0.0, 2.0)


def test_featureless_frame_and_keyframe(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    # a smooth ramp has contrast but no corners
    _, xx = np.mgrid[0:loc.camera.height, 0:loc.camera.width]
    ramp = (40 + 150 * xx / xx.max() * loc.camera.valid_mask()).astype(np.uint8)
    res = loc.locate(Frame(1.0, ramp, 1), att, h, feats)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.TOO_FEW_FEATURES
    empty = GroundFeatures(px=feats.px[:5], rays=feats.rays[:5], ground=feats.ground[:5],
                           descriptors=feats.descriptors[:5], height_m=feats.height_m, roll=0.0, pitch=0.0)
    res = loc.locate(frame, att, h, empty, keyframe_index=3)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.TOO_FEW_FEATURES and res.keyframe == 3


def test_too_few_matches_and_no_consensus(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    # complemented descriptors: every Hamming distance is large, nothing passes the distance cap
    unlike = replace(feats, descriptors=np.ascontiguousarray(255 - feats.descriptors))
    res = loc.locate(frame, att, h, unlike)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.TOO_FEW_MATCHES
    # same descriptors, ground points scrambled: matches exist but agree on no motion
    rng = np.random.default_rng(1)
    scrambled = replace(feats, ground=feats.ground[rng.permutation(len(feats))])
    res = loc.locate(frame, att, h, scrambled)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.NO_CONSENSUS
    assert res.matches >= loc.cfg.min_matches and res.consensus < loc.cfg.consensus_floor


def test_look_alikes_all_over_are_ambiguous(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    # every keyframe feature also appears 1.5 m away: the ground repeats itself
    shift = np.array([1.5, 0.0])
    twin = GroundFeatures(px=np.vstack([feats.px, feats.px]), rays=np.vstack([feats.rays, feats.rays]),
                          ground=np.vstack([feats.ground, feats.ground + shift]),
                          descriptors=np.vstack([feats.descriptors, feats.descriptors]),
                          height_m=feats.height_m, roll=feats.roll, pitch=feats.pitch)
    assert self_similarity(twin.descriptors, twin.ground, 50, 0.3) > 0.9
    assert self_similarity(feats.descriptors, feats.ground, 50, 0.3) < 0.1
    res = loc.locate(frame, att, h, twin)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.AMBIGUOUS, res
    assert "look-alike" in res.detail


def test_two_equally_supported_motions_are_ambiguous(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    live = loc.prepare(frame, att, h)
    assert isinstance(live, LiveFeatures)
    m = loc.match(live.ground, live.descriptors, feats, h)
    assert len(m) >= 60
    src, dst = live.ground[m.query], feats.ground[m.train].copy()
    half = np.arange(len(dst)) % 2 == 0
    dst[half] += np.array([0.0, 1.2])  # half the matches say "1.2 m further right"
    fit = ransac_rigid(src, dst, loc.threshold_m(h), seed=2, separation_m=loc.cfg.ambiguity_separation_m_per_m * h)
    res = loc.judge(fit, len(src), h, 0.0, 0)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.AMBIGUOUS, res


def test_prediction_gate(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    free = loc.locate(frame, att, h, feats)
    assert isinstance(free, Fix)
    gated = loc.locate(frame, att, h, feats, predicted=(free.dx + 0.2, free.dy - 0.2))
    assert isinstance(gated, Fix)
    assert math.hypot(gated.dx - free.dx, gated.dy - free.dy) < 0.02
    with_yaw = loc.locate(frame, att, h, feats, predicted=(free.dx, free.dy, free.dyaw))
    assert isinstance(with_yaw, Fix) and with_yaw.matches <= gated.matches
    far = loc.locate(frame, att, h, feats, predicted=(free.dx + 3 * h, free.dy, free.dyaw))
    assert isinstance(far, NoFix)


def test_keyframe_order_and_neighbours(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    assert keyframe_order([1.0, 1.1, 1.2, 1.3], 1.25, 1) == [2, 3, 1]
    assert keyframe_order([1.3, 1.0, 1.2, 1.1], 1.25, 2) == [2, 0, 3, 1]
    assert keyframe_order([2.0, 3.0], 0.5, 1) == [0, 1]
    assert keyframe_order([], 2.0) == []
    feats, frame, att, h = sample
    unlike = replace(feats, descriptors=np.ascontiguousarray(255 - feats.descriptors), height_m=h - 0.05)
    # the keyframe just below fails; its neighbour above gives the fix
    res = loc.locate_best(frame, att, h, [unlike, replace(feats, height_m=h + 0.2)], neighbours=1)
    assert isinstance(res, Fix) and res.keyframe == 1
    res = loc.locate_best(frame, att, h, [unlike], neighbours=1)
    assert isinstance(res, NoFix) and res.reason is NoFixReason.TOO_FEW_MATCHES and res.keyframe == 0
    assert loc.locate_best(frame, att, h, []).reason is NoFixReason.NO_KEYFRAME  # type: ignore[union-attr]


def test_locate_is_deterministic_and_keyframes_are_small(loc: Localizer,
                                                         sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    a = loc.locate(frame, att, h, feats)
    b = loc.locate(frame, att, h, feats)
    assert isinstance(a, Fix) and isinstance(b, Fix)
    assert (a.dx, a.dy, a.dyaw, a.inliers) == (b.dx, b.dy, b.dyaw, b.inliers)
    assert feats.descriptors.shape[1] == 32 and feats.descriptors.dtype == np.uint8
    assert len(feats.px) == len(feats.rays) == len(feats.ground) == len(feats)
    np.testing.assert_allclose(np.linalg.norm(feats.rays, axis=1), 1.0, atol=1e-5)
    assert 60 * feats.nbytes <= 30e6


@pytest.mark.slow
def test_repetitive_ground_never_gives_a_confident_wrong_fix(camera, loc: Localizer) -> None:  # type: ignore[no-untyped-def]
    # a 1 m tile of gravel repeated without variation, seen from 4-8 m
    path, gsd = SURFACES["gravel"]
    tile_img = cv2.imread(str(resolve_path(path, None)), cv2.IMREAD_GRAYSCALE)
    side = round(1.0 / gsd)
    tile = cv2.resize(tile_img[:side, :side], (50, 50), interpolation=cv2.INTER_AREA)
    site = np.ascontiguousarray(np.tile(tile, (40, 40)))
    world = World(WorldSpec(site=LayerSpec("tiled", 0.02), surface=None), site_image=site)
    r = Renderer(camera, world, SensorEffects(), seed=4)
    outcomes = []
    for i, (h, dn, de, dyaw) in enumerate([(4.5, 1.3, -0.6, 0.3), (6.0, -2.2, 1.7, -0.5), (7.5, 0.4, 3.1, 0.7)]):
        kf = (0.0, 0.0, h, 0.05, 0.0, 0.2)
        cur = (dn, de, h + 0.1, 0.0, -0.05, 0.2 + dyaw)
        feats, frame, att = _pair(loc, r, kf, cur, seq=i)
        res = loc.locate(frame, att, cur[2], feats)
        if isinstance(res, Fix):
            tx, ty, _ = _truth(kf, cur)
            wrong = math.hypot(res.dx - tx, res.dy - ty) > 0.03 * cur[2]
            assert not (wrong and res.consensus >= 0.3), res
        outcomes.append(res.reason if isinstance(res, NoFix) else "fix")
    assert NoFixReason.AMBIGUOUS in outcomes, outcomes


def test_malformed_keyframe_is_refused(loc: Localizer, sample: tuple[GroundFeatures, Frame, Attitude, float]) -> None:
    feats, frame, att, h = sample
    for bad in (replace(feats, ground=feats.ground[:-1]), replace(feats, descriptors=feats.descriptors[:, :16]),
                replace(feats, ground=np.full_like(feats.ground, np.nan)), replace(feats, height_m=math.nan), None):
        res = loc.locate(frame, att, h, bad, keyframe_index=4)  # type: ignore[arg-type]
        assert isinstance(res, NoFix) and res.reason is NoFixReason.NO_KEYFRAME and res.keyframe == 4, res


def test_peers_are_exact_on_noise_free_views() -> None:
    # Ground points seen by two pinhole views with known poses; the bench's peers must answer in Fix terms.
    from companion.geometry import r_world_cam
    from companion.vision.ground import ground_points, pinhole_rays
    from companion.vision.peers import PEERS, PeerInput

    rng = np.random.default_rng(0)
    f, c = 138.6, 239.5
    k = np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]])
    world = np.column_stack((rng.uniform(-6, 6, 300), rng.uniform(-6, 6, 300), np.zeros(300)))

    def view(pose: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        pc = (world - np.array([pose[0], pose[1], -pose[2]])) @ r_world_cam(*pose[3:])
        uv = pc[:, :2] / pc[:, 2:3] * f + c
        return uv, (pc[:, 2] > 0) & np.all((uv > 0) & (uv < 480), axis=1)

    kf, cur = (0.0, 0.0, 4.0, 0.1, -0.05, 0.5), (1.0, -0.7, 4.2, -0.08, 0.12, 0.8)
    (u1, o1), (u2, o2) = view(kf), view(cur)
    ok = o1 & o2
    g1, _ = ground_points(pinhole_rays(u1[ok], k), kf[3], kf[4], kf[2])
    g2, _ = ground_points(pinhole_rays(u2[ok], k), cur[3], cur[4], cur[2])
    m = PeerInput(px_cur=u2[ok], px_kf=u1[ok], ground_cur=g2, ground_kf=g1, k=k, roll_cur=cur[3], pitch_cur=cur[4],
                  roll_kf=kf[3], pitch_kf=kf[4], height_kf_m=kf[2], threshold_m=0.05)
    truth = _truth(kf, cur)
    for name in ("affine_partial", "homography"):
        r = PEERS[name](m)
        assert r is not None, name
        assert (r.dx, r.dy, r.dyaw) == pytest.approx(truth, abs=1e-5), name
    # the essential matrix is ill-posed for a plane (more than one E fits every point); it must still
    # answer in the same terms or decline, never raise
    r = PEERS["essential"](m)
    assert r is None or all(math.isfinite(v) for v in (r.dx, r.dy, r.dyaw))
