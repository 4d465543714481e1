"""Objects in the renderer: boxes ray-cast face by face and raised or sunken ground patches slab by
slab, each only in the packed tiles whose ray cone can meet it, painted far first over the ground."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.sim.render.state import F32, F64, I64, TILE, U8, RenderState
from companion.sim.world import World
from companion.sim.worldspec import Box, Patch

if TYPE_CHECKING:
    from companion.sim.scene import FieldFrame



_FACE_NORMALS = np.array([[-1.0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]])  #: face 2a + side


class ObjectPass(RenderState):
    """Boxes and patches over the ground (mixed into `Renderer`)."""

    def _candidates(self, frame: tuple[F64, F64, F64, F64], R: F64, block_ok: NDArray[np.bool_] | None = None) -> I64:
        """Tiles whose ray cone can meet the object's volume (`frame`: see `_object_frame`; the test:
        `_cones_meet`). Blocks of 4×4 tiles are tested first (or `block_ok` says which pass), then the
        tiles of the blocks that pass."""
        pre = self._pre
        rot, o_l, lo, hi = frame
        M = rot @ R
        if block_ok is None:
            block_ok = _cones_meet(pre["block_axis"], pre["block_sin"], M, o_l, lo, hi)
        blocks = np.flatnonzero(block_ok)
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
        tt = TILE * TILE
        if fr is not None:  # in the field's clutter, skip what spans under ~2 pixels (a stone far off)
            objs = [o for o in objs if math.sqrt(o.length_m**2 + o.width_m**2 + o.height_m**2)
                    >= 0.006 * math.dist((o.north, o.east, 0.0), (pos[0], pos[1], pos[2]))]
        frames = [_object_frame(w, o, pos) for o in objs]
        blocks = _blocks_meet(self._pre, frames, R)  # every object's block test at once
        for o, frame, block_ok in zip(objs, frames, blocks, strict=True):
            tiles = self._candidates(frame, R, block_ok)
            if tiles.size == 0:
                continue
            if isinstance(o, Box):
                self._cast_box(o, frame, R, tiles, packed, fr)
                continue
            idx = (tiles[:, None] * tt + np.arange(tt)).ravel()
            hit, vals = self._cast_patch(o, pos, R, idx, fr)
            if hit.size:
                flat[idx[hit]] = vals

    def _cast_box(self, o: Box, frame: tuple[F64, F64, F64, F64], R: F64, tiles: I64, packed: U8,
                  fr: FieldFrame | None = None) -> None:
        """Ray-cast a box in the candidate tiles and paint the pixels that see it (in place).

        Per face that faces the camera (at most three; they never overlap in the image), only in the
        candidate tiles whose cone can meet that face, the ray's coordinates on the face plane are
        ratios D_j / D_a of the ray's object-axis components, each of them affine in the chart
        p = (x/z, y/z) (one `cv2.addWeighted`); a pixel sees the face if both lie on the face and the
        hit is in front of the camera. The face texture is sampled like the ground (level from the float
        exponent of the footprint, one `cv2.remap`)."""
        pre, w = self._pre, self.world
        rot, o_l, lo, hi = frame
        M = rot @ R  # camera ray -> object-axis direction
        atlas = w.box_texture(o)
        normals = _FACE_NORMALS
        shades = w.light.shade(normals @ rot) if fr is None else fr.face_scales(normals @ rot, o.north, o.east)
        gain = o.brightness * atlas_gain(atlas.mean)
        axes, sins = pre["tile_axis"][tiles], pre["tile_sin"][tiles]
        shared: tuple[Any, ...] | None = None
        if tiles.size <= 32:
            gp = pre["tile_planes"][tiles]  # one gather: (tiles, px py z alpha, 256)
            g = (gp[:, 0], gp[:, 1], gp[:, 2], gp[:, 3])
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
                    gp = pre["tile_planes"][ft]
                    px, py, z, alpha = gp[:, 0], gp[:, 1], gp[:, 2], gp[:, 3]
                    D = {}
                    for j in range(3):
                        D[j] = np.empty_like(px)
                        cv2.addWeighted(px, float(M[j, 0]), py, float(M[j, 1]), float(M[j, 2]), D[j])
                else:  # a small box: every face on all its few tiles, the ray components made once
                    ft = tiles
                    px, py, z, alpha, D0 = shared
                    D = {j: D0[j].copy() for j in range(3)}
                self._paint_face(packed, ft, (z, alpha), D, a, sgn, bnd, o_l, lo, hi, o,
                                 gain * float(shades[2 * a + side]))

    def _paint_face(self, packed: U8, ft: I64, planes: tuple[F32, F32], D: dict[int, F32], a: int,
                    sgn: float, bnd: float, o_l: F64, lo: F64, hi: F64, o: Box, value_scale: float) -> None:
        """Paint the pixels of tiles `ft` that see the box face on axis `a` at `bnd` (object axes; outward
        normal sgn·e_a): the face plane's hit (D: the rays' object-axis components over z, overwritten)
        within the face and in front of the camera, sampled from the box's atlas at the footprint's
        level, × value_scale (brightness and light of the face)."""
        z, alpha = planes  # per pixel: the ray's z and angular size
        tt = TILE * TILE
        atlas = self.world.box_texture(o)
        gsd = o.gsd_m_per_px
        lut = atlas.scale_lut(0)
        inv, zd = np.empty_like(z), np.empty_like(z)
        cv2.divide(float(bnd - o_l[a]), D[a], inv)  # (b − o_a) / D_a = distance · z
        cv2.multiply(D[a], z, zd)  # direction along the normal axis (signed cos of incidence)
        ok = np.asarray(cv2.compare(zd, np.zeros_like(zd), cv2.CMP_LT if sgn > 0 else cv2.CMP_GT))  # in front
        for j in range(3):
            if j != a:
                cv2.multiply(D[j], inv, D[j])  # face coordinate − camera coordinate
                cv2.bitwise_and(ok, cv2.inRange(D[j], float(lo[j] - o_l[j]), float(hi[j] - o_l[j])), ok)
        if not cv2.countNonZero(ok):
            return
        # footprint / gsd = distance · alpha / max(cos, 0.05) / gsd, distance = inv / z
        fp = np.empty_like(z)
        np.abs(zd, zd)
        cv2.max(zd, 0.05, zd)
        cv2.divide(inv, z, fp)
        cv2.multiply(fp, alpha, fp, 2.0**self.lod_bias / gsd)
        cv2.divide(fp, zd, fp)
        ls = np.asarray(cv2.LUT(cv2.convertScaleAbs(fp.view(np.int32), alpha=2.0**-23, beta=-0.5), lut),
                        np.int32)
        # face coordinates in metres: top (along, across), sides (along or across, height)
        ju, jv = (0, 1) if a == 2 else ((1, 2) if a == 0 else (0, 2))
        X, Y = np.empty_like(z), np.empty_like(z)
        for j, extra, period, c1, out in ((ju, 0.0, atlas.px, atlas.cx1, X),
                                          (jv, 0.0 if a == 2 else 7.3 * a, atlas.py, atlas.cy1, Y)):
            scale = 1.0 / (gsd * period)
            cv2.addWeighted(D[j], scale, D[j], 0.0, (o_l[j] + extra) * scale, fp)
            _wrap(fp, float(period), c1, zd, out, out.view(np.int32), ls)
        base = cv2.remap(atlas.atlas, X, Y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        vals = cv2.convertScaleAbs(base, alpha=value_scale)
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


def _wrap(q: F32, period: float, c1: float, fl: F32, X: F32, Xi: NDArray[np.int32], ls: NDArray[np.int32]) -> None:
    """Atlas coordinate X = 2^-L · (P·frac(q) + c1) of period coordinates q, in place in X
    (`Xi` is X's int32 view, `ls` the per-pixel L << 23, `fl` scratch)."""
    np.floor(q, out=fl)
    cv2.addWeighted(q, period, fl, -period, c1, dst=X)  # P·frac(q) + c1 (c1 >= 1: never 0)
    np.subtract(Xi, ls, out=Xi)  # × 2^-L, exactly (numpy: no saturation, faster)


def _blocks_meet(pre: dict[str, Any], frames: list[tuple[F64, F64, F64, F64]], R: F64) -> NDArray[np.bool_]:
    """`_cones_meet` of the 4×4-tile blocks for several objects at once (one row per object)."""
    if not frames:
        return np.zeros((0, pre["block_axis"].shape[0]), bool)
    M = np.stack([f[0] @ R for f in frames])
    o_l, lo, hi = (np.stack([f[k] for f in frames]) for k in (1, 2, 3))
    return _cones_meet(pre["block_axis"], pre["block_sin"], M, o_l, lo, hi)


def _cones_meet(axes: F64, sins: F64, M: F64, o_l: F64, lo: F64, hi: F64) -> NDArray[np.bool_]:
    """Which ray cones (unit axes in camera axes, sines of their half-angles) can meet the object-axis
    volume [lo, hi] (a box, or a face when lo = hi on one axis) seen from o_l; M turns camera axes
    into object axes. A cone can only if its axis ray hits the volume grown by (farthest corner
    distance) · sin(half-angle). M, o_l, lo and hi may be stacked for several objects (a leading
    axis): then one row of answers per object."""
    many = M.ndim == 3
    if not many:
        M, o_l, lo, hi = M[None], o_l[None], lo[None], hi[None]
    lo_r, hi_r = lo - o_l, hi - o_l
    far = np.maximum(np.abs(lo_r), np.abs(hi_r))  # per axis, to the farther face
    dmax = np.sqrt((far * far).sum(axis=1))[:, None]  # farthest corner
    d = np.matmul(M, axes.T)  # cone axes in object axes: (object, axis, cone)
    d[np.abs(d) < 1e-12] = 1e-12
    grow = dmax * sins + 1e-3
    t_near, t_far = _slab(d[:, 0], lo_r[:, 0:1], hi_r[:, 0:1], grow)
    for k in (1, 2):  # the slab test axis by axis (a reduction over a short axis is slow in numpy)
        t1, t2 = _slab(d[:, k], lo_r[:, k:k + 1], hi_r[:, k:k + 1], grow)
        np.maximum(t_near, t1, out=t_near)
        np.minimum(t_far, t2, out=t_far)
    ok: NDArray[np.bool_] = (t_near <= t_far) & (t_far > 0)
    return ok if many else ok[0]


def _slab(d: F64, lo: F64, hi: F64, grow: F64) -> tuple[F64, F64]:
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
