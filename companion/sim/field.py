"""The `field` world profile: what a real field adds to a flight that the `ideal` world leaves out.

A `FieldProfile` holds one component per effect (timing, compute, estimator, yaw, wind, ground_effect,
gear, land_detector, rangefinder, lens, mount, vibration). Each component is a frozen dataclass of
parameters whose `RANGES` give the documented range of every parameter (docs/world.md says where each
range comes from); `draw(rng)` picks values uniformly inside those ranges. `FieldProfile.draw(seed, off)`
draws every component from the scenario seed with a generator of its own, so switching one effect off
leaves the others' values unchanged (an experiment can switch each off in turn). A component that is
None is off and the simulator behaves as in the ideal world for that effect.

This module also holds the small runtime pieces the components need: a first-order Gauss–Markov
process and the message timing of one telemetry stream (the camera whose lens differs from the
calibration the app loads is companion.sim.true_lens).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray

from companion.geometry import rot_x, rot_z

F64 = NDArray[np.float64]
BoolA = NDArray[np.bool_]

PROFILES = ("ideal", "field")
C = TypeVar("C", bound="Component")


class Component:
    """Base of the effect components: uniform draws inside `RANGES`, and a range check."""

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {}

    @classmethod
    def draw(cls: type[C], rng: np.random.Generator) -> C:
        """Parameters drawn uniformly inside RANGES (the others keep their defaults)."""
        return cls(**{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in cls.RANGES.items()})

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, float | int) and not math.isfinite(v):
                raise ValueError(f"{type(self).__name__}.{f.name} must be finite, got {v}")

    def as_dict(self) -> dict[str, Any]:
        """The parameters by name (for landing.json)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- timing
@dataclass(frozen=True)
class Timing(Component):
    """Rates and latencies of the streams the app reads. Every message is stamped on arrival (as the
    MAVSDK adapter, the SF30 driver and the capture thread stamp theirs), carries the value of its sample
    time, and arrives `latency + jitter` after it (jitter half-normal, at most 3 sigma)."""

    camera_latency_s: float = 0.05  #: exposure to grab (sensor readout, USB transfer, driver queue)
    camera_jitter_s: float = 0.003
    attitude_hz: float = 50.0
    attitude_latency_s: float = 0.02
    attitude_jitter_s: float = 0.003
    position_hz: float = 8.0  #: LOCAL_POSITION_NED (EKF position and velocity)
    position_latency_s: float = 0.1
    position_jitter_s: float = 0.01
    range_hz: float = 30.0
    range_latency_s: float = 0.01
    range_jitter_s: float = 0.002

    #: what the camera's documentation gives and a user configures (camera.latency_s): the middle of
    #: the range the true latency is drawn from, so the app's alignment is up to ±25 ms off
    NOMINAL_CAMERA_LATENCY_S: ClassVar[float] = 0.055

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "camera_latency_s": (0.03, 0.08), "camera_jitter_s": (0.001, 0.005),
        "attitude_hz": (50.0, 50.0), "attitude_latency_s": (0.01, 0.03), "attitude_jitter_s": (0.001, 0.005),
        "position_hz": (5.0, 10.0), "position_latency_s": (0.05, 0.15), "position_jitter_s": (0.005, 0.02),
        "range_hz": (20.0, 50.0), "range_latency_s": (0.005, 0.02), "range_jitter_s": (0.001, 0.003),
    }


@dataclass(frozen=True)
class Compute(Component):
    """The app's processing time charged to simulated time in lockstep: the process CPU time the app
    spends on a step here (all its threads, as if on the one target core), times `factor` (how much
    slower the target computer's core is). A frame that arrives while the app is busy is dropped for a
    newer one, and a setpoint reaches the autopilot that much later. `fixed_s` > 0 charges that instead
    of a measurement (deterministic tests)."""

    factor: float = 4.0  #: Jetson TX2-class Cortex-A57 core against this machine's core
    fixed_s: float = 0.0

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {"factor": (4.0, 4.0)}


# ------------------------------------------------------------------------------------------- estimator
@dataclass(frozen=True)
class Estimator(Component):
    """Errors of the autopilot's EKF: horizontal position as a first-order Gauss–Markov process with
    occasional steps (a satellite change, a GPS glitch), smoothed as the EKF smooths its GPS input (the
    fused IMU makes the output differentiable: no random-walk jitter from one message to the next),
    velocity noise and a drifting bias (the autopilot's own velocity loop flies on it), roll/pitch with
    a slowly drifting bias and a yaw error."""

    pos_sigma_m: float = 2.0  #: horizontal RMS (both axes together) of the position error
    pos_tau_s: float = 120.0
    pos_smooth_s: float = 5.0  #: time constant of the EKF's smoothing of the GPS error
    jump_rate_per_s: float = 1.0 / 300.0
    jump_min_m: float = 0.3
    jump_max_m: float = 1.0
    vel_noise_m_s: float = 0.07
    vel_noise_tau_s: float = 0.5
    vel_bias_m_s: float = 0.07
    vel_bias_tau_s: float = 60.0
    att_bias_deg: float = 0.5
    att_bias_tau_s: float = 120.0
    yaw_error_deg: float = 2.0  #: magnitude of the constant part (its sign is drawn)
    yaw_drift_deg: float = 0.3
    yaw_tau_s: float = 300.0

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "pos_sigma_m": (1.0, 3.0), "pos_tau_s": (60.0, 300.0), "pos_smooth_s": (2.0, 10.0),
        "jump_rate_per_s": (1.0 / 600.0, 1.0 / 120.0),
        "vel_noise_m_s": (0.05, 0.1), "vel_noise_tau_s": (0.2, 1.0),
        "vel_bias_m_s": (0.05, 0.1), "vel_bias_tau_s": (30.0, 120.0),
        "att_bias_deg": (0.2, 1.0), "att_bias_tau_s": (60.0, 300.0),
        "yaw_error_deg": (1.0, 3.0), "yaw_drift_deg": (0.1, 0.5),
    }


# ------------------------------------------------------------------------------------ vehicle near ground
@dataclass(frozen=True)
class YawBehaviour(Component):
    """ArduCopter's WP_YAW_BEHAVIOR default (2, face the next waypoint except in RTL): in AUTO the nose
    turns toward a waypoint whose leg is longer than `min_leg_m`, at most `slew_deg_s`; RTL keeps the
    heading it has. The vehicle comes home with the heading of its last leg, not its takeoff heading."""

    slew_deg_s: float = 60.0  #: AUTO_YAW_SLEW_RATE / ATC_SLEW_YAW 6000 cdeg/s
    min_leg_m: float = 2.0  #: WPNAV_YAW_DIST_MIN 200 cm

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {}


@dataclass(frozen=True)
class WindModel(Component):
    """Mean wind with a logarithmic height profile (Scenario.wind_m_s is the mean at `ref_height_m`) and
    Dryden low-altitude turbulence (MIL-F-8785C), frozen into the flow that passes the vehicle."""

    roughness_m: float = 0.03  #: aerodynamic roughness length z0 (mown grass .. long grass)
    ref_height_m: float = 10.0
    intensity_scale: float = 1.0  #: sigma_w = 0.1 W20 (light turbulence) times this

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {"roughness_m": (0.01, 0.05), "intensity_scale": (0.8, 1.5)}


@dataclass(frozen=True)
class GroundEffect(Component):
    """Thrust gain near the ground (Cheeseman–Bennett, T_IGE/T_OGE = 1 / (1 - (R/4z)^2)) and the
    recirculating downwash that pushes the vehicle sideways below `recirc_radii` rotor radii."""

    rotor_radius_m: float = 0.127  #: 10-inch propellers
    rotor_above_camera_m: float = 0.1  #: rotor plane above the camera (and rangefinder)
    recirc_radii: float = 2.0
    recirc_accel_m_s2: float = 0.4  #: RMS lateral acceleration at the ground
    recirc_tau_s: float = 0.3

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "rotor_radius_m": (0.1, 0.19), "rotor_above_camera_m": (0.05, 0.15),
        "recirc_accel_m_s2": (0.2, 0.6), "recirc_tau_s": (0.2, 0.5),
    }


@dataclass(frozen=True)
class Gear(Component):
    """Landing gear on the ground with Coulomb friction: the legs carry the weight the thrust does not,
    and the thrust winds down after touchdown (`spool_tau_s` to `idle_thrust`), so a vehicle that touches
    down moving, or in wind, slides until friction holds it."""

    friction: float = 0.45  #: kinetic friction coefficient of the feet on the ground
    static_ratio: float = 1.2  #: static / kinetic friction
    spool_tau_s: float = 0.5
    idle_thrust: float = 0.1  #: thrust at MOT_SPIN_MIN as a fraction of the hover thrust

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "friction": (0.3, 0.6), "spool_tau_s": (0.3, 1.0), "idle_thrust": (0.05, 0.15),
    }


@dataclass(frozen=True)
class LandDetector(Component):
    """The autopilot reports the vehicle landed only after `delay_s` on the ground (ArduCopter: the
    throttle must first reach its lower limit, then every condition must hold for
    LAND_DETECTOR_TRIGGER_SEC = 1 s); LAND disarms then."""

    delay_s: float = 1.5

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {"delay_s": (1.2, 2.0)}


# ----------------------------------------------------------------------------------------- rangefinder
@dataclass(frozen=True)
class RangefinderErrors(Component):
    """A laser rangefinder in a field: over grass the beam returns partly from the blade tops (reads
    short by `grass_bias_m`), a footprint straddling an edge gives a mixed return, oblique incidence adds
    noise and dropouts, readings drop out at random, and below `min_m` (SF30: 0.2 m) the sensor has no
    valid reading."""

    grass_bias_m: float = 0.04
    grass_sigma_m: float = 0.01
    divergence_deg: float = 0.3  #: full beam divergence
    dropout: float = 0.01  #: probability of a reading without return
    oblique_dropout: float = 0.5  #: extra dropout probability at 30 deg incidence, growing as sin^2
    min_m: float = 0.2

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "grass_bias_m": (0.02, 0.08), "grass_sigma_m": (0.005, 0.02), "divergence_deg": (0.2, 0.5),
        "dropout": (0.005, 0.03), "oblique_dropout": (0.2, 0.8),
    }


# --------------------------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class Lens(Component):
    """The true lens differs from the calibration the app loads: focal scale, principal point offset and
    a smooth residual field of `residual_px` RMS (a calibration's usual reprojection residual)."""

    focal_pct: float = 0.0  #: focal (radial scale about the image centre) error, percent
    centre_dx_px: float = 0.0
    centre_dy_px: float = 0.0
    residual_px: float = 0.3

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {
        "focal_pct": (-0.5, 0.5), "centre_dx_px": (-2.0, 2.0), "centre_dy_px": (-2.0, 2.0),
        "residual_px": (0.2, 0.5),
    }


@dataclass(frozen=True)
class Mount(Component):
    """The camera is mounted `tilt_deg` off the body's down axis, toward `azimuth_deg` (from the nose,
    clockwise); the app assumes it is exact."""

    tilt_deg: float = 1.0
    azimuth_deg: float = 0.0

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {"tilt_deg": (0.5, 2.0), "azimuth_deg": (0.0, 360.0)}

    def rotation(self) -> F64:
        """Body-from-mounted-body rotation: R_world_body @ this is the attitude the camera really has."""
        a = math.radians(self.azimuth_deg)
        return rot_z(a) @ rot_x(math.radians(self.tilt_deg)) @ rot_z(-a)


@dataclass(frozen=True)
class Vibration(Component):
    """Airframe vibration seen by the camera as a per-frame jitter of the body rates (RMS per axis)
    that feeds the renderer's motion blur."""

    rate_rms_deg_s: float = 10.0

    RANGES: ClassVar[dict[str, tuple[float, float]]] = {"rate_rms_deg_s": (3.0, 30.0)}


# ---------------------------------------------------------------------------------------------- profile
COMPONENTS: dict[str, type[Component]] = {
    "timing": Timing, "compute": Compute, "estimator": Estimator, "yaw": YawBehaviour, "wind": WindModel,
    "ground_effect": GroundEffect, "gear": Gear, "land_detector": LandDetector, "rangefinder": RangefinderErrors,
    "lens": Lens, "mount": Mount, "vibration": Vibration,
}
EFFECTS = tuple(COMPONENTS)


@dataclass(frozen=True)
class FieldProfile:
    """Which field effects are on, with their parameters (None: off, the ideal world's behaviour)."""

    timing: Timing | None = None
    compute: Compute | None = None
    estimator: Estimator | None = None
    yaw: YawBehaviour | None = None
    wind: WindModel | None = None
    ground_effect: GroundEffect | None = None
    gear: Gear | None = None
    land_detector: LandDetector | None = None
    rangefinder: RangefinderErrors | None = None
    lens: Lens | None = None
    mount: Mount | None = None
    vibration: Vibration | None = None

    @classmethod
    def draw(cls, seed: int, off: Iterable[str] = (), scene: Iterable[str] = ()) -> FieldProfile:
        """Every effect not in `off`, drawn from `seed` (each with its own generator). `scene` names the
        scene effects (the renderer's and the world's), which `off` may also name."""
        off = set(off)
        known = [*EFFECTS, *scene]
        unknown = off - set(known)
        if unknown:
            raise ValueError(f"unknown field effect(s) {sorted(unknown)} (known: {', '.join(known)})")
        kw: dict[str, Any] = {}
        for i, (name, comp) in enumerate(COMPONENTS.items()):
            if name not in off:
                kw[name] = comp.draw(component_rng(seed, i))
        return cls(**kw)

    @classmethod
    def for_profile(cls, profile: str, seed: int, off: Iterable[str] = (), scene: Iterable[str] = ()) -> FieldProfile:
        """The profile's effects: none for "ideal", every effect not in `off` for "field"."""
        if profile not in PROFILES:
            raise ValueError(f"unknown world profile {profile!r} (one of {', '.join(PROFILES)})")
        return cls() if profile == "ideal" else cls.draw(seed, off, scene)

    def with_values(self, values: dict[str, float]) -> FieldProfile:
        """These effects with some parameters set ("effect.parameter" -> value) instead of drawn; an effect
        that is off, an unknown effect or parameter, or a non-finite value is an error that names it."""
        out = self
        for key, value in values.items():
            name, _, param = key.partition(".")
            comp = getattr(out, name, None) if name in EFFECTS else None
            if comp is None:
                raise ValueError(f"field value {key!r}: effect {name!r} is off or unknown (known: {', '.join(EFFECTS)})")
            if param not in {f.name for f in fields(comp)}:
                raise ValueError(f"field value {key!r}: {type(comp).__name__} has no parameter {param!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"field value {key!r} must be finite, got {value!r}")
            out = replace(out, **{name: replace(comp, **{param: float(value)})})
        return out

    def active(self) -> list[str]:
        """The names of the effects that are on."""
        return [n for n in EFFECTS if getattr(self, n) is not None]

    def as_dict(self) -> dict[str, Any]:
        """Every effect that is on with its parameters."""
        return {n: c.as_dict() for n in EFFECTS if (c := getattr(self, n)) is not None}


def component_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The generator of one component (`stream` > 0: its runtime noise), independent of the others."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xF1E1D, index, stream])


def effect_rng(seed: int, name: str, stream: int = 1) -> np.random.Generator:
    """The runtime generator of the named effect."""
    return component_rng(seed, EFFECTS.index(name), stream)


# --------------------------------------------------------------------------------------- runtime pieces
class GaussMarkov:
    """First-order Gauss–Markov (Ornstein–Uhlenbeck) vector process with stationary RMS `sigma` per
    component and correlation time `tau` (autocorrelation exp(-|dt|/tau)); exact discretisation, so
    any step size gives the same statistics. Starts from its stationary distribution."""

    def __init__(self, sigma: float, tau_s: float, dim: int, rng: np.random.Generator) -> None:
        if tau_s <= 0 or sigma < 0:
            raise ValueError("GaussMarkov needs tau > 0 and sigma >= 0")
        self.sigma, self.tau, self.rng = float(sigma), float(tau_s), rng
        self.x = rng.normal(0.0, self.sigma, dim)

    def step(self, dt: float, sigma: float | None = None, tau_s: float | None = None) -> F64:
        """Advance by dt (optionally with new sigma and tau: a process whose statistics change)."""
        if sigma is not None:
            self.sigma = sigma
        if tau_s is not None:
            self.tau = max(tau_s, 1e-6)
        a = math.exp(-dt / self.tau)
        self.x = a * self.x + self.sigma * math.sqrt(max(0.0, 1.0 - a * a)) * self.rng.normal(0.0, 1.0, self.x.shape)
        return self.x


class StreamClock:
    """When the messages of one periodic stream are sampled and when they arrive. Message i is sampled
    at phase + i / rate and arrives latency + jitter_i later (jitter_i half-normal, at most 3 sigma);
    `newest(t)` is the newest message that has arrived by t (a late one overtaken is never seen)."""

    _N = 4096

    def __init__(self, rate_hz: float, latency_s: float, jitter_s: float, rng: np.random.Generator) -> None:
        if rate_hz <= 0 or latency_s < 0 or jitter_s < 0:
            raise ValueError("StreamClock needs rate > 0 and latency, jitter >= 0")
        self.period = 1.0 / rate_hz
        self.latency = latency_s
        self.phase = float(rng.uniform(0.0, self.period))
        self.jitter = np.minimum(np.abs(rng.normal(0.0, jitter_s, self._N)), 3.0 * jitter_s)
        self.jmax = 3.0 * jitter_s
        self.values = rng.normal(0.0, 1.0, (self._N, 3))  #: per-message unit noise (e.g. IMU noise)

    def sample_time(self, i: int) -> float:
        """When message i was sampled."""
        return self.phase + i * self.period

    def arrival(self, i: int) -> float:
        """When message i arrives (and is stamped)."""
        return self.sample_time(i) + self.latency + float(self.jitter[i % self._N])

    def newest(self, t: float) -> int | None:
        """Index of the newest message arrived by time t, or None if none has."""
        k = math.floor((t - self.latency - self.phase) / self.period + 1e-9)
        lowest = k - math.ceil(self.jmax / self.period) - 1
        for i in range(k, lowest - 1, -1):
            if i < 0:
                return None
            if self.arrival(i) <= t + 1e-12:
                return i
        return None


def euler_zyx(R: F64) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX) of a rotation matrix (the inverse of geometry.r_world_body)."""
    pitch = -math.asin(max(-1.0, min(1.0, float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw
