"""The landing's states, events, actions and its transition table (docs/design.md shows the table:
`table_markdown()`); `LandingMachine` (companion.landing.machine) runs it."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from companion.types import FlightMode


class LandingState(enum.Enum):
    IDLE = "IDLE"
    ASCEND_RECORD = "ASCEND_RECORD"
    PASSIVE = "PASSIVE"
    RETURN = "RETURN"
    DESCEND_MATCH = "DESCEND_MATCH"
    RECOVERY_CLIMB = "RECOVERY_CLIMB"
    HOLD_1M = "HOLD_1M"
    FINAL_DESCENT = "FINAL_DESCENT"
    LANDED = "LANDED"
    FALLBACK = "FALLBACK"
    #: landing.mode = landing_target: the autopilot lands; the companion streams LANDING_TARGET
    TARGET = "TARGET"


S = LandingState
#: States in which the app has control of the vehicle.
ACTIVE = frozenset({S.RETURN, S.DESCEND_MATCH, S.RECOVERY_CLIMB, S.HOLD_1M, S.FINAL_DESCENT})
RTL_MODES = frozenset({FlightMode.RTL, FlightMode.AUTO_RTL, FlightMode.SMART_RTL})
#: states in which the vision runs (the app flies, or it tells the autopilot where the target is)
LOCATING = ACTIVE | {S.TARGET}
#: states whose setpoints turn the vehicle to its keyframes' heading (control.yaw_kp)
STEERED = frozenset({S.DESCEND_MATCH, S.RECOVERY_CLIMB, S.HOLD_1M, S.FINAL_DESCENT})
class Event(enum.Enum):
    ARMED = "armed"
    RESUMED = "resumed in flight with a stored teach"
    DISARMED = "disarmed"
    TEACH_DONE = "teach complete"
    RTL_NEAR_HOME = "RTL brought the vehicle near home"
    START_COMMAND = "start command"
    NO_TEACH_AT_HOME = "RTL reached home but no teach is stored"
    TARGET_START = "returning home: the autopilot lands, the companion streams LANDING_TARGET"
    TARGET_LEFT = "the vehicle left RTL/LAND: LANDING_TARGET stopped"
    FIX_ACQUIRED = "visual fix acquired"
    HOLD_HEIGHT_REACHED = "hold height reached"
    CONSENSUS_LOST = "consensus lost"
    FIX_REGAINED = "fix regained"
    RECOVERY_EXHAUSTED = "recovery ceiling, time or attempts exhausted"
    ALIGNED = "aligned with the hold keyframe"
    TOUCHDOWN = "touchdown"
    GROUND_CONTACT = "on the ground by the companion's own sensors; the autopilot has not seen it"
    # faults: any active state -> FALLBACK
    PILOT_OVERRIDE = "pilot changed mode"
    CONTROL_REFUSED = "autopilot did not enter the guided mode"
    STALE_SENSOR = "camera, rangefinder or telemetry stale too long"
    FIX_TIMEOUT = "no fix for too long"
    GEOFENCE = "left the geofence around the teach path"
    LANDING_TIMEOUT = "landing took too long"
    PIPELINE_ERROR = "pipeline error"
    ABORT_COMMAND = "abort command"


FAULTS = (Event.PILOT_OVERRIDE, Event.CONTROL_REFUSED, Event.STALE_SENSOR, Event.FIX_TIMEOUT, Event.GEOFENCE,
          Event.LANDING_TIMEOUT, Event.PIPELINE_ERROR, Event.ABORT_COMMAND)


class Action(enum.Enum):
    NONE = "none"
    TAKE_CONTROL = "take control"
    RELEASE_FALLBACK = "release to the fallback mode"
    RELEASE_TO_PILOT = "stop sending setpoints; the pilot's mode stays"
    RELEASE_LAND = "hand the vehicle on the ground to the autopilot's LAND (it disarms when its detector fires)"
    DISARM = "disarm"


class Command(enum.Enum):
    """Operator commands (GCS / MQTT)."""

    START = "start"
    ABORT = "abort"
    #: the app restarted mid-landing (the store says so): start again, also from GUIDED
    RESUME = "resume"


@dataclass(frozen=True, slots=True)
class Row:
    state: LandingState
    event: Event
    guard: str
    next: LandingState
    action: Action


def _rows() -> tuple[Row, ...]:
    rows = [
        Row(S.IDLE, Event.ARMED, "armed on the ground (a stored teach of an earlier flight is dropped)",
            S.ASCEND_RECORD, Action.NONE),
        Row(S.IDLE, Event.RESUMED, "armed and already in the air (stored teach loaded, or none)", S.PASSIVE,
            Action.NONE),
        Row(S.ASCEND_RECORD, Event.TEACH_DONE, "top keyframe taken or climb ended", S.PASSIVE, Action.NONE),
        Row(S.ASCEND_RECORD, Event.DISARMED, "disarmed before the teach ended", S.IDLE, Action.NONE),
        Row(S.PASSIVE, Event.RTL_NEAR_HOME, "RTL mode or RTL item, near home, at landing height, slow", S.RETURN,
            Action.TAKE_CONTROL),
        Row(S.PASSIVE, Event.START_COMMAND, "operator start in RTL near home (or the app's own resume in GUIDED), "
            "teach loaded", S.RETURN, Action.TAKE_CONTROL),
        Row(S.PASSIVE, Event.NO_TEACH_AT_HOME, "RTL near home at landing height, no usable teach", S.FALLBACK,
            Action.RELEASE_FALLBACK),
        Row(S.PASSIVE, Event.DISARMED, "flight ended without a precision landing", S.IDLE, Action.NONE),
        Row(S.PASSIVE, Event.TARGET_START, "landing_target mode: RTL/LAND near home below target_max_height_m, "
            "teach loaded", S.TARGET, Action.NONE),
        Row(S.TARGET, Event.TARGET_LEFT, "mode is no longer RTL or LAND (the pilot or a mission)", S.PASSIVE,
            Action.NONE),
        Row(S.TARGET, Event.TOUCHDOWN, "autopilot reports landed (it disarms by itself)", S.LANDED, Action.NONE),
        Row(S.TARGET, Event.DISARMED, "disarmed", S.IDLE, Action.NONE),
        Row(S.RETURN, Event.FIX_ACQUIRED, "a fix passed the gate", S.DESCEND_MATCH, Action.NONE),
        Row(S.DESCEND_MATCH, Event.HOLD_HEIGHT_REACHED, "height <= hold height", S.HOLD_1M, Action.NONE),
        Row(S.DESCEND_MATCH, Event.CONSENSUS_LOST, "N frames without consensus, attempts left", S.RECOVERY_CLIMB,
            Action.NONE),
        Row(S.DESCEND_MATCH, Event.RECOVERY_EXHAUSTED, "N frames without consensus, no attempts left", S.FALLBACK,
            Action.RELEASE_FALLBACK),
        Row(S.RECOVERY_CLIMB, Event.FIX_REGAINED, "a fix passed the gate", S.DESCEND_MATCH, Action.NONE),
        Row(S.RECOVERY_CLIMB, Event.RECOVERY_EXHAUSTED, "ceiling or recovery time reached", S.FALLBACK,
            Action.RELEASE_FALLBACK),
        Row(S.HOLD_1M, Event.CONSENSUS_LOST, "N frames without consensus, attempts left", S.RECOVERY_CLIMB,
            Action.NONE),
        Row(S.HOLD_1M, Event.RECOVERY_EXHAUSTED, "N frames without consensus, no attempts left", S.FALLBACK,
            Action.RELEASE_FALLBACK),
        Row(S.HOLD_1M, Event.ALIGNED, "error < threshold for N fresh fixes", S.FINAL_DESCENT, Action.NONE),
        Row(S.FINAL_DESCENT, Event.TOUCHDOWN, "autopilot reports landed", S.LANDED, Action.DISARM),
        Row(S.FINAL_DESCENT, Event.GROUND_CONTACT, "range at the takeoff height, no vertical motion, for "
            "ground_contact_s; autopilot still reports in the air", S.LANDED, Action.RELEASE_LAND),
        Row(S.LANDED, Event.DISARMED, "disarmed", S.IDLE, Action.NONE),
        Row(S.FALLBACK, Event.DISARMED, "disarmed", S.IDLE, Action.NONE),
    ]
    for s in sorted(ACTIVE, key=lambda x: x.value):
        for e in FAULTS:
            if s in (S.FINAL_DESCENT, S.RECOVERY_CLIMB) and e is Event.FIX_TIMEOUT:
                continue  # the final descent may be blind; the recovery climb has its own time limit
            act = Action.RELEASE_TO_PILOT if e is Event.PILOT_OVERRIDE else Action.RELEASE_FALLBACK
            rows.append(Row(s, e, "any time", S.FALLBACK, act))
    return tuple(rows)


#: The transition table (docs/design.md shows it: table_markdown()), one row per (state, event).
TRANSITIONS: tuple[Row, ...] = _rows()
_TABLE: dict[tuple[LandingState, Event], Row] = {(r.state, r.event): r for r in TRANSITIONS}


def table_markdown() -> str:
    """The transition table as markdown: every row but the fault rows of the active states, which follow
    one rule (any fault in any active state: FALLBACK and a hand-off; a pilot's mode change: setpoints
    stop, the pilot's mode stays)."""
    lines = ["| state | event | guard | next | action |", "|---|---|---|---|---|"]
    for r in TRANSITIONS:
        if r.state in ACTIVE and r.event in FAULTS:
            continue
        lines.append(f"| {r.state.value} | {r.event.name} | {r.guard} | {r.next.value} | {r.action.name} |")
    return "\n".join(lines)
