"""Camera models: exact round trips, cross-checks against OpenCV, validity, calibration file checks."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.vision.camera import (
    CalibrationError,
    KannalaBrandtModel,
    OcamModel,
    PinholeModel,
    calibration_hash,
    camera_from_dict,
    load_camera,
)
from companion.vision.undistort import Undistorter

ROOT = Path(__file__).resolve().parent.parent
NAMES = ["fisheye", "fisheye_kb", "pinhole"]


def _grid(cam, step: float = 1.0, jitter: bool = True) -> np.ndarray:
    rng = np.random.default_rng(1)
    vv, uu = np.mgrid[0:cam.height:step, 0:cam.width:step]
    px = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    if jitter:
        px += rng.uniform(-0.5, 0.5, px.shape)
    return px


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_dense_grid(name: str) -> None:
    cam = load_camera(name)
    px = _grid(cam)
    rays, ok = cam.unproject(px)
    assert ok.sum() > 0.7 * ok.size
    np.testing.assert_allclose(np.linalg.norm(rays[ok], axis=1), 1.0, atol=1e-12)
    # any distance along the ray projects back to the same pixel
    dist = np.random.default_rng(2).uniform(0.2, 50.0, (len(px), 1))
    uv, ok2 = cam.project(rays * dist)
    assert ok2[ok].all(), "a valid pixel's ray must project validly"
    err = np.linalg.norm(uv[ok] - px[ok], axis=1)
    assert err.max() < 1e-6


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_from_rays(name: str) -> None:
    cam = load_camera(name)
    rng = np.random.default_rng(3)
    v = rng.normal(size=(200000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    uv, ok = cam.project(v)
    assert ok.sum() > 1000
    rays, ok2 = cam.unproject(uv[ok])
    assert ok2.all()
    assert np.abs(rays - v[ok]).max() < 1e-9


def test_fisheye_geometry_matches_the_lens() -> None:
    cam = load_camera("fisheye")
    assert (cam.width, cam.height) == (1100, 1100)
    mask = cam.valid_mask()
    # the ~185 deg image circle fits the sensor, touching no border
    assert not mask[0].any() and not mask[-1].any() and not mask[:, 0].any() and not mask[:, -1].any()
    rows = np.nonzero(mask.any(axis=1))[0]
    assert rows[-1] - rows[0] > 1050
    # rays at 92 deg from the axis are inside, 93 deg outside, straight behind is invalid
    for ang, inside in ((91.9, True), (93.0, False), (180.0, False)):
        a = math.radians(ang)
        _, ok = cam.project(np.array([[math.sin(a), 0.0, math.cos(a)]]))
        assert bool(ok[0]) is inside
    # outside the circle is invalid for unprojection
    _, ok = cam.unproject(np.array([[5.0, 5.0], [550.0, 550.0]]))
    assert ok.tolist() == [False, True]


def test_fisheye_kb_is_the_same_lens() -> None:
    oc, kb = load_camera("fisheye"), load_camera("fisheye_kb")
    rng = np.random.default_rng(4)
    v = rng.normal(size=(5000, 3))
    v[:, 2] = np.abs(v[:, 2])
    a, oka = oc.project(v)
    b, okb = kb.project(v)
    ok = oka & okb
    assert ok.mean() > 0.9
    assert np.abs(a[ok] - b[ok]).max() < 2.0


def test_kannala_brandt_matches_cv2_fisheye() -> None:
    kb = load_camera("fisheye_kb")
    assert isinstance(kb, KannalaBrandtModel)
    rng = np.random.default_rng(5)
    pts = rng.uniform(-1, 1, (2000, 3))
    pts[:, 2] = rng.uniform(0.3, 2.0, 2000)  # in front: cv2.fisheye only handles z > 0
    K = np.array([[kb.fx, 0, kb.cx], [0, kb.fy, kb.cy], [0, 0, 1.0]])
    ref, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, kb.k)
    uv, ok = kb.project(pts)
    assert np.abs(uv[ok] - ref.reshape(-1, 2)[ok]).max() < 1e-6
    und = cv2.fisheye.undistortPoints(uv[ok].reshape(-1, 1, 2), K, kb.k).reshape(-1, 2)
    rays, _ = kb.unproject(uv[ok])
    assert np.abs(rays[:, :2] / rays[:, 2:] - und).max() < 1e-5


def test_pinhole_matches_cv2() -> None:
    ph = load_camera("pinhole")
    assert isinstance(ph, PinholeModel)
    K = np.array([[ph.fx, 0, ph.cx], [0, ph.fy, ph.cy], [0, 0, 1.0]])
    dist = np.array([ph.k1, ph.k2, ph.p1, ph.p2, ph.k3])
    rng = np.random.default_rng(6)
    pts = np.column_stack([rng.uniform(-0.6, 0.6, 3000), rng.uniform(-0.5, 0.5, 3000), np.ones(3000)])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
    uv, ok = ph.project(pts)
    assert ok.mean() > 0.9
    assert np.abs(uv[ok] - ref.reshape(-1, 2)[ok]).max() < 1e-6
    # field of view about 70 x 58 deg
    r, _ = ph.unproject(np.array([[0.0, ph.cy], [ph.width - 1.0, ph.cy], [ph.cx, 0.0], [ph.cx, ph.height - 1.0]]))
    hfov = math.degrees(math.atan2(-r[0, 0], r[0, 2]) + math.atan2(r[1, 0], r[1, 2]))
    vfov = math.degrees(math.atan2(-r[2, 1], r[2, 2]) + math.atan2(r[3, 1], r[3, 2]))
    assert 64 < hfov < 76 and 52 < vfov < 64
    # behind the camera is invalid
    _, ok = ph.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
    assert ok.tolist() == [False, True]


def test_packaged_calibrations_equal_config() -> None:
    pkg = ROOT / "companion" / "assets" / "cameras"
    for name in NAMES:
        assert (pkg / f"{name}.toml").read_text() == (ROOT / "config" / "cameras" / f"{name}.toml").read_text()


def test_calibration_hash_is_stable_and_sensitive() -> None:
    a, b = load_camera("fisheye"), load_camera("fisheye")
    assert calibration_hash(a) == calibration_hash(b)
    hashes = {calibration_hash(load_camera(n)) for n in NAMES}
    assert len(hashes) == 3
    data = _toml("fisheye")
    data["xc"] += 0.01
    assert calibration_hash(camera_from_dict(data, "fisheye")) != calibration_hash(a)


def _toml(name: str) -> dict:
    import tomllib

    return tomllib.loads((ROOT / "config" / "cameras" / f"{name}.toml").read_text())


@pytest.mark.parametrize("name", NAMES)
def test_missing_extra_and_nonfinite_fields_are_refused(name: str, tmp_path: Path) -> None:
    base = _toml(name)
    for key in base:
        bad = {k: v for k, v in base.items() if k != key}
        with pytest.raises(CalibrationError, match=f"'{key}'"):
            camera_from_dict(bad, name)
    with pytest.raises(CalibrationError, match="'focal_mm'"):
        camera_from_dict({**base, "focal_mm": 2.0}, name)
    numeric = [k for k, v in base.items() if isinstance(v, float)]
    for key in numeric:
        for value in (math.nan, math.inf):
            with pytest.raises(CalibrationError, match=f"'{key}'"):
                camera_from_dict({**base, key: value}, name)
    with pytest.raises(CalibrationError, match="'width'"):
        camera_from_dict({**base, "width": 11.5}, name)
    # the same through a file, which names the file too
    text = (ROOT / "config" / "cameras" / f"{name}.toml").read_text()
    numeric_key = numeric[0]
    lines = [ln if not ln.startswith(f"{numeric_key} =") else f"{numeric_key} = nan" for ln in text.splitlines()]
    p = tmp_path / "bad.toml"
    p.write_text("\n".join(lines))
    with pytest.raises(CalibrationError, match=rf"bad\.toml.*'{numeric_key}'"):
        load_camera(p)


def test_bad_model_parameters_are_refused() -> None:
    oc = _toml("fisheye")
    with pytest.raises(CalibrationError, match="invpol"):
        camera_from_dict({**oc, "invpol": [500.0, 300.0]}, "x")
    with pytest.raises(CalibrationError, match="'a0'"):
        camera_from_dict({**oc, "a0": 10.0}, "x")
    kb = _toml("fisheye_kb")
    with pytest.raises(CalibrationError, match="monotonic"):
        camera_from_dict({**kb, "k1": -0.5}, "x")
    with pytest.raises(CalibrationError, match="model"):
        camera_from_dict({**kb, "model": "orthographic"}, "x")
    with pytest.raises(CalibrationError, match="no calibration named"):
        load_camera("nosuchlens")
    with pytest.raises(CalibrationError, match="does not exist"):
        load_camera("/nonexistent/dir/lens.toml")


def test_ocam_sign_convention_is_opencv_frame() -> None:
    cam = load_camera("fisheye")
    assert isinstance(cam, OcamModel)
    ray, ok = cam.unproject(np.array([[cam.xc, cam.yc], [cam.xc + 100.0, cam.yc], [cam.xc, cam.yc + 100.0]]))
    assert ok.all()
    np.testing.assert_allclose(ray[0], [0, 0, 1], atol=1e-12)  # the centre looks along +z
    assert ray[1, 0] > 0 and ray[2, 1] > 0  # right of centre looks right, below looks down


@pytest.mark.parametrize("name", ["fisheye", "fisheye_kb", "pinhole"])
def test_undistorter(name: str) -> None:
    cam = load_camera(name)
    und = Undistorter(cam, 480, 480, 120.0 if name != "pinhole" else 60.0)
    assert und.K[0, 0] == pytest.approx(240.0 / math.tan(math.radians(und.fov_deg / 2)))
    # rays: centre pixel is the optical axis, ray through a pixel projects back through K
    r = und.rays(np.array([[239.5, 239.5], [10.0, 400.0]]))
    np.testing.assert_allclose(r[0], [0, 0, 1], atol=1e-12)
    back = (und.K @ (r[1] / r[1, 2]))[:2]
    np.testing.assert_allclose(back, [10.0, 400.0], atol=1e-9)
    # a smooth source image (value = 0.2 * column) resamples to the column each virtual ray hits
    src = np.tile((np.arange(cam.width) * 0.2).astype(np.float32), (cam.height, 1))
    src_u8 = np.clip(np.rint(src), 0, 255).astype(np.uint8)
    out = und.apply(src_u8)
    vv, uu = np.nonzero(und.valid)
    sel = np.random.default_rng(7).choice(len(vv), 3000)
    pix = np.stack([uu[sel], vv[sel]], axis=1).astype(np.float64)
    uv, ok = cam.project(und.rays(pix))
    assert ok.all()
    expect = uv[:, 0] * 0.2
    got = out[vv[sel], uu[sel]].astype(np.float64)
    assert np.abs(got - expect)[expect < 254].max() < 1.1  # rounding of the source plus fixed-point maps
    assert und.valid.mean() > 0.9
    assert (out[~und.valid] == 0).all()
    with pytest.raises(ValueError):
        und.apply(np.zeros((10, 10), np.uint8))
