"""Camera models: exact projection and unprojection for the fisheye and pinhole lenses.

Three models share one interface (`CameraModel`):

* `OcamModel` — Scaramuzza's omnidirectional polynomial (OCamCalib, thesis eq. 3.1),
* `KannalaBrandtModel` — OpenCV's fisheye model,
* `PinholeModel` — pinhole with radial-tangential (Brown–Conrady) distortion.

The public API always uses the OpenCV camera frame (x right, y down, z along the optical axis, see
companion/geometry.py) and pixel coordinates whose integers are pixel centres (the `cv2.remap`
convention): pixel (0, 0) covers [-0.5, 0.5]².

Calibrations are TOML files (config/cameras/<name>.toml; copies ship in companion/assets/cameras so an
installed package finds them). Every field is required, unknown fields are refused, and every number
must be finite: a bad file raises `CalibrationError` naming the field.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.errors import CalibrationError

F64 = NDArray[np.float64]
BoolA = NDArray[np.bool_]

#: Where named calibrations are looked up, in order (repo checkout first, then the package copy).
_PACKAGE_CAMERAS = Path(__file__).resolve().parent.parent / "assets" / "cameras"
_REPO_CAMERAS = Path(__file__).resolve().parent.parent.parent / "config" / "cameras"


def pixel_mask(unproject: Callable[[F64], tuple[F64, BoolA]], width: int, height: int) -> BoolA:
    """(H,W) True where a pixel centre unprojects to a valid ray (any camera's `unproject`)."""
    vv, uu = np.mgrid[0:height, 0:width]
    px = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    _, ok = unproject(px)
    return ok.reshape(height, width)


@runtime_checkable
class CameraModel(Protocol):
    """What every lens model offers: exact projection, unprojection and the lens image mask."""

    name: str
    width: int
    height: int

    def project(self, pts_cam: NDArray[Any]) -> tuple[F64, BoolA]:
        """(N,3) camera-frame points -> (N,2) pixels and (N,) validity."""
        ...

    def unproject(self, px: NDArray[Any]) -> tuple[F64, BoolA]:
        """(N,2) pixels -> (N,3) unit rays in the camera frame and (N,) validity."""
        ...

    def valid_mask(self) -> BoolA:
        """(H,W) True where a pixel lies inside the lens image."""
        ...


def _as_points(pts: ArrayLike, dim: int, what: str) -> F64:
    a = np.asarray(pts, dtype=np.float64)
    if a.ndim == 1 and a.shape[0] == dim:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{what} must have shape (N,{dim}), got {a.shape}")
    return a


class _Base:
    """Shared plumbing: image size, in-image test and the cached lens mask."""

    kind: str = ""

    def __init__(self, name: str, width: int, height: int, params: dict[str, Any]) -> None:
        self.name = name
        self.width = int(width)
        self.height = int(height)
        self._params = dict(params)
        self._mask: BoolA | None = None

    def calibration_params(self) -> dict[str, Any]:
        """Every parameter that defines the model (what `calibration_hash` hashes)."""
        return {"model": self.kind, "width": self.width, "height": self.height, **self._params}

    def _in_image(self, uv: F64) -> BoolA:
        u, v = uv[:, 0], uv[:, 1]
        ok: BoolA = (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)
        return ok

    def project(self, pts_cam: NDArray[Any]) -> tuple[F64, BoolA]:  # pragma: no cover - overridden
        raise NotImplementedError

    def unproject(self, px: NDArray[Any]) -> tuple[F64, BoolA]:  # pragma: no cover - overridden
        raise NotImplementedError

    def valid_mask(self) -> BoolA:
        """(H,W) True where the pixel centre unprojects to a ray inside the lens' field of view."""
        if self._mask is None:
            self._mask = pixel_mask(self.unproject, self.width, self.height)
        return self._mask.copy()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, {self.width}x{self.height})"


class OcamModel(_Base):
    """Scaramuzza omnidirectional model (OCamCalib, thesis eq. 3.1).

    Sensor-plane point p' = A⁻¹ (p − (xc, yc)), with A = [[c, d], [e, 1]] and p = (column, row).
    The back-projected ray, in OCamCalib's frame, is (p'x, p'y, a0 + a2ρ² + a3ρ³ + a4ρ⁴) with ρ = |p'|;
    OCamCalib's z points away from the scene (a0 < 0), so the OpenCV-frame ray is (p'x, p'y, −f(ρ)).
    `invpol` (ascending powers of the elevation angle atan2(z_ocam, r)) gives ρ for projection; it is
    checked against the forward polynomial at load and refined by Newton steps, so projection inverts
    unprojection exactly.
    """

    kind = "ocam"

    def __init__(self, name: str, width: int, height: int, *, xc: float, yc: float, c: float, d: float,
                 e: float, a0: float, a2: float, a3: float, a4: float, invpol: list[float],
                 max_fov_deg: float) -> None:
        super().__init__(name, width, height, dict(xc=xc, yc=yc, c=c, d=d, e=e, a0=a0, a2=a2, a3=a3,
                                                   a4=a4, invpol=list(invpol), max_fov_deg=max_fov_deg))
        if a0 >= 0.0:
            raise CalibrationError(f"{name}: field 'a0' must be negative (OCamCalib sign convention)")
        det = c - d * e
        if abs(det) < 1e-6:
            raise CalibrationError(f"{name}: fields 'c', 'd', 'e' give a singular affine matrix")
        if not 0.0 < max_fov_deg < 360.0:
            raise CalibrationError(f"{name}: field 'max_fov_deg' must be in (0, 360)")
        self.xc, self.yc = float(xc), float(yc)
        self.A = np.array([[c, d], [e, 1.0]])
        self.A_inv = np.linalg.inv(self.A)
        # forward polynomial in the OpenCV sign: z_cv(rho) = -(a0 + a2 rho^2 + a3 rho^3 + a4 rho^4)
        self._fz = np.array([-a0, 0.0, -a2, -a3, -a4])  # ascending
        self._dfz = np.array([0.0, -2.0 * a2, -3.0 * a3, -4.0 * a4])
        self.theta_max = math.radians(max_fov_deg) / 2.0
        self.rho_max = self._rho_at_angle(self.theta_max)
        self.invpol = np.asarray(invpol, dtype=np.float64)
        if self.invpol.size < 2:
            raise CalibrationError(f"{name}: field 'invpol' needs at least 2 coefficients")
        self._check_invpol()

    # -- forward polynomial helpers
    def _z(self, rho: F64) -> F64:
        return np.polynomial.polynomial.polyval(rho, self._fz)

    def _dz(self, rho: F64) -> F64:
        return np.polynomial.polynomial.polyval(rho, self._dfz)

    def _angle(self, rho: F64) -> F64:
        """Angle from the optical axis of the ray at sensor radius rho."""
        return np.arctan2(rho, self._z(rho))

    def _rho_at_angle(self, theta: float) -> float:
        """Sensor radius at which the ray leaves the optical axis by `theta` (must be monotonic up to it)."""
        grid = np.linspace(0.0, 4.0 * max(self.width, self.height), 20001)
        ang = self._angle(grid)
        above = np.nonzero(ang >= theta)[0]
        if above.size == 0:
            raise CalibrationError(f"{self.name}: the forward polynomial never reaches max_fov_deg/2")
        k = int(above[0])
        if k == 0 or np.any(np.diff(ang[: k + 1]) <= 0.0):
            raise CalibrationError(f"{self.name}: the forward polynomial is not monotonic inside max_fov_deg")
        lo, hi = grid[k - 1], grid[k]
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if float(self._angle(np.array([mid]))[0]) < theta:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def _check_invpol(self) -> None:
        rho = np.linspace(0.0, self.rho_max, 2001)
        elev = np.arctan2(-self._z(rho), rho)  # OCamCalib's theta = atan(z_ocam / r)
        err = np.abs(np.polynomial.polynomial.polyval(elev, self.invpol) - rho)
        if not np.all(np.isfinite(err)) or err.max() > 2.0:
            raise CalibrationError(
                f"{self.name}: field 'invpol' does not invert the forward polynomial "
                f"(error up to {float(np.nanmax(err)):.2f} px inside the field of view)")

    def unproject(self, px: NDArray[Any]) -> tuple[F64, BoolA]:
        uv = _as_points(px, 2, "pixels")
        q = (uv - np.array([self.xc, self.yc])) @ self.A_inv.T
        rho = np.hypot(q[:, 0], q[:, 1])
        ray = np.column_stack([q, self._z(rho)])
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        ok = (rho <= self.rho_max) & self._in_image(uv)
        return ray, ok

    def project(self, pts_cam: NDArray[Any]) -> tuple[F64, BoolA]:
        p = _as_points(pts_cam, 3, "points")
        r = np.hypot(p[:, 0], p[:, 1])
        norm = np.hypot(r, p[:, 2])
        safe = np.where(norm > 0.0, norm, 1.0)
        rn: F64 = r / safe
        zn: F64 = p[:, 2] / safe
        theta = np.arctan2(r, p[:, 2])
        rho: F64 = np.asarray(np.polynomial.polynomial.polyval(np.arctan2(-p[:, 2], r), self.invpol),
                              dtype=np.float64)
        # Newton on g(rho) = r * z(rho) - z * rho (the ray through rho is parallel to the point)
        for _ in range(4):
            g = rn * self._z(rho) - zn * rho
            dg = rn * self._dz(rho) - zn
            rho = rho - g / np.where(np.abs(dg) > 1e-12, dg, 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 0.0, rho / np.where(r > 0.0, r, 1.0), 0.0)
        q = p[:, :2] * s[:, None]
        uv = q @ self.A.T + np.array([self.xc, self.yc])
        ok = (norm > 0.0) & (theta <= self.theta_max) & np.isfinite(uv).all(axis=1) & self._in_image(uv)
        return uv, ok


class _FocalModel(_Base):
    """A model with focal lengths and a principal point (px): fx and fy must be positive."""

    def __init__(self, name: str, width: int, height: int, params: dict[str, Any]) -> None:
        super().__init__(name, width, height, params)
        fx, fy = params["fx"], params["fy"]
        if fx <= 0 or fy <= 0:
            raise CalibrationError(f"{name}: fields 'fx' and 'fy' must be positive")
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(params["cx"]), float(params["cy"])


class KannalaBrandtModel(_FocalModel):
    """OpenCV fisheye (Kannala–Brandt): θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸), pixel = f·θd·(x, y)/r + c.

    Unlike cv2.fisheye it uses θ = atan2(r, z), so rays beyond 90° (a 185° lens) are handled.
    """

    kind = "kannala_brandt"

    def __init__(self, name: str, width: int, height: int, *, fx: float, fy: float, cx: float, cy: float,
                 k1: float, k2: float, k3: float, k4: float, max_fov_deg: float) -> None:
        super().__init__(name, width, height, dict(fx=fx, fy=fy, cx=cx, cy=cy, k1=k1, k2=k2, k3=k3, k4=k4,
                                                   max_fov_deg=max_fov_deg))
        if not 0.0 < max_fov_deg < 360.0:
            raise CalibrationError(f"{name}: field 'max_fov_deg' must be in (0, 360)")
        self.k = np.array([k1, k2, k3, k4], dtype=np.float64)
        self.theta_max = math.radians(max_fov_deg) / 2.0
        th = np.linspace(0.0, self.theta_max, 5001)
        if np.any(self._dtheta_d(th) <= 0.0):
            raise CalibrationError(f"{name}: fields 'k1'..'k4' make θd(θ) non-monotonic inside max_fov_deg")
        self.theta_d_max = float(self._theta_d(np.array([self.theta_max]))[0])

    def _theta_d(self, th: F64) -> F64:
        t2 = th * th
        k1, k2, k3, k4 = self.k
        return th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _dtheta_d(self, th: F64) -> F64:
        t2 = th * th
        k1, k2, k3, k4 = self.k
        return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def project(self, pts_cam: NDArray[Any]) -> tuple[F64, BoolA]:
        p = _as_points(pts_cam, 3, "points")
        r = np.hypot(p[:, 0], p[:, 1])
        th = np.arctan2(r, p[:, 2])
        td = self._theta_d(th)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 0.0, td / np.where(r > 0.0, r, 1.0), 0.0)
        uv = np.column_stack([self.fx * p[:, 0] * s + self.cx, self.fy * p[:, 1] * s + self.cy])
        ok = (np.hypot(r, p[:, 2]) > 0.0) & (th <= self.theta_max) & self._in_image(uv)
        return uv, ok

    def unproject(self, px: NDArray[Any]) -> tuple[F64, BoolA]:
        uv = _as_points(px, 2, "pixels")
        xd = (uv[:, 0] - self.cx) / self.fx
        yd = (uv[:, 1] - self.cy) / self.fy
        td = np.hypot(xd, yd)
        inside = td <= self.theta_d_max
        tdc = np.minimum(td, self.theta_d_max)
        th = tdc.copy()
        for _ in range(30):
            step = (self._theta_d(th) - tdc) / self._dtheta_d(th)
            th -= step
            if np.all(np.abs(step) < 1e-15):
                break
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(td > 0.0, np.sin(th) / np.where(td > 0.0, td, 1.0), 1.0)
        ray = np.column_stack([xd * s, yd * s, np.cos(th)])
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        return ray, inside & self._in_image(uv)


class PinholeModel(_FocalModel):
    """Pinhole with radial-tangential distortion (OpenCV's k1, k2, p1, p2, k3)."""

    kind = "pinhole"

    def __init__(self, name: str, width: int, height: int, *, fx: float, fy: float, cx: float, cy: float,
                 k1: float, k2: float, p1: float, p2: float, k3: float) -> None:
        super().__init__(name, width, height, dict(fx=fx, fy=fy, cx=cx, cy=cy, k1=k1, k2=k2, p1=p1, p2=p2,
                                                   k3=k3))
        self.k1, self.k2, self.p1, self.p2, self.k3 = float(k1), float(k2), float(p1), float(p2), float(k3)
        # radius (normalised, undistorted) up to which the radial map r -> r*L(r) keeps increasing
        corner = math.hypot(max(cx, width - cx) / fx, max(cy, height - cy) / fy)
        rr = np.linspace(0.0, 3.0 * corner, 30001)
        r2 = rr * rr
        dr = 1.0 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3
        bad = np.nonzero(dr <= 0.05)[0]
        self.r_max = float(rr[bad[0]] * 0.98) if bad.size else float(rr[-1])
        # the distorted radius of the image corners must be reachable inside that range
        rd_max = self.r_max * (1 + k1 * self.r_max**2 + k2 * self.r_max**4 + k3 * self.r_max**6)
        if rd_max < corner * 0.999:
            raise CalibrationError(f"{name}: fields 'k1', 'k2', 'k3' fold the image back inside its corners")

    def _distort(self, x: F64, y: F64) -> tuple[F64, F64]:
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return xd, yd

    def project(self, pts_cam: NDArray[Any]) -> tuple[F64, BoolA]:
        p = _as_points(pts_cam, 3, "points")
        front = p[:, 2] > 1e-12
        z = np.where(front, p[:, 2], 1.0)
        x, y = p[:, 0] / z, p[:, 1] / z
        xd, yd = self._distort(x, y)
        uv = np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy])
        ok = front & (np.hypot(x, y) <= self.r_max) & self._in_image(uv)
        return uv, ok

    def unproject(self, px: NDArray[Any]) -> tuple[F64, BoolA]:
        uv = _as_points(px, 2, "pixels")
        xd = (uv[:, 0] - self.cx) / self.fx
        yd = (uv[:, 1] - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        k1, k2, k3, p1, p2 = self.k1, self.k2, self.k3, self.p1, self.p2
        for _ in range(50):  # Newton on the 2-D distortion map
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            drad = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2  # d radial / d r2
            fx_, fy_ = self._distort(x, y)
            ex, ey = fx_ - xd, fy_ - yd
            j11 = radial + 2 * x * x * drad + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            j21 = 2 * x * y * drad + 2 * p1 * x + 2 * p2 * y
            j22 = radial + 2 * y * y * drad + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j21
            dx = (j22 * ex - j12 * ey) / det
            dy = (-j21 * ex + j11 * ey) / det
            x -= dx
            y -= dy
            if np.all(np.hypot(dx, dy) < 1e-14):
                break
        fx_, fy_ = self._distort(x, y)
        resid = np.hypot(fx_ - xd, fy_ - yd)
        ray = np.column_stack([x, y, np.ones_like(x)])
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        ok = (resid < 1e-9) & (np.hypot(x, y) <= self.r_max) & self._in_image(uv)
        return ray, ok


# ----------------------------------------------------------------------------------------------- loading

_COMMON = {"model": str, "width": int, "height": int}
_FIELDS: dict[str, dict[str, type]] = {
    "ocam": {"xc": float, "yc": float, "c": float, "d": float, "e": float, "a0": float, "a2": float,
             "a3": float, "a4": float, "invpol": list, "max_fov_deg": float},
    "kannala_brandt": {"fx": float, "fy": float, "cx": float, "cy": float, "k1": float, "k2": float,
                       "k3": float, "k4": float, "max_fov_deg": float},
    "pinhole": {"fx": float, "fy": float, "cx": float, "cy": float, "k1": float, "k2": float, "p1": float,
                "p2": float, "k3": float},
}
_CLASSES: dict[str, type[_Base]] = {"ocam": OcamModel, "kannala_brandt": KannalaBrandtModel,
                                     "pinhole": PinholeModel}


def _check_number(name: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CalibrationError(f"{name}: field '{key}' must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise CalibrationError(f"{name}: field '{key}' is not finite ({value})")
    return float(value)


def camera_from_dict(data: dict[str, Any], name: str = "camera") -> CameraModel:
    """Build a camera model from a parsed calibration table; refuses missing, extra or bad fields."""
    model = data.get("model")
    if model is None:
        raise CalibrationError(f"{name}: missing field 'model' (one of {sorted(_FIELDS)})")
    if model not in _FIELDS:
        raise CalibrationError(f"{name}: field 'model' is {model!r}, expected one of {sorted(_FIELDS)}")
    spec = {**_COMMON, **_FIELDS[model]}
    for key in spec:
        if key not in data:
            raise CalibrationError(f"{name}: missing field '{key}'")
    for key in data:
        if key not in spec:
            raise CalibrationError(f"{name}: unknown field '{key}' for model {model!r}")
    kwargs: dict[str, Any] = {}
    for key, typ in spec.items():
        if key == "model":
            continue
        value = data[key]
        if typ is int:
            if isinstance(value, bool) or not isinstance(value, int) or not 16 <= value <= 20000:
                raise CalibrationError(f"{name}: field '{key}' must be an integer pixel count in [16, 20000]")
            kwargs[key] = value
        elif typ is list:
            if not isinstance(value, list) or not value:
                raise CalibrationError(f"{name}: field '{key}' must be a non-empty list of numbers")
            kwargs[key] = [_check_number(name, f"{key}[{i}]", v) for i, v in enumerate(value)]
        else:
            kwargs[key] = _check_number(name, key, value)
    width, height = kwargs.pop("width"), kwargs.pop("height")
    cam: CameraModel = _CLASSES[model](name, width, height, **kwargs)
    return cam


def camera_path(name_or_path: str | Path) -> Path:
    """Resolve a calibration name ("fisheye", "pinhole", ...) or path to an existing file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.is_file() or len(p.parts) > 1:
        if not p.is_file():
            raise CalibrationError(f"calibration file {p} does not exist")
        return p
    for folder in (_REPO_CAMERAS, _PACKAGE_CAMERAS):
        cand = folder / f"{p.name}.toml"
        if cand.is_file():
            return cand
    known = sorted({q.stem for d in (_REPO_CAMERAS, _PACKAGE_CAMERAS) if d.is_dir() for q in d.glob("*.toml")})
    raise CalibrationError(f"no calibration named {str(name_or_path)!r} (known: {', '.join(known)})")


def load_camera(name_or_path: str | Path) -> CameraModel:
    """Load a calibration by name (config/cameras/<name>.toml) or by path; validated."""
    path = camera_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration: {exc}") from exc
    try:
        return camera_from_dict(data, path.stem)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


def calibration_hash(model: CameraModel) -> str:
    """Stable hex digest of the calibration parameters (changes whenever any parameter changes)."""
    params_fn = getattr(model, "calibration_params", None)
    if params_fn is None:
        raise TypeError(f"{type(model).__name__} does not expose calibration_params()")
    params = params_fn()
    blob = json.dumps(params, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]
