"""Undistortion of a lens image to a virtual pinhole image, as one precomputed `cv2.remap`.

The virtual camera shares the real camera's centre and optical axis (camera z), has square pixels and
the requested horizontal field of view; its principal point is the image centre. The map is built once
(fixed-point maps, so each frame costs one remap).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.vision.camera import CameraModel


class Undistorter:
    """Resample a lens image into a virtual pinhole image (`apply`) and give that image's rays (`rays`)."""

    def __init__(self, model: CameraModel, width: int, height: int, fov_deg: float) -> None:
        if width < 2 or height < 2:
            raise ValueError(f"virtual image must be at least 2x2 px, got {width}x{height}")
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"virtual pinhole field of view must be in (0, 180) deg, got {fov_deg}")
        self.model = model
        self.width = int(width)
        self.height = int(height)
        self.fov_deg = float(fov_deg)
        f = (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        self.K: NDArray[np.float64] = np.array(
            [[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])
        self._K_inv = np.linalg.inv(self.K)
        vv, uu = np.mgrid[0:self.height, 0:self.width]
        px = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
        src, ok = model.project(self.rays(px))
        lens = model.valid_mask()
        iu = np.clip(np.rint(src[:, 0]), 0, model.width - 1).astype(np.intp)
        iv = np.clip(np.rint(src[:, 1]), 0, model.height - 1).astype(np.intp)
        ok &= lens[iv, iu]
        # bilinear sampling must stay inside the source image
        ok &= (src[:, 0] >= 0.0) & (src[:, 0] <= model.width - 1) & (src[:, 1] >= 0.0) & (src[:, 1] <= model.height - 1)
        self.valid: NDArray[np.bool_] = ok.reshape(self.height, self.width)
        mx = np.where(ok, src[:, 0], -10.0).astype(np.float32).reshape(self.height, self.width)
        my = np.where(ok, src[:, 1], -10.0).astype(np.float32).reshape(self.height, self.width)
        self._map1, self._map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)

    def apply(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Virtual pinhole image of a lens image (pixels outside the lens image are 0)."""
        if image.shape[:2] != (self.model.height, self.model.width):
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, camera "
                             f"{self.model.name!r} is {self.model.width}x{self.model.height}")
        out = cv2.remap(image, self._map1, self._map2, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.asarray(out, dtype=np.uint8)

    def rays(self, px: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N,2) virtual pixels -> (N,3) unit rays in the camera frame."""
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        h = np.column_stack([p, np.ones(len(p))]) @ self._K_inv.T
        out: NDArray[np.float64] = h / np.linalg.norm(h, axis=1, keepdims=True)
        return out
