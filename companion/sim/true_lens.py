"""The true lens of a simulated flight: the camera the renderer draws with, which differs from the
calibration the app loads by the field profile's `Lens` component (companion.sim.field)."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.sim.field import Lens
from companion.vision.camera import CameraModel, pixel_mask

F64 = NDArray[np.float64]
BoolA = NDArray[np.bool_]
_STEP, _PAD = 4, 16  #: spacing and margin (px) of the lens residual's table


class LensCamera:
    """The true lens: a nominal calibration whose pixels are moved by a focal scale about the image
    centre, a principal-point offset and a smooth residual field (a few low-order sinusoids of the given
    RMS). Offers the CameraModel interface, so the renderer can render with it while the app keeps the
    nominal model."""

    def __init__(self, nominal: CameraModel, lens: Lens, rng: np.random.Generator) -> None:
        self.nominal = nominal
        self.lens = lens
        self.name = f"{nominal.name}+lens"
        self.width, self.height = nominal.width, nominal.height
        self._c = np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0])
        self._k = 1.0 + lens.focal_pct / 100.0
        self._d = np.array([lens.centre_dx_px, lens.centre_dy_px])
        n = 4  # residual modes per axis, wavelengths of a half to two image widths
        self._wk = rng.uniform(0.5, 2.0, (2, n, 2)) * 2 * math.pi / max(self.width, self.height)
        self._wk *= rng.choice([-1.0, 1.0], (2, n, 2))
        self._ph = rng.uniform(0, 2 * math.pi, (2, n))
        amp = rng.uniform(0.5, 1.0, (2, n))
        # a sum of sinusoids sum a_i sin(.) has RMS sqrt(sum a_i^2 / 2); residual_px is the RMS length
        self._amp = amp * lens.residual_px / math.sqrt(float((amp ** 2).sum()) / 2.0)
        self._mask: BoolA | None = None
        self._table: NDArray[np.float32] | None = None

    def residual_exact(self, uv: F64) -> F64:
        """The residual displacement (px) at nominal pixel positions (N, 2), from its sinusoids."""
        out = np.empty_like(uv)
        u, v = uv[:, 0:1], uv[:, 1:2]
        for ax in range(2):
            arg = u * self._wk[ax, :, 0] + v * self._wk[ax, :, 1] + self._ph[ax]
            out[:, ax] = (np.sin(arg) * self._amp[ax]).sum(axis=1)
        return out

    def residual(self, uv: F64) -> F64:
        """The residual displacement (px) at nominal pixel positions (N, 2): bilinear in a 4-px table of
        residual_exact (the field's shortest wavelength is half the image: the table is exact to 1e-4 of
        its amplitude), so that the renderer's per-pixel tables take seconds, not minutes."""
        if self._table is None:
            gy, gx = np.mgrid[-_PAD:self.height + _PAD + _STEP:_STEP, -_PAD:self.width + _PAD + _STEP:_STEP]
            grid = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)
            self._table = self.residual_exact(grid).reshape(gy.shape[0], gy.shape[1], 2).astype(np.float32)
        n = uv.shape[0]
        cols = 1024
        rows = -(-n // cols)
        m = np.zeros((rows * cols, 2), np.float32)
        m[:n] = (uv + _PAD) / _STEP
        m = m.reshape(rows, cols, 2)
        out = cv2.remap(self._table, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.asarray(out.reshape(-1, 2)[:n], np.float64)

    def to_true(self, uv: F64) -> F64:
        """Nominal-model pixels -> where the true lens puts them."""
        return self._c + self._k * (uv - self._c) + self._d + self.residual(uv)

    def to_nominal(self, uv: F64) -> F64:
        """Inverse of to_true (fixed point; the residual is small and smooth)."""
        x = self._c + (uv - self._c - self._d) / self._k
        for _ in range(2):  # the residual's gradient is ~0.01 px/px: two steps leave < 1e-4 px
            x = self._c + (uv - self._c - self._d - self.residual(x)) / self._k
        return x

    def calibration_params(self) -> dict[str, Any]:
        """The nominal calibration's parameters and the lens' own (a hash of them keys the renderer's tables)."""
        params: dict[str, Any] = getattr(self.nominal, "calibration_params", dict)()
        return {**params, "true_lens": self.lens.as_dict(), "residual_seed": self._ph.tolist()}

    def project(self, pts_cam: NDArray[Any]) -> tuple[F64, BoolA]:
        """(N,3) camera-frame points -> where the true lens images them, and validity."""
        uv, ok = self.nominal.project(pts_cam)
        t = self.to_true(uv)
        inside = (t[:, 0] >= -0.5) & (t[:, 0] <= self.width - 0.5) & (t[:, 1] >= -0.5) & (t[:, 1] <= self.height - 0.5)
        return t, ok & inside

    def unproject(self, px: NDArray[Any]) -> tuple[F64, BoolA]:
        """(N,2) true-lens pixels -> unit rays in the camera frame, and validity."""
        return self.nominal.unproject(self.to_nominal(np.asarray(px, np.float64).reshape(-1, 2)))

    def valid_mask(self) -> BoolA:
        """(H,W) True where a pixel of the true lens sees through it."""
        if self._mask is None:
            self._mask = pixel_mask(self.unproject, self.width, self.height)
        return self._mask.copy()
