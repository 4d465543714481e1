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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import WorldError

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

ASSETS = Path(__file__).resolve().parent.parent / "assets"
TEXTURES = ASSETS / "textures"
WORLDS = ASSETS / "worlds"

DEFAULT_SITE = "textures/site_park_brighton_DJI_0027_2000.jpg"
DEFAULT_SITE_GSD = 0.0171 * 2.0  # the 4000 px frame at 1.71 cm/px, shipped at 2000 px
DEFAULT_SURFACE = "textures/grass_lawn_gazebo-cloverleaf.jpg"
DEFAULT_SURFACE_GSD = 0.0025
SKY_GREY = 232  #: grey level of rays that never meet the ground (bright, nearly saturated sky)


# ------------------------------------------------------------------------------------------ mip atlas

class MipAtlas:
    """A seamless periodic texture and its mip levels packed in one image, for a single `cv2.remap`.

    Texel coordinates count texel centres (texel j of level 0 is at j). Texel j of level L (texels
    2^L times larger) is centred on level-0 texel 2^L·j, so a point at period fraction f sits at level-L
    coordinate 2^-L·P·f. Level L is stored at column 2^(lmax−L) and row B·2^-L, B = P_y + 2^(lmax+1),
    with a one-texel wrap border right and below, so atlas coordinates are plain multiples of s = 2^-L,
    with no offset to add:  X = s·(f_x·P_x + cx1),  Y = s·(f_y·P_y + cy1),  cx1 = 2^lmax, cy1 = B.
    The levels converge on (0, 0) as s → 0; a 2×2 block of `limit_value` there is what a "level ∞"
    lookup reads (the renderer's sky, in the same remap).

    Each level is the one below filtered at its even texels with the symmetric half-band kernel
    [−1, 0, 9, 16, 9, 0, −1]/32 (periodic): it keeps the period and every feature's centroid, cuts what
    would alias, and is sharper below the new Nyquist than a 2×2 box.
    """

    LIMIT_LEVEL = 100  #: 2^-100 takes any atlas coordinate (at least 1, at most 2^14) to within 2^-86 of (0, 0)
    _HALF_BAND = ((1, 9.0 / 32.0), (3, -1.0 / 32.0))  #: (offset, weight) of the kernel besides its 1/2 centre

    def __init__(self, canvas: U8, max_level: int | None = None, limit_value: int = 128) -> None:
        h, w = canvas.shape
        lmax = 0
        while (h % (2 ** (lmax + 2)) == 0 and w % (2 ** (lmax + 2)) == 0 and h >> (lmax + 1) >= 16
               and w >> (lmax + 1) >= 16):
            lmax += 1
        if max_level is not None:
            lmax = min(lmax, max_level)
        self.px, self.py = w, h
        self.max_level = lmax
        cx, by = 2 ** lmax, h + 2 ** (lmax + 1)
        atlas = np.zeros((by + h + 1, cx + w + 1), np.uint8)
        atlas[0:2, 0:2] = int(limit_value)
        level = canvas.astype(np.float32)
        for L in range(lmax + 1):
            lv = np.clip(np.rint(level), 0, 255).astype(np.uint8)
            r0, c0 = by >> L, cx >> L
            atlas[r0:r0 + lv.shape[0] + 1, c0:c0 + lv.shape[1] + 1] = np.pad(lv, ((0, 1), (0, 1)), mode="wrap")
            if lmax > L:
                level = np.ascontiguousarray(self._down(self._down(level).T).T)
        self.atlas: U8 = atlas
        self.cx1, self.cy1 = float(cx), float(by)  # X = s·(f·P + c1), see the class docstring
        self.mean = float(canvas.mean())
        self._scale_luts: dict[tuple[int, int, int], NDArray[np.int32]] = {}

    @classmethod
    def _down(cls, a: F32) -> F32:
        """Half the rows: the periodic half-band filter evaluated at the even rows."""
        out = 0.5 * a[0::2]
        for k, wgt in cls._HALF_BAND:
            out += wgt * (np.roll(a, k, axis=0)[0::2] + np.roll(a, -k, axis=0)[0::2])
        return np.asarray(out, np.float32)

    def scale_lut(self, shift: int = 0, offset: int = 0, limit_below: int = -1) -> NDArray[np.int32]:
        """Per-level table indexed by the biased float exponent e of the footprint in site texels, plus
        `offset`: (level << 23) with level = clip(e − 127 + shift, 0, max_level). Subtracting it from the
        bits of a (nonzero, normal) float32 multiplies that float by 2^-level exactly. Indices up to
        `limit_below` get LIMIT_LEVEL instead, which takes any atlas coordinate to the limit block."""
        key = (shift, offset, limit_below)
        if key not in self._scale_luts:
            i = np.arange(256)
            level = np.clip(i - offset - 127 + shift, 0, self.max_level)
            level = np.where(i <= limit_below, self.LIMIT_LEVEL, level)
            self._scale_luts[key] = (level.astype(np.int32) << 23).reshape(1, 256)
        return self._scale_luts[key]

    def coords(self, fx: NDArray[np.floating[Any]], fy: NDArray[np.floating[Any]],
               level: NDArray[np.integer[Any]]) -> tuple[F32, F32]:
        """Atlas coordinates of wrapped period fractions (fx, fy) ∈ [0, 1) at integer levels."""
        s = np.exp2(-np.arange(self.max_level + 1, dtype=np.float64))[np.clip(level, 0, self.max_level)]
        x = s * (fx * self.px + self.cx1)
        y = s * (fy * self.py + self.cy1)
        return x.astype(np.float32), y.astype(np.float32)

    def sample(self, fx: NDArray[np.floating[Any]], fy: NDArray[np.floating[Any]],
               level: NDArray[np.integer[Any]]) -> U8:
        """Bilinear samples at wrapped fractions and levels (for small pixel subsets)."""
        n = fx.size
        if n == 0:
            return np.zeros(0, np.uint8)
        x, y = self.coords(fx, fy, level)
        cols = 1024
        rows = -(-n // cols)
        mx = np.empty(rows * cols, np.float32)
        my = np.empty(rows * cols, np.float32)
        mx[:n], my[:n] = x, y
        mx[n:], my[n:] = self.cx1, self.cy1
        out = cv2.remap(self.atlas, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out, np.uint8).ravel()[:n]


# --------------------------------------------------------------------------------------- texture bake

_ATLAS_CACHE: dict[tuple[Any, ...], MipAtlas] = {}


def _cache_put(key: tuple[Any, ...], atlas: MipAtlas) -> None:
    """Keep the few most recent atlases: worlds built from the same textures share them (read-only)."""
    if len(_ATLAS_CACHE) >= 8:
        _ATLAS_CACHE.pop(next(iter(_ATLAS_CACHE)))
    _ATLAS_CACHE[key] = atlas


def _read_gray(path: Path) -> U8:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise WorldError(f"cannot read texture image {path}")
    if min(img.shape) < 32:
        raise WorldError(f"texture image {path} is too small ({img.shape[1]}x{img.shape[0]})")
    return np.asarray(img, np.uint8)


def _feather(dist: F32, width: float, rng: np.random.Generator) -> F32:
    """Patch alpha: 1 inside, smooth ramp to 0 over `width` px at a wobbly edge (no straight seams)."""
    size = dist.shape[0]
    c = (size - 1) / 2.0
    wob = rng.normal(0, 1, (6, 6)).astype(np.float32)
    wob = cv2.resize(wob, (size, size), interpolation=cv2.INTER_CUBIC) * np.float32(0.35 * width)
    a = np.clip((c - dist + wob) / np.float32(width), 0.0, 1.0)
    return np.asarray(a * a * (3 - 2 * a), np.float32)


_BAKE_CACHE: dict[tuple[Any, ...], U8] = {}


def bake_surface(tile: U8, src_gsd: float, out_gsd: float, size: int, seed: int,
                 patch_m: float = 0.8, rotate: bool = True) -> U8:
    """Seamless `size`×`size` canvas at `out_gsd` from random rotated/flipped/offset patches of `tile`.

    Seams are feathered with wobbly edges and blended so the local contrast is kept (variance-
    preserving), so no patch border and no repetition of the source tile is visible.
    """
    key = (hash(tile.tobytes()), tile.shape, src_gsd, out_gsd, size, seed, patch_m, rotate)
    if key in _BAKE_CACHE:
        return _BAKE_CACHE[key]
    rng = np.random.default_rng(seed)
    scale = src_gsd / out_gsd
    src = tile.astype(np.float32)
    if abs(scale - 1.0) > 1e-3:
        new = (max(8, round(tile.shape[1] * scale)), max(8, round(tile.shape[0] * scale)))
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
        src = np.asarray(cv2.resize(src, new, interpolation=interp), np.float32)
    sh, sw = src.shape
    mean = np.float32(src.mean())
    p = int(np.clip(round(patch_m / out_gsd), 64, min(sh, sw, size // 2)))
    feather = max(4.0, p / 8.0)
    jitter = int(p // 16)
    step = int(p - 2 * feather - 2 * jitter)  # neighbours always overlap beyond their feathered rims
    # start from the (seamless) source tiled at a random offset, so no flat area can show through
    reps = (-(-size // sh) + 1, -(-size // sw) + 1)
    oy0, ox0 = int(rng.integers(0, sh)), int(rng.integers(0, sw))
    canvas = np.ascontiguousarray(np.tile(src, reps)[oy0:oy0 + size, ox0:ox0 + size])
    yy, xx = np.mgrid[0:p, 0:p].astype(np.float32)
    c = (p - 1) / 2.0
    dist = np.maximum(np.abs(xx - c), np.abs(yy - c)) + np.float32(feather)
    n = math.ceil(size / step)
    order = [(i, j) for i in range(n) for j in range(n)]
    rng.shuffle(order)
    half = p // 2
    for i, j in order:
        cy = (i * step + int(rng.integers(-jitter, jitter + 1))) % size
        cx = (j * step + int(rng.integers(-jitter, jitter + 1))) % size
        ang = rng.uniform(0, 360) if rotate else 90.0 * int(rng.integers(0, 4))
        sx, sy = rng.uniform(0, sw), rng.uniform(0, sh)
        m = cv2.getRotationMatrix2D((c, c), ang, 1.0)
        m[:, 2] += np.array([sx - c, sy - c])
        patch = cv2.warpAffine(src, m, (p, p), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_WRAP)
        if rng.random() < 0.5:
            patch = patch[:, ::-1]
        a = _feather(dist, feather, rng)
        norm = np.sqrt((1 - a) ** 2 + a * a)
        y0, x0 = cy - half, cx - half
        if y0 >= 0 and x0 >= 0 and y0 + p <= size and x0 + p <= size:
            cur = canvas[y0:y0 + p, x0:x0 + p]
            cur[...] = mean + ((1 - a) * (cur - mean) + a * (patch - mean)) / norm
        else:  # the patch crosses the canvas border: wrap it (the canvas is periodic)
            ix = np.ix_((np.arange(p) + y0) % size, (np.arange(p) + x0) % size)
            cur = canvas[ix]
            canvas[ix] = mean + ((1 - a) * (cur - mean) + a * (patch - mean)) / norm
    out = canvas
    res = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if len(_BAKE_CACHE) > 6:
        _BAKE_CACHE.pop(next(iter(_BAKE_CACHE)))
    _BAKE_CACHE[key] = res
    return res


def bake_pattern(tile: U8, src_gsd: float, out_gsd: float, size: int) -> tuple[U8, float]:
    """Seamless canvas of a laid pattern (pavers, setts, tiles) at its true period and orientation.

    Random rotation and mixing (`bake_surface`) turns a paver course into a mosaic; a pattern is instead
    the (seamless) tile repeated. Its period is kept exact by giving the tile a power-of-two number of
    texels (the mip levels need it) and returning the canvas's own pixel size, the power-of-two
    resampling of the tile nearest to `out_gsd`: within a factor √2 of it, so the mip level that the
    renderer picks for `out_gsd` is at most half a level off."""
    th, tw = tile.shape
    period_m = 0.5 * (th + tw) * src_gsd  # a square tile of the mean side (photographed tiles are square)
    n = int(2 ** round(math.log2(max(period_m / out_gsd, 16.0))))
    n = min(n, size)
    key = ("pattern", hash(tile.tobytes()), tile.shape, n, size)
    if key not in _BAKE_CACHE:
        interp = cv2.INTER_AREA if n < min(th, tw) else cv2.INTER_CUBIC
        t = np.asarray(cv2.resize(tile, (n, n), interpolation=interp), np.uint8)
        reps = max(1, size // n)
        if len(_BAKE_CACHE) > 6:
            _BAKE_CACHE.pop(next(iter(_BAKE_CACHE)))
        _BAKE_CACHE[key] = np.ascontiguousarray(np.tile(t, (reps, reps)))
    return _BAKE_CACHE[key], period_m / n


#: the share of a surface's fine texture that rotor downwash moves, by the leading word of its file name
VEGETATION_BY_KIND = {"grass": 1.0, "soil": 0.4, "gravel": 0.5, "paving": 0.0, "asphalt": 0.0, "concrete": 0.0}


def vegetation_of(image: str) -> float:
    """Mobile share of a surface texture from its file name (grass 1, gravel on grass 0.5, soil with
    leaves and twigs 0.4, hard surfaces 0); 0.5 for a name of no known kind."""
    kind = Path(image).name.split("_", 1)[0].lower()
    return VEGETATION_BY_KIND.get(kind, 0.5)


def _periodic_blur(c: F32, sigma_px: float) -> F32:
    """Gaussian blur of a periodic image (done on a downscaled copy for large sigma)."""
    f = 1
    while sigma_px / (2 * f) >= 3.0 and c.shape[0] % (2 * f) == 0 and c.shape[1] % (2 * f) == 0:
        f *= 2
    small = cv2.resize(c, (c.shape[1] // f, c.shape[0] // f), interpolation=cv2.INTER_AREA) if f > 1 else c
    sig = sigma_px / f
    pad = math.ceil(3 * sig) + 2
    big = cv2.GaussianBlur(np.pad(small, pad, mode="wrap"), (0, 0), sig)
    if f == 1:
        return np.asarray(big[pad:-pad, pad:-pad], np.float32)
    up = cv2.resize(big, (big.shape[1] * f, big.shape[0] * f), interpolation=cv2.INTER_LINEAR)
    o = pad * f + (f - 1) // 2
    return np.asarray(up[o:o + c.shape[0], o:o + c.shape[1]], np.float32)


def highpass_modulation(canvas: U8, sigma_px: float, contrast: float = 1.0) -> U8:
    """Detail modulation canvas: canvas / blur(canvas), 128 = ×1, periodic blur."""
    c = canvas.astype(np.float32) + 4.0
    blur = _periodic_blur(c, sigma_px)
    ratio = 1.0 + contrast * (c / blur - 1.0)
    return np.clip(np.rint(128.0 * ratio), 0, 255).astype(np.uint8)


def mirror_canvas(img: U8, multiple: int) -> U8:
    """Seamless periodic canvas: the image and its mirror images (2W × 2H), cropped to a multiple."""
    h, w = img.shape
    h2, w2 = (h // multiple) * multiple, (w // multiple) * multiple
    if h2 < 16 or w2 < 16:
        raise WorldError(f"site image {w}x{h} is too small")
    oy, ox = (h - h2) // 2, (w - w2) // 2
    c = img[oy:oy + h2, ox:ox + w2]
    top = np.hstack([c, c[:, ::-1]])
    return np.ascontiguousarray(np.vstack([top, top[::-1]]))


# ------------------------------------------------------------------------------------------- objects

@dataclass
class Box:
    """A textured box standing on the ground (length along `yaw_deg` from north)."""

    name: str
    north: float
    east: float
    yaw_deg: float = 0.0
    length_m: float = 5.0
    width_m: float = 2.0
    height_m: float = 2.0
    texture: str = "textures/concrete_brushed_polyhaven-brushed_concrete.jpg"
    gsd_m_per_px: float = 0.003
    brightness: float = 1.0


@dataclass
class Patch:
    """A raised (height_m > 0) or sunken (height_m < 0) rectangular patch of the ground."""

    name: str
    north: float
    east: float
    yaw_deg: float = 0.0
    length_m: float = 1.0
    width_m: float = 1.0
    height_m: float = 0.1


@dataclass
class Light:
    """Directional sun for shading box faces and patch walls (the ground itself is the reference)."""

    azimuth_deg: float = 135.0
    elevation_deg: float = 50.0
    ambient: float = 0.45

    def to_sun_ned(self) -> F64:
        """Unit vector from the ground towards the sun (NED)."""
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])

    def shade(self, normal_ned: F64) -> F64:
        """Brightness factor of surfaces with these normals, relative to the flat ground (= 1)."""
        to_sun = self.to_sun_ned()
        lam = np.clip(np.asarray(normal_ned, np.float64) @ to_sun, 0.0, None)
        ground = self.ambient + (1 - self.ambient) * math.sin(math.radians(self.elevation_deg))
        out: F64 = (self.ambient + (1 - self.ambient) * lam) / ground
        return out


@dataclass
class LayerSpec:
    """One texture layer of a world file."""

    image: str
    gsd_m_per_px: float
    contrast: float = 1.0
    origin_px: tuple[float, float] | None = None  # site only: image (column, row) at world (0, 0)
    patch_m: float = 0.8  # surface only: size of the baked patches
    rotate: bool = True  # surface only: any-angle rotation (else right angles)
    pattern: bool = False  # surface only: a laid pattern (pavers, setts, tiles): tiled at its true period, never rotated
    yaw_deg: float = 0.0  # surface only: orientation of the texture's rows from north (a pattern's courses)
    vegetation: float | None = None  # surface only: share that downwash moves (0 hard .. 1 grass); None: by file name


@dataclass
class WorldSpec:
    """Everything a world file says (validated)."""

    site: LayerSpec
    surface: LayerSpec | None
    boxes: list[Box] = field(default_factory=list)
    patches: list[Patch] = field(default_factory=list)
    light: Light = field(default_factory=Light)
    seed: int = 0
    detail_size_px: int = 4096
    base_dir: Path | None = None
    slope_deg: float = 0.0  #: the ground is a plane through the datum at (0, 0) tilted by this much ...
    slope_toward_deg: float = 0.0  #: ... rising towards this bearing (from north)


# ---------------------------------------------------------------------------------------- validation

def _num(where: str, key: str, v: Any, lo: float | None = None, hi: float | None = None,
         positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise WorldError(f"{where}: '{key}' must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise WorldError(f"{where}: '{key}' must be > 0, got {v}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise WorldError(f"{where}: '{key}' = {v} is outside [{lo}, {hi}]")
    return float(v)


def _check_keys(where: str, table: dict[str, Any], required: set[str], optional: set[str]) -> None:
    for k in required:
        if k not in table:
            raise WorldError(f"{where}: missing key '{k}'")
    for k in table:
        if k not in required | optional:
            raise WorldError(f"{where}: unknown key '{k}'")


def _layer(where: str, t: Any, site: bool) -> LayerSpec:
    if not isinstance(t, dict):
        raise WorldError(f"{where} must be a table")
    opt = {"contrast", "origin_px"} if site else {"contrast", "patch_m", "rotate", "pattern", "yaw_deg", "vegetation"}
    _check_keys(where, t, {"image", "gsd_m_per_px"}, opt)
    if not isinstance(t["image"], str):
        raise WorldError(f"{where}: 'image' must be a path string")
    spec = LayerSpec(image=t["image"], gsd_m_per_px=_num(where, "gsd_m_per_px", t["gsd_m_per_px"], 1e-5, 10.0),
                     contrast=_num(where, "contrast", t.get("contrast", 1.0), 0.0, 3.0))
    if "origin_px" in t:
        o = t["origin_px"]
        if not isinstance(o, list) or len(o) != 2:
            raise WorldError(f"{where}: 'origin_px' must be [column, row]")
        spec.origin_px = (_num(where, "origin_px", o[0]), _num(where, "origin_px", o[1]))
    if "patch_m" in t:
        spec.patch_m = _num(where, "patch_m", t["patch_m"], 0.05, 20.0)
    if "rotate" in t:
        if not isinstance(t["rotate"], bool):
            raise WorldError(f"{where}: 'rotate' must be true or false")
        spec.rotate = t["rotate"]
    if "pattern" in t:
        if not isinstance(t["pattern"], bool):
            raise WorldError(f"{where}: 'pattern' must be true or false")
        spec.pattern = t["pattern"]
    if "yaw_deg" in t:
        spec.yaw_deg = _num(where, "yaw_deg", t["yaw_deg"], -360.0, 360.0)
    if "vegetation" in t:
        spec.vegetation = _num(where, "vegetation", t["vegetation"], 0.0, 1.0)
    return spec


def _objects(where: str, items: Any, kind: str) -> list[Any]:
    if not isinstance(items, list):
        raise WorldError(f"{where}: '{kind}' must be an array of tables ([[{kind}]])")
    out: list[Any] = []
    for i, t in enumerate(items):
        w = f"{where} {kind}[{i}]"
        if not isinstance(t, dict):
            raise WorldError(f"{w} must be a table")
        if kind == "box":
            opt = {"yaw_deg", "length_m", "width_m", "height_m", "texture", "gsd_m_per_px", "brightness"}
        else:
            opt = {"yaw_deg", "length_m", "width_m", "height_m"}
        _check_keys(w, t, {"name", "north", "east"}, opt)
        if not isinstance(t["name"], str) or not t["name"]:
            raise WorldError(f"{w}: 'name' must be a non-empty string")
        kw: dict[str, Any] = {"name": t["name"]}
        for k in ("north", "east", "yaw_deg"):
            if k in t:
                kw[k] = _num(w, k, t[k])
        for k in ("length_m", "width_m"):
            if k in t:
                kw[k] = _num(w, k, t[k], 0.01, 1000.0)
        if "height_m" in t:
            kw["height_m"] = _num(w, "height_m", t["height_m"], -100.0, 100.0)
            if kind == "box" and kw["height_m"] <= 0:
                raise WorldError(f"{w}: 'height_m' of a box must be > 0")
            if kind == "patch" and kw["height_m"] == 0:
                raise WorldError(f"{w}: 'height_m' of a patch must not be 0")
        if "texture" in t:
            if not isinstance(t["texture"], str):
                raise WorldError(f"{w}: 'texture' must be a path string")
            kw["texture"] = t["texture"]
        if "gsd_m_per_px" in t:
            kw["gsd_m_per_px"] = _num(w, "gsd_m_per_px", t["gsd_m_per_px"], 1e-5, 1.0)
        if "brightness" in t:
            kw["brightness"] = _num(w, "brightness", t["brightness"], 0.0, 4.0)
        out.append(Box(**kw) if kind == "box" else Patch(**kw))
    names = [o.name for o in out]
    if len(set(names)) != len(names):
        raise WorldError(f"{where}: duplicate {kind} names {names}")
    return out


def parse_world(data: dict[str, Any], where: str = "world", base_dir: Path | None = None) -> WorldSpec:
    """Validate a parsed world table; unknown keys and bad values are refused, naming the key."""
    _check_keys(where, data, {"site"}, {"surface", "box", "patch", "light", "seed", "detail_size_px", "relief"})
    spec = WorldSpec(site=_layer(f"{where} [site]", data["site"], True),
                     surface=_layer(f"{where} [surface]", data["surface"], False) if "surface" in data else None,
                     base_dir=base_dir)
    if "seed" in data:
        s = data["seed"]
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise WorldError(f"{where}: 'seed' must be a non-negative integer")
        spec.seed = s
    if "detail_size_px" in data:
        s = data["detail_size_px"]
        if s not in (512, 1024, 2048, 4096, 8192):
            raise WorldError(f"{where}: 'detail_size_px' must be one of 512, 1024, 2048, 4096, 8192")
        spec.detail_size_px = s
    spec.boxes = _objects(where, data.get("box", []), "box")
    spec.patches = _objects(where, data.get("patch", []), "patch")
    if "light" in data:
        t = data["light"]
        if not isinstance(t, dict):
            raise WorldError(f"{where} [light] must be a table")
        _check_keys(f"{where} [light]", t, set(), {"azimuth_deg", "elevation_deg", "ambient"})
        spec.light = Light(azimuth_deg=_num(where, "azimuth_deg", t.get("azimuth_deg", 135.0)),
                           elevation_deg=_num(where, "elevation_deg", t.get("elevation_deg", 50.0), 1.0, 90.0),
                           ambient=_num(where, "ambient", t.get("ambient", 0.45), 0.0, 1.0))
    if "relief" in data:
        t = data["relief"]
        if not isinstance(t, dict):
            raise WorldError(f"{where} [relief] must be a table")
        _check_keys(f"{where} [relief]", t, set(), {"slope_deg", "toward_deg"})
        spec.slope_deg = _num(where, "slope_deg", t.get("slope_deg", 0.0), 0.0, 30.0)
        spec.slope_toward_deg = _num(where, "toward_deg", t.get("toward_deg", 0.0), -360.0, 360.0)
    return spec


def resolve_path(p: str, base_dir: Path | None) -> Path:
    """A texture path: relative to the world file, absolute, or relative to the package assets."""
    path = Path(p)
    candidates = []
    if base_dir is not None and not path.is_absolute():
        candidates.append(base_dir / path)
    candidates.append(path)
    if not path.is_absolute():
        candidates.append(ASSETS / path)
    for c in candidates:
        if c.is_file():
            return c
    raise WorldError(f"texture {p!r} not found (looked in {', '.join(str(c) for c in candidates)})")


# --------------------------------------------------------------------------------------------- world

class World:
    """Ground layers as mip atlases, objects and patches; built from a `WorldSpec`."""

    def __init__(self, spec: WorldSpec, site_image: U8 | None = None, detail_image: U8 | None = None) -> None:
        self.spec = spec
        self.seed = spec.seed
        self.light = spec.light
        base = spec.base_dir
        # ---- site layer
        site = site_image if site_image is not None else _read_gray(resolve_path(spec.site.image, base))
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
        # ---- detail layer
        k = 0
        self.detail_shift = 0
        g_d_true: float | None = None
        if spec.surface is not None or detail_image is not None:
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
                tile = _read_gray(resolve_path(spec.surface.image, base))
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
        else:
            self.detail = MipAtlas(np.full((256, 256), 128, np.uint8))
        self.detail_gsd = g_d_true if g_d_true is not None else self.site_gsd / 2**self.detail_shift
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
        img = _read_gray(p)
        _num(str(p), "gsd", gsd_m_per_px, 1e-5, 10.0)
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
        tex = _read_gray(resolve_path(box.texture, self.spec.base_dir))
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
