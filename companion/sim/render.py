"""Renderer: the 8-bit monochrome image the downward camera sees, for a pose in a `World`.

Per camera, once (cached per calibration): every lens pixel's unit ray and angular size. The pixels
are packed tile by tile (16×16 tiles that touch the lens circle; the rest of the square is skipped),
so that neighbouring packed pixels look at neighbouring ground (cache-friendly texture reads) and each
tile has a small cone holding its rays. Rays are kept in the chart p = (x/z, y/z) of the camera frame:
any linear form of a ray divided by z is then affine in p (one `cv2.addWeighted`), and ratios of two
forms, which is all a plane intersection needs, do not depend on that per-pixel scale.

Per frame, chunk by chunk (20 packed rows, whose temporaries stay in the CPU cache), with OpenCV
array operations in float32: every ray is intersected with the ground plane, each layer's texture
coordinate is wrapped into the layer's period, the pyramid level comes from the float exponent of
the pixel's ground footprint (no logarithm; its scale 2^-L is applied exactly by subtracting L from
the exponent bits of the coordinate), and one `cv2.remap` per layer samples its mip atlas bilinearly
(rays that miss the ground are sent by their level to a block of sky in the same atlas).
Boxes are ray-cast face by face, and patches slab by slab, only in the tiles whose ray cone can meet
them. Sensor effects (vignetting, exposure and gain, Gaussian plus shot noise, motion blur from body
rates) are seeded: the same seed and the same sequence of calls give the same images.

Pose: `position_ned` is the camera centre in NED (height h above flat ground is down = −h); roll,
pitch, yaw are the body's ZYX Euler angles in radians; the camera is mounted per R_BODY_CAM.
Pixel convention as in companion/vision/camera.py (integers are pixel centres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.geometry import R_BODY_CAM, r_world_cam
from companion.sim.world import World
from companion.sim.worldspec import Box, Patch
from companion.vision.camera import CameraModel, calibration_hash

if TYPE_CHECKING:
    from companion.sim.scene import FieldFrame, FieldScene

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

_COLS = 1024  #: width of the packed per-pixel arrays
_TILE = 16  #: lens pixels are packed tile by tile (tiles of _TILE × _TILE pixels)
_CHUNK_ROWS = 20  #: at most this many packed rows per pipeline chunk (~20 k pixels, its temporaries stay in the L2 cache; of 12-48 measured, 20-29 are fastest)
_EB_OFFSET = 100  #: offset of the footprint's exponent byte (positive footprints: e + 100 >= 157)
_EB_SKY_MAX = 256 - _EB_OFFSET  #: ... and negative ones (rays that miss the ground) at most this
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
                 seed: int = 0, lod_bias: float = 0.0, scene: FieldScene | None = None) -> None:
        self.camera = camera
        self.world = world
        self.scene = scene  #: field effects (companion.sim.scene), advanced once a frame; None: the ideal world
        self.last_frame: FieldFrame | None = None  #: what the scene gave the last frame (exposure, gain, ...)
        self.effects = effects if effects is not None else SensorEffects()
        self.seed = int(seed)
        self.lod_bias = float(lod_bias)
        if not -8.0 <= self.lod_bias <= 8.0:  # also keeps every footprint's float exponent in range
            raise ValueError(f"lod_bias must be within ±8 levels, got {lod_bias}")
        self._frame = 0
        pre = _precompute(camera)
        self._pre = pre
        self.mask: NDArray[np.bool_] = pre["mask"]
        self._rows = pre["rows"]
        n_chunks = -(-self._rows // _CHUNK_ROWS)
        self._chunk_rows = -(-self._rows // n_chunks)  # chunks of equal size (no sliver of a last chunk)
        self._vig: U8 | None = None
        self._vig_strength = -1.0
        # seeded noise bank (standard normal, 1/16 grey level units), read at a random offset per frame;
        # kept as its positive and negative parts so that adding it is two saturating 8-bit operations
        rng = np.random.default_rng([self.seed, 0x5EED])
        bank = np.clip(np.rint(rng.standard_normal(self._rows * _COLS + _BANK_PAD) * 16.0), -255, 255)
        self._bank = (np.maximum(bank, 0).astype(np.uint8), np.maximum(-bank, 0).astype(np.uint8))

    # ------------------------------------------------------------------------------ public
    def render(self, position_ned: ArrayLike, roll: float, pitch: float, yaw: float,
               body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0), exposure: float = 1.0,
               t: float = 0.0) -> U8:
        """Image at a camera pose; `body_rates` (rad/s, FRD) blur it, `exposure` scales brightness,
        `t` (s) drives the slow illumination drift."""
        pos = np.asarray(position_ned, np.float64).reshape(3)
        if not np.all(np.isfinite(pos)) or not all(math.isfinite(v) for v in (roll, pitch, yaw, exposure, t)):
            raise ValueError("pose, exposure and t must be finite")
        w = self.world
        h = -pos[2]
        if w.gradient != (0.0, 0.0):
            h -= w.plane_height(float(pos[0]), float(pos[1]))  # height above the ground plane, vertically
        if h <= 0.01:
            raise ValueError(f"camera must be above the ground (down = {pos[2]:.3f} m, {h:.3f} m above the plane)")
        rng = np.random.default_rng([self.seed, 1, self._frame])
        self._frame += 1
        R = r_world_cam(roll, pitch, yaw)
        fr = self.scene.prepare(w, t, pos, yaw) if self.scene is not None else None
        self.last_frame = fr
        packed = self._ground(R, pos, h, fr)
        self._draw_objects(packed, R, pos, fr)
        e = self.effects
        blur_s = e.motion_blur_exposure_s
        if fr is not None and fr.exposure_s is not None and blur_s > 0:
            blur_s = fr.exposure_s  # the auto-exposure's exposure time is what smears the image
        if blur_s > 0 and any(r != 0 for r in body_rates):
            flow = self._blur_flow(body_rates, blur_s)
            if flow is not None:
                cv2.bitwise_and(packed, self._pre["valid"], dst=packed)  # blur black, not ground, in at the rim
                packed = self._motion_blur(self._unpack(packed), flow)
        self._effects(packed, exposure, t, rng, 1.0 if fr is None else fr.gain)
        if self.scene is not None:
            self.scene.observe(self._mean_grey(packed), t)
        return self._unpack(packed)

    def _mean_grey(self, packed: U8) -> float:
        """Mean grey of the lens pixels (every 4th packed row): what an auto-exposure meters."""
        valid = self._pre["valid"]
        return float(cv2.mean(packed[::4], valid[::4])[0])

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
        """This renderer's work buffers and, per chunk, the views the pipeline works on."""
        if not hasattr(self, "_buf"):
            step = self._chunk_rows
            c = (step, _COLS)
            buf: dict[str, Any] = {k: np.empty(c, np.float32) for k in ("wz", "qx", "qy", "fl")}
            buf.update({k: np.empty(c, np.uint8) for k in ("eb", "site", "det")})
            buf["ls"] = np.empty(c, np.int32)
            buf["sig"] = np.empty(c, np.uint8)
            buf["part"] = np.empty(c, np.uint8)
            buf["skym"] = np.empty(c, np.uint8)
            buf.update({k: np.empty(c, np.float32) for k in ("irr", "skyv", "dxb", "dyb")})
            buf["out"] = np.empty((self._rows, _COLS), np.uint8)
            pre = self._pre
            chunks = []  # per chunk: views of the per-camera planes, the output and the work buffers
            for r0 in range(0, self._rows, step):
                r1 = min(r0 + step, self._rows)
                m = r1 - r0
                v = {k: buf[k][:m] for k in ("wz", "fl", "eb", "ls", "qx", "qy", "site", "det")}
                chunks.append((pre["px"][r0:r1], pre["py"][r0:r1], pre["beta"][r0:r1], buf["out"][r0:r1],
                               v["wz"], v["wz"].view(np.int32), v["fl"], v["fl"].view(np.int32), v["eb"], v["ls"],
                               v["qx"], v["qx"].view(np.int32), v["qy"], v["qy"].view(np.int32), v["site"], v["det"]))
            buf["chunks"] = chunks
            buf["field_chunks"] = [(*ch, *(buf[k][:ch[0].shape[0]] for k in ("irr", "skym", "skyv", "dxb", "dyb")))
                                   for ch in chunks]
            self._buf = buf
        return self._buf

    def _layer_maps(self, R: F64, pos: F64, h: float) -> tuple[tuple[Any, ...], tuple[Any, ...], F64]:
        """Per layer: atlas, level-scale table and, per axis, how its period coordinate q is made and
        then (period P, c1) of the atlas coordinate X = 2^-L · (P·frac(q) + c1) (see MipAtlas); and the
        row r_m that gives a ray's descent towards the ground plane (R's third row on flat ground).

        Site: q = (a · ray) / (r_m · ray), given as the row a. Detail: its axes are the site's, so its q
        is affine in the site's, q_d = s·q + o, given as (s, o) (one operation instead of two); a rotated
        detail (a laid pattern's courses) mixes both site axes, given as ((s_x, s_y), o) per axis.

        On a slope the ground is the plane m·X = 0 with m = (g_n, g_e, 1) (NED): a ray meets it at
        t = h'/(m·d), h' the camera's vertical height above the plane, so replacing R's third row by
        m·R and h by h' is all the ground pass needs."""
        w = self.world
        r_n, r_e, r_z = R[0], R[1], R[2]  # rows: world components of a camera ray
        if w.gradient != (0.0, 0.0):
            r_z = w.gradient[0] * r_n + w.gradient[1] * r_e + r_z
        pn, pe = float(pos[0]), float(pos[1])
        frac = []
        for atlas, g, origin in ((w.site, w.site_gsd, w.site_origin), (w.detail, w.detail_gsd, w.detail_origin)):
            # the camera's own period fraction, wrapped in float64 (keeps float32 precision far from 0)
            ee, nn = pe, pn
            if atlas is w.detail and w.detail_yaw:
                cy, sy_ = math.cos(w.detail_yaw), math.sin(w.detail_yaw)
                ee, nn = cy * pe - sy_ * pn, sy_ * pe + cy * pn
            fx = (ee / g + origin[0]) / atlas.px
            fy = (-nn / g + origin[1]) / atlas.py
            frac.append((fx - math.floor(fx), fy - math.floor(fy)))
        (sx, sy), (dx, dy) = frac
        s_at, d_at = w.site, w.detail
        g = w.site_gsd
        site_axes = ((sx * r_z + (h / (g * s_at.px)) * r_e, float(s_at.px), s_at.cx1),
                     (sy * r_z - (h / (g * s_at.py)) * r_n, float(s_at.py), s_at.cy1))
        kx = (g * s_at.px) / (w.detail_gsd * d_at.px)
        ky = (g * s_at.py) / (w.detail_gsd * d_at.py)
        det_axes: tuple[Any, ...]
        if not w.detail_yaw:
            det_axes = (((kx, dx - kx * sx), float(d_at.px), d_at.cx1),
                        ((ky, dy - ky * sy), float(d_at.py), d_at.cy1))
        else:  # see World.ground_fractions: the texture's axes are the world's turned by detail_yaw
            c, sn = math.cos(w.detail_yaw), math.sin(w.detail_yaw)
            a00, a01 = c * kx, sn * (g * s_at.py) / (w.detail_gsd * d_at.px)
            a10, a11 = -sn * (g * s_at.px) / (w.detail_gsd * d_at.py), c * ky
            det_axes = ((((a00, a01), dx - a00 * sx - a01 * sy), float(d_at.px), d_at.cx1),
                        (((a10, a11), dy - a10 * sx - a11 * sy), float(d_at.py), d_at.cy1))
        return ((s_at, s_at.scale_lut(0, _EB_OFFSET, _EB_SKY_MAX), site_axes),
                (d_at, d_at.scale_lut(w.detail_shift, _EB_OFFSET, _EB_SKY_MAX), det_axes), r_z)

    def _field_maps(self, fr: FieldFrame, sx: float, sy: float) -> dict[str, Any]:
        """Per frame, what the ground pass needs of the field scene: the light map and its affine in
        the site's period coordinates, the sky's value, and the downwash displacement in the detail
        layer's period units (or None)."""
        w = self.world
        lm = fr.light
        g = w.site_gsd
        ls = lm.scale * g
        lx, ly = ls * w.site.px, ls * w.site.py  # light-map texels per unit of site period coordinate
        half = lm.n / 2.0
        out: dict[str, Any] = {"map": lm.map, "far": float(lm.far), "lx": (lx, half - lx * sx),
                               "ly": (ly, half - ly * sy), "sky": fr.sky, "disp": None}
        if fr.displacement is not None:
            de, dn = fr.displacement
            c, sn = math.cos(w.detail_yaw), math.sin(w.detail_yaw)
            kx = 1.0 / (w.detail_gsd * w.detail.px)
            ky = 1.0 / (w.detail_gsd * w.detail.py)
            b = self._buffers()
            if "dmx" not in b or b["dmx"].shape != de.shape:
                b["dmx"], b["dmy"] = np.empty_like(de), np.empty_like(de)
            cv2.addWeighted(de, c * kx, dn, -sn * kx, 0.0, dst=b["dmx"])
            cv2.addWeighted(de, -sn * ky, dn, -c * ky, 0.0, dst=b["dmy"])
            out["disp"] = (b["dmx"], b["dmy"])
            out["roi"] = tuple(float(v) for v in fr.displacement_roi) if fr.displacement_roi is not None else None
        return out

    def _ground(self, R: F64, pos: F64, h: float, fr: FieldFrame | None = None) -> U8:
        """Ground (site × detail) grey values of the packed lens pixels, sky where rays miss the ground.

        Rays are used in the chart p = (x/z, y/z) of the camera frame (any linear form of a ray divided
        by z is affine in p, so every per-pixel linear form is one `cv2.addWeighted`); ratios of two
        forms, which is all the ground intersection needs, do not depend on that scaling.

        The footprint carries the sign of the ray's downward component d_z: k·alpha/(z·|z|)/(w·|w|) with
        w = d_z/z. Its float bits, read as an int32 and scaled by 2^-23 with the offset _EB_OFFSET − 0.5,
        give in one saturating conversion the exponent e + _EB_OFFSET for a positive footprint (e is at
        least 57 for any real one) and at most 156 for a negative one (the int32 of a negative float
        is its magnitude's bits − 2^31). The level table sends the negative ones to MipAtlas.LIMIT_LEVEL:
        subtracting that from the exponent of the atlas coordinate lands on the atlas' limit point,
        filled with the sky (site) and with the neutral 128 (detail), so the sky costs no extra pass.

        With a field frame, after the site lookup the site's period coordinates (affine in ground
        metres) also give the light map's coordinates: one more lookup per pixel brings irradiance ×
        exposure (the sky, known by its footprint's sign, gets the exposure alone), and, on vegetation,
        two more the downwash displacement that is added to the detail layer's coordinates. Without one
        the pipeline is exactly the ideal world's."""
        b = self._buffers()
        (site_at, site_lut, ((ax, Px, cx), (ay, Py, cy))), (det_at, det_lut, det_axes), r_m = \
            self._layer_maps(R, pos, h)
        ((sdx, odx), Pdx, cdx), ((sdy, ody), Pdy, cdy) = det_axes
        rotated = isinstance(sdx, tuple)
        site_atlas, det_atlas = site_at.atlas, det_at.atlas
        c0, c1, c2 = (float(v) for v in r_m)
        k = h / self.world.site_gsd * 2.0**self.lod_bias
        # the loop runs ~47 times a frame with 28 array operations each: positional arguments and local
        # names keep the interpreter's share small (the arrays are 20 k pixels, a few microseconds each)
        aw, mul, div, lut, remap, csa = cv2.addWeighted, cv2.multiply, cv2.divide, cv2.LUT, cv2.remap, cv2.convertScaleAbs
        floor, sub, absolute = np.floor, np.subtract, np.abs
        linear, replicate, eb_scale, eb_beta = cv2.INTER_LINEAR, cv2.BORDER_REPLICATE, 2.0**-23, _EB_OFFSET - 0.5
        if fr is None and not rotated:
            for px, py, beta, oc, wz, wzi, fl, fli, eb, ls, qx, qxi, qy, qyi, site, det in b["chunks"]:
                aw(px, c0, py, c1, c2, wz)  # d_z / z
                # signed footprint in site texels, k·alpha / (z·|z|) / (wz·|wz|); its exponent byte, as above
                absolute(wz, fl)
                mul(wz, fl, fl)
                div(beta, fl, fl, k)
                csa(fli, eb, eb_scale, eb_beta)
                lut(eb, site_lut, ls)  # L << 23 per pixel
                # site: period coordinates q = (a · p) / w, then X = 2^-L · (P·frac(q) + c1) (see _wrap);
                # four float buffers in all (X in wz, Y in fl once they are free): more of a chunk stays cached
                aw(px, ax[0], py, ax[1], ax[2], qx)
                div(qx, wz, qx)
                aw(px, ay[0], py, ay[1], ay[2], qy)
                div(qy, wz, qy)
                floor(qx, fl)
                aw(qx, Px, fl, -Px, cx, wz)
                sub(wzi, ls, wzi)
                floor(qy, fl)
                aw(qy, Py, fl, -Py, cy, fl)
                sub(fli, ls, fli)
                remap(site_atlas, wz, fl, linear, site, replicate)
                # detail: its period coordinates are affine in the site's (X in qx, Y in qy)
                lut(eb, det_lut, ls)
                aw(qx, sdx, qx, 0.0, odx, qx)
                floor(qx, wz)
                aw(qx, Pdx, wz, -Pdx, cdx, qx)
                sub(qxi, ls, qxi)
                aw(qy, sdy, qy, 0.0, ody, qy)
                floor(qy, wz)
                aw(qy, Pdy, wz, -Pdy, cdy, qy)
                sub(qyi, ls, qyi)
                remap(det_atlas, qx, qy, linear, det, replicate)
                mul(site, det, oc, 1.0 / 128.0)
            out: U8 = b["out"]
            return out
        # the same pipeline with the field's light and downwash, and/or a rotated detail layer
        fm = self._field_maps(fr, *self._site_frac(pos)) if fr is not None else None
        light = fm is not None
        if fm is not None:
            lmap, far, (lx, lxo), (ly, lyo) = fm["map"], fm["far"], fm["lx"], fm["ly"]
            disp = fm["disp"]
            if disp is not None:
                rx0, ry0, rx1, ry1 = fm["roi"]
            b["skyv"].fill(fm["sky"])
        else:
            disp = None
        constant, u8, cmp, le, sky_max = cv2.BORDER_CONSTANT, cv2.CV_8U, cv2.compare, cv2.CMP_LE, float(_EB_SKY_MAX)
        copy_to, add, minmax = cv2.copyTo, cv2.add, cv2.minMaxLoc
        for px, py, beta, oc, wz, wzi, fl, fli, eb, ls, qx, qxi, qy, qyi, site, det, irr, skym, skyv, dxb, dyb \
                in b["field_chunks"]:
            aw(px, c0, py, c1, c2, wz)
            absolute(wz, fl)
            mul(wz, fl, fl)
            div(beta, fl, fl, k)
            csa(fli, eb, eb_scale, eb_beta)
            lut(eb, site_lut, ls)
            aw(px, ax[0], py, ax[1], ax[2], qx)
            div(qx, wz, qx)
            aw(px, ay[0], py, ay[1], ay[2], qy)
            div(qy, wz, qy)
            floor(qx, fl)
            aw(qx, Px, fl, -Px, cx, wz)
            sub(wzi, ls, wzi)
            floor(qy, fl)
            aw(qy, Py, fl, -Py, cy, fl)
            sub(fli, ls, fli)
            remap(site_atlas, wz, fl, linear, site, replicate)
            if light:
                # light-map coordinates are affine in the site's period coordinates (X in wz, Y in fl)
                aw(qx, lx, qx, 0.0, lxo, wz)
                aw(qy, ly, qy, 0.0, lyo, fl)
                remap(lmap, wz, fl, linear, irr, constant, far)
                cmp(eb, sky_max, le, skym)  # type: ignore[call-overload]  # the sky (exponent byte <= _EB_SKY_MAX): exposure alone
                copy_to(skyv, skym, irr)
                mul(site, irr, site, 1.0, u8)
                moved = False
                if disp is not None:  # only chunks that can see the displaced region pay for it
                    xlo, xhi, _, _ = minmax(wz)
                    ylo, yhi, _, _ = minmax(fl)
                    moved = xhi >= rx0 and xlo <= rx1 and yhi >= ry0 and ylo <= ry1
                    if moved:
                        remap(disp[0], wz, fl, linear, dxb, constant, 0.0)
                        remap(disp[1], wz, fl, linear, dyb, constant, 0.0)
            else:
                moved = False
            lut(eb, det_lut, ls)
            if rotated:
                aw(qx, sdx[0], qy, sdx[1], odx, wz)
                aw(qx, sdy[0], qy, sdy[1], ody, fl)
                if moved:
                    add(wz, dxb, wz)
                    add(fl, dyb, fl)
                floor(wz, qx)
                aw(wz, Pdx, qx, -Pdx, cdx, wz)
                sub(wzi, ls, wzi)
                floor(fl, qy)
                aw(fl, Pdy, qy, -Pdy, cdy, fl)
                sub(fli, ls, fli)
                remap(det_atlas, wz, fl, linear, det, replicate)
            else:
                if moved:
                    aw(qx, sdx, dxb, 1.0, odx, qx)
                    aw(qy, sdy, dyb, 1.0, ody, qy)
                else:
                    aw(qx, sdx, qx, 0.0, odx, qx)
                    aw(qy, sdy, qy, 0.0, ody, qy)
                floor(qx, wz)
                aw(qx, Pdx, wz, -Pdx, cdx, qx)
                sub(qxi, ls, qxi)
                floor(qy, wz)
                aw(qy, Pdy, wz, -Pdy, cdy, qy)
                sub(qyi, ls, qyi)
                remap(det_atlas, qx, qy, linear, det, replicate)
            mul(site, det, oc, 1.0 / 128.0)
        res: U8 = b["out"]
        return res

    def _site_frac(self, pos: F64) -> tuple[float, float]:
        """The camera's own period fraction of the site layer (as in `_layer_maps`)."""
        w = self.world
        fx = (float(pos[1]) / w.site_gsd + w.site_origin[0]) / w.site.px
        fy = (-float(pos[0]) / w.site_gsd + w.site_origin[1]) / w.site.py
        return fx - math.floor(fx), fy - math.floor(fy)

    def _unpack(self, packed: U8) -> U8:
        """The camera image from the packed tiles (pixels of no tile are black)."""
        H, W = self.camera.height, self.camera.width
        T = _TILE
        img = np.zeros((H, W), np.uint8)
        flat = packed.reshape(-1)
        for ty, tx0, tx1, p0 in self._pre["tile_rows"]:
            nt = tx1 - tx0 + 1
            blocks = flat[p0:p0 + nt * T * T].reshape(nt, T, T).transpose(1, 0, 2)  # (row, tile, column)
            v0, u0 = ty * T, tx0 * T
            hh = min(T, H - v0)
            full = min(nt, (W - u0) // T)  # tiles inside the image
            img[v0:v0 + hh, u0:u0 + full * T].reshape(hh, full, T)[...] = blocks[:hh, :full]
            if full < nt:  # the last tile crosses the right border
                ww = W - (u0 + full * T)
                img[v0:v0 + hh, u0 + full * T:W] = blocks[:hh, full, :ww]
        return img

    # ------------------------------------------------------------------------------ objects
    def _candidates(self, o: Box | Patch, R: F64, pos: F64) -> I64:
        """Tiles whose ray cone can meet the object's volume (see `_cones_meet`). Blocks of 4×4 tiles
        are tested first, then the tiles of the blocks that pass."""
        pre = self._pre
        rot, o_l, lo, hi = _object_frame(self.world, o, pos)
        M = rot @ R
        blocks = np.flatnonzero(_cones_meet(pre["block_axis"], pre["block_sin"], M, o_l, lo, hi))
        if blocks.size == 0:
            return np.zeros(0, np.int64)
        starts, lens = pre["block_start"][blocks], pre["block_len"][blocks]
        offs = np.cumsum(lens) - lens
        cand = pre["block_tiles"][np.arange(int(lens.sum())) + np.repeat(starts - offs, lens)]
        sel: I64 = cand[_cones_meet(pre["tile_axis"][cand], pre["tile_sin"][cand], M, o_l, lo, hi)]
        return sel

    def _draw_objects(self, packed: U8, R: F64, pos: F64, fr: FieldFrame | None = None) -> None:
        """Paint boxes and patches over the ground, farthest first (lit by the field frame's sun,
        irradiance and exposure at each object's foot, if there is one)."""
        w = self.world
        objs: list[Box | Patch] = [*w.patches.values(), *w.boxes.values()]
        if not objs:
            return
        objs.sort(key=lambda o: -math.hypot(o.north - pos[0], o.east - pos[1]))  # far first
        flat = packed.reshape(-1)
        tt = _TILE * _TILE
        for o in objs:
            if fr is not None:  # in the field's clutter, skip what spans under ~2 pixels (a stone far off)
                size = math.sqrt(o.length_m**2 + o.width_m**2 + o.height_m**2)
                if size < 0.006 * math.dist((o.north, o.east, 0.0), (pos[0], pos[1], pos[2])):
                    continue
            tiles = self._candidates(o, R, pos)
            if tiles.size == 0:
                continue
            if isinstance(o, Box):
                self._cast_box(o, pos, R, tiles, packed, fr)
                continue
            idx = (tiles[:, None] * tt + np.arange(tt)).ravel()
            hit, vals = self._cast_patch(o, pos, R, idx, fr)
            if hit.size:
                flat[idx[hit]] = vals

    def _cast_box(self, o: Box, pos: F64, R: F64, tiles: I64, packed: U8, fr: FieldFrame | None = None) -> None:
        """Ray-cast a box in the candidate tiles and paint the pixels that see it (in place).

        Per face that faces the camera (at most three; they never overlap in the image), only in the
        candidate tiles whose cone can meet that face, the ray's coordinates on the face plane are
        ratios D_j / D_a of the ray's object-axis components, each of them affine in the chart
        p = (x/z, y/z) (one `cv2.addWeighted`); a pixel sees the face if both lie on the face and the
        hit is in front of the camera. The face texture is sampled like the ground (level from the float
        exponent of the footprint, one `cv2.remap`)."""
        pre, w = self._pre, self.world
        tt = _TILE * _TILE
        rot, o_l, lo, hi = _object_frame(w, o, pos)
        M = rot @ R  # camera ray -> object-axis direction
        atlas = w.box_texture(o)
        gsd = o.gsd_m_per_px
        lut = atlas.scale_lut(0)
        normals = np.zeros((6, 3))
        for a in range(3):
            normals[2 * a, a], normals[2 * a + 1, a] = -1.0, 1.0
        shades = w.light.shade(normals @ rot) if fr is None else fr.face_scales(normals @ rot, o.north, o.east)
        gain = o.brightness * atlas_gain(atlas.mean)
        axes, sins = pre["tile_axis"][tiles], pre["tile_sin"][tiles]
        shared: tuple[Any, ...] | None = None
        if tiles.size <= 32:
            g = tuple(pre[k].reshape(-1, tt)[tiles] for k in ("px", "py", "z", "alpha"))
            D0 = [np.asarray(cv2.addWeighted(g[0], float(M[j, 0]), g[1], float(M[j, 1]), float(M[j, 2])), np.float32)
                  for j in range(3)]
            shared = (*g, D0)
        for a in range(3):
            for side, bnd in ((0, lo[a]), (1, hi[a])):
                sgn = 1.0 if side else -1.0  # outward normal sgn·e_a
                if sgn * (o_l[a] - bnd) <= 0:
                    continue  # the camera is behind this face's plane: not seen
                if shared is None:
                    f_lo, f_hi = lo.copy(), hi.copy()
                    f_lo[a] = f_hi[a] = bnd
                    ft = tiles[_cones_meet(axes, sins, M, o_l, f_lo, f_hi)]
                    if ft.size == 0:
                        continue
                    px, py, z, alpha = (pre[k].reshape(-1, tt)[ft] for k in ("px", "py", "z", "alpha"))
                    D = {}
                    for j in range(3):
                        D[j] = np.empty_like(px)
                        cv2.addWeighted(px, float(M[j, 0]), py, float(M[j, 1]), float(M[j, 2]), D[j])
                else:  # a small box: every face on all its few tiles, the ray components made once
                    ft = tiles
                    px, py, z, alpha, D0 = shared
                    D = {j: D0[j].copy() for j in range(3)}
                inv, zd = np.empty_like(px), np.empty_like(px)
                cv2.divide(float(bnd - o_l[a]), D[a], inv)  # (b − o_a) / D_a = distance · z
                cv2.multiply(D[a], z, zd)  # direction along the normal axis (signed cos of incidence)
                ok = np.asarray(cv2.compare(zd, np.zeros_like(zd), cv2.CMP_LT if sgn > 0 else cv2.CMP_GT))  # in front
                for j in range(3):
                    if j != a:
                        cv2.multiply(D[j], inv, D[j])  # face coordinate − camera coordinate
                        cv2.bitwise_and(ok, cv2.inRange(D[j], float(lo[j] - o_l[j]), float(hi[j] - o_l[j])), ok)
                if not cv2.countNonZero(ok):
                    continue
                # footprint / gsd = distance · alpha / max(cos, 0.05) / gsd, distance = inv / z
                fp = np.empty_like(px)
                np.abs(zd, zd)
                cv2.max(zd, 0.05, zd)
                cv2.divide(inv, z, fp)
                cv2.multiply(fp, alpha, fp, 2.0**self.lod_bias / gsd)
                cv2.divide(fp, zd, fp)
                ls = np.asarray(cv2.LUT(cv2.convertScaleAbs(fp.view(np.int32), alpha=2.0**-23, beta=-0.5), lut),
                                np.int32)
                # face coordinates in metres: top (along, across), sides (along or across, height)
                ju, jv = (0, 1) if a == 2 else ((1, 2) if a == 0 else (0, 2))
                X, Y = np.empty_like(px), np.empty_like(px)
                for j, extra, period, c1, out in ((ju, 0.0, atlas.px, atlas.cx1, X),
                                                  (jv, 0.0 if a == 2 else 7.3 * a, atlas.py, atlas.cy1, Y)):
                    scale = 1.0 / (gsd * period)
                    cv2.addWeighted(D[j], scale, D[j], 0.0, (o_l[j] + extra) * scale, fp)
                    _wrap(fp, float(period), c1, zd, out, out.view(np.int32), ls)
                base = cv2.remap(atlas.atlas, X, Y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                vals = cv2.convertScaleAbs(base, alpha=gain * float(shades[2 * a + side]))
                cur = packed.reshape(-1, tt)[ft]
                cv2.copyTo(vals, ok, cur)
                packed.reshape(-1, tt)[ft] = cur

    def _cast_patch(self, o: Patch, pos: F64, R: F64, idx: I64, fr: FieldFrame | None = None) -> tuple[I64, U8]:
        """Ray-cast a raised or sunken ground patch (float32 slabs) at packed pixels `idx`; returns the
        hit subset (indices into idx) and their grey values (ground texture on top, floor and walls)."""
        w = self.world
        rot, o_l64, lo64, hi64 = _object_frame(w, o, pos)
        d_l = (rot @ R).astype(np.float32) @ np.take(self._pre["rays_t"], idx, axis=1)  # (3, N), object axes
        o_l, lo, hi = o_l64.astype(np.float32), lo64.astype(np.float32), hi64.astype(np.float32)
        sunken = o.height_m < 0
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
        face = axis * 2 + (d_ax > 0)  # normal -sign(d)·e_axis (outward when raised, inward for a pit)
        fp = t_hit * self._pre["alpha32"][idx[sel]] / np.maximum(np.abs(d_ax), np.float32(0.05))
        normals = np.zeros((6, 3))
        for k in range(3):
            normals[2 * k, k], normals[2 * k + 1, k] = 1.0, -1.0
        # per face, back in world axes
        shade = (w.light.shade(normals @ rot) if fr is None else fr.face_scales(normals @ rot, o.north, o.east))[face]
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

    def _effects(self, packed: U8, exposure: float, t: float, rng: np.random.Generator, analog: float = 1.0) -> None:
        """Gain, vignetting and noise, in place on the packed lens pixels; then black outside the lens.
        `analog` is an extra analog gain (the auto-exposure's): it scales signal and noise alike."""
        e = self.effects
        gain = exposure * e.gain * analog
        if e.exposure_jitter > 0:
            gain *= max(0.0, 1.0 + e.exposure_jitter * float(rng.standard_normal()))
        if e.illumination_drift > 0:
            phase = (self.seed % 1000) * 0.618
            gain *= 1.0 + e.illumination_drift * math.sin(2 * math.pi * t / e.illumination_period_s + phase)
        noisy = e.noise_sigma > 0 or e.shot_noise > 0
        if noisy:
            # per-pixel sigma (in 1/8 grey levels) from the signal, times the noise bank at a random offset
            sig_lut = self._sigma_lut(e if analog == 1.0 else replace(e, gain=e.gain * analog))
            o = int(rng.integers(0, _BANK_PAD + 1))
            pos, neg = (bk[o:o + self._rows * _COLS].reshape(self._rows, _COLS) for bk in self._bank)
            if rng.random() < 0.5:
                pos, neg = neg, pos
        vig = self._vignette(e.vignetting) if e.vignetting > 0 else None
        valid = self._pre["valid"]
        b = self._buffers()
        step = self._chunk_rows
        for r0 in range(0, self._rows, step):  # in chunks: the temporaries stay in the cache
            r1 = min(r0 + step, self._rows)
            pc = packed[r0:r1]
            if vig is not None:
                cv2.multiply(pc, vig[r0:r1], dst=pc, scale=gain / 255.0)
            elif gain != 1.0:
                cv2.convertScaleAbs(pc, dst=pc, alpha=gain)
            if noisy:
                sig, part = b["sig"][:r1 - r0], b["part"][:r1 - r0]
                cv2.LUT(pc, sig_lut, dst=sig)
                cv2.multiply(pos[r0:r1], sig, dst=part, scale=1.0 / 128.0)
                cv2.multiply(neg[r0:r1], sig, dst=sig, scale=1.0 / 128.0)
                cv2.add(pc, part, dst=pc)  # a pixel gets either a positive or a negative part
                cv2.subtract(pc, sig, dst=pc)
            cv2.bitwise_and(pc, valid[r0:r1], dst=pc)

    def _sigma_lut(self, e: SensorEffects) -> U8:
        """Noise sigma per grey level, in 1/8 grey levels (for `cv2.LUT`)."""
        key = (e.gain, e.noise_sigma, e.shot_noise)
        if getattr(self, "_sig_key", None) != key:
            levels = np.arange(256, dtype=np.float64)
            sig = np.sqrt((e.gain * e.noise_sigma) ** 2 + e.gain * e.shot_noise * levels) * 8.0
            self._sig = np.clip(np.rint(sig), 0, 255).astype(np.uint8).reshape(1, 256)
            self._sig_key = key
        return self._sig

    def _unit_flows(self) -> tuple[F32, F32, F32, F32]:
        """Image motion (px per rad) of every packed pixel for a unit rotation about each camera axis,
        and the packed pixels' own image coordinates (all (rows, cols, 2))."""
        if "flows" not in self._pre:
            cam = self.camera
            H, W = cam.height, cam.width
            step = 4  # the flow fields are smooth: compute on a coarse grid, interpolate
            vv, uu = np.mgrid[0:H + step:step, 0:W + step:step]
            gh, gw = vv.shape
            px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
            rays, ok = cam.unproject(px)
            v_p, u_p = np.divmod(self._pre["flat"], W)
            at = np.stack([u_p, v_p], axis=1).astype(np.float32).reshape(self._rows, _COLS, 2)
            eps = 1e-3
            flows, nodes = [], []
            for axis in range(3):
                wv = np.zeros(3)
                wv[axis] = eps
                # camera rotating by w: scene rays in the camera frame rotate by -w
                uv, ok2 = cam.project(rays - np.cross(wv, rays))
                f = np.where((ok & ok2)[:, None], (uv - px) / eps, 0.0).astype(np.float32).reshape(gh, gw, 2)
                flows.append(np.asarray(cv2.remap(f, at / np.float32(step), None, cv2.INTER_LINEAR), np.float32))
                nodes.append(f.reshape(-1, 2).astype(np.float64))
            self._pre["flows"] = (flows[0], flows[1], flows[2], at)
            self._pre["flow_nodes"] = np.stack(nodes)  # (axis, node, 2): the coarse grid the flows interpolate
        flows_t: tuple[F32, F32, F32, F32] = self._pre["flows"]
        return flows_t

    def _blur_flow(self, rates_frd: tuple[float, float, float], exposure_s: float) -> F32 | None:
        """Per packed pixel, the image motion (px) during the exposure; None if it stays under 0.5 px."""
        w_cam = R_BODY_CAM.T @ np.asarray(rates_frd, np.float64) * exposure_s
        fx, fy, fz, _ = self._unit_flows()
        if "flow_max" not in self._pre:  # per axis, the largest image motion component of a unit rotation
            self._pre["flow_max"] = np.array([float(np.abs(f).max()) for f in (fx, fy, fz)])
        if float(np.abs(w_cam) @ self._pre["flow_max"]) < 0.5:
            return None  # a bound on every pixel's motion: no need to build the flow field
        # a tighter bound: every packed pixel's flow is a convex (bilinear) mix of coarse-grid nodes, so
        # it is no larger than the largest node's (less a margin far above float32 rounding)
        nodes = np.tensordot(w_cam, self._pre["flow_nodes"], axes=1)
        if float(np.abs(nodes).max()) < 0.5 - 1e-3:
            return None
        flow = np.empty_like(fx)
        cv2.addWeighted(fx, float(w_cam[0]), fy, float(w_cam[1]), 0.0, dst=flow)
        cv2.scaleAdd(fz, float(w_cam[2]), flow, dst=flow)
        lo, hi, _, _ = cv2.minMaxLoc(flow.reshape(self._rows, -1))
        return flow if max(-lo, hi) >= 0.5 else None

    def _motion_blur(self, img: U8, flow: F32) -> U8:
        """Packed pixels of `img` averaged along their motion (`taps` samples over the exposure)."""
        length = float(np.abs(flow).max())
        taps = int(min(9, max(2, math.ceil(length))))
        base = self._unit_flows()[3]
        acc = np.zeros(flow.shape[:2], np.float32)
        mp = np.empty_like(base)
        for s in np.linspace(-0.5, 0.5, taps):
            cv2.scaleAdd(flow, float(s), base, dst=mp)
            cv2.accumulate(cv2.remap(img, mp, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), acc)
        return np.asarray(cv2.convertScaleAbs(acc, alpha=1.0 / taps), np.uint8)


def _wrap(q: F32, period: float, c1: float, fl: F32, X: F32, Xi: NDArray[np.int32], ls: NDArray[np.int32]) -> None:
    """Atlas coordinate X = 2^-L · (P·frac(q) + c1) of period coordinates q, in place in X
    (`Xi` is X's int32 view, `ls` the per-pixel L << 23, `fl` scratch)."""
    np.floor(q, out=fl)
    cv2.addWeighted(q, period, fl, -period, c1, dst=X)  # P·frac(q) + c1 (c1 >= 1: never 0)
    np.subtract(Xi, ls, out=Xi)  # × 2^-L, exactly (numpy: no saturation, faster)


def pixel_rays(camera: CameraModel, px: F64) -> tuple[F64, F64]:
    """Unit rays of pixels (N×2, image coordinates) and their angular size in radians: the largest
    singular value of d(ray)/d(pixel), from forward differences (the footprint that picks a mip level)."""
    rays, _ = camera.unproject(px)
    ju = camera.unproject(px + np.array([1.0, 0.0]))[0] - rays
    jv = camera.unproject(px + np.array([0.0, 1.0]))[0] - rays
    a, b, c = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
    return rays, np.sqrt(0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b))


_PRECOMPUTED: dict[str, dict[str, Any]] = {}


def _precompute(camera: CameraModel) -> dict[str, Any]:
    """Per-camera arrays (rays, pixel footprints, packing, tile cones); computed once per calibration.

    Packing: every 16×16 tile that holds a lens pixel (and, per row of tiles, every tile between the
    first and the last such tile) is stored whole, tile after tile, row-major inside the tile; a tile's
    pixels outside the lens or the image borrow a lens pixel's ray and are blacked out at the end."""
    key = f"{calibration_hash(camera)}:{camera.width}x{camera.height}"
    if key in _PRECOMPUTED:
        return _PRECOMPUTED[key]
    H, W = camera.height, camera.width
    mask = camera.valid_mask()
    if not mask.any():
        raise ValueError(f"camera {camera.name!r} has no valid pixels")
    T = _TILE
    nty, ntx = -(-H // T), -(-W // T)
    mpad = np.zeros((nty * T, ntx * T), bool)
    mpad[:H, :W] = mask
    used = np.asarray(mpad.reshape(nty, T, ntx, T).any(axis=(1, 3)), bool)
    tile_rows: list[tuple[int, int, int, int]] = []  # (tile row, first tile column, last one, first index)
    tiles: list[tuple[int, int]] = []
    for ty in range(nty):
        cols = np.flatnonzero(used[ty])
        if cols.size:
            tile_rows.append((ty, int(cols[0]), int(cols[-1]), len(tiles) * T * T))
            tiles += [(ty, tx) for tx in range(int(cols[0]), int(cols[-1]) + 1)]
    n_tiles = len(tiles)
    per_row = _COLS // (T * T)
    n_all = -(-n_tiles // per_row) * per_row  # whole packed rows; the extra tiles repeat the last one
    tl = np.array(tiles + [tiles[-1]] * (n_all - n_tiles))
    iy, ix = np.divmod(np.arange(T * T), T)
    v = tl[:, 0:1] * T + iy  # (tiles, 256) pixel rows and columns
    u = tl[:, 1:2] * T + ix
    valid = mpad[v, u]
    # pixels outside the lens borrow the first lens pixel of their tile (or of the image)
    vv0, uu0 = np.nonzero(mask)
    first = np.argmax(valid, axis=1)
    has = valid.any(axis=1)
    sub_v = np.where(has, v[np.arange(n_all), first], vv0[0])
    sub_u = np.where(has, u[np.arange(n_all), first], uu0[0])
    v = np.where(valid, v, sub_v[:, None]).ravel()
    u = np.where(valid, u, sub_u[:, None]).ravel()
    valid = valid.ravel()
    n = v.size
    rows = n // _COLS
    flat = v.astype(np.int64) * W + u
    px = np.stack([u, v], axis=1).astype(np.float64)
    rays, alpha = pixel_rays(camera, px)
    theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    # tile cones (axis, half-angle) holding the rays of each tile
    rt = rays.reshape(n_all, T * T, 3)
    axis = rt.sum(1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = np.arccos(np.clip((rt * axis[:, None, :]).sum(2).min(1), -1.0, 1.0)) + 1e-4
    # blocks of 4×4 tiles, with cones holding their tiles' cones
    bid = (tl[:, 0] // 4) * (-(-ntx // 4)) + tl[:, 1] // 4
    block_tiles = np.argsort(bid, kind="stable")
    b_sorted = bid[block_tiles]
    b_start = np.flatnonzero(np.r_[True, b_sorted[1:] != b_sorted[:-1]])
    b_len = np.diff(np.r_[b_start, n_all])
    b_axis = np.add.reduceat(axis[block_tiles], b_start, axis=0)
    b_axis /= np.linalg.norm(b_axis, axis=1, keepdims=True)
    spread = np.arccos(np.clip((axis[block_tiles] * np.repeat(b_axis, b_len, axis=0)).sum(1), -1.0, 1.0))
    b_half = np.maximum.reduceat(spread + half[block_tiles], b_start) + 1e-4
    # chart p = (x/z, y/z) (|z| kept >= 1e-6: a direction change of at most 1e-6 rad)
    z = np.where(np.abs(rays[:, 2]) < 1e-6, np.where(rays[:, 2] < 0, -1e-6, 1e-6), rays[:, 2])

    def plane(x: NDArray[Any], dtype: Any = np.float32) -> NDArray[Any]:
        return np.ascontiguousarray(x.astype(dtype).reshape(rows, _COLS))

    pre: dict[str, Any] = {
        "mask": mask, "rows": rows, "flat": flat, "valid": plane(valid * 255, np.uint8),
        "px": plane(rays[:, 0] / z), "py": plane(rays[:, 1] / z), "z": plane(z), "beta": plane(alpha / (z * np.abs(z))),
        "alpha": plane(alpha),
        "rays_t": np.ascontiguousarray(rays.T, np.float32), "alpha32": alpha.astype(np.float32),
        "tile_rows": tile_rows,
        "theta": theta.astype(np.float32), "theta_max": float(theta[valid].max()),
        "tile_axis": axis, "tile_sin": np.sin(np.minimum(half, 0.5 * math.pi)),
        "block_tiles": block_tiles, "block_start": b_start, "block_len": b_len,
        "block_axis": b_axis, "block_sin": np.sin(np.minimum(b_half, 0.5 * math.pi)),
    }
    if len(_PRECOMPUTED) > 4:
        _PRECOMPUTED.pop(next(iter(_PRECOMPUTED)))
    _PRECOMPUTED[key] = pre
    return pre


def _cones_meet(axes: F64, sins: F64, M: F64, o_l: F64, lo: F64, hi: F64) -> NDArray[np.bool_]:
    """Which ray cones (unit axes in camera axes, sines of their half-angles) can meet the object-axis
    volume [lo, hi] (a box, or a face when lo = hi on one axis) seen from o_l; M turns camera axes
    into object axes. A cone can only if its axis ray hits the volume grown by (farthest corner
    distance) · sin(half-angle)."""
    far = np.maximum(np.abs(lo - o_l), np.abs(hi - o_l))  # per axis, to the farther face
    dmax = math.sqrt(float((far * far).sum()))  # farthest corner
    d = np.ascontiguousarray((axes @ M.T).T)  # cone axes in object axes, one row per axis
    d[np.abs(d) < 1e-12] = 1e-12
    grow = dmax * sins + 1e-3
    t_near, t_far = _slab(d[0], lo[0] - o_l[0], hi[0] - o_l[0], grow)
    for k in (1, 2):  # the slab test axis by axis (a reduction over a short axis is slow in numpy)
        t1, t2 = _slab(d[k], lo[k] - o_l[k], hi[k] - o_l[k], grow)
        np.maximum(t_near, t1, out=t_near)
        np.minimum(t_far, t2, out=t_far)
    ok: NDArray[np.bool_] = (t_near <= t_far) & (t_far > 0)
    return ok


def _slab(d: F64, lo: float, hi: float, grow: F64) -> tuple[F64, F64]:
    """Entry and exit parameters of rays of direction component d through the slab [lo − grow, hi + grow]."""
    t1 = (lo - grow) / d
    t2 = (hi + grow) / d
    return np.minimum(t1, t2), np.maximum(t1, t2)


def _object_frame(world: World, o: Box | Patch, pos: F64) -> tuple[F64, F64, F64, F64]:
    """World-to-object rotation, camera position in object axes, and the object's volume (lo, hi)
    (the object stands on the world's ground plane: `World.object_frame`)."""
    rot, origin = world.object_frame(o)
    o_l = rot @ (pos - origin)
    sunken = isinstance(o, Patch) and o.height_m < 0
    lo = np.array([-o.length_m / 2, -o.width_m / 2, 0.0 if sunken else -abs(o.height_m)])
    hi = np.array([o.length_m / 2, o.width_m / 2, abs(o.height_m) if sunken else 0.0])
    return rot, o_l, lo, hi


def atlas_gain(mean: float) -> float:
    """Scale that brings a box texture of this mean grey to a mid-grey paint (about 140)."""
    return 140.0 / max(mean, 1.0)
