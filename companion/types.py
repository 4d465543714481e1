"""Plain value types that cross the ports. Every measurement carries its own timestamp `t`
(seconds on the monotonic clock of whoever produced it; the simulator's clock in simulation)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image: 8-bit monochrome, raw (distorted) sensor pixels."""

    t: float
    image: NDArray[np.uint8]
    seq: int


@dataclass(frozen=True, slots=True)
class Range:
    """One rangefinder reading: slant range along the sensor axis in metres."""

    t: float
    metres: float
    valid: bool
    #: the longest range the sensor can measure (m): its own report (DISTANCE_SENSOR) or the configured one
    max_m: float = math.inf

    @property
    def usable(self) -> bool:
        return self.valid and math.isfinite(self.metres) and self.metres > 0.0


@dataclass(frozen=True, slots=True)
class Attitude:
    """Roll, pitch, yaw (rad, ZYX Euler, NED/FRD) and body rates p, q, r (rad/s)."""

    t: float
    roll: float
    pitch: float
    yaw: float
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.roll, self.pitch, self.yaw, self.p, self.q, self.r))


@dataclass(frozen=True, slots=True)
class Ned:
    """A position or velocity in the local NED frame (m or m/s)."""

    t: float
    north: float
    east: float
    down: float

    def as_array(self) -> NDArray[np.float64]:
        return np.array([self.north, self.east, self.down])


class FlightMode(enum.Enum):
    """Autopilot modes the app reasons about, independent of the autopilot's own numbering."""

    UNKNOWN = "UNKNOWN"
    STABILIZE = "STABILIZE"
    ALT_HOLD = "ALT_HOLD"
    LOITER = "LOITER"
    POSHOLD = "POSHOLD"
    BRAKE = "BRAKE"
    AUTO = "AUTO"
    GUIDED = "GUIDED"  # ArduPilot GUIDED; PX4 Offboard maps here too
    RTL = "RTL"
    SMART_RTL = "SMART_RTL"
    AUTO_RTL = "AUTO_RTL"
    LAND = "LAND"
    ACRO = "ACRO"
    CIRCLE = "CIRCLE"
    TAKEOFF = "TAKEOFF"
    OTHER = "OTHER"


class Severity(enum.IntEnum):
    """MAVLink MAV_SEVERITY values."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A telemetry snapshot. `t` is when the newest field in it was received."""

    t: float
    armed: bool
    in_air: bool
    mode: FlightMode
    position: Ned
    velocity: Ned
    attitude: Attitude
    home: Ned | None = None
    mission_item: int = -1
    mission_item_is_rtl: bool = False
    extra: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Fix:
    """A visual position fix of the current frame against one keyframe.

    dx, dy: position (m) of the current camera's nadir point relative to the keyframe camera's
    nadir point, in the keyframe's level heading frame (x forward along the keyframe's heading,
    y right). dyaw: current yaw minus keyframe yaw (rad), from the images.
    cov: 3x3 covariance of (dx, dy, dyaw) in m², m·rad, rad².
    """

    t: float
    keyframe: int
    dx: float
    dy: float
    dyaw: float
    inliers: int
    matches: int
    consensus: float
    rms_m: float
    cov: NDArray[np.float64]
    height_m: float
    #: roll and pitch correction (rad) the fit found for the live frame (vision.tilt_refine; 0: rigid)
    droll: float = 0.0
    dpitch: float = 0.0


class NoFixReason(enum.Enum):
    TOO_FEW_FEATURES = "too few features"
    TOO_FEW_MATCHES = "too few matches"
    NO_CONSENSUS = "no consensus"
    AMBIGUOUS = "ambiguous"
    INVALID_HEIGHT = "invalid height"
    INVALID_ATTITUDE = "invalid attitude"
    IMAGE_INVALID = "image invalid"
    NO_KEYFRAME = "no keyframe"


@dataclass(frozen=True, slots=True)
class NoFix:
    """No usable fix, with the reason and what was seen (for logs and the failed-localisation rate)."""

    t: float
    reason: NoFixReason
    keyframe: int = -1
    matches: int = 0
    inliers: int = 0
    consensus: float = 0.0
    detail: str = ""


@dataclass(frozen=True, slots=True)
class LandingTarget:
    """Where the takeoff point is, from one accepted fix (landing_target mode).

    t: the fix's frame time. offset_*: from the vehicle to the target, NED (m), in the autopilot's frame
    (its EKF position plus our visual correction). target_*: the target's absolute position in the
    autopilot's local NED frame. roll/pitch/yaw: the attitude the frame was taken at (for a body frame)."""

    t: float
    offset_n: float
    offset_e: float
    offset_d: float
    target_n: float
    target_e: float
    target_d: float
    roll: float
    pitch: float
    yaw: float
