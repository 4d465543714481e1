"""Autopilot mode numbers <-> companion.types.FlightMode.

MAVSDK's own flight-mode enum is PX4's: it reads ArduCopter's LOITER and BRAKE both as HOLD and
CIRCLE or SMART_RTL as UNKNOWN. The true mode is HEARTBEAT.custom_mode, whose meaning depends on
the autopilot (MAV_AUTOPILOT) and, for ArduPilot, on the vehicle type. This module decodes it.

ArduCopter: custom_mode is the mode number of ArduCopter's `Mode::Number` (libraries ArduCopter/mode.h).
PX4: custom_mode packs main mode in bits 16..23 and sub mode in bits 24..31 (px4_custom_mode.h).
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.errors import UnsupportedModeError
from companion.types import FlightMode

#: MAV_AUTOPILOT values
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12

#: MAV_TYPE values flown with ArduCopter (quad, coaxial, heli, hexa, octo, tri, dodeca, deca)
COPTER_MAV_TYPES = frozenset({2, 3, 4, 13, 14, 15, 29, 35})

#: MAV_MODE_FLAG bits of HEARTBEAT.base_mode
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128

#: ArduCopter mode number -> name, as ArduCopter reports it (Copter 4.x).
ARDUCOPTER_MODE_NAMES: dict[int, str] = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
    22: "FLOWHOLD",
    23: "FOLLOW",
    24: "ZIGZAG",
    25: "SYSTEMID",
    26: "AUTOROTATE",
    27: "AUTO_RTL",
    28: "TURTLE",
}

#: ArduCopter mode number -> FlightMode; known numbers without a FlightMode of their own are OTHER.
_COPTER_TO_MODE: dict[int, FlightMode] = {
    0: FlightMode.STABILIZE,
    1: FlightMode.ACRO,
    2: FlightMode.ALT_HOLD,
    3: FlightMode.AUTO,
    4: FlightMode.GUIDED,
    5: FlightMode.LOITER,
    6: FlightMode.RTL,
    7: FlightMode.CIRCLE,
    9: FlightMode.LAND,
    16: FlightMode.POSHOLD,
    17: FlightMode.BRAKE,
    21: FlightMode.SMART_RTL,
    27: FlightMode.AUTO_RTL,
}

#: FlightMode -> ArduCopter mode number, for the modes the app may select.
_MODE_TO_COPTER: dict[FlightMode, int] = {m: n for n, m in _COPTER_TO_MODE.items()}

# PX4 main modes (px4_custom_mode.h)
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_MAIN_RATTITUDE = 8
# PX4 AUTO sub modes
PX4_AUTO_READY = 1
PX4_AUTO_TAKEOFF = 2
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5
PX4_AUTO_LAND = 6
PX4_AUTO_FOLLOW_TARGET = 8
PX4_AUTO_PRECLAND = 9

_PX4_MAIN_TO_MODE: dict[int, FlightMode] = {
    PX4_MAIN_MANUAL: FlightMode.STABILIZE,
    PX4_MAIN_STABILIZED: FlightMode.STABILIZE,
    PX4_MAIN_ALTCTL: FlightMode.ALT_HOLD,
    PX4_MAIN_POSCTL: FlightMode.POSHOLD,
    PX4_MAIN_ACRO: FlightMode.ACRO,
    PX4_MAIN_RATTITUDE: FlightMode.ACRO,
    PX4_MAIN_OFFBOARD: FlightMode.GUIDED,
}
_PX4_AUTO_TO_MODE: dict[int, FlightMode] = {
    PX4_AUTO_READY: FlightMode.OTHER,
    PX4_AUTO_TAKEOFF: FlightMode.TAKEOFF,
    PX4_AUTO_LOITER: FlightMode.LOITER,
    PX4_AUTO_MISSION: FlightMode.AUTO,
    PX4_AUTO_RTL: FlightMode.RTL,
    PX4_AUTO_LAND: FlightMode.LAND,
    PX4_AUTO_FOLLOW_TARGET: FlightMode.OTHER,
    PX4_AUTO_PRECLAND: FlightMode.LAND,
}
#: FlightMode -> (PX4 main mode, sub mode) for the modes the app may select.
_MODE_TO_PX4: dict[FlightMode, tuple[int, int]] = {
    FlightMode.STABILIZE: (PX4_MAIN_STABILIZED, 0),
    FlightMode.ALT_HOLD: (PX4_MAIN_ALTCTL, 0),
    FlightMode.POSHOLD: (PX4_MAIN_POSCTL, 0),
    FlightMode.ACRO: (PX4_MAIN_ACRO, 0),
    FlightMode.GUIDED: (PX4_MAIN_OFFBOARD, 0),
    FlightMode.LOITER: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    FlightMode.BRAKE: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    FlightMode.AUTO: (PX4_MAIN_AUTO, PX4_AUTO_MISSION),
    FlightMode.RTL: (PX4_MAIN_AUTO, PX4_AUTO_RTL),
    FlightMode.LAND: (PX4_MAIN_AUTO, PX4_AUTO_LAND),
    FlightMode.TAKEOFF: (PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF),
}


def copter_mode(custom_mode: int) -> FlightMode:
    """FlightMode of an ArduCopter mode number; unknown numbers are UNKNOWN."""
    if custom_mode in _COPTER_TO_MODE:
        return _COPTER_TO_MODE[custom_mode]
    return FlightMode.OTHER if custom_mode in ARDUCOPTER_MODE_NAMES else FlightMode.UNKNOWN


def copter_number(mode: FlightMode) -> int:
    """ArduCopter mode number that selects `mode`."""
    try:
        return _MODE_TO_COPTER[mode]
    except KeyError:
        raise UnsupportedModeError(f"ArduCopter has no mode for {mode.value}") from None


def px4_split(custom_mode: int) -> tuple[int, int]:
    """(main mode, sub mode) packed in a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode(custom_mode: int) -> FlightMode:
    """FlightMode of a PX4 custom_mode; unknown combinations are UNKNOWN."""
    main, sub = px4_split(custom_mode)
    if main == PX4_MAIN_AUTO:
        return _PX4_AUTO_TO_MODE.get(sub, FlightMode.UNKNOWN)
    return _PX4_MAIN_TO_MODE.get(main, FlightMode.UNKNOWN)


def px4_numbers(mode: FlightMode) -> tuple[int, int]:
    """(main mode, sub mode) that selects `mode` on PX4."""
    try:
        return _MODE_TO_PX4[mode]
    except KeyError:
        raise UnsupportedModeError(f"PX4 has no mode for {mode.value}") from None


@dataclass(frozen=True, slots=True)
class DecodedMode:
    """A HEARTBEAT's mode, decoded: the FlightMode and the autopilot's own name for it."""

    mode: FlightMode
    name: str
    custom_mode: int


def decode_heartbeat_mode(autopilot: int, mav_type: int, base_mode: int, custom_mode: int) -> DecodedMode:
    """Decode HEARTBEAT fields into a FlightMode (UNKNOWN when the numbering is not known)."""
    if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return DecodedMode(FlightMode.UNKNOWN, f"base_mode {base_mode}", custom_mode)
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA and mav_type in COPTER_MAV_TYPES:
        name = ARDUCOPTER_MODE_NAMES.get(custom_mode, f"mode {custom_mode}")
        return DecodedMode(copter_mode(custom_mode), name, custom_mode)
    if autopilot == MAV_AUTOPILOT_PX4:
        main, sub = px4_split(custom_mode)
        return DecodedMode(px4_mode(custom_mode), f"PX4 {main}.{sub}", custom_mode)
    return DecodedMode(FlightMode.UNKNOWN, f"autopilot {autopilot} type {mav_type} mode {custom_mode}",
                       custom_mode)


def set_mode_params(autopilot: int, mode: FlightMode) -> tuple[float, float, float]:
    """(param1, param2, param3) of MAV_CMD_DO_SET_MODE selecting `mode` on this autopilot."""
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(copter_number(mode)), 0.0
    if autopilot == MAV_AUTOPILOT_PX4:
        main, sub = px4_numbers(mode)
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
    raise UnsupportedModeError(f"mode selection on autopilot type {autopilot} is not supported")
