"""What a world file says: its layers, objects and light (`WorldSpec`), validated from TOML
(`parse_world`), and where its textures are found (`resolve_path`). World files are TOML (see
config/worlds/default.toml); texture paths are resolved relative to the world file, then absolute,
then relative to the package's assets folder."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.errors import WorldError

F64 = NDArray[np.float64]

ASSETS = Path(__file__).resolve().parent.parent / "assets"
TEXTURES = ASSETS / "textures"
WORLDS = ASSETS / "worlds"

DEFAULT_SITE = "textures/site_park_brighton_DJI_0027_2000.jpg"
DEFAULT_SITE_GSD = 0.0171 * 2.0  # the 4000 px frame at 1.71 cm/px, shipped at 2000 px
DEFAULT_SURFACE = "textures/grass_lawn_gazebo-cloverleaf.jpg"
DEFAULT_SURFACE_GSD = 0.0025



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

def checked_number(where: str, key: str, v: Any, lo: float | None = None, hi: float | None = None,
                   positive: bool = False) -> float:
    """`v` as a float if it is a finite number within [lo, hi] (and > 0 if `positive`); else a
    WorldError naming `where` and `key`."""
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
    spec = LayerSpec(image=t["image"], gsd_m_per_px=checked_number(where, "gsd_m_per_px", t["gsd_m_per_px"], 1e-5, 10.0),
                     contrast=checked_number(where, "contrast", t.get("contrast", 1.0), 0.0, 3.0))
    if "origin_px" in t:
        o = t["origin_px"]
        if not isinstance(o, list) or len(o) != 2:
            raise WorldError(f"{where}: 'origin_px' must be [column, row]")
        spec.origin_px = (checked_number(where, "origin_px", o[0]), checked_number(where, "origin_px", o[1]))
    if "patch_m" in t:
        spec.patch_m = checked_number(where, "patch_m", t["patch_m"], 0.05, 20.0)
    if "rotate" in t:
        if not isinstance(t["rotate"], bool):
            raise WorldError(f"{where}: 'rotate' must be true or false")
        spec.rotate = t["rotate"]
    if "pattern" in t:
        if not isinstance(t["pattern"], bool):
            raise WorldError(f"{where}: 'pattern' must be true or false")
        spec.pattern = t["pattern"]
    if "yaw_deg" in t:
        spec.yaw_deg = checked_number(where, "yaw_deg", t["yaw_deg"], -360.0, 360.0)
    if "vegetation" in t:
        spec.vegetation = checked_number(where, "vegetation", t["vegetation"], 0.0, 1.0)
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
                kw[k] = checked_number(w, k, t[k])
        for k in ("length_m", "width_m"):
            if k in t:
                kw[k] = checked_number(w, k, t[k], 0.01, 1000.0)
        if "height_m" in t:
            kw["height_m"] = checked_number(w, "height_m", t["height_m"], -100.0, 100.0)
            if kind == "box" and kw["height_m"] <= 0:
                raise WorldError(f"{w}: 'height_m' of a box must be > 0")
            if kind == "patch" and kw["height_m"] == 0:
                raise WorldError(f"{w}: 'height_m' of a patch must not be 0")
        if "texture" in t:
            if not isinstance(t["texture"], str):
                raise WorldError(f"{w}: 'texture' must be a path string")
            kw["texture"] = t["texture"]
        if "gsd_m_per_px" in t:
            kw["gsd_m_per_px"] = checked_number(w, "gsd_m_per_px", t["gsd_m_per_px"], 1e-5, 1.0)
        if "brightness" in t:
            kw["brightness"] = checked_number(w, "brightness", t["brightness"], 0.0, 4.0)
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
        spec.light = Light(azimuth_deg=checked_number(where, "azimuth_deg", t.get("azimuth_deg", 135.0)),
                           elevation_deg=checked_number(where, "elevation_deg", t.get("elevation_deg", 50.0), 1.0, 90.0),
                           ambient=checked_number(where, "ambient", t.get("ambient", 0.45), 0.0, 1.0))
    if "relief" in data:
        t = data["relief"]
        if not isinstance(t, dict):
            raise WorldError(f"{where} [relief] must be a table")
        _check_keys(f"{where} [relief]", t, set(), {"slope_deg", "toward_deg"})
        spec.slope_deg = checked_number(where, "slope_deg", t.get("slope_deg", 0.0), 0.0, 30.0)
        spec.slope_toward_deg = checked_number(where, "toward_deg", t.get("toward_deg", 0.0), -360.0, 360.0)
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
