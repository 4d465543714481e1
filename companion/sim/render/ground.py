"""The ground pass of the renderer: every packed ray intersected with the ground plane, its site and
detail texture coordinates wrapped into their periods and sampled from their mip atlases, chunk by
chunk (see the package docstring); with a field frame also the light map and the downwash."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from companion.sim.render.state import EB_OFFSET, EB_SKY_MAX, F64, U8, RenderState

if TYPE_CHECKING:
    from companion.sim.scene import FieldFrame



class GroundPass(RenderState):
    """Ground (site × detail, lit in the field) of the packed pixels (mixed into `Renderer`)."""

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
        return ((s_at, s_at.scale_lut(0, EB_OFFSET, EB_SKY_MAX), site_axes),
                (d_at, d_at.scale_lut(w.detail_shift, EB_OFFSET, EB_SKY_MAX), det_axes), r_z)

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
            # light and displacement in one 4-channel map: where a chunk sees the displaced region one
            # lookup (4-channel float remaps are vectorised, single-channel ones not) brings all three
            if "lm4" not in b or b["lm4"].shape[:2] != de.shape:
                b["lm4"], b["zero"] = np.empty((*de.shape, 4), np.float32), np.zeros_like(de)
            cv2.merge([lm.map, b["dmx"], b["dmy"], b["zero"]], dst=b["lm4"])
            out["map4"] = b["lm4"]
            out["roi"] = tuple(float(v) for v in fr.displacement_roi) if fr.displacement_roi is not None else None
        return out

    def _ground(self, R: F64, pos: F64, h: float, fr: FieldFrame | None = None) -> U8:
        """Ground (site × detail) grey values of the packed lens pixels, sky where rays miss the ground.

        Rays are used in the chart p = (x/z, y/z) of the camera frame (any linear form of a ray divided
        by z is affine in p, so every per-pixel linear form is one `cv2.addWeighted`); ratios of two
        forms, which is all the ground intersection needs, do not depend on that scaling.

        The footprint carries the sign of the ray's downward component d_z: k·alpha/(z·|z|)/(w·|w|) with
        w = d_z/z. Its float bits, read as an int32 and scaled by 2^-23 with the offset EB_OFFSET − 0.5,
        give in one saturating conversion the exponent e + EB_OFFSET for a positive footprint (e is at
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
        site, det, r_m = self._layer_maps(R, pos, h)
        k = h / self.world.site_gsd * 2.0**self.lod_bias
        fm = self._field_maps(fr, *self._site_frac(pos)) if fr is not None else None
        if fm is not None:
            b["skyv"].fill(fm["sky"])
        _ground_kernel(b["chunks"], site, det, r_m, k, fm)
        out: U8 = b["out"]
        return out

    def _site_frac(self, pos: F64) -> tuple[float, float]:
        """The camera's own period fraction of the site layer (as in `_layer_maps`)."""
        w = self.world
        fx = (float(pos[1]) / w.site_gsd + w.site_origin[0]) / w.site.px
        fy = (-float(pos[0]) / w.site_gsd + w.site_origin[1]) / w.site.py
        return fx - math.floor(fx), fy - math.floor(fy)


def _ground_kernel(chunks: list[tuple[Any, ...]], site_layer: tuple[Any, ...], det_layer: tuple[Any, ...], r_m: F64,
                  k: float, fm: dict[str, Any] | None) -> None:
    """The ground pass's kernel: per chunk, ray to ground plane, footprint level, site lookup; with the
    field's light map and downwash (`fm`, see `_field_maps`) the light lookup (the sky gets the
    exposure alone) and, in chunks that can see the displaced region, the downwash's; the detail
    lookup (its axes the site's, or turned) and the product into the chunk's output view. One loop on
    purpose: its up to 35 operations share 21 chunk buffers that stay in the cache, and a call per
    step would pass them all."""
    rotated = isinstance(det_layer[2][0][0][0], tuple)
    (site_at, site_lut, ((ax, Px, cx), (ay, Py, cy))), (det_at, det_lut, det_axes) = site_layer, det_layer
    ((sdx, odx), Pdx, cdx), ((sdy, ody), Pdy, cdy) = det_axes
    site_atlas, det_atlas = site_at.atlas, det_at.atlas
    c0, c1, c2 = (float(v) for v in r_m)
    # the loop runs ~47 times a frame with 28 array operations each: positional arguments and local
    # names keep the interpreter's share small (the arrays are 20 k pixels, a few microseconds each)
    aw, mul, div, lut, remap, csa = cv2.addWeighted, cv2.multiply, cv2.divide, cv2.LUT, cv2.remap, cv2.convertScaleAbs
    floor, sub, absolute = np.floor, np.subtract, np.abs
    linear, replicate, eb_scale, eb_beta = cv2.INTER_LINEAR, cv2.BORDER_REPLICATE, 2.0**-23, EB_OFFSET - 0.5
    light = fm is not None
    if fm is not None:
        lmap, far, (lx, lxo), (ly, lyo) = fm["map"], fm["far"], fm["lx"], fm["ly"]
        disp = fm["disp"]
        if disp is not None:
            rx0, ry0, rx1, ry1 = fm["roi"]
            lmap4, far4 = fm["map4"], (far, 0.0, 0.0, 0.0)
    else:
        disp = None
    constant, u8, cmp, le, sky_max = cv2.BORDER_CONSTANT, cv2.CV_8U, cv2.compare, cv2.CMP_LE, float(EB_SKY_MAX)
    copy_to, add, minmax, split = cv2.copyTo, cv2.add, cv2.minMaxLoc, cv2.split
    for px, py, beta, oc, wz, wzi, fl, fli, eb, ls, qx, qxi, qy, qyi, site, det, irr, skym, skyv, dxb, dyb, l4 \
            in chunks:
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
            moved = False
            if disp is not None:  # only chunks that can see the displaced region pay for it
                xlo, xhi, _, _ = minmax(wz)
                ylo, yhi, _, _ = minmax(fl)
                moved = xhi >= rx0 and xlo <= rx1 and yhi >= ry0 and ylo <= ry1
            if moved:  # light and displacement in one lookup
                remap(lmap4, wz, fl, linear, l4, constant, far4)
                split(l4, [irr, dxb, dyb, fl])  # one pass (fl takes the unused fourth channel)
            else:
                remap(lmap, wz, fl, linear, irr, constant, far)
            if minmax(eb)[0] <= sky_max:  # the sky (exponent byte <= EB_SKY_MAX) gets the exposure alone
                cmp(eb, sky_max, le, skym)  # type: ignore[call-overload]
                copy_to(skyv, skym, irr)
            mul(site, irr, site, 1.0, u8)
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
