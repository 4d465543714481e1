"""`MipAtlas`: a seamless periodic texture and its mip levels packed in one image, so that the renderer
samples any level of it with a single `cv2.remap` (the ground's site and detail layers, box faces)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]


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

