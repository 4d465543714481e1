"""What one simulated flight is: the `Scenario` (seed, world, wind, path, lens, profile, faults), the
faults it may inject and who acts on each, and what a scenario builds before the flight: the world,
its scene options and sensor effects, and the teach climb's mission."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.sim.autopilot import MissionItem
from companion.sim.field import PROFILES
from companion.sim.render import SensorEffects
from companion.sim.world import World

#: fault kinds handled by SimHarness._scene_faults (they change the world or the airframe's attitude)
SCENE_FAULTS = frozenset({"move_box", "wobble"})
#: fault kinds the harness itself acts on while they are active (see SimHarness._apply_faults); others
#: ("kill_app", "corrupt_store", "abort", "sigterm", "command_flood", "disk_full", "read_only") are acted on
#: by companion.sim.trial
HARNESS_FAULTS = frozenset({
    "camera_stall", "range_stall", "pilot_mode", "gust", "link_loss", "refuse_mode", "freeze_position",
    "freeze_attitude", "ekf_jump", "range_spike", "range_dropout", "camera_exception", "garbage_frames",
    "no_land_detect"})
#: the scripted pilot who took over (fault pilot_mode) switches from LOITER to LAND this long after (s)
PILOT_LANDS_AFTER_S = 5.0
#: fault kinds companion.sim.trial acts on
TRIAL_FAULTS = frozenset({"kill_app", "corrupt_store", "abort", "sigterm", "command_flood", "disk_full", "read_only"})
#: faults that SimHarness._apply_faults logs when they begin (the others log themselves)
LOGGED_HERE = (HARNESS_FAULTS - {"pilot_mode", "gust"}) | {"disk_full", "read_only"}


@dataclass
class Fault:
    """A scripted fault: `kind` happens when the landing state is `state` (or at sim time `t`)."""

    kind: str  # one of HARNESS_FAULTS, SCENE_FAULTS or the trial's kinds (kill_app, abort, sigterm, ...)
    t: float | None = None
    state: str | None = None
    below_m: float | None = None  # and the vehicle is below this height
    duration_s: float = 3.0
    value: float = 0.0
    # scene faults (see SimHarness._scene_faults): "move_box" moves box `name` to (north, east);
    # "wobble" rocks the airframe by ±`value` deg in roll and pitch at about `hz`
    name: str = ""
    north: float = 0.0
    east: float = 0.0
    hz: float = 2.0


@dataclass
class Scenario:
    """One simulated flight. Everything random is derived from `seed`."""

    seed: int = 0
    world: str | None = None
    ground: str | None = None
    gsd_m_per_px: float | None = None
    surface: str | None = None  # a texture file for World.from_surface
    surface_gsd: float | None = None
    wind_m_s: float = 3.0
    gust_m_s: float = 5.0
    wind_from_deg: float | None = None
    offset_m: float | None = None  # GPS/EKF drift at landing; random 1-3 m if None
    path: str = "diagonal"  # straight | diagonal | curved
    lens: str = "fisheye"
    climb_to_m: float = 10.0
    fly_out_m: float | None = None  # random 20-50 m if None
    rtl_alt_final_m: float = 8.0
    effects: bool = True
    faults: list[Fault] = field(default_factory=list)
    exposure_s: float | None = None  # camera exposure (motion blur from body rates); None: the renderer's default
    time_limit_s: float = 400.0
    range_max_m: float = 40.0  # the simulated rangefinder's maximum range (DISTANCE_SENSOR max_distance)
    autopilot_precland: bool = False  # the autopilot's own precision landing on LANDING_TARGET (landing_target mode)
    profile: str = "ideal"  # world profile: "ideal" or "field" (companion.sim.field, docs/world.md)
    field_off: list[str] = field(default_factory=list)  # field effects switched off (names of field.EFFECTS)
    #: field parameters set instead of drawn, "effect.parameter" -> value (e.g. "mount.tilt_deg": 2.0): sweeps
    field_set: dict[str, float] = field(default_factory=dict)
    start_yaw_deg: float | None = None  # heading on the ground at takeoff; random if None
    fly_bearing_deg: float | None = None  # bearing of the fly-out leg (the heading it comes home with); random if None

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown world profile {self.profile!r} (one of {', '.join(PROFILES)})")

    def rng(self) -> np.random.Generator:
        return np.random.default_rng(self.seed)


#: names of the scene effects (companion.sim.scene.FieldScene: light, ground, people, downwash), switchable
#: through Scenario.field_off like the others
SCENE_EFFECTS: tuple[str, ...] = ("light", "clouds", "sun_motion", "exposure", "shadows", "relief", "objects",
                                  "people", "downwash")


@dataclass
class SceneOptions:
    """Keyword options for the World constructor and the Renderer that a world profile asks for."""

    world: dict[str, Any] = field(default_factory=dict)
    renderer: dict[str, Any] = field(default_factory=dict)


def scene_effects(sc: Scenario) -> SceneOptions:
    """The hook for the scene's field effects (light, ground patterns, relief, people, downwash): the
    World and Renderer options that `sc.profile` (and `sc.field_off`, `sc.seed`) ask for. build_world passes
    `world` to the World constructor it calls and SimHarness passes `renderer` to Renderer(...). The ideal
    profile asks for none; the field profile's scene options are filled in here as companion.sim.world and
    companion.sim.render offer them."""
    return SceneOptions()


#: words in a surface's or world's name that say it is vegetated (the rangefinder sees the grass tops)
VEGETATION = ("grass", "lawn", "moss", "meadow", "default")


def vegetated(sc: Scenario) -> bool:
    """Whether the scenario's ground is grass: named so, or the default world (a lawn in a park)."""
    name = sc.surface or sc.ground or sc.world
    return name is None or any(w in Path(name).name.lower() for w in VEGETATION)


def sensor_effects(sc: Scenario) -> SensorEffects | None:
    """The camera effects of a scenario (None: the renderer's defaults)."""
    if not sc.effects:
        return SensorEffects.none()
    if sc.exposure_s is not None:
        return SensorEffects(motion_blur_exposure_s=sc.exposure_s)
    return None


def build_world(sc: Scenario, options: SceneOptions | None = None) -> World:
    kw = (options or scene_effects(sc)).world
    if sc.world:
        return World.from_file(sc.world, **kw)
    if sc.ground:
        return World.from_image(sc.ground, sc.gsd_m_per_px or 0.01, seed=sc.seed, **kw)
    if sc.surface:
        return World.from_surface(sc.surface, sc.surface_gsd or 0.002, seed=sc.seed, **kw)
    return World.default(**kw)


def takeoff_path(sc: Scenario) -> list[MissionItem]:
    """The teach climb: straight up, diagonal (thesis Table 4.1 style) or curved, to climb_to_m."""
    r = sc.rng()
    top = sc.climb_to_m
    if sc.path == "straight":
        return [MissionItem(0.0, 0.0, top, 0.8)]
    ang = r.uniform(0, 2 * math.pi)
    if sc.path == "diagonal":
        d = r.uniform(2.0, 4.0)
        return [MissionItem(d * math.cos(ang), d * math.sin(ang), top, 0.8)]
    if sc.path == "curved":
        items = []
        rad = r.uniform(1.5, 3.0)
        for i in range(1, 9):
            a = ang + i * math.pi / 8
            items.append(MissionItem(rad * (math.cos(a) - math.cos(ang)), rad * (math.sin(a) - math.sin(ang)),
                                     top * i / 8, 0.8))
        return items
    raise ValueError(f"unknown path {sc.path!r} (straight, diagonal, curved)")
