"""The field as it is: light, relief, clutter, people and rotor downwash around the simulated vehicle.

`FieldScene` gathers the effects that make the simulator as unkind as a field, each a seeded component
with its own parameters that can be left out (None) or switched off:

* `Lighting`: the sun's course over the flight, cast shadows of boxes and people, the vehicle's own
  shadow (`VehicleShape`), moving cloud shadows, and the camera's `AutoExposure` (companion.sim.light);
* `Relief`: a slope of the whole ground, kerbs, a step and stones (raised patches; `World.height_at`,
  which the vehicle and the rangefinder use, sees them);
* `Clutter`: 3-D objects with parallax (a parked car, a bench, bushes: boxes);
* `People`: the pilot standing 3–10 m from the takeoff point, turned towards the vehicle, and walkers
  crossing the view (boxes that move between frames and cast shadows);
* `Downwash` (companion.sim.downwash): the rotor downwash displacing the fine layer of grass, leaves and loose material (the
  renderer's detail layer) on vegetated ground, with an amplitude and a frame-to-frame re-arrangement
  that follow the downwash velocity at the ground; hard surfaces stay still.

`FieldScene.from_seed(seed, world)` draws every parameter from its range (docs/world-light.md) and
installs the static parts (slope, kerbs, objects, people) in the world. The `Renderer` takes the scene
as its `scene` argument and calls `FieldScene.prepare` once per frame with the simulation time and the
camera's pose (everything else, the height above the ground included, it derives from the world), and
`FieldScene.observe` with the frame's mean grey (auto-exposure).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from companion.sim.downwash import Downwash, VehicleShape
from companion.sim.light import (
    AutoExposure,
    CloudShadows,
    LightMap,
    Occluder,
    SunPath,
    box_shadow,
    penumbra_sigma,
    sun_vector,
)
from companion.sim.world import World
from companion.sim.worldspec import Box, Light, Patch

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


# ------------------------------------------------------------------------------------------ light

@dataclass
class Lighting:
    """Sun, shadows, clouds and the camera's exposure loop. `sun_to_shade` is how much brighter open
    sun is than shade (3–5 on a clear day: the diffuse share of the irradiance is its inverse)."""

    sun: SunPath = field(default_factory=SunPath)
    sun_to_shade: float = 4.0
    clouds: CloudShadows | None = None
    exposure: AutoExposure | None = field(default_factory=AutoExposure)
    box_shadows: bool = True
    vehicle_shadow: bool = True

    def __post_init__(self) -> None:
        if not 1.0 <= self.sun_to_shade <= 20.0:
            raise ValueError("Lighting.sun_to_shade must be within [1, 20]")

    @property
    def diffuse(self) -> float:
        """The share of the open-sun irradiance that reaches a shadow."""
        return 1.0 / self.sun_to_shade


# ------------------------------------------------------------------------------------------ ground

@dataclass
class Relief:
    """A slope of the whole ground (a plane through the takeoff point) and what stands a few
    centimetres out of it: a kerb, a step, stones (textured boxes: a kerb stone is concrete, not the
    lawn), and optionally raised or sunken patches of the ground itself. Installed into the world."""

    slope_deg: float = 0.0
    toward_deg: float = 0.0
    blocks: list[Box] = field(default_factory=list)
    patches: list[Patch] = field(default_factory=list)

    def install(self, world: World) -> None:
        """Put the slope, the blocks and the patches into the world (replacing those of the same names)."""
        world.set_slope(self.slope_deg, self.toward_deg)
        for b in self.blocks:
            world.add_box(b)
        for p in self.patches:
            world.patches[p.name] = p


@dataclass
class Clutter:
    """Boxes with parallax: a parked car, a bench, bushes (installed into the world's boxes)."""

    boxes: list[Box] = field(default_factory=list)

    def install(self, world: World) -> None:
        for b in self.boxes:
            world.add_box(b)


@dataclass
class Walker:
    """A person walking to and fro along a straight line through `centre` (north, east) on bearing
    `heading_deg`, `length_m` long, at `speed_m_s`, starting `phase_m` along it."""

    name: str
    centre: tuple[float, float]
    heading_deg: float
    speed_m_s: float = 1.3
    length_m: float = 30.0
    phase_m: float = 0.0

    def at(self, t: float) -> tuple[float, float, float]:
        """(north, east, yaw rad) at time t: a triangle wave along the line, turning at its ends."""
        L = self.length_m
        s = (self.phase_m + self.speed_m_s * t) % (2 * L)
        fwd = s < L
        d = (s if fwd else 2 * L - s) - L / 2
        h = math.radians(self.heading_deg)
        yaw = h if fwd else h + math.pi
        return self.centre[0] + d * math.cos(h), self.centre[1] + d * math.sin(h), yaw


@dataclass
class People:
    """The pilot standing at `pilot_ne` (turned towards the vehicle, swaying a little) and walkers.
    Each person is a box of `height_m` × 0.45 × 0.28 m (shoulders, chest) in the world's boxes."""

    pilot_ne: tuple[float, float] | None = (5.0, 0.0)
    walkers: list[Walker] = field(default_factory=list)
    height_m: float = 1.75
    sway_m: float = 0.02
    texture: str = "textures/concrete_brushed_polyhaven-brushed_concrete.jpg"
    brightness: tuple[float, ...] = (0.8,)

    def install(self, world: World) -> None:
        """Add every person as a box (their positions are set per frame by `move`)."""
        names = (["pilot"] if self.pilot_ne is not None else []) + [w.name for w in self.walkers]
        for i, name in enumerate(names):
            world.add_box(Box(name=name, north=0.0, east=0.0, length_m=0.28, width_m=0.45, height_m=self.height_m,
                              texture=self.texture, gsd_m_per_px=0.003,
                              brightness=self.brightness[i % len(self.brightness)]))

    def move(self, world: World, t: float, vehicle_ne: tuple[float, float]) -> None:
        """Place every person at time t (the pilot faces the vehicle)."""
        if self.pilot_ne is not None and "pilot" in world.boxes:
            pn, pe = self.pilot_ne
            sway = self.sway_m * math.sin(2 * math.pi * 0.25 * t)
            yaw = math.atan2(vehicle_ne[1] - pe, vehicle_ne[0] - pn)
            world.move_object("pilot", pn + sway * math.cos(yaw), pe + sway * math.sin(yaw), yaw)
        for w in self.walkers:
            if w.name in world.boxes:
                n, e, yaw = w.at(t)
                world.move_object(w.name, n, e, yaw)


# ------------------------------------------------------------------------------------------ the scene

@dataclass
class FieldFrame:
    """What one frame of the field scene gives the renderer."""

    light: LightMap  #: irradiance × exposure map (1 = the photographs' grey levels) around the camera
    sky: float  #: the sky's value on the same scale (exposure only)
    exposure_s: float | None  #: exposure time (motion blur); None: the sensor effects' own
    gain: float  #: analog gain (signal and noise)
    shade: Light  #: the sun now (its azimuth, elevation and the diffuse share)
    displacement: tuple[F32, F32] | None  #: downwash displacement (east, north m) on the light map, or None
    displacement_roi: tuple[int, int, int, int] | None = None  #: light-map texels (x0, y0, x1, y1) where it is not 0
    to_sun: F64 = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))  #: unit vector towards the sun (NED)
    diffuse: float = 1.0  #: E·f: what every face gets
    direct: float = 0.0  #: E·(1 − f)·(sin e / sin e0) / sin e: the direct beam per unit cosine
    clouds: CloudShadows | None = None
    t: float = 0.0

    def face_scales(self, normals: F64, north: float, east: float) -> F64:
        """Irradiance × exposure on faces of these outward normals (world, NED) of an object at
        (north, east), relative to the photographs' grey levels: diffuse light plus the direct beam by
        the cosine to the sun, through the clouds over the object (a top face gets what the ground does)."""
        tr = 1.0 if self.clouds is None else self.clouds.transmission_at(north, east, self.t)
        lam = np.clip(np.asarray(normals, np.float64) @ self.to_sun, 0.0, None)
        out: F64 = self.diffuse + self.direct * tr * lam
        return out


@dataclass
class FieldScene:
    """All field effects for one flight; see the module docstring. Any component may be None."""

    lighting: Lighting | None = field(default_factory=Lighting)
    relief: Relief | None = None
    clutter: Clutter | None = None
    people: People | None = None
    downwash: Downwash | None = field(default_factory=Downwash)
    vehicle: VehicleShape = field(default_factory=VehicleShape)
    map_size: int = 384
    _lm: LightMap = field(init=False, repr=False)
    _disp: tuple[F32, F32] = field(init=False, repr=False)
    _disp_roi: tuple[int, int, int, int] | None = field(init=False, repr=False, default=None)
    _t_last: float | None = field(init=False, repr=False, default=None)
    _e0: float = field(init=False, repr=False, default=0.0)
    _settled: bool = field(init=False, repr=False, default=False)

    def __post_init__(self) -> None:
        self._lm = LightMap(self.map_size)
        self._disp = (np.zeros((self.map_size,) * 2, np.float32), np.zeros((self.map_size,) * 2, np.float32))
        if self.lighting is not None:
            self._e0 = math.radians(self.lighting.sun.at(0.0)[1])

    # ---------------------------------------------------------------------------- construction
    @classmethod
    def from_seed(cls, seed: int, world: World, *, light: bool = True, clouds: bool = True, sun_motion: bool = True,
                  exposure: bool = True, shadows: bool = True, relief: bool = True, objects: bool = True,
                  people: bool = True, downwash: bool = True, install: bool = True) -> FieldScene:
        """A field scene with every parameter drawn from its range (docs/world-light.md), the same for
        the same seed; each keyword switches one effect off. With `install` (default) the slope,
        patches, objects and people are put into `world` (so `world.height_at` sees them)."""
        rng = np.random.default_rng([int(seed), 0xF1E1D])
        vehicle = VehicleShape()
        # the draws come in this order, each only for an effect that is on (a seed's scene stays the same)
        lighting = _draw_lighting(rng, clouds, sun_motion, exposure, shadows) if light else None
        rel = _draw_relief(rng) if relief else None
        clut = _draw_clutter(rng) if objects else None
        ppl = _draw_people(rng) if people else None
        dw = Downwash(vehicle=vehicle, blade_m=float(rng.uniform(0.03, 0.06)), turbulence=float(rng.uniform(0.3, 0.5)),
                      seed=int(rng.integers(1 << 30))) if downwash else None
        scene = cls(lighting=lighting, relief=rel, clutter=clut, people=ppl, downwash=dw, vehicle=vehicle)
        if install:
            scene.install(world)
        return scene

    def install(self, world: World) -> None:
        """Put the static parts (slope, patches, objects, people) into the world."""
        for part in (self.relief, self.clutter, self.people):
            if part is not None:
                part.install(world)
        if self.people is not None:
            self.people.move(world, 0.0, (0.0, 0.0))

    # ---------------------------------------------------------------------------- per frame
    def prepare(self, world: World, t: float, position_ned: F64, yaw: float) -> FieldFrame:
        """Advance the scene to time t for a camera at `position_ned` with heading `yaw` (rad): move the
        people, build the light map (sun, shadows, clouds, exposure) and the downwash field."""
        pn, pe = float(position_ned[0]), float(position_ned[1])
        height = max(-float(position_ned[2]) - world.height_at(pn, pe), 0.02)
        dt = 1.0 / 15.0 if self._t_last is None else max(t - self._t_last, 1e-3)
        self._t_last = t
        if self.people is not None:
            self.people.move(world, t, (pn, pe))
        lm = self._lm
        lit = self.lighting
        if lit is None:
            lm.build(pn, pe, height, [], None, t, 1.0, 0.0, 1.0)
            shade, e_time, gain, exp_s = world.light, 1.0, 1.0, None
            faces = None
        else:
            az, el = lit.sun.at(t)
            to_sun = sun_vector(az, el)
            f = lit.diffuse
            sun_gain = (1.0 - f) * math.sin(math.radians(el)) / math.sin(self._e0)
            ae = lit.exposure
            if ae is not None and ae.settle_at_start and not self._settled:
                t_cam = 1.0 if lit.clouds is None else lit.clouds.transmission_at(pn, pe, t)
                ae.settle(f + sun_gain * t_cam)
                self._settled = True
            if ae is not None:
                exp_s, gain = ae.exposure_s, ae.gain
                e_time = exp_s / ae.sun_exposure_s
            else:
                exp_s, gain, e_time = None, 1.0, 1.0
            occ = self._occluders(world, lit, pn, pe, -float(position_ned[2]), height, yaw, to_sun, el)
            lm.build(pn, pe, height, occ, lit.clouds, t, f, sun_gain, e_time)
            shade = Light(azimuth_deg=az, elevation_deg=el, ambient=f)
            faces = (to_sun, e_time * f, e_time * sun_gain / math.sin(math.radians(el)), lit.clouds)
        disp = None
        if self._disp_roi is not None:
            x0, y0, x1, y1 = self._disp_roi
            self._disp[0][y0:y1, x0:x1] = 0.0
            self._disp[1][y0:y1, x0:x1] = 0.0
            self._disp_roi = None
        if self.downwash is not None and world.vegetation > 0:
            self._disp_roi = self.downwash.fields(lm, (pn, pe), height, world.vegetation, dt, *self._disp)
            if self._disp_roi is not None:
                disp = self._disp
        fr = FieldFrame(lm, e_time, exp_s, gain, shade, disp, self._disp_roi if disp is not None else None)
        if faces is not None:
            fr.to_sun, fr.diffuse, fr.direct, fr.clouds = faces
            fr.t = t
        return fr

    def observe(self, mean_grey: float, t: float) -> None:
        """The mean grey of the frame just rendered at time t (the auto-exposure's measurement)."""
        if self.lighting is not None and self.lighting.exposure is not None:
            self.lighting.exposure.observe(mean_grey, t)

    def _occluders(self, world: World, lit: Lighting, pn: float, pe: float, alt: float, height: float, yaw: float,
                   to_sun: F64, el: float) -> list[Occluder]:
        """Shadow outlines on the ground: every box near enough to throw one into the map, and the vehicle."""
        occ: list[Occluder] = []
        reach = self._lm.reach * height
        tan_el = max(math.tan(math.radians(el)), 0.05)
        if lit.box_shadows:
            for b in world.boxes.values():
                long = max(b.length_m, b.width_m)
                if math.hypot(b.north - pn, b.east - pe) > reach + long + b.height_m / tan_el:
                    continue
                rot, origin = world.object_frame(b)
                lo = np.array([-b.length_m / 2, -b.width_m / 2, -b.height_m])
                hi = np.array([b.length_m / 2, b.width_m / 2, 0.0])
                occ.append(Occluder([box_shadow(rot, origin, lo, hi, to_sun, world.gradient)], 1.0, 0.0))
        if lit.vehicle_shadow:
            # the outline at the vehicle's altitude, carried along the sun onto the plane below
            gn, ge = world.gradient
            m = np.array([gn, ge, 1.0])
            p = np.array([pn, pe, -alt])
            step = (p @ m) / (to_sun @ m)
            foot = p - step * to_sun
            sig = penumbra_sigma(height, el)
            for polys, opacity in self.vehicle.outlines(float(foot[0]), float(foot[1]), yaw):
                occ.append(Occluder(polys, opacity, sig))
        return occ


# ------------------------------------------------------------------------------------------ from_seed's draws

def _draw_lighting(rng: np.random.Generator, clouds: bool, sun_motion: bool, exposure: bool, shadows: bool) -> Lighting:
    """The sun's course, cloud shadows (if `clouds`) and the sun-to-shade ratio drawn from their ranges."""
    sun = SunPath(latitude_deg=float(rng.uniform(35.0, 60.0)), day_of_year=float(rng.uniform(60.0, 290.0)),
                  start_hour=float(rng.uniform(9.0, 17.0)), moving=sun_motion)
    cl = None
    if clouds:
        speed, bearing = float(rng.uniform(3.0, 15.0)), float(rng.uniform(0.0, 2 * math.pi))
        cl = CloudShadows(cover=float(rng.uniform(0.2, 0.6)), size_m=float(rng.uniform(200.0, 1000.0)),
                          edge_m=float(rng.uniform(20.0, 80.0)), drift_north=speed * math.cos(bearing),
                          drift_east=speed * math.sin(bearing), seed=int(rng.integers(1 << 30)))
    ae = AutoExposure() if exposure else None
    return Lighting(sun=sun, sun_to_shade=float(rng.uniform(3.0, 5.0)), clouds=cl, exposure=ae,
                    box_shadows=shadows, vehicle_shadow=shadows)


def _draw_relief(rng: np.random.Generator) -> Relief:
    """A kerb, a step and one or two stones around the takeoff point, on a slope drawn from its range."""
    kerbs: list[Box] = []
    b = float(rng.uniform(0, 360))
    d = float(rng.uniform(1.5, 5.0))  # the kerb's line passes this far from the takeoff point
    concrete = "textures/concrete_brushed_polyhaven-brushed_concrete.jpg"
    kerbs.append(Box("kerb", north=d * math.cos(math.radians(b)), east=d * math.sin(math.radians(b)),
                     yaw_deg=b + 90.0, length_m=float(rng.uniform(6.0, 15.0)), width_m=float(rng.uniform(0.12, 0.30)),
                     height_m=float(rng.uniform(0.05, 0.20)), texture=concrete, brightness=float(rng.uniform(0.9, 1.4))))
    b2 = b + float(rng.uniform(90.0, 270.0))
    d2 = float(rng.uniform(3.0, 6.0))
    kerbs.append(Box("step", north=d2 * math.cos(math.radians(b2)), east=d2 * math.sin(math.radians(b2)),
                     yaw_deg=b2 + 90.0, length_m=float(rng.uniform(1.0, 2.5)), width_m=float(rng.uniform(0.3, 0.5)),
                     height_m=float(rng.uniform(0.10, 0.20)), texture=concrete, brightness=float(rng.uniform(0.8, 1.3))))
    for i in range(int(rng.integers(1, 3))):
        r, a = float(rng.uniform(0.8, 6.0)), float(rng.uniform(0, 2 * math.pi))
        s = float(rng.uniform(0.08, 0.3))
        kerbs.append(Box(f"stone-{i}", north=r * math.cos(a), east=r * math.sin(a), yaw_deg=float(rng.uniform(0, 180)),
                         length_m=s, width_m=s * float(rng.uniform(0.6, 1.0)), height_m=float(rng.uniform(0.03, 0.10)),
                         texture="textures/gravel_stones-on-grass_polyhaven-aerial_rocks_01.jpg", gsd_m_per_px=0.004,
                         brightness=float(rng.uniform(0.7, 1.3))))
    return Relief(slope_deg=float(rng.uniform(2.0, 8.0)), toward_deg=float(rng.uniform(0, 360)), blocks=kerbs)


def _draw_clutter(rng: np.random.Generator) -> Clutter:
    """A parked car, a bench and one or two bushes at distances drawn from their ranges."""
    def spot(lo: float, hi: float) -> tuple[float, float, float]:
        r, a = float(rng.uniform(lo, hi)), float(rng.uniform(0, 2 * math.pi))
        return r * math.cos(a), r * math.sin(a), float(rng.uniform(0, 180))

    boxes = []
    n, e, y = spot(7.0, 15.0)
    boxes.append(Box("car", n, e, y, float(rng.uniform(4.2, 4.8)), float(rng.uniform(1.7, 1.85)),
                     float(rng.uniform(1.4, 1.6)), brightness=float(rng.uniform(0.5, 1.5))))
    n, e, y = spot(3.5, 10.0)
    boxes.append(Box("bench", n, e, y, 1.8, 0.5, 0.45, texture="textures/soil_dirt-twigs_polyhaven-aerial_ground_rock.jpg",
                     gsd_m_per_px=0.004, brightness=0.9))
    for i in range(int(rng.integers(1, 3))):
        n, e, y = spot(4.0, 12.0)
        s = float(rng.uniform(0.6, 2.0))
        boxes.append(Box(f"bush-{i}", n, e, y, s, s * float(rng.uniform(0.6, 1.0)), float(rng.uniform(0.5, 1.5)),
                         texture="textures/grass_moss-leaves_ambientcg-Ground037.jpg", gsd_m_per_px=0.0025,
                         brightness=float(rng.uniform(0.5, 0.8))))
    return Clutter(boxes)


def _draw_people(rng: np.random.Generator) -> People:
    """The pilot 3–10 m from the takeoff point and a walker crossing the area."""
    r, a = float(rng.uniform(3.0, 10.0)), float(rng.uniform(0, 2 * math.pi))
    walkers = []
    for i in range(1):
        wa = float(rng.uniform(0, 2 * math.pi))
        off = float(rng.uniform(0.0, 8.0))
        walkers.append(Walker(f"walker-{i}", (off * math.cos(wa), off * math.sin(wa)),
                              heading_deg=float(rng.uniform(0, 360)), speed_m_s=float(rng.uniform(1.0, 1.6)),
                              length_m=float(rng.uniform(20.0, 40.0)), phase_m=float(rng.uniform(0, 80))))
    return People(pilot_ne=(r * math.cos(a), r * math.sin(a)), walkers=walkers,
                  height_m=float(rng.uniform(1.6, 1.9)),
                  brightness=tuple(float(v) for v in rng.uniform(0.4, 1.4, 1 + len(walkers))))
