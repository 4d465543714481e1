"""Renderer: the 8-bit monochrome image the downward camera sees, for a pose in a `World`.

Per camera, once: every lens pixel's unit ray, its angular size and its vignetting are computed and
the lens pixels are packed (outside the lens circle skipped) in 16×16-tile order, so that neighbouring
packed pixels look at neighbouring ground (cache-friendly texture reads) and each tile has a small
bounding cone of rays.

Per frame, in chunks of packed rows that stay in the CPU cache: the rays (pre-divided by the square
root of their angular size) are rotated into the world (`cv2.transform`), intersected with the ground
plane, wrapped into each layer's period, given a pyramid level from their ground footprint (straight
from the float exponent of the footprint, no logarithm; the level's scale 2^-L is applied by
subtracting L from the exponent of the coordinate) and sampled with one `cv2.remap` per layer over its
mip atlas. Boxes and ground patches are ray-cast only in the tiles whose ray cone can meet them.
Sensor effects (vignetting, exposure and gain, Gaussian plus shot noise, motion blur from body rates)
are seeded: the same seed and the same sequence of calls give the same images.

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
from companion.sim.world import Box, MipAtlas, Patch, World
from companion.vision.camera import CameraModel, calibration_hash

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SKY_GREY = 232  #: grey level of rays that never meet the ground (bright, nearly saturated sky)
_COLS = 1024  #: width of the packed per-pixel arrays
_TILE = 16  #: lens pixels are packed tile by tile (tiles of _TILE × _TILE pixels)
_CHUNK_ROWS = 32  #: packed rows per pipeline chunk (its temporaries stay in the L2 cache)
_EPS_DZ = 1e-5
_BANK_PAD = 1 << 16  #: range of the random offset into the noise bank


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
        pre = _precompute(camera)
        self._pre = pre
        self.mask: NDArray[np.bool_] = pre["mask"]
        self._n, self._rows = pre["n"], pre["rows"]
        self._vig: U8 | None = None
        self._vig_strength = -1.0
        # seeded noise bank (standard normal, 1/16 grey level units), read at a random offset per frame
        rng = np.random.default_rng([self.seed, 0x5EED])
        bank = rng.standard_normal(self._rows * _COLS + _BANK_PAD) * 16.0
        self._bank = np.clip(np.rint(bank), -32000, 32000).astype(np.int16)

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
        packed = self._ground(R, pos, h)
        self._draw_objects(packed, R, pos)
        e = self.effects
        if e.motion_blur_exposure_s > 0 and any(r != 0 for r in body_rates):
            img = self._motion_blur(self._unpack(packed), body_rates, e.motion_blur_exposure_s)
            packed = np.ascontiguousarray(img.reshape(-1)[self._pre["flat"]].reshape(self._rows, _COLS))
        self._effects(packed, exposure, t, rng)
        return self._unpack(packed)

    def ground_point_pixel(self, point_ned: ArrayLike, position_ned: ArrayLike, roll: float, pitch: float,
                           yaw: float) -> tuple[F64, bool]:
        """Where the camera model predicts a world point in the image (for checks and overlays)."""
        R = r_world_cam(roll, pitch, yaw)
        p_cam = (np.asarray(point_ned, np.float64) - np.asarray(position_ned, np.float64)) @ R
        uv, ok = self.camera.project(p_cam.reshape(1, 3))
        return uv[0], bool(ok[0])

    def with_effects(self, effects: SensorEffects) -> Renderer:
        """A renderer sharing this one's precomputation with other sensor effects."""
        r = Renderer.__new__(Renderer)
        r.__dict__.update(self.__dict__)
        r.__dict__.pop("_buf", None)  # own work buffers, so both can render from different threads
        r.effects = replace(effects)
        return r

    # ------------------------------------------------------------------------------ ground
    def _buffers(self) -> dict[str, Any]:
        if not hasattr(self, "_buf"):
            c = (min(_CHUNK_ROWS, self._rows), _COLS)
            buf: dict[str, Any] = {k: np.empty(c, np.float32) for k in ("dz", "u", "q", "fl", "x", "y")}
            buf.update({k: np.empty(c, np.uint8) for k in ("eb", "site", "det")})
            buf["ls"] = np.empty(c, np.int32)
            buf["out"] = np.empty((self._rows, _COLS), np.uint8)
            self._buf = buf
        return self._buf

    def _layer_maps(self, R: F64, pos: F64, h: float) -> list[tuple[MipAtlas, NDArray[np.int32], tuple[Any, ...]]]:
        """Per layer: atlas, level-scale table and, per axis, (numerator row a, period P, c1, c0).

        Texture fraction f = frac(q) with q = (a · ray) / (r_z · ray); atlas coordinate
        X = 2^-L · (P·f + c1) + c0 (see MipAtlas)."""
        w = self.world
        r_n, r_e, r_z = R[0], R[1], R[2]  # rows: world components of a camera ray
        pn, pe = float(pos[0]), float(pos[1])
        out = []
        for atlas, g, origin, shift in ((w.site, w.site_gsd, w.site_origin, 0),
                                        (w.detail, w.detail_gsd, w.detail_origin, w.detail_shift)):
            # the camera's own period fraction, wrapped in float64 (keeps float32 precision far from 0)
            fx = (pe / g + origin[0]) / atlas.px
            fy = (-pn / g + origin[1]) / atlas.py
            fx, fy = fx - math.floor(fx), fy - math.floor(fy)
            ax = fx * r_z + (h / (g * atlas.px)) * r_e
            ay = fy * r_z - (h / (g * atlas.py)) * r_n
            out.append((atlas, atlas.scale_lut(shift),
                        ((ax, float(atlas.px), atlas.cx1, atlas.cx0), (ay, float(atlas.py), atlas.cy1, atlas.cy0))))
        return out

    def _ground(self, R: F64, pos: F64, h: float) -> U8:
        """Ground (site × detail) grey values of the packed lens pixels.

        Rays are used in the chart p = (x/z, y/z) of the camera frame (any linear form of a ray divided
        by z is affine in p, so every per-pixel linear form is one `cv2.addWeighted`); ratios of two
        forms, which is all the ground intersection needs, do not depend on that scaling."""
        pre = self._pre
        b = self._buffers()
        layers = self._layer_maps(R, pos, h)
        c = R[2]
        k = h / self.world.site_gsd * 2.0**self.lod_bias
        tilt = math.acos(max(-1.0, min(1.0, float(R[2, 2]))))
        sky_chunks = pre["chunk_theta_max"] + tilt >= math.acos(_EPS_DZ) - 1e-3
        px_all, py_all, beta_all = pre["px"], pre["py"], pre["beta"]
        out = b["out"]
        for ci, r0 in enumerate(range(0, self._rows, _CHUNK_ROWS)):
            r1 = min(r0 + _CHUNK_ROWS, self._rows)
            m = r1 - r0
            px, py = px_all[r0:r1], py_all[r0:r1]
            wz, u, q, fl = b["dz"][:m], b["u"][:m], b["q"][:m], b["fl"][:m]
            eb, ls = b["eb"][:m], b["ls"][:m]
            # u = z / dz; footprint in site texels = alpha · h / dz² / g = k · u² · alpha / z²
            cv2.addWeighted(px, c[0], py, c[1], c[2], dst=wz)
            cv2.divide(1.0, wz, dst=u)
            cv2.multiply(u, u, dst=q, scale=k)
            cv2.multiply(q, beta_all[r0:r1], dst=q)
            # biased float exponent of the footprint: its bits / 2^23, rounded down
            cv2.convertScaleAbs(q.view(np.int32), dst=eb, alpha=2.0**-23, beta=-0.5)
            for (atlas, lut, axes), dst in zip(layers, (b["site"], b["det"]), strict=True):
                cv2.LUT(eb, lut, dst=ls)  # L << 23 per pixel
                for (a, period, c1, c0), xy in zip(axes, (b["x"], b["y"]), strict=True):
                    X = xy[:m]
                    cv2.addWeighted(px, a[0], py, a[1], a[2], dst=q)
                    cv2.multiply(q, u, dst=q)
                    np.floor(q, out=fl)
                    cv2.addWeighted(q, period, fl, -period, c1, dst=X)  # P·frac(q) + c1 (never 0)
                    cv2.subtract(X.view(np.int32), ls, dst=X.view(np.int32))  # × 2^-L, exactly
                    cv2.add(X, c0, dst=X)
                cv2.remap(atlas.atlas, b["x"][:m], b["y"][:m], cv2.INTER_LINEAR, dst=dst[:m],
                          borderMode=cv2.BORDER_REPLICATE)
            oc = out[r0:r1]
            cv2.multiply(b["site"][:m], b["det"][:m], dst=oc, scale=1.0 / 128.0)
            if sky_chunks[ci]:  # some ray of this chunk may miss the ground
                cv2.multiply(wz, pre["z"][r0:r1], dst=q)
                np.copyto(oc, np.uint8(SKY_GREY), where=q <= _EPS_DZ)
        return out

    def _unpack(self, packed: U8) -> U8:
        return np.asarray(cv2.remap(packed, self._pre["unpack"], None, cv2.INTER_NEAREST,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0), np.uint8)

    # ------------------------------------------------------------------------------ objects
    def _candidates(self, o: Box | Patch, R: F64, pos: F64) -> I64:
        """Packed indices of the pixels of every tile whose ray cone can meet the object's volume: the
        tile's axis ray must hit the volume grown by (farthest corner distance) · sin(cone half-angle)."""
        pre = self._pre
        rot, o_l, lo, hi = _object_frame(o, pos)
        far = np.maximum(np.abs(lo - o_l), np.abs(hi - o_l))  # per axis, to the farther face
        dmax = math.sqrt(float((far * far).sum()))  # farthest corner
        d = pre["tile_axis"] @ (rot @ R).T  # tile axes in object axes
        grow = (dmax * pre["tile_sin"] + 1e-3)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            t1 = (lo - grow - o_l) * inv
            t2 = (hi + grow - o_l) * inv
        t_near = np.minimum(t1, t2).max(1)
        t_far = np.maximum(t1, t2).min(1)
        sel = np.flatnonzero((t_near <= t_far) & (t_far > 0))
        if sel.size == 0:
            return np.zeros(0, np.int64)
        starts, lens = pre["tile_start"][sel], pre["tile_len"][sel]
        offs = np.cumsum(lens) - lens
        idx: I64 = np.arange(int(lens.sum()), dtype=np.int64) + np.repeat(starts - offs, lens)
        return idx

    def _draw_objects(self, packed: U8, R: F64, pos: F64) -> None:
        w = self.world
        objs: list[Box | Patch] = [*w.patches.values(), *w.boxes.values()]
        if not objs:
            return
        objs.sort(key=lambda o: -math.hypot(o.north - pos[0], o.east - pos[1]))  # far first
        flat = packed.reshape(-1)
        for o in objs:
            idx = self._candidates(o, R, pos)
            if idx.size == 0:
                continue
            hit, vals = self._cast(o, pos, R, idx)
            if hit.size:
                flat[idx[hit]] = vals

    def _cast(self, o: Box | Patch, pos: F64, R: F64, idx: I64) -> tuple[I64, U8]:
        """Ray-cast one object (float32 slabs); returns the hit subset (indices into idx) and grey values."""
        w = self.world
        rot, o_l64, lo64, hi64 = _object_frame(o, pos)
        d_l = (rot @ R).astype(np.float32) @ np.take(self._pre["rays_t"], idx, axis=1)  # (3, N), object axes
        o_l, lo, hi = o_l64.astype(np.float32), lo64.astype(np.float32), hi64.astype(np.float32)
        sunken = isinstance(o, Patch) and o.height_m < 0
        tmin, tmax = [], []
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for k in range(3):
                dk = d_l[k]
                inv = np.float32(1.0) / np.where(np.abs(dk) < 1e-12, np.float32(1e-12), dk)
                t1 = (lo[k] - o_l[k]) * inv
                t2 = (hi[k] - o_l[k]) * inv
                tmin.append(np.minimum(t1, t2))
                tmax.append(np.maximum(t1, t2))
        t_near = np.maximum(np.maximum(tmin[0], tmin[1]), tmin[2])
        t_far = np.minimum(np.minimum(tmax[0], tmax[1]), tmax[2])
        if sunken:
            # enters through the opening in the ground plane (its near face is the top), leaves by floor or wall
            sel = np.flatnonzero((t_near <= t_far) & (t_far > 0) & (tmin[2] > np.maximum(tmin[0], tmin[1]))
                                 & (d_l[2] > 0))
            t_hit = t_far[sel]
            tx, ty, tz = tmax[0][sel], tmax[1][sel], tmax[2][sel]
            axis = np.where((tz < tx) & (tz < ty), 2, np.where(ty < tx, 1, 0))  # first minimum, as argmin
        else:
            sel = np.flatnonzero((t_near <= t_far) & (t_near > 0))
            t_hit = t_near[sel]
            tx, ty, tz = tmin[0][sel], tmin[1][sel], tmin[2][sel]
            axis = np.where((tz > tx) & (tz > ty), 2, np.where(ty > tx, 1, 0))  # first maximum, as argmax
        if sel.size == 0:
            return sel, np.zeros(0, np.uint8)
        ds = d_l[:, sel]
        d_ax = np.choose(axis, ds)
        face = axis * 2 + (d_ax > 0)  # normal -sign(d)·e_axis (outward for a box, inward for a pit)
        p_l = o_l[:, None] + ds * t_hit
        fp = t_hit * self._pre["alpha32"][idx[sel]] / np.maximum(np.abs(d_ax), np.float32(0.05))
        normals = np.zeros((6, 3))
        for k in range(3):
            normals[2 * k, k], normals[2 * k + 1, k] = 1.0, -1.0
        shade = w.light.shade(normals @ rot)[face]  # per face, back in world axes
        if isinstance(o, Box):
            # face coordinates in metres: top (along, across), sides (along or across, height)
            u = np.where(axis == 2, p_l[0], np.where(axis == 0, p_l[1], p_l[0]))
            v = np.where(axis == 2, p_l[1], p_l[2] + np.float32(7.3) * axis)
            atlas = w.box_texture(o)
            gsd = o.gsd_m_per_px
            fx, fy = u / np.float32(gsd * atlas.px), v / np.float32(gsd * atlas.py)
            level = np.floor(np.log2(np.maximum(fp / np.float32(gsd), 1e-9)) + self.lod_bias).astype(np.int64)
            base = atlas.sample(fx - np.floor(fx), fy - np.floor(fy), level).astype(np.float64)
            base *= o.brightness * atlas_gain(atlas.mean)
        else:
            # ground texture continues on the top / floor; walls get it along the wall and the depth
            p_w = pos[:, None] + (rot.T @ ds.astype(np.float64)) * t_hit.astype(np.float64)
            vn, ve = p_w[0], p_w[1]
            wall = axis != 2
            vn = np.where(wall, vn + 0.9 * p_w[2], vn)
            ve = np.where(wall, ve - 0.9 * p_w[2], ve)
            base = w.sample_ground(vn, ve, fp, self.lod_bias).astype(np.float64)
        vals = np.clip(np.rint(base * shade), 0, 255).astype(np.uint8)
        return sel, vals

    # ------------------------------------------------------------------------------ sensor
    def _vignette(self, strength: float) -> U8:
        """Packed vignetting gains ×255 (the edge of the field of view loses `strength`)."""
        if self._vig is None or self._vig_strength != strength:
            x = self._pre["theta"] / max(self._pre["theta_max"], 1e-6)
            g = 1.0 - strength * x**2.5
            self._vig = np.clip(np.rint(g * 255.0), 0, 255).astype(np.uint8).reshape(self._rows, _COLS)
            self._vig_strength = strength
        return self._vig

    def _effects(self, packed: U8, exposure: float, t: float, rng: np.random.Generator) -> None:
        """Gain, vignetting and noise, in place on the packed lens pixels."""
        e = self.effects
        gain = exposure * e.gain
        if e.exposure_jitter > 0:
            gain *= max(0.0, 1.0 + e.exposure_jitter * float(rng.standard_normal()))
        if e.illumination_drift > 0:
            phase = (self.seed % 1000) * 0.618
            gain *= 1.0 + e.illumination_drift * math.sin(2 * math.pi * t / e.illumination_period_s + phase)
        if e.vignetting > 0:
            cv2.multiply(packed, self._vignette(e.vignetting), dst=packed, scale=gain / 255.0)
        elif gain != 1.0:
            cv2.convertScaleAbs(packed, dst=packed, alpha=gain)
        if e.noise_sigma > 0 or e.shot_noise > 0:
            # per-pixel sigma (in 1/8 grey levels) from the signal, times the noise bank at a random offset
            levels = np.arange(256, dtype=np.float64)
            sig = np.sqrt((e.gain * e.noise_sigma) ** 2 + e.gain * e.shot_noise * levels) * 8.0
            sigma = cv2.LUT(packed, np.clip(np.rint(sig), 0, 255).astype(np.uint8).reshape(1, 256))
            size = self._rows * _COLS
            o = int(rng.integers(0, _BANK_PAD + 1))
            noise = self._bank[o:o + size].reshape(self._rows, _COLS)
            sign = -1.0 if rng.random() < 0.5 else 1.0
            n = cv2.multiply(noise, sigma, scale=sign / 128.0, dtype=cv2.CV_16S)
            cv2.add(packed, n, dst=packed, dtype=cv2.CV_8U)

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
        if "grid" not in self._pre:
            vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
            self._pre["grid"] = np.stack([uu, vv], axis=2)
        base = self._pre["grid"]
        acc = np.zeros((H, W), np.float32)
        mp = np.empty_like(base)
        for s in np.linspace(-0.5, 0.5, taps):
            cv2.scaleAdd(flow, float(s), base, dst=mp)
            cv2.accumulate(cv2.remap(img, mp, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), acc)
        return np.clip(np.rint(acc / taps), 0, 255).astype(np.uint8)


_PRECOMPUTED: dict[str, dict[str, Any]] = {}


def _precompute(camera: CameraModel) -> dict[str, Any]:
    """Per-camera arrays (rays, pixel footprints, packing, tile cones); computed once per calibration."""
    key = f"{calibration_hash(camera)}:{camera.width}x{camera.height}"
    if key in _PRECOMPUTED:
        return _PRECOMPUTED[key]
    H, W = camera.height, camera.width
    mask = camera.valid_mask()
    vv, uu = np.nonzero(mask)
    n = vv.size
    if n == 0:
        raise ValueError(f"camera {camera.name!r} has no valid pixels")
    T = _TILE
    order = np.lexsort((uu, vv, uu // T, vv // T))  # tile by tile, row-major inside a tile
    vv, uu = vv[order], uu[order]
    flat = vv.astype(np.int64) * W + uu
    rows = -(-n // _COLS)
    pad = rows * _COLS - n
    flat_pad = np.concatenate([flat, np.full(pad, flat[-1])])
    v_pad, u_pad = np.divmod(flat_pad, W)
    px = np.stack([u_pad, v_pad], axis=1).astype(np.float64)
    rays, _ = camera.unproject(px)
    # angular size of a pixel: largest singular value of d(ray)/d(pixel) (forward differences)
    ru, _ = camera.unproject(px + np.array([1.0, 0.0]))
    rd, _ = camera.unproject(px + np.array([0.0, 1.0]))
    ju, jv = ru - rays, rd - rays
    a, b, c = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
    lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    alpha = np.sqrt(lam)
    index = np.full(H * W, -1, np.int64)
    index[flat] = np.arange(n)
    ux = np.where(index >= 0, index % _COLS, -1).astype(np.int16)
    uy = np.where(index >= 0, index // _COLS, -1).astype(np.int16)
    theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    # tiles: contiguous runs of the packed order, with a cone (axis, half-angle) holding their rays
    tid = (vv // T) * (-(-W // T)) + uu // T
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    lens = np.diff(np.r_[starts, n])
    axis = np.add.reduceat(rays[:n], starts, axis=0)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    cosd = (rays[:n] * np.repeat(axis, lens, axis=0)).sum(1)
    half = np.arccos(np.clip(np.minimum.reduceat(cosd, starts), -1.0, 1.0)) + 1e-4
    # chart p = (x/z, y/z) (|z| kept >= 1e-6: a direction change of at most 1e-6 rad)
    z = np.where(np.abs(rays[:, 2]) < 1e-6, np.where(rays[:, 2] < 0, -1e-6, 1e-6), rays[:, 2])
    chunk_theta = theta.reshape(rows, _COLS)
    n_chunks = -(-rows // _CHUNK_ROWS)
    chunk_theta_max = np.array([chunk_theta[i * _CHUNK_ROWS:(i + 1) * _CHUNK_ROWS].max() for i in range(n_chunks)])
    pre: dict[str, Any] = {
        "mask": mask, "n": n, "rows": rows, "flat": flat_pad,
        "px": (rays[:, 0] / z).astype(np.float32).reshape(rows, _COLS),
        "py": (rays[:, 1] / z).astype(np.float32).reshape(rows, _COLS),
        "z": z.astype(np.float32).reshape(rows, _COLS),
        "beta": (alpha / (z * z)).astype(np.float32).reshape(rows, _COLS),
        "chunk_theta_max": chunk_theta_max,
        "rays_t": np.ascontiguousarray(rays.T, np.float32), "alpha32": alpha.astype(np.float32),
        "unpack": np.ascontiguousarray(np.stack([ux, uy], axis=1).reshape(H, W, 2)),
        "theta": theta, "theta_max": float(theta[:n].max()),
        "tile_start": starts.astype(np.int64), "tile_len": lens.astype(np.int64),
        "tile_axis": axis, "tile_sin": np.sin(np.minimum(half, 0.5 * math.pi)),
    }
    if len(_PRECOMPUTED) > 4:
        _PRECOMPUTED.pop(next(iter(_PRECOMPUTED)))
    _PRECOMPUTED[key] = pre
    return pre


def _object_frame(o: Box | Patch, pos: F64) -> tuple[F64, F64, F64, F64]:
    """World-to-object rotation, camera position in object axes, and the object's volume (lo, hi)."""
    yaw = math.radians(o.yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    o_l = rot @ (pos - np.array([o.north, o.east, 0.0]))
    sunken = isinstance(o, Patch) and o.height_m < 0
    lo = np.array([-o.length_m / 2, -o.width_m / 2, 0.0 if sunken else -abs(o.height_m)])
    hi = np.array([o.length_m / 2, o.width_m / 2, abs(o.height_m) if sunken else 0.0])
    return rot, o_l, lo, hi


def atlas_gain(mean: float) -> float:
    """Scale that brings a box texture of this mean grey to a mid-grey paint (about 140)."""
    return 140.0 / max(mean, 1.0)
