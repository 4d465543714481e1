"""Where the experiments' ground photographs come from, and the worlds built from them.

The thesis' environments are mapped to real photographs, which `companion data fetch` brings into the
user cache (on development and CI machines they are also in ../shared/data; an experiment that finds
neither says so and stops). Worlds with objects (the van, a
raised step) are written as world files so the standard `Scenario(world=...)` path flies them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.errors import DataMissing
from companion.experiments.dataset import cache_dir, is_fetched
from companion.sim.scenario import Scenario, takeoff_path
from companion.sim.worldspec import ASSETS

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data"


@dataclass(frozen=True)
class Environment:
    """A thesis environment (Table 4.2) and the photograph that stands in for it."""

    key: str
    thesis_name: str
    texture: str  # file name in the data folder
    gsd_m_per_px: float  # SOURCES.md estimate
    wind_m_s: float
    gust_m_s: float
    why: str
    thesis_trials: int
    thesis_mean_cm: float
    thesis_std_cm: float


#: Table 4.2's four environments, with the thesis' wind (METAR mean / max gust) and results.
ENVIRONMENTS: tuple[Environment, ...] = (
    Environment("patio", "Patio", "paving_concrete-pavers_polyhaven-blue_floor_tiles_01_1k.jpg", 0.0013, 3.0, 5.0,
                "stone pavers with moss in the joints (the thesis' patio is stone tiling)", 18, 38.0, 23.0),
    Environment("grass1", "Grass 1", "grass_lawn_gazebo-cloverleaf_1024.png", 0.0025, 3.0, 5.0,
                "mown green lawn", 17, 44.0, 42.0),
    Environment("turf", "Turf", "grass_moss-leaves_ambientcg-Ground037_1024.png", 0.0025, 7.0, 12.0,
                "short patchy grass and moss with leaves (closest to turf among the photographs)", 10, 34.0, 17.0),
    Environment("grass2", "Grass 2", "grass_dry-patchy_gazebo-vrc_driving_terrain_512.png", 0.005, 8.0, 15.0,
                "dry, patchy grass over bare soil (a second, different grass)", 10, 45.0, 24.0),
)

#: thesis Table 4.2, state-estimate (GPS/IMU EKF) landings
THESIS_STATE_ESTIMATE = {"patio": (10, 183.0, 74.0, 2.0, 0.0), "grass1": (10, 359.0, 205.0, 2.0, 0.0)}


def data_dir(path: str | Path | None = None) -> Path:
    """The folder of ground photographs: `path` (--data) when given, else the cache that
    `companion data fetch` fills, else ../shared/data beside the repository (development machines);
    DataMissing, saying how to get them, when none is there."""
    if path is not None:
        p = Path(path)
        if not p.is_dir():
            raise DataMissing(f"texture folder {p} not found (--data DIR)")
        return p
    cache = cache_dir()
    if is_fetched(cache):
        return cache
    if DEFAULT_DATA.is_dir():
        return DEFAULT_DATA
    raise DataMissing(f"the ground photographs are not in {cache}: run `companion data fetch` (or "
                      "`companion data fetch --mirror DIR` offline), or pass --data DIR")


def texture(data: Path, name: str) -> Path:
    """The photograph `name` in the folder `data`; DataMissing if it is not there."""
    p = data / name
    if not p.is_file():
        raise DataMissing(f"texture {name} not found in {data} (`companion data fetch` brings it)")
    return p


# ---------------------------------------------------------------------------------------------- worlds

FT = 0.3048
VAN = {"length_m": 5.0, "width_m": 2.0, "height_m": 2.0}


def climb_bearing(sc: Scenario) -> float:
    """Bearing (rad, from north) of the scenario's takeoff climb; 0 for a straight climb."""
    items = takeoff_path(sc)
    n, e = items[-1].north, items[-1].east
    return math.atan2(e, n) if math.hypot(n, e) > 1e-6 else 0.0


def van_centre(gap_m: float, bearing: float) -> tuple[float, float]:
    """Centre of the van whose long side faces the takeoff point `gap_m` away, along `bearing`."""
    d = gap_m + VAN["width_m"] / 2
    return d * math.cos(bearing), d * math.sin(bearing)


def lawn_world(seed: int, boxes: list[dict[str, Any]] | None = None, patches: list[dict[str, Any]] | None = None,
               surface: str = "textures/grass_lawn_gazebo-cloverleaf.jpg", surface_gsd: float = 0.0025,
               site_contrast: float = 1.0) -> str:
    """World file text: the shipped park site photo and lawn (packaged assets only; another packaged
    surface may replace the lawn) plus boxes and ground patches."""
    lines = [f"seed = {seed}", "",
             "[site]", 'image = "textures/site_park_brighton_DJI_0027_2000.jpg"', "gsd_m_per_px = 0.0342",
             "origin_px = [1200, 660]", f"contrast = {site_contrast!r}", "",
             "[surface]", f'image = "{surface}"', f"gsd_m_per_px = {surface_gsd!r}",
             "contrast = 1.0", "patch_m = 0.8", ""]
    for b in boxes or []:
        lines.append("[[box]]")
        defaults: dict[str, Any] = {
            **VAN, "texture": "textures/concrete_brushed_polyhaven-brushed_concrete.jpg",
            "gsd_m_per_px": 0.003, "brightness": 1.3}
        for k, v in {**defaults, **b}.items():
            lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {float(v)!r}")
        lines.append("")
    for p in patches or []:
        lines.append("[[patch]]")
        for k, v in p.items():
            lines.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {float(v)!r}")
        lines.append("")
    return "\n".join(lines)


def packaged_texture(name: str) -> Path:
    """A texture shipped with the package (no ../shared/data needed)."""
    p = ASSETS / "textures" / name
    if not p.is_file():
        raise DataMissing(f"packaged texture {p} missing")
    return p
