"""Renderer: the 8-bit monochrome image the downward camera sees, for a pose in a `World`.

Per frame, every lens pixel's precomputed unit ray is rotated into the world (one `cv2.transform`
that directly yields the numerators of both texture layers' coordinates), intersected with the ground
plane, wrapped into each layer's period, given a pyramid level from its ground footprint (the level
comes straight from the float exponent of the footprint, no logarithm), and sampled with one
`cv2.remap` per layer over its mip atlas. Boxes and ground patches are ray-cast only inside their
projected bounding rectangle. Sensor effects (vignetting, exposure and gain, Gaussian plus shot noise,
motion blur from body rates) are seeded: the same seed and the same sequence of calls give the same
images.

Pose: `position_ned` is the camera centre in NED (height h above flat ground is down = −h); roll,
pitch, yaw are the body's ZYX Euler angles in radians; the camera is mounted per R_BODY_CAM.
Pixel convention as in companion/vision/camera.py (integers are pixel centres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import R_BODY_CAM, r_world_cam
from companion.sim.world import Box, Patch, World
from companion.vision.camera import CameraModel, calibration_hash

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

SKY_GREY = 232  #: grey level of rays that never meet the ground (bright, nearly saturated sky)
_COLS = 1024  #: width of the packed per-pixel arrays
_EPS_DZ = 1e-5


@dataclass(frozen=True)
class SensorEffects:
    """Camera effects; defaults are on and roughly those of an 8-bit global-shutter machine camera."""

    noise_sigma: float = 1.5  #: read noise, grey levels (at gain 1)
    shot_noise: float = 0.04  #: shot-noise variance per grey level of signal (at gain 1)
    gain: float = 1.0  #: analog gain: scales the signal and the noise
    vignetting: float = 0.35  #: brightness lost at the edge of the field of view (0 = none)
    motion_blur_exposure_s: float = 0.004  #: exposure time that turns body rates into blur
    exposure_jitter: float = 0.01  #: frame-to-frame relative exposure noise (auto-exposure wobble)
    illumination_drift: float = 0.03  #: amplitude of slow illumination change over time t (clouds)
    illumination_period_s: float = 40.0  #: period of that change

    @classmethod
    def none(cls) -> SensorEffects:
        """No effects at all: exact geometry and exact texture values (for tests)."""
        return cls(noise_sigma=0.0, shot_noise=0.0, gain=1.0, vignetting=0.0, motion_blur_exposure_s=0.0,
                   exposure_jitter=0.0, illumination_drift=0.0)

    def __post_init__(self) -> None:
        for name in ("noise_sigma", "shot_noise", "gain", "vignetting", "motion_blur_exposure_s",
                     "exposure_jitter", "illumination_drift", "illumination_period_s"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise ValueError(f"SensorEffects.{name} must be finite and >= 0, got {v}")
        if self.vignetting >= 1.0:
            raise ValueError("SensorEffects.vignetting must be < 1")
        if self.illumination_period_s <= 0:
            raise ValueError("SensorEffects.illumination_period_s must be > 0")


class Renderer:
    """Renders a camera model's view of a world; per-camera work is done once, in the constructor."""

    def __init__(self, camera: CameraModel, world: World, effects: SensorEffects | None = None,
                 seed: int = 0, lod_bias: float = 0.0) -> None:
        self.camera = camera
        self.world = world
        self.effects = effects if effects is not None else SensorEffects()
        self.seed = int(seed)
        self.lod_bias = float(lod_bias)
        self._frame = 0
        H, W = camera.height, camera.width
        pre = _precompute(camera)
        self.mask = pre["mask"]
        self._n, self._rows = pre["n"], pre["rows"]
        self._rays64, self._rays, self._alpha = pre["rays64"], pre["rays"], pre["alpha"]
        self._index, self._unpack = pre["index"], pre["unpack"]
        self._theta_img, self._theta_max = pre["theta_img"], pre["theta_max"]
        self._pre = pre
        self._vig: U8 | None = None
        self._vig_strength = -1.0
        mask = self.mask
        # seeded noise bank (standard normal), zero outside the lens; cropped at a random offset per frame
        rng = np.random.default_rng([self.seed, 0x5EED])
        self._bank_pad = 48
        bank = rng.standard_normal((H + self._bank_pad, W + self._bank_pad)) * 16.0  # 1/16 grey level units
        self._bank = np.clip(np.rint(bank), -32000, 32000).astype(np.int16)
        self._mask_u8 = mask.astype(np.uint8)

    # ------------------------------------------------------------------------------ public
    def render(self, position_ned: ArrayLike, roll: float, pitch: float, yaw: float,
               body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0), exposure: float = 1.0,
               t: float = 0.0) -> U8:
        """Image at a camera pose; `body_rates` (rad/s, FRD) blur it, `exposure` scales brightness,
        `t` (s) drives the slow illumination drift."""
        pos = np.asarray(position_ned, np.float64).reshape(3)
        if not np.all(np.isfinite(pos)) or not all(math.isfinite(v) for v in (roll, pitch, yaw, exposure, t)):
            raise ValueError("pose, exposure and t must be finite")
        h = -pos[2]
        if h <= 0.01:
            raise ValueError(f"camera must be above the ground datum (down = {pos[2]:.3f} m)")
        rng = np.random.default_rng([self.seed, 1, self._frame])
        self._frame += 1
        R = r_world_cam(roll, pitch, yaw)
        packed, dz = self._ground(R, pos, h)
        self._draw_objects(packed, R, pos)
        np.copyto(packed, np.uint8(SKY_GREY), where=dz <= _EPS_DZ)
        img = np.asarray(cv2.remap(packed, self._unpack, None, cv2.INTER_NEAREST,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0), np.uint8)
        return self._effects(img, body_rates, exposure, t, rng)

    def ground_point_pixel(self, point_ned: ArrayLike, position_ned: ArrayLike, roll: float, pitch: float,
                           yaw: float) -> tuple[F64, bool]:
        """Where the camera model predicts a world point in the image (for checks and overlays)."""
        R = r_world_cam(roll, pitch, yaw)
        p_cam = (np.asarray(point_ned, np.float64) - np.asarray(position_ned, np.float64)) @ R
        uv, ok = self.camera.project(p_cam.reshape(1, 3))
        return uv[0], bool(ok[0])

    # ------------------------------------------------------------------------------ ground
    def _buffers(self) -> dict[str, F32]:
        if not hasattr(self, "_buf"):
            shape = (self._rows, _COLS)
            self._buf = {k: np.empty(shape, np.float32) for k in ("dz", "inv", "fp", "q", "fl", "x", "y", "t")}
            self._buf_u8 = {k: np.empty(shape, np.uint8) for k in ("eb", "site", "det", "out")}
        return self._buf

    def _ground(self, R: F64, pos: F64, h: float) -> tuple[U8, F32]:
        w = self.world
        site, det = w.site, w.detail
        g = w.site_gsd
        gd = w.detail_gsd
        pn, pe = pos[0], pos[1]
        r_n, r_e, r_z = R[0], R[1], R[2]  # rows: world components of a camera ray
        rays = self._rays
        b = self._buffers()
        bu = self._buf_u8
        dz, inv, fp, q, fl, t = b["dz"], b["inv"], b["fp"], b["q"], b["fl"], b["t"]
        cv2.transform(rays, r_z.reshape(1, 3).astype(np.float32), dst=dz)
        cv2.max(dz, _EPS_DZ, dst=inv)
        cv2.divide(1.0, inv, dst=inv)
        # footprint in site texels -> level index from the float exponent (floor(log2) without a log)
        cv2.multiply(inv, inv, dst=fp)
        cv2.multiply(fp, self._alpha, dst=fp, scale=h / g * 2.0**self.lod_bias)
        eb = bu["eb"]
        np.right_shift(fp.view(np.int32), 23, out=fp.view(np.int32))
        np.copyto(eb, fp.view(np.int32), casting="unsafe")
        # q = (a · ray) / (r_z · ray): period fractions of each layer's coordinate, then wrapped
        layers = (
            (site, ((pe / g + w.site_origin[0]) * r_z + (h / g) * r_e) / site.px,
             ((-pn / g + w.site_origin[1]) * r_z - (h / g) * r_n) / site.py, 0, bu["site"]),
            (det, ((pe / gd + w.detail_origin[0]) * r_z + (h / gd) * r_e) / det.px,
             ((-pn / gd + w.detail_origin[1]) * r_z - (h / gd) * r_n) / det.py, w.detail_shift, bu["det"]),
        )
        for atlas, ax, ay, shift, dst in layers:
            tab = atlas.lut(shift)
            for a, ta, tb, out in ((ax, tab[0], tab[1], b["x"]), (ay, tab[2], tab[3], b["y"])):
                cv2.transform(rays, a.reshape(1, 3).astype(np.float32), dst=q)
                cv2.multiply(q, inv, dst=q)
                np.floor(q, out=fl)
                cv2.subtract(q, fl, dst=q)
                cv2.LUT(eb, ta, dst=t)
                cv2.multiply(q, t, dst=q)
                cv2.LUT(eb, tb, dst=t)
                cv2.add(q, t, dst=out)
            cv2.remap(atlas.atlas, b["x"], b["y"], cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_REPLICATE)
        packed = bu["out"]
        cv2.multiply(bu["site"], bu["det"], dst=packed, scale=1.0 / 128.0)
        return packed, dz

    # ------------------------------------------------------------------------------ objects
    def _rect_pixels(self, points_ned: F64, R: F64, pos: F64) -> NDArray[np.int64]:
        """Packed indices of lens pixels inside the projected convex hull of points sampled on an object
        (dilated a little; extended when part of the object lies outside the field of view)."""
        cam = self.camera
        uv, ok = cam.project((points_ned - pos) @ R)
        if not ok.any():
            return np.zeros(0, np.int64)
        H, W = cam.height, cam.width
        pts = uv[ok]
        c0, c1 = pts[:, 0].min(), pts[:, 0].max()
        r0, r1 = pts[:, 1].min(), pts[:, 1].max()
        grow = 6.0 if ok.all() else 6.0 + 0.25 * max(c1 - c0, r1 - r0, 40.0)
        c0, r0 = max(0, int(c0 - grow)), max(0, int(r0 - grow))
        c1, r1 = min(W, int(c1 + grow) + 1), min(H, int(r1 + grow) + 1)
        if r1 <= r0 or c1 <= c0:
            return np.zeros(0, np.int64)
        region = self._index[r0:r1, c0:c1]
        if ok.all():
            hull = cv2.convexHull((pts - [c0, r0]).astype(np.float32)).astype(np.int32)
            m = np.zeros(region.shape, np.uint8)
            cv2.fillConvexPoly(m, hull, 1)
            m = cv2.dilate(m, np.ones((7, 7), np.uint8))
            idx = region[m.astype(bool)]
        else:
            idx = region.ravel()
        return idx[idx >= 0]

    def _draw_objects(self, packed: U8, R: F64, pos: F64) -> None:
        w = self.world
        objs: list[Box | Patch] = [*w.patches.values(), *w.boxes.values()]
        if not objs:
            return
        objs.sort(key=lambda o: -math.hypot(o.north - pos[0], o.east - pos[1]))  # far first
        flat = packed.reshape(-1)
        for o in objs:
            top = -o.height_m if isinstance(o, Box) or o.height_m > 0 else 0.0
            bot = 0.0 if isinstance(o, Box) or o.height_m > 0 else -o.height_m
            corners = _box_points(o.north, o.east, o.yaw_deg, o.length_m, o.width_m, top, bot)
            idx = self._rect_pixels(corners, R, pos)
            if idx.size == 0:
                continue
            d = self._rays64[idx] @ R.T  # world ray directions
            hit, vals = self._cast(o, pos, d, idx)
            if hit.size:
                flat[idx[hit]] = vals

    def _cast(self, o: Box | Patch, pos: F64, d: F64, idx: NDArray[np.int64]) -> tuple[NDArray[np.int64], U8]:
        """Ray-cast one object; returns the hit subset (indices into idx) and their grey values."""
        w = self.world
        yaw = math.radians(o.yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> object axes
        o_l = rot @ (pos - np.array([o.north, o.east, 0.0]))
        d_l = d @ rot.T
        half = np.array([o.length_m / 2, o.width_m / 2])
        sunken = isinstance(o, Patch) and o.height_m < 0
        lo = np.array([-half[0], -half[1], 0.0 if sunken else -abs(o.height_m)])
        hi = np.array([half[0], half[1], abs(o.height_m) if sunken else 0.0])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d_l) < 1e-12, 1e-12, d_l)
            t1 = (lo - o_l) * inv
            t2 = (hi - o_l) * inv
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near, t_far = tmin.max(1), tmax.min(1)
        if sunken:
            # enters through the opening in the ground plane (its near face is the top), leaves by floor or wall
            ok = (t_near <= t_far) & (t_far > 0) & (tmin.argmax(1) == 2) & (d_l[:, 2] > 0)
            t_hit = t_far
            axis = tmax.argmin(1)
            sign = -np.sign(d_l[np.arange(len(d_l)), axis])  # inward-facing wall / floor normal
        else:
            ok = (t_near <= t_far) & (t_near > 0)
            t_hit = t_near
            axis = tmin.argmax(1)
            sign = -np.sign(d_l[np.arange(len(d_l)), axis])
        sel = np.nonzero(ok)[0]
        if sel.size == 0:
            return sel, np.zeros(0, np.uint8)
        t_hit, axis, sign = t_hit[sel], axis[sel], sign[sel]
        p_l = o_l + d_l[sel] * t_hit[:, None]
        n_l = np.zeros((sel.size, 3))
        n_l[np.arange(sel.size), axis] = sign
        n_w = n_l @ rot  # back to world axes
        d_s = d[sel]
        cos_inc = np.abs((d_s * n_w).sum(1))
        fp = t_hit * self._alpha.reshape(-1)[idx[sel]] / np.maximum(cos_inc, 0.05)
        shade = w.light.shade(n_w)
        p_w = pos + d_s * t_hit[:, None]
        if isinstance(o, Box):
            # face coordinates in metres: top (along, across), sides (along or across, height)
            u = np.where(axis == 2, p_l[:, 0], np.where(axis == 0, p_l[:, 1], p_l[:, 0]))
            v = np.where(axis == 2, p_l[:, 1], p_l[:, 2] + 7.3 * axis)
            atlas = w.box_texture(o)
            gsd = o.gsd_m_per_px
            fx, fy = u / (gsd * atlas.px), v / (gsd * atlas.py)
            level = np.floor(np.log2(np.maximum(fp / gsd, 1e-9)) + self.lod_bias).astype(np.int64)
            base = atlas.sample(fx - np.floor(fx), fy - np.floor(fy), level).astype(np.float64)
            base *= o.brightness * atlas_gain(atlas.mean)
        else:
            # ground texture continues on the top / floor; walls get it along the wall and the depth
            vn, ve = p_w[:, 0], p_w[:, 1]
            wall = axis != 2
            vn = np.where(wall, vn + 0.9 * p_w[:, 2], vn)
            ve = np.where(wall, ve - 0.9 * p_w[:, 2], ve)
            base = w.sample_ground(vn, ve, fp, self.lod_bias).astype(np.float64)
        vals = np.clip(np.rint(base * shade), 0, 255).astype(np.uint8)
        return sel, vals

    # ------------------------------------------------------------------------------ sensor
    def _vignette(self, strength: float) -> U8:
        if self._vig is None or self._vig_strength != strength:
            x = self._theta_img / max(self._theta_max, 1e-6)
            g = (1.0 - strength * x**2.5) * self.mask
            self._vig = np.clip(np.rint(g * 255.0), 0, 255).astype(np.uint8)
            self._vig_strength = strength
        return self._vig

    def _effects(self, img: U8, rates: tuple[float, float, float], exposure: float, t: float,
                 rng: np.random.Generator) -> U8:
        e = self.effects
        if e.motion_blur_exposure_s > 0 and any(r != 0 for r in rates):
            img = self._motion_blur(img, rates, e.motion_blur_exposure_s)
        gain = exposure * e.gain
        if e.exposure_jitter > 0:
            gain *= max(0.0, 1.0 + e.exposure_jitter * float(rng.standard_normal()))
        if e.illumination_drift > 0:
            phase = (self.seed % 1000) * 0.618
            gain *= 1.0 + e.illumination_drift * math.sin(2 * math.pi * t / e.illumination_period_s + phase)
        if e.vignetting > 0:
            img = np.asarray(cv2.multiply(img, self._vignette(e.vignetting), scale=gain / 255.0), np.uint8)
        elif gain != 1.0:
            img = np.asarray(cv2.multiply(img, np.full_like(img, 255), scale=gain / 255.0), np.uint8)
        if e.noise_sigma > 0 or e.shot_noise > 0:
            # per-pixel sigma (in 1/8 grey levels) from the signal, times a crop of the noise bank
            levels = np.arange(256, dtype=np.float64)
            sig = np.sqrt((e.gain * e.noise_sigma) ** 2 + e.gain * e.shot_noise * levels) * 8.0
            sigma = cv2.LUT(img, np.clip(np.rint(sig), 0, 255).astype(np.uint8).reshape(1, 256))
            sigma = cv2.multiply(sigma, self._mask_u8)  # black stays black outside the lens
            H, W = img.shape
            oy, ox = rng.integers(0, self._bank_pad + 1, 2)
            noise = self._bank[oy:oy + H, ox:ox + W]
            if rng.random() < 0.5:
                noise = noise[::-1]
            n = cv2.multiply(np.ascontiguousarray(noise), sigma, scale=1.0 / 128.0, dtype=cv2.CV_16S)
            img = np.asarray(cv2.add(img, n, dtype=cv2.CV_8U), np.uint8)
        return img

    def _unit_flows(self) -> tuple[F32, F32, F32]:
        """Image motion (px per rad) of every pixel for a unit rotation about each camera axis."""
        if "flows" not in self._pre:
            cam = self.camera
            H, W = cam.height, cam.width
            step = 4  # the flow fields are smooth: compute on a coarse grid, interpolate
            vv, uu = np.mgrid[0:H + step:step, 0:W + step:step]
            gh, gw = vv.shape
            px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
            rays, ok = cam.unproject(px)
            eps = 1e-3
            flows = []
            for axis in range(3):
                wv = np.zeros(3)
                wv[axis] = eps
                # camera rotating by w: scene rays in the camera frame rotate by -w
                uv, ok2 = cam.project(rays - np.cross(wv, rays))
                f = np.where((ok & ok2)[:, None], (uv - px) / eps, 0.0).astype(np.float32).reshape(gh, gw, 2)
                mx = (np.arange(W, dtype=np.float32) / step)[None, :].repeat(H, 0)
                my = (np.arange(H, dtype=np.float32) / step)[:, None].repeat(W, 1)
                flows.append(np.asarray(cv2.remap(f, mx, my, cv2.INTER_LINEAR), np.float32))
            self._pre["flows"] = (flows[0], flows[1], flows[2])
        flows_t: tuple[F32, F32, F32] = self._pre["flows"]
        return flows_t

    def _motion_blur(self, img: U8, rates_frd: tuple[float, float, float], exposure_s: float) -> U8:
        w_cam = R_BODY_CAM.T @ np.asarray(rates_frd, np.float64)
        fx, fy, fz = self._unit_flows()
        flow = (fx * w_cam[0] + fy * w_cam[1] + fz * w_cam[2]).astype(np.float32) * exposure_s
        length = float(np.abs(flow).max())
        if length < 0.5:
            return img
        taps = int(min(9, max(2, math.ceil(length))))
        H, W = img.shape
        vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
        base = np.stack([uu, vv], axis=2)
        acc = np.zeros((H, W), np.float32)
        for s in np.linspace(-0.5, 0.5, taps):
            mp = base + flow * np.float32(s)
            acc += cv2.remap(img, mp, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).astype(np.float32)
        return np.clip(np.rint(acc / taps), 0, 255).astype(np.uint8)

    def with_effects(self, effects: SensorEffects) -> Renderer:
        """A renderer sharing this one's precomputation with other sensor effects."""
        r = Renderer.__new__(Renderer)
        r.__dict__.update(self.__dict__)
        r.__dict__.pop("_buf", None)  # own work buffers, so both can render from different threads
        r.__dict__.pop("_buf_u8", None)
        r.effects = replace(effects)
        return r


_PRECOMPUTED: dict[str, dict[str, Any]] = {}


def _precompute(camera: CameraModel) -> dict[str, Any]:
    """Per-camera arrays (rays, pixel footprints, packing); computed once per calibration."""
    key = f"{calibration_hash(camera)}:{camera.width}x{camera.height}"
    if key in _PRECOMPUTED:
        return _PRECOMPUTED[key]
    H, W = camera.height, camera.width
    mask = camera.valid_mask()
    flat = np.flatnonzero(mask.ravel())
    n = flat.size
    if n == 0:
        raise ValueError(f"camera {camera.name!r} has no valid pixels")
    rows = -(-n // _COLS)
    pad_idx = np.concatenate([flat, np.full(rows * _COLS - n, flat[-1])])
    vv, uu = np.divmod(pad_idx, W)
    px = np.stack([uu, vv], axis=1).astype(np.float64)
    rays, _ = camera.unproject(px)
    # angular size of a pixel: largest singular value of d(ray)/d(pixel) (forward differences)
    ru, _ = camera.unproject(px + np.array([1.0, 0.0]))
    rd, _ = camera.unproject(px + np.array([0.0, 1.0]))
    ju, jv = ru - rays, rd - rays
    a, b, c = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
    lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    index = np.full(H * W, -1, np.int64)
    index[flat] = np.arange(n)
    ux = np.where(index >= 0, index % _COLS, -1).astype(np.int16)
    uy = np.where(index >= 0, index // _COLS, -1).astype(np.int16)
    theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    theta_img = np.zeros(H * W, np.float32)
    theta_img[flat] = theta[:n]
    pre: dict[str, Any] = {
        "mask": mask, "n": n, "rows": rows, "rays64": rays,
        "rays": rays.astype(np.float32).reshape(rows, _COLS, 3),
        "alpha": np.sqrt(lam).astype(np.float32).reshape(rows, _COLS),
        "index": index.reshape(H, W),
        "unpack": np.ascontiguousarray(np.stack([ux, uy], axis=1).reshape(H, W, 2)),
        "theta_img": theta_img.reshape(H, W), "theta_max": float(theta[:n].max()),
    }
    if len(_PRECOMPUTED) > 4:
        _PRECOMPUTED.pop(next(iter(_PRECOMPUTED)))
    _PRECOMPUTED[key] = pre
    return pre


def atlas_gain(mean: float) -> float:
    """Scale that brings a box texture of this mean grey to a mid-grey paint (about 140)."""
    return 140.0 / max(mean, 1.0)


def _box_points(n0: float, e0: float, yaw_deg: float, length: float, width: float, top: float,
                bottom: float) -> F64:
    """Points on the surface of an oriented box, 7 per edge (NED; top/bottom are down coordinates)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    g = np.linspace(-0.5, 0.5, 7)
    a, b, z = np.meshgrid(g, g, np.linspace(top, bottom, 7), indexing="ij")
    on_surface = (np.abs(a) == 0.5) | (np.abs(b) == 0.5) | (z == top) | (z == bottom)
    x, y, z = a[on_surface] * length, b[on_surface] * width, z[on_surface]
    return np.column_stack([n0 + c * x - s * y, e0 + s * x + c * y, z])
