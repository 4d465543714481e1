"""What the landing machine takes in one step and what it gives back."""

from __future__ import annotations

from dataclasses import dataclass, field

from companion.landing.table import Action, Command, Event, LandingState
from companion.types import Fix, LandingTarget, NoFix, Range, Severity, VehicleState


@dataclass(frozen=True, slots=True)
class Inputs:
    """Everything the machine sees in one step. `now` is the step's clock (the newest frame's time
    when a frame drives the step)."""

    now: float
    vehicle: VehicleState | None
    range: Range | None = None
    frame_t: float | None = None
    vision: Fix | NoFix | None = None
    vision_ekf_ne: tuple[float, float] | None = None  # autopilot position when the frame was taken
    teach_done: bool = False
    command: Command | None = None
    fault: str | None = None
    #: height above the takeoff plane when the app has a better one than the rangefinder's (steps in
    #: the ground below held by the EKF height, companion.landing.height); None: from `range`
    height_m: float | None = None


@dataclass(frozen=True, slots=True)
class Setpoint:
    north: float
    east: float
    down: float
    yaw_rate: float = 0.0


@dataclass(frozen=True, slots=True)
class Transition:
    t: float
    prev: LandingState
    next: LandingState
    event: Event
    action: Action
    detail: str


@dataclass(slots=True)
class Outputs:
    state: LandingState
    setpoint: Setpoint | None = None
    target: LandingTarget | None = None
    transition: Transition | None = None
    messages: list[tuple[Severity, str]] = field(default_factory=list)
    info: dict[str, float | str | list[float] | None] = field(default_factory=dict)
    #: keep this step's frame as a landing keyframe: its anchor (north, east) and heading (teach.descent_keyframes)
    descent_keyframe: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class VisionRequest:
    """Which keyframes the app should try for the next frame, in order, and the predicted fix."""

    keyframes: tuple[int, ...]  # positions in TeachSummary.keyframes
    predicted: tuple[tuple[float, float] | None, ...]
