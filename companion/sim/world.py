"""The simulated world: flat ground textured with real photographs at two scales, plus objects.

Ground albedo = site layer × detail modulation:

* the **site** layer is a nadir drone photograph (about 1.7–3.4 cm/px) that carries the metre-scale
  structure (lawns, paths, shadows). It is mirrored into a seamless periodic canvas, so the world never
  ends and the period (twice the photo's footprint) is far larger than anything the camera resolves
  at that distance;
* the **detail** layer is a surface photograph (mm–cm per pixel) baked into a large seamless canvas
  from randomly rotated, flipped and offset patches blended with feathered, variance-preserving seams,
  then high-passed (divided by its own blur at the site's resolution) so it only adds the fine texture
  the site photo cannot resolve. Its period is broken by the site layer.

Both layers are stored as mip atlases (`MipAtlas`) so the renderer can pick a pyramid level per pixel
from the pixel's ground footprint. The detail pixel size is the site pixel size divided by a power of
two, so one level number serves both layers.

Objects: textured boxes standing on the ground (e.g. the thesis' 5 × 2 × 2 m van) that can be moved,
and raised or sunken rectangular ground patches. `height_at` gives the ground height including them
(for the simulated rangefinder).

Coordinates: NED world frame, metres; ground datum is down = 0; heights are up-positive.
World files are TOML (see config/worlds/default.toml); texture paths are resolved relative to the
world file, then absolute, then relative to the package's assets folder.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.sim.mipatlas import MipAtlas
from companion.sim.texture import (
    bake_pattern,
    bake_surface,
    highpass_modulation,
    mirror_canvas,
    read_gray,
    vegetation_of,
)
from companion.sim.worldspec import (
    DEFAULT_SITE,
    DEFAULT_SITE_GSD,
    DEFAULT_SURFACE,
    DEFAULT_SURFACE_GSD,
    WORLDS,
    Box,
    LayerSpec,
    Patch,
    WorldError,
    WorldSpec,
    checked_number,
    parse_world,
    resolve_path,
)

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

SKY_GREY = 232  #: grey level of rays that never meet the ground (bright, nearly saturated sky)

_ATLAS_CACHE: dict[tuple[Any, ...], MipAtlas] = {}


def _cache_put(key: tuple[Any, ...], atlas: MipAtlas) -> None:
    """Keep the few most recent atlases: worlds built from the same textures share them (read-only)."""
    if len(_ATLAS_CACHE) >= 8:
        _ATLAS_CACHE.pop(next(iter(_ATLAS_CACHE)))
    _ATLAS_CACHE[key] = atlas


# --------------------------------------------------------------------------------------------- world

class World:
    """Ground layers as mip atlases, objects and patches; built from a `WorldSpec`."""

    def __init__(self, spec: WorldSpec, site_image: U8 | None = None, detail_image: U8 | None = None) -> None:
        self.spec = spec
        self.seed = spec.seed
        self.light = spec.light
        self._site_layer(site_image)
        self._detail_layer(detail_image)
        rng = np.random.default_rng(spec.seed)
        self.detail_origin = (float(rng.uniform(0, self.detail.px)), float(rng.uniform(0, self.detail.py)))
        #: orientation of the detail texture's rows from north (radians); 0 keeps the site's axes
        self.detail_yaw = math.radians(spec.surface.yaw_deg) if spec.surface is not None else 0.0
        #: share of the fine texture that rotor downwash moves (0: hard ground, 1: grass)
        if spec.surface is None:
            self.vegetation = 0.0
        elif spec.surface.vegetation is not None:
            self.vegetation = float(spec.surface.vegetation)
        else:
            self.vegetation = vegetation_of(spec.surface.image)
        # ---- relief: the ground plane's height gradient (dh/dnorth, dh/deast), zero by default
        self.set_slope(spec.slope_deg, spec.slope_toward_deg)
        # ---- objects
        self.boxes: dict[str, Box] = {}
        self.box_atlas: dict[str, MipAtlas] = {}
        for b in spec.boxes:
            self.add_box(b)
        self.patches: dict[str, Patch] = {p.name: p for p in spec.patches}

    def _site_layer(self, site_image: U8 | None) -> None:
        """The site layer: the photograph (contrast-adjusted) mirrored into a periodic canvas, its atlas
        (shared through the atlas cache), pixel size and the canvas texel of world (0, 0)."""
        spec = self.spec
        site = site_image if site_image is not None else read_gray(resolve_path(spec.site.image, spec.base_dir))
        self.site_gsd = spec.site.gsd_m_per_px
        mult = 128
        while mult > 16 and min(site.shape) < 4 * mult:
            mult //= 2
        h0, w0 = site.shape
        oy, ox = (h0 - (h0 // mult) * mult) // 2, (w0 - (w0 // mult) * mult) // 2
        if spec.site.contrast != 1.0:
            m = float(site.mean())
            site = np.clip(np.rint(m + spec.site.contrast * (site.astype(np.float32) - m)), 0, 255).astype(np.uint8)
        skey = ("site", hash(site.tobytes()), site.shape, mult)
        if skey not in _ATLAS_CACHE:
            _cache_put(skey, MipAtlas(mirror_canvas(site, mult), limit_value=SKY_GREY))
        self.site = _ATLAS_CACHE[skey]
        org = spec.site.origin_px if spec.site.origin_px is not None else ((w0 - 1) / 2, (h0 - 1) / 2)
        # canvas texel coordinate (column, row) of world (north 0, east 0)
        self.site_origin = (org[0] - ox, org[1] - oy)

    def _detail_layer(self, detail_image: U8 | None) -> None:
        """The detail layer: the surface baked (or a laid pattern tiled) at the site's pixel size over a
        power of two, high-passed into a modulation atlas; a flat 128 without a surface."""
        spec = self.spec
        self.detail_shift = 0
        g_d_true: float | None = None
        if spec.surface is None and detail_image is None:
            self.detail = MipAtlas(np.full((256, 256), 128, np.uint8))
            self.detail_gsd = self.site_gsd
            return
        g_src = spec.surface.gsd_m_per_px if spec.surface is not None else self.site_gsd / 8
        k = max(0, round(math.log2(self.site_gsd / g_src)))
        self.detail_shift = k
        g_d = self.site_gsd / 2**k
        size = spec.detail_size_px
        contrast = spec.surface.contrast if spec.surface is not None else 1.0
        pattern = spec.surface is not None and spec.surface.pattern and detail_image is None
        if detail_image is not None:
            tile = detail_image
            dkey: tuple[Any, ...] = ("detail-img", hash(tile.tobytes()), tile.shape, k, contrast)
        else:
            assert spec.surface is not None
            tile = read_gray(resolve_path(spec.surface.image, spec.base_dir))
            dkey = ("detail", hash(tile.tobytes()), tile.shape, g_src, g_d, size, spec.seed,
                    spec.surface.patch_m, spec.surface.rotate, k, contrast, pattern)
        if pattern:
            _, g_d_true = bake_pattern(tile, g_src, g_d, size)
        if dkey not in _ATLAS_CACHE:
            if detail_image is not None:
                baked = tile
            elif pattern:
                baked, _ = bake_pattern(tile, g_src, g_d, size)
            else:
                baked = bake_surface(tile, g_src, g_d, size, spec.seed * 7919 + 1,
                                     patch_m=spec.surface.patch_m, rotate=spec.surface.rotate)  # type: ignore[union-attr]
            # the band kept reaches ~3 site pixels, so the surface keeps the bodies of stones and
            # tufts where the site photo is magnified (the same at every level: no seam between levels)
            _cache_put(dkey, MipAtlas(highpass_modulation(baked, sigma_px=3.0 * 2**k, contrast=contrast)))
        self.detail = _ATLAS_CACHE[dkey]
        self.detail_gsd = g_d_true if g_d_true is not None else self.site_gsd / 2**self.detail_shift

    # ---------------------------------------------------------------------------- constructors
    @classmethod
    def from_file(cls, path: str | Path) -> World:
        """Load a world description (TOML)."""
        p = Path(path)
        if not p.is_file() and not p.suffix and (WORLDS / f"{p.name}.toml").is_file():
            p = WORLDS / f"{p.name}.toml"
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise WorldError(f"{p}: cannot read world file: {exc}") from exc
        return cls(parse_world(data, str(p), p.resolve().parent))

    @classmethod
    def from_image(cls, path: str | Path, gsd_m_per_px: float, seed: int = 0) -> World:
        """A world from one photograph: a large one (≥ 20 m across) becomes the site layer with the
        shipped lawn as detail; a small one becomes the surface layer over the shipped site photo
        (contrast halved, to break the surface's period)."""
        p = Path(path)
        img = read_gray(p)
        checked_number(str(p), "gsd", gsd_m_per_px, 1e-5, 10.0)
        if max(img.shape) * gsd_m_per_px >= 20.0:
            spec = WorldSpec(site=LayerSpec(str(p.resolve()), gsd_m_per_px),
                             surface=LayerSpec(DEFAULT_SURFACE, DEFAULT_SURFACE_GSD, contrast=0.6), seed=seed)
            return cls(spec, site_image=img)
        return cls.from_surface(p, gsd_m_per_px, seed=seed)

    @classmethod
    def from_surface(cls, surface_path: str | Path, gsd_m_per_px: float, site: str | Path | None = None,
                     site_gsd_m_per_px: float | None = None, seed: int = 0,
                     site_contrast: float = 0.5) -> World:
        """A world per surface texture (for benchmarks/experiments): `site` defaults to the shipped photo."""
        if site is None:
            site_spec = LayerSpec(DEFAULT_SITE, DEFAULT_SITE_GSD, contrast=site_contrast, origin_px=(1200.0, 660.0))
        else:
            g = site_gsd_m_per_px if site_gsd_m_per_px is not None else 0.0171
            site_spec = LayerSpec(str(Path(site).resolve()), g, contrast=site_contrast)
        spec = WorldSpec(site=site_spec, surface=LayerSpec(str(Path(surface_path).resolve()), gsd_m_per_px),
                         seed=seed)
        return cls(spec)

    @classmethod
    def default(cls) -> World:
        """The shipped default world (lawn in a park, with the van), using only packaged assets."""
        return cls.from_file(WORLDS / "default.toml")

    # ---------------------------------------------------------------------------- objects
    def add_box(self, box: Box) -> None:
        """Add (or replace) a box."""
        tex = read_gray(resolve_path(box.texture, self.spec.base_dir))
        key = f"{box.texture}|{box.gsd_m_per_px}"
        if key not in self.box_atlas:
            canvas = bake_surface(tex, box.gsd_m_per_px, box.gsd_m_per_px, 1024, self.seed + 17, patch_m=1.0)
            self.box_atlas[key] = MipAtlas(canvas)
        self.boxes[box.name] = box

    def box_texture(self, box: Box) -> MipAtlas:
        return self.box_atlas[f"{box.texture}|{box.gsd_m_per_px}"]

    def move_object(self, name: str, north: float, east: float, yaw: float | None = None) -> None:
        """Move a box or patch to (north, east) with heading `yaw` (radians; None keeps it)."""
        if name in self.boxes:
            b = self.boxes[name]
            self.boxes[name] = replace(b, north=float(north), east=float(east),
                                       yaw_deg=b.yaw_deg if yaw is None else math.degrees(yaw))
        elif name in self.patches:
            p = self.patches[name]
            self.patches[name] = replace(p, north=float(north), east=float(east),
                                         yaw_deg=p.yaw_deg if yaw is None else math.degrees(yaw))
        else:
            raise KeyError(f"no object named {name!r} (boxes: {sorted(self.boxes)}, patches: {sorted(self.patches)})")

    def set_slope(self, slope_deg: float, toward_deg: float = 0.0) -> None:
        """Tilt the ground: a plane through the datum at north = east = 0, rising `slope_deg` towards the
        bearing `toward_deg`. Objects stand on it (tilted with it) and `height_at` follows it."""
        if not (math.isfinite(slope_deg) and 0.0 <= slope_deg < 45.0 and math.isfinite(toward_deg)):
            raise WorldError(f"slope must be within [0, 45) degrees, got {slope_deg}")
        t = math.tan(math.radians(slope_deg))
        b = math.radians(toward_deg)
        self.gradient = (t * math.cos(b), t * math.sin(b)) if slope_deg > 0 else (0.0, 0.0)
        self._object_frames: dict[tuple[Any, ...], tuple[F64, F64]] = {}

    def plane_height(self, north: float, east: float) -> float:
        """Height (m, up) of the ground plane alone at a point (0 on flat ground)."""
        return self.gradient[0] * north + self.gradient[1] * east

    def object_frame(self, o: Box | Patch) -> tuple[F64, F64]:
        """World-to-object rotation and the object's origin (its base centre, NED) on the ground plane.

        On flat ground: the rotation by the object's yaw and (north, east, 0), exactly. On a slope the
        object's vertical axis is the plane's normal, so a box stands on the slope as a car parks on it."""
        yaw = math.radians(o.yaw_deg)
        c, s = math.cos(yaw), math.sin(yaw)
        if self.gradient == (0.0, 0.0):
            return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([o.north, o.east, 0.0])
        key = (o.north, o.east, o.yaw_deg)
        if key not in self._object_frames:
            gn, ge = self.gradient
            z = np.array([gn, ge, 1.0]) / math.sqrt(1.0 + gn * gn + ge * ge)  # plane normal, pointing down
            x = np.array([c, s, 0.0])
            x = x - (x @ z) * z
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            origin = np.array([o.north, o.east, -self.plane_height(o.north, o.east)])
            if len(self._object_frames) > 256:
                self._object_frames.clear()
            self._object_frames[key] = (np.stack([x, y, z]), origin)
        return self._object_frames[key]

    def remove_object(self, name: str) -> None:
        """Remove a box or patch (the scene changed between takeoff and landing)."""
        if self.boxes.pop(name, None) is None and self.patches.pop(name, None) is None:
            raise KeyError(f"no object named {name!r}")

    def height_at(self, north: float, east: float) -> float:
        """Ground height above the datum (m, up positive) at a point, including the slope, boxes and
        patches (on a slope an object's height is counted from the plane below the point)."""
        h = 0.0
        for p in self.patches.values():
            if _inside(p.north, p.east, p.yaw_deg, p.length_m, p.width_m, north, east):
                h = p.height_m
        for b in self.boxes.values():
            if _inside(b.north, b.east, b.yaw_deg, b.length_m, b.width_m, north, east):
                h = max(h, b.height_m)
        if self.gradient != (0.0, 0.0):
            h += self.plane_height(north, east)
        return h

    # ---------------------------------------------------------------------------- ground sampling
    def ground_fractions(self, north: F64, east: F64) -> tuple[F64, F64, F64, F64]:
        """Wrapped period fractions of both layers at world points."""
        sx = (east / self.site_gsd + self.site_origin[0]) / self.site.px
        sy = (-north / self.site_gsd + self.site_origin[1]) / self.site.py
        if self.detail_yaw:
            c, s = math.cos(self.detail_yaw), math.sin(self.detail_yaw)
            east, north = c * east - s * north, s * east + c * north  # world axes into the texture's rows
        dx = (east / self.detail_gsd + self.detail_origin[0]) / self.detail.px
        dy = (-north / self.detail_gsd + self.detail_origin[1]) / self.detail.py
        return sx - np.floor(sx), sy - np.floor(sy), dx - np.floor(dx), dy - np.floor(dy)

    def sample_ground(self, north: F64, east: F64, footprint_m: F64, lod_bias: float = 0.0) -> U8:
        """Ground grey values at world points for pixels of the given ground footprint (subset path)."""
        north = np.asarray(north, np.float64).ravel()
        east = np.asarray(east, np.float64).ravel()
        fp = np.maximum(np.asarray(footprint_m, np.float64).ravel(), 1e-9)
        level = np.floor(np.log2(fp / self.site_gsd) + lod_bias).astype(np.int64)
        sx, sy, dx, dy = self.ground_fractions(north, east)
        site = self.site.sample(sx, sy, np.clip(level, 0, self.site.max_level))
        det = self.detail.sample(dx, dy, np.clip(level + self.detail_shift, 0, self.detail.max_level))
        return np.asarray(np.clip((site.astype(np.uint16) * det.astype(np.uint16) + 64) >> 7, 0, 255), np.uint8)


def _inside(n0: float, e0: float, yaw_deg: float, length: float, width: float, n: float, e: float) -> bool:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    dn, de = n - n0, e - e0
    along = c * dn + s * de
    across = -s * dn + c * de
    return abs(along) <= length / 2 and abs(across) <= width / 2
