"""Per-camera precomputation of the renderer, once per calibration: every lens pixel's ray and angular
size, packed tile by tile (16×16 tiles that touch the lens circle, stored whole, tile after tile), the
tiles' and 4×4 blocks' ray cones, and the unpacking of packed pixels back into the camera image."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.sim.render.state import COLS, F64, TILE, U8
from companion.vision.camera import CameraModel, calibration_hash


def pixel_rays(camera: CameraModel, px: F64) -> tuple[F64, F64]:
    """Unit rays of pixels (N×2, image coordinates) and their angular size in radians: the largest
    singular value of d(ray)/d(pixel), from forward differences (the footprint that picks a mip level)."""
    rays, _ = camera.unproject(px)
    ju = camera.unproject(px + np.array([1.0, 0.0]))[0] - rays
    jv = camera.unproject(px + np.array([0.0, 1.0]))[0] - rays
    a, b, c = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
    return rays, np.sqrt(0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b))


_PRECOMPUTED: dict[str, dict[str, Any]] = {}


def precompute(camera: CameraModel) -> dict[str, Any]:
    """Per-camera arrays (rays, pixel footprints, packing, tile cones); computed once per calibration.

    Packing: every 16×16 tile that holds a lens pixel (and, per row of tiles, every tile between the
    first and the last such tile) is stored whole, tile after tile, row-major inside the tile; a tile's
    pixels outside the lens or the image borrow a lens pixel's ray and are blacked out at the end."""
    key = f"{calibration_hash(camera)}:{camera.width}x{camera.height}"
    if key in _PRECOMPUTED:
        return _PRECOMPUTED[key]
    W = camera.width
    mask = camera.valid_mask()
    if not mask.any():
        raise ValueError(f"camera {camera.name!r} has no valid pixels")
    tl, tile_rows, u, v, valid = _pack_tiles(mask)
    n_all = tl.shape[0]
    rows = v.size // COLS
    flat = v.astype(np.int64) * W + u
    rays, alpha = pixel_rays(camera, np.stack([u, v], axis=1).astype(np.float64))
    theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    # tile cones (axis, half-angle) holding the rays of each tile
    rt = rays.reshape(n_all, TILE * TILE, 3)
    axis = rt.sum(1)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = np.arccos(np.clip((rt * axis[:, None, :]).sum(2).min(1), -1.0, 1.0)) + 1e-4
    block_tiles, b_start, b_len, b_axis, b_half = _block_cones(tl, -(-W // TILE), axis, half)
    # chart p = (x/z, y/z) (|z| kept >= 1e-6: a direction change of at most 1e-6 rad)
    z = np.where(np.abs(rays[:, 2]) < 1e-6, np.where(rays[:, 2] < 0, -1e-6, 1e-6), rays[:, 2])

    def plane(x: NDArray[Any], dtype: Any = np.float32) -> NDArray[Any]:
        return np.ascontiguousarray(x.astype(dtype).reshape(rows, COLS))

    pre: dict[str, Any] = {
        "mask": mask, "rows": rows, "flat": flat, "valid": plane(valid * 255, np.uint8),
        "px": plane(rays[:, 0] / z), "py": plane(rays[:, 1] / z), "z": plane(z), "beta": plane(alpha / (z * np.abs(z))),
        "alpha": plane(alpha),
        # the same four per tile, side by side: what a box's candidate tiles gather in one go
        "tile_planes": np.ascontiguousarray(np.stack([rays[:, 0] / z, rays[:, 1] / z, z, alpha], axis=1)
                                            .astype(np.float32).reshape(n_all, TILE * TILE, 4).transpose(0, 2, 1)),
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


def _pack_tiles(mask: NDArray[np.bool_]) -> tuple[NDArray[np.int64], list[tuple[int, int, int, int]], NDArray[np.int64],
                                                  NDArray[np.int64], NDArray[np.bool_]]:
    """The packing of a lens mask: the tiles stored (tile row, tile column; whole packed rows, the extra
    tiles repeating the last), per row of tiles (tile row, first column, last column, first packed
    index), and per packed pixel its image column, row and whether it is a lens pixel (the others
    borrow the first lens pixel of their tile, or of the image)."""
    H, W = mask.shape
    T = TILE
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
    per_row = COLS // (T * T)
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
    return tl, tile_rows, u, v, valid.ravel()


def _block_cones(tl: NDArray[np.int64], ntx: int, axis: F64, half: F64) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                                                            NDArray[np.int64], F64, F64]:
    """Blocks of 4×4 tiles with cones holding their tiles' cones: the tiles sorted by block, each
    block's first index and length in that order, its cone's axis and half-angle."""
    bid = (tl[:, 0] // 4) * (-(-ntx // 4)) + tl[:, 1] // 4
    block_tiles = np.argsort(bid, kind="stable")
    b_sorted = bid[block_tiles]
    b_start = np.flatnonzero(np.r_[True, b_sorted[1:] != b_sorted[:-1]])
    b_len = np.diff(np.r_[b_start, tl.shape[0]])
    b_axis = np.add.reduceat(axis[block_tiles], b_start, axis=0)
    b_axis /= np.linalg.norm(b_axis, axis=1, keepdims=True)
    spread = np.arccos(np.clip((axis[block_tiles] * np.repeat(b_axis, b_len, axis=0)).sum(1), -1.0, 1.0))
    b_half = np.maximum.reduceat(spread + half[block_tiles], b_start) + 1e-4
    return block_tiles, b_start, b_len, b_axis, b_half


def unpack(pre: dict[str, Any], camera: CameraModel, packed: U8) -> U8:
    """The camera image from the packed tiles (pixels of no tile are black)."""
    H, W = camera.height, camera.width
    T = TILE
    img = np.zeros((H, W), np.uint8)
    flat = packed.reshape(-1)
    for ty, tx0, tx1, p0 in pre["tile_rows"]:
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
