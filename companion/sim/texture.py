"""Texture baking for the world's layers and objects: a surface photograph baked into a large seamless
canvas from randomly rotated, flipped and offset patches (`bake_surface`), a laid pattern repeated at
its true period (`bake_pattern`), the detail layer's high-pass modulation, the site photo's mirrored
periodic canvas, and the share of a surface that rotor downwash moves (`vegetation_of`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.sim.worldspec import WorldError

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


def read_gray(path: Path) -> U8:
    """A texture image as 8-bit grey; a clear error if it is missing, unreadable or tiny."""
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
    dist = np.maximum(np.abs(xx - (p - 1) / 2.0), np.abs(yy - (p - 1) / 2.0)) + np.float32(feather)
    n = math.ceil(size / step)
    order = [(i, j) for i in range(n) for j in range(n)]
    rng.shuffle(order)
    half = p // 2
    for i, j in order:
        cy = (i * step + int(rng.integers(-jitter, jitter + 1))) % size
        cx = (j * step + int(rng.integers(-jitter, jitter + 1))) % size
        patch = _random_patch(src, rng, p, rotate)
        _blend(canvas, patch, _feather(dist, feather, rng), cy - half, cx - half, mean)
    out = canvas
    res = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if len(_BAKE_CACHE) > 6:
        _BAKE_CACHE.pop(next(iter(_BAKE_CACHE)))
    _BAKE_CACHE[key] = res
    return res


def _random_patch(src: F32, rng: np.random.Generator, p: int, rotate: bool) -> F32:
    """A p×p patch of the (periodic) source at a random offset, turned by a random angle (or a right
    angle) and mirrored half the time."""
    sh, sw = src.shape
    c = (p - 1) / 2.0
    ang = rng.uniform(0, 360) if rotate else 90.0 * int(rng.integers(0, 4))
    sx, sy = rng.uniform(0, sw), rng.uniform(0, sh)
    m = cv2.getRotationMatrix2D((c, c), ang, 1.0)
    m[:, 2] += np.array([sx - c, sy - c])
    patch = np.asarray(cv2.warpAffine(src, m, (p, p), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_WRAP), np.float32)
    if rng.random() < 0.5:
        patch = patch[:, ::-1]
    return patch


def _blend(canvas: F32, patch: F32, a: F32, y0: int, x0: int, mean: np.float32) -> None:
    """Blend a patch into the periodic canvas at (y0, x0) with alpha `a`, keeping the local contrast
    (variance-preserving: deviations from the mean divided by the norm of the two weights)."""
    p, size = patch.shape[0], canvas.shape[0]
    norm = np.sqrt((1 - a) ** 2 + a * a)
    if y0 >= 0 and x0 >= 0 and y0 + p <= size and x0 + p <= size:
        cur = canvas[y0:y0 + p, x0:x0 + p]
        cur[...] = mean + ((1 - a) * (cur - mean) + a * (patch - mean)) / norm
    else:  # the patch crosses the canvas border: wrap it (the canvas is periodic)
        ix = np.ix_((np.arange(p) + y0) % size, (np.arange(p) + x0) % size)
        cur = canvas[ix]
        canvas[ix] = mean + ((1 - a) * (cur - mean) + a * (patch - mean)) / norm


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
