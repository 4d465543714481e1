"""Pre-flight check: the autopilot settings the precision landing depends on, and what is wrong with them.

The landing only works if the autopilot plays its part: RTL must bring the vehicle home and hover at a
height where the app takes over (ArduCopter RTL_ALT_FINAL > 0, PX4 RTL_LAND_DELAY -1), GUIDED/Offboard
must stop the vehicle soon after the companion stops, the rangefinder (when it is wired to the
autopilot) must look down and reach the landing heights, and the failsafes decide what happens to a
landing in progress when the RC or GCS link is lost. `check_autopilot()` reads the whole parameter
table once and compares it with the app's configuration; every finding names the parameter it is
about, and a parameter the autopilot does not have is a finding too, never an error.

Both naming generations of ArduCopter work: the centimetre names of Copter 4.6 and before
(RTL_ALT_FINAL, RNGFND1_MAX_CM) and the metre names of newer firmware (RTL_ALT_FINAL_M, RNGFND1_MAX);
whichever exists is read. Messages start with "PL " and fit a 50-character STATUSTEXT where they can
(the adapter chunks longer ones); `summarise()` gives the lines to send once to the GCS and over MQTT.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from companion.config import Config
from companion.errors import VehicleError
from companion.io.ardupilot_params import RENAMED
from companion.landing.machine import LANDING_START_BAND_M
from companion.types import Severity

#: the landing machine takes over at heights up to control.landing_start_height_m plus this (its takeover
#: rule in companion/landing/machine.py); an RTL that hovers higher is never taken over
TAKEOVER_BAND_M = LANDING_START_BAND_M
#: the rangefinder must reach this factor beyond a height: it measures the slant range, longer when tilted
RANGE_MARGIN = 1.05
#: a GUIDED/Offboard timeout shorter than this many setpoint periods stops the vehicle on one late setpoint
SETPOINT_PERIODS = 3
#: RNGFNDn_ORIENT of a downward rangefinder (ROTATION_PITCH_270), the only one the adapter reads
ORIENT_DOWN = 25

# ArduCopter failsafe actions (FS_GCS_ENABLE and FS_THR_ENABLE number them differently)
_GCS_ACTIONS = {1: "RTL", 2: "RTL", 3: "SmartRTL", 4: "SmartRTL/LAND", 5: "LAND", 6: "RTL/mission land",
                7: "Brake/LAND"}
_THR_ACTIONS = {1: "RTL", 2: "RTL", 3: "LAND", 4: "SmartRTL/RTL", 5: "SmartRTL/LAND", 6: "RTL/mission land",
                7: "Brake/LAND"}
_RTL_ACTIONS = frozenset({"RTL", "RTL/mission land"})
#: FS_OPTIONS bit 2: "Continue if in Guided on RC failsafe"
FS_OPTION_RC_CONTINUE_GUIDED = 1 << 2
# PX4 failsafe actions
_OBL_ACTIONS = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land", 5: "Hold",
                6: "Terminate", 7: "Disarm"}
_RCL_ACTIONS = {1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm"}
_DLL_ACTIONS = {1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm"}
#: COM_RCL_EXCEPT / COM_DLL_EXCEPT bit 2: no failsafe in Offboard
PX4_EXCEPT_OFFBOARD = 1 << 2


@dataclass(frozen=True, slots=True)
class Finding:
    """One thing the check has to say about one parameter.

    `value` is the parameter's value as the autopilot reports it (in its own unit), None when the
    autopilot does not have it; `param` then lists the names tried. `message` is the short line for the
    GCS; `advice` says why it matters and what to set (for the CLI, logs and the docs).
    """

    severity: Severity
    param: str
    value: float | None
    message: str
    advice: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (severity by name)."""
        return {"severity": self.severity.name, "param": self.param, "value": self.value,
                "message": self.message, "advice": self.advice}


class ParamSource(Protocol):
    """What the check needs from the vehicle adapter (MavsdkVehicle provides it)."""

    async def get_all_params(self) -> dict[str, float]:
        """The autopilot's whole parameter table, integers as floats."""
        ...


async def check_autopilot(vehicle: ParamSource, cfg: Config) -> list[Finding]:
    """Read the autopilot's parameters once and check them against `cfg` (see evaluate()).

    Raises VehicleError when no parameter table can be had; a single missing parameter is a finding.
    """
    params = await vehicle.get_all_params()
    if not params:
        raise VehicleError("read the parameters: the autopilot sent none")
    return evaluate(params, cfg)


def evaluate(params: Mapping[str, float], cfg: Config) -> list[Finding]:
    """The findings for a parameter table: ArduCopter or PX4 rules as cfg.vehicle.autopilot says."""
    check = _Check(params, cfg)
    if cfg.vehicle.autopilot == "px4":
        check.px4()
    else:
        check.arducopter()
    return check.findings


def summarise(findings: Sequence[Finding]) -> list[tuple[Severity, str]]:
    """The lines to send once to the GCS (STATUSTEXT) and over MQTT: every error and warning, most
    severe first, then one summary line (its severity the worst one found). INFO findings (settings that
    are fine, or do not matter much) stay out: the GCS link is narrow and the CLI shows them all."""
    serious = sorted((f for f in findings if f.severity <= Severity.WARNING), key=lambda f: f.severity)
    lines: list[tuple[Severity, str]] = []
    for f in serious:
        if (f.severity, f.message) not in lines:
            lines.append((f.severity, f.message))
    errors = sum(1 for f in serious if f.severity <= Severity.ERROR)
    warnings = len(serious) - errors
    if not serious:
        lines.append((Severity.INFO, f"PL check: autopilot settings OK ({len(findings)} checked)"))
    else:
        counts = [_count(n, word) for n, word in ((errors, "error"), (warnings, "warning")) if n]
        lines.append((Severity.ERROR if errors else Severity.WARNING, "PL check: " + ", ".join(counts)))
    return lines


def _count(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _g(x: float) -> str:
    """A parameter value as people write it (float32 noise rounded away)."""
    return f"{x:.6g}"


def _d(x: float) -> str:
    """A derived figure (a period, a distance) to three digits."""
    return f"{x:.3g}"


@dataclass(frozen=True, slots=True)
class _Length:
    """A length parameter of either naming generation: the name found, its raw value and unit, metres."""

    name: str
    raw: float
    unit: str
    metres: float

    @property
    def text(self) -> str:
        return f"{self.name} {_g(self.raw)} {self.unit}"

    def setting(self, metres: float) -> str:
        """How to write `metres` into this parameter."""
        return f"{_g(metres)} (m)" if self.unit == "m" else f"{_g(round(metres * 100.0))} (cm)"


class _Check:
    """Collects the findings of one evaluation."""

    def __init__(self, params: Mapping[str, float], cfg: Config) -> None:
        self.p = params
        self.cfg = cfg
        self.findings: list[Finding] = []
        c, v = cfg.control, cfg.vehicle
        self.start = c.landing_start_height_m
        self.limit = c.landing_start_height_m + TAKEOVER_BAND_M
        self.period = 1.0 / v.setpoint_rate_hz
        #: the app allows its takeover (mode change acknowledged, then seen in HEARTBEAT) this long
        self.window = 2.0 * v.command_timeout_s + 1.0 + v.offboard_preroll_s

    def add(self, severity: Severity, param: str, value: float | None, message: str, advice: str = "") -> None:
        self.findings.append(Finding(severity, param, value, message, advice))

    def get(self, name: str) -> float | None:
        v = self.p.get(name)
        return None if v is None else float(v)

    def length(self, metre_name: str, cm_name: str) -> _Length | None:
        """Whichever of the two names exists (the metre name when, oddly, both do)."""
        if metre_name in self.p:
            raw = float(self.p[metre_name])
            return _Length(metre_name, raw, "m", raw)
        if cm_name in self.p:
            assert RENAMED[metre_name][0] == cm_name, (metre_name, cm_name)
            raw = float(self.p[cm_name])
            return _Length(cm_name, raw, "cm", raw / RENAMED[metre_name][1])
        return None

    # ------------------------------------------------------------------ ArduCopter

    def arducopter(self) -> None:
        final = self.rtl_final()
        self.rtl_loiter(final)
        self.rally()
        self.timeout("GUID_TIMEOUT", 3.0, "stops", "GUIDED stops the vehicle")
        if self.cfg.rangefinder.kind == "mavlink":
            self.rangefinder(final)
        options = self.fs_options()
        self.fs_gcs(final)
        self.fs_thr(options)
        self.fs_ekf()

    def rtl_final(self) -> _Length | None:
        final = self.length("RTL_ALT_FINAL_M", "RTL_ALT_FINAL")
        start = self.start
        if final is None:
            self.add(Severity.WARNING, "RTL_ALT_FINAL_M/RTL_ALT_FINAL", None,
                     "PL RTL_ALT_FINAL(_M) not found: RTL unchecked",
                     "Neither RTL_ALT_FINAL_M (m) nor RTL_ALT_FINAL (cm) exists, so the check cannot tell whether "
                     "RTL hovers for the takeover or lands by itself.")
            return None
        h = final.metres
        if h <= 0.0:
            self.add(Severity.ERROR, final.name, final.raw, f"PL {final.name} is 0: RTL lands by itself",
                     f"RTL then descends and lands instead of hovering for the companion to take over. Set "
                     f"{final.name} to {final.setting(start)}, the landing start height "
                     f"(control.landing_start_height_m).")
        elif h > self.limit:
            self.add(Severity.ERROR, final.name, final.raw, f"PL {final.text} > {_g(self.limit)} m: no takeover",
                     f"RTL hovers at {_g(h)} m; the app takes over at most {_g(TAKEOVER_BAND_M)} m above "
                     f"control.landing_start_height_m ({_g(start)} m), so it never does and the vehicle hovers "
                     f"until a failsafe or the pilot acts. Set {final.name} to {final.setting(start)}.")
        elif h < start - TAKEOVER_BAND_M:
            self.add(Severity.INFO, final.name, final.raw, f"PL {final.text}: below the {_g(start)} m start",
                     f"The app takes over on RTL's way down (at {_g(self.limit)} m or below) or at the hover, and "
                     f"climbs back to the landing start ({_g(start)} m).")
        else:
            self.add(Severity.INFO, final.name, final.raw, f"PL {final.text}: RTL hovers for takeover",
                     f"RTL descends to {_g(h)} m above home and hovers there; the app takes over at or below "
                     f"{_g(self.limit)} m.")
        return final

    def rtl_loiter(self, final: _Length | None) -> None:
        ms = self.get("RTL_LOIT_TIME")
        if ms is None:
            self.add(Severity.INFO, "RTL_LOIT_TIME", None, "PL RTL_LOIT_TIME not found: not checked")
            return
        s = ms / 1000.0
        if final is not None and final.metres > 0.0:
            self.add(Severity.INFO, "RTL_LOIT_TIME", ms, f"PL RTL_LOIT_TIME {_g(ms)} ms: {_g(s)} s before descent",
                     f"RTL loiters at its return altitude this long, then descends to {final.name} and hovers: "
                     f"it only delays the takeover.")
        elif s < self.window:
            self.add(Severity.WARNING, "RTL_LOIT_TIME", ms,
                     f"PL RTL_LOIT_TIME {_g(ms)} ms < {_d(self.window)} s to take over",
                     f"With RTL landing by itself, its loiter above home is the only time the app has to take "
                     f"over, and a takeover may take {_d(self.window)} s (the mode change's ack and HEARTBEAT). "
                     f"Better: make RTL hover (RTL_ALT_FINAL).")
        else:
            self.add(Severity.INFO, "RTL_LOIT_TIME", ms, f"PL RTL_LOIT_TIME {_g(ms)} ms: {_g(s)} s to take over",
                     "RTL loiters above home this long before it descends.")

    def rally(self) -> None:
        n = self.get("RALLY_TOTAL")
        r = self.cfg.safety.takeover_radius_m
        if n is None:
            self.add(Severity.INFO, "RALLY_TOTAL", None, "PL RALLY_TOTAL not found: rally unchecked")
        elif n > 0:
            self.add(Severity.WARNING, "RALLY_TOTAL", n, f"PL RALLY_TOTAL {_g(n)}: RTL may not return home",
                     f"With rally points RTL flies to the nearest rally point (or home); the app takes over only "
                     f"within safety.takeover_radius_m ({_g(r)} m) of home.")
        else:
            self.add(Severity.INFO, "RALLY_TOTAL", n, "PL RALLY_TOTAL 0: RTL returns home")

    def timeout(self, name: str, default_s: float, short: str, effect: str) -> None:
        """GUID_TIMEOUT (ArduCopter) or COM_OF_LOSS_T (PX4) against the app's setpoint stream: `effect` is
        what the autopilot does when the setpoints stop for that long (`short`: the same in a word)."""
        t = self.get(name)
        v = self.cfg.vehicle
        if t is None:
            self.add(Severity.WARNING, name, None, f"PL {name} not found: not checked",
                     f"The check cannot tell how soon {effect} when the companion stops.")
            return
        stream = (f"The app sends a setpoint every {_d(self.period)} s (vehicle.setpoint_rate_hz "
                  f"{_g(v.setpoint_rate_hz)} Hz)")
        flown = t * self.cfg.control.max_speed_m_s
        if t <= self.period:
            self.add(Severity.ERROR, name, t, f"PL {name} {_g(t)} s: trips between setpoints",
                     f"{stream}, not within {_g(t)} s, so {effect} between two of them. Set {name} to "
                     f"{_g(default_s)} s (the default).")
        elif t < SETPOINT_PERIODS * self.period:
            self.add(Severity.WARNING, name, t, f"PL {name} {_g(t)} s: a late setpoint trips it",
                     f"{stream}; when one comes {_g(t)} s late, {effect}. Set {name} to "
                     f"{_d(SETPOINT_PERIODS * self.period)} s or more ({_g(default_s)} s is the default).")
        elif flown > self.cfg.safety.geofence_radius_m:
            self.add(Severity.WARNING, name, t, f"PL {name} {_g(t)} s: flies {_d(flown)} m after app loss",
                     f"If the companion dies, the vehicle flies its last setpoint (up to control.max_speed_m_s "
                     f"{_g(self.cfg.control.max_speed_m_s)} m/s) for {_g(t)} s before {effect}, beyond "
                     f"safety.geofence_radius_m ({_g(self.cfg.safety.geofence_radius_m)} m).")
        else:
            self.add(Severity.INFO, name, t, f"PL {name} {_g(t)} s: {short} {_g(t)} s after the app",
                     f"{stream}; {_g(t)} s after the last one {effect}. While the process runs, the adapter sends "
                     f"zero velocity after vehicle.setpoint_watchdog_s without a setpoint from the app.")

    def rangefinder(self, final: _Length | None) -> None:
        kind = self.get("RNGFND1_TYPE")
        if kind is None:
            self.add(Severity.WARNING, "RNGFND1_TYPE", None, "PL RNGFND1_TYPE not found: rangefinder unchecked",
                     'rangefinder.kind is "mavlink": the app needs the autopilot\'s downward DISTANCE_SENSOR.')
            return
        if kind == 0:
            self.add(Severity.ERROR, "RNGFND1_TYPE", kind, "PL RNGFND1_TYPE 0: no rangefinder on autopilot",
                     'rangefinder.kind is "mavlink": the app needs the autopilot\'s downward DISTANCE_SENSOR for '
                     'every height. Set up RNGFND1_* for the sensor, or wire it to the companion '
                     '(rangefinder.kind = "sf30").')
            return
        self.add(Severity.INFO, "RNGFND1_TYPE", kind, f"PL RNGFND1_TYPE {_g(kind)}: rangefinder set up")
        orient = self.get("RNGFND1_ORIENT")
        if orient is None:
            self.add(Severity.WARNING, "RNGFND1_ORIENT", None, "PL RNGFND1_ORIENT not found: unchecked",
                     "The app reads only a downward DISTANCE_SENSOR (orientation 25).")
        elif orient != ORIENT_DOWN:
            self.add(Severity.ERROR, "RNGFND1_ORIENT", orient, f"PL RNGFND1_ORIENT {_g(orient)}: not 25 (down)",
                     "The app reads only the downward DISTANCE_SENSOR (RNGFND1_ORIENT 25, pitch 270): it gets no "
                     "height from this one, so no teach and no landing.")
        else:
            self.add(Severity.INFO, "RNGFND1_ORIENT", orient, "PL RNGFND1_ORIENT 25: points down")
        reach = self.length("RNGFND1_MAX", "RNGFND1_MAX_CM")
        if reach is None:
            self.add(Severity.WARNING, "RNGFND1_MAX/RNGFND1_MAX_CM", None,
                     "PL RNGFND1_MAX(_CM) not found: range unchecked",
                     "Neither RNGFND1_MAX (m) nor RNGFND1_MAX_CM (cm) exists: the check cannot tell how high the "
                     "rangefinder reaches.")
            return
        m = reach.metres
        usable = m / RANGE_MARGIN
        top = self.cfg.teach.top_m
        hover = final.metres if final is not None and final.metres > 0.0 else None
        need = f"{_d(RANGE_MARGIN * max(self.start, top))} m"
        if hover is not None and usable < hover:
            self.add(Severity.ERROR, reach.name, reach.raw, f"PL {reach.text}: short of {_g(hover)} m RTL hover",
                     f"Above {_g(m)} m the app has no height, and at RTL's hover ({_g(hover)} m) it cannot take "
                     f"over. Set {reach.name} to the sensor's real range; it must reach {need} "
                     f"(slant range when tilted) or RTL must hover lower.")
        elif usable < top:
            self.add(Severity.WARNING, reach.name, reach.raw, f"PL {reach.text}: teach tops out at {usable:.1f} m",
                     f"Keyframes need a height, so the teach stops at the rangefinder's reach, below teach.top_m "
                     f"({_g(top)} m), and the landing starts above the taught heights. It must reach {need}.")
        elif usable < self.start:
            self.add(Severity.WARNING, reach.name, reach.raw, f"PL {reach.text}: short of the {_g(self.start)} m start",
                     f"At the landing start (control.landing_start_height_m {_g(self.start)} m) the app has no "
                     f"height and holds until it falls back. It must reach {need}.")
        else:
            self.add(Severity.INFO, reach.name, reach.raw, f"PL {reach.text}: reaches the {_g(self.start)} m start")

    def fs_options(self) -> int:
        v = self.get("FS_OPTIONS")
        if v is None:
            self.add(Severity.INFO, "FS_OPTIONS", None, "PL FS_OPTIONS not found: taken as 0")
            return 0
        bits = int(v)
        state = "set" if bits & FS_OPTION_RC_CONTINUE_GUIDED else "clear"
        self.add(Severity.INFO, "FS_OPTIONS", v, f"PL FS_OPTIONS {_g(v)}: bit 2 (GUIDED on RC loss) {state}",
                 "Bit 2 lets GUIDED go on through an RC failsafe; no bit does so for a GCS failsafe (bits 1 and 4 "
                 "cover AUTO and the pilot's modes).")
        return bits

    def fs_gcs(self, final: _Length | None) -> None:
        v = self.get("FS_GCS_ENABLE")
        if v is None:
            self.add(Severity.INFO, "FS_GCS_ENABLE", None, "PL FS_GCS_ENABLE not found: not checked")
            return
        if v == 0:
            self.add(Severity.INFO, "FS_GCS_ENABLE", v, "PL FS_GCS_ENABLE 0: GCS loss ignored",
                     "A lost GCS link does not interrupt the landing.")
            return
        action = _GCS_ACTIONS.get(int(v), f"action {_g(v)}")
        advice = ("A lost GCS link (no HEARTBEAT from the SYSID_MYGCS system for FS_GCS_TIMEOUT s, once one was "
                  "seen) switches the vehicle out of GUIDED mid-landing: no FS_OPTIONS bit keeps GUIDED on a GCS "
                  "failsafe. The app then stops its setpoints and leaves the vehicle to the failsafe.")
        if action in _RTL_ACTIONS and final is not None and final.metres > 0.0:
            advice += (f" RTL then hovers at {final.name} ({_g(final.metres)} m) and does not land, and the app "
                       f"does not take over again before the vehicle disarms.")
        self.add(Severity.WARNING, "FS_GCS_ENABLE", v, f"PL FS_GCS_ENABLE {_g(v)}: GCS loss -> {action}",
                 advice + " 5 (LAND) ends it in a plain landing.")

    def fs_thr(self, options: int) -> None:
        v = self.get("FS_THR_ENABLE")
        if v is None:
            self.add(Severity.INFO, "FS_THR_ENABLE", None, "PL FS_THR_ENABLE not found: not checked")
        elif v == 0:
            self.add(Severity.INFO, "FS_THR_ENABLE", v, "PL FS_THR_ENABLE 0: RC loss ignored",
                     "A lost RC link does not interrupt the landing.")
        elif options & FS_OPTION_RC_CONTINUE_GUIDED:
            self.add(Severity.INFO, "FS_THR_ENABLE", v, f"PL FS_THR_ENABLE {_g(v)}: RC loss keeps GUIDED",
                     "FS_OPTIONS bit 2 lets the GUIDED landing go on through an RC failsafe.")
        else:
            action = _THR_ACTIONS.get(int(v), f"action {_g(v)}")
            self.add(Severity.WARNING, "FS_THR_ENABLE", v, f"PL FS_THR_ENABLE {_g(v)}: RC loss -> {action}",
                     "An RC failsafe switches the vehicle out of GUIDED mid-landing (an RC-failsafe RTL lands "
                     "even with RTL_ALT_FINAL above 0). FS_OPTIONS bit 2 (+4) lets the GUIDED landing go on.")

    def fs_ekf(self) -> None:
        v = self.get("FS_EKF_ACTION")
        if v is None:
            self.add(Severity.INFO, "FS_EKF_ACTION", None, "PL FS_EKF_ACTION not found: not checked")
        elif v == 0:
            self.add(Severity.WARNING, "FS_EKF_ACTION", v, "PL FS_EKF_ACTION 0: EKF failure only reported",
                     "GUIDED goes on with a failed position estimate, and the app's setpoints rest on it. 1 or 3 "
                     "switch to LAND.")
        elif v == 2:
            self.add(Severity.WARNING, "FS_EKF_ACTION", v, "PL FS_EKF_ACTION 2: EKF failure -> AltHold",
                     "AltHold holds the height but drifts with the wind until a pilot flies it. 1 or 3 switch to "
                     "LAND.")
        elif v in (1, 3):
            self.add(Severity.INFO, "FS_EKF_ACTION", v, f"PL FS_EKF_ACTION {_g(v)}: EKF failure -> LAND",
                     "The landing ends in the autopilot's LAND when its position estimate fails.")
        else:
            self.add(Severity.INFO, "FS_EKF_ACTION", v, f"PL FS_EKF_ACTION {_g(v)}: unknown action")

    # ------------------------------------------------------------------ PX4

    def px4(self) -> None:
        delay = self.rtl_land_delay()
        self.rtl_descend_alt()
        self.timeout("COM_OF_LOSS_T", 1.0, "failsafe", "the offboard-loss failsafe (COM_OBL_RC_ACT) acts")
        self.offboard_loss(delay)
        self.px4_link_loss("NAV_RCL_ACT", "COM_RCL_EXCEPT", "RC", _RCL_ACTIONS)
        self.px4_link_loss("NAV_DLL_ACT", "COM_DLL_EXCEPT", "GCS", _DLL_ACTIONS)

    def rtl_land_delay(self) -> float | None:
        d = self.get("RTL_LAND_DELAY")
        w = self.window
        if d is None:
            self.add(Severity.WARNING, "RTL_LAND_DELAY", None, "PL RTL_LAND_DELAY not found: RTL unchecked",
                     "The check cannot tell whether Return hovers for the takeover or lands by itself.")
        elif d < 0:
            self.add(Severity.INFO, "RTL_LAND_DELAY", d, f"PL RTL_LAND_DELAY {_g(d)}: RTL hovers for takeover",
                     "Return waits at RTL_DESCEND_ALT without landing until the app takes over.")
        elif d == 0:
            self.add(Severity.ERROR, "RTL_LAND_DELAY", d, "PL RTL_LAND_DELAY 0: RTL lands by itself",
                     f"Return lands as soon as it reaches RTL_DESCEND_ALT. Set RTL_LAND_DELAY to -1 (hover until "
                     f"the app takes over), or to {_g(w)} s or more.")
        elif d < w:
            self.add(Severity.WARNING, "RTL_LAND_DELAY", d, f"PL RTL_LAND_DELAY {_g(d)} s < {_g(w)} s to take over",
                     f"Return lands after {_g(d)} s at RTL_DESCEND_ALT; a takeover may take {_g(w)} s. Set -1.")
        else:
            self.add(Severity.INFO, "RTL_LAND_DELAY", d, f"PL RTL_LAND_DELAY {_g(d)} s: lands after {_g(d)} s",
                     "Return lands by itself if the app has not taken over by then.")
        return d

    def rtl_descend_alt(self) -> None:
        h = self.get("RTL_DESCEND_ALT")
        start = self.start
        if h is None:
            self.add(Severity.WARNING, "RTL_DESCEND_ALT", None, "PL RTL_DESCEND_ALT not found: unchecked")
        elif h > self.limit:
            self.add(Severity.ERROR, "RTL_DESCEND_ALT", h, f"PL RTL_DESCEND_ALT {_g(h)} m > {_g(self.limit)} m: no takeover",
                     f"Return waits at {_g(h)} m; the app takes over at most {_g(TAKEOVER_BAND_M)} m above "
                     f"control.landing_start_height_m ({_g(start)} m), so it never does. Set RTL_DESCEND_ALT to "
                     f"{_g(start)} (m).")
        elif h < start - TAKEOVER_BAND_M:
            self.add(Severity.INFO, "RTL_DESCEND_ALT", h, f"PL RTL_DESCEND_ALT {_g(h)} m: below {_g(start)} m start",
                     f"The app takes over on the way down or at {_g(h)} m and climbs back to the landing start.")
        else:
            self.add(Severity.INFO, "RTL_DESCEND_ALT", h, f"PL RTL_DESCEND_ALT {_g(h)} m: waits for takeover")

    def offboard_loss(self, land_delay: float | None) -> None:
        v = self.get("COM_OBL_RC_ACT")
        if v is None:
            self.add(Severity.WARNING, "COM_OBL_RC_ACT", None, "PL COM_OBL_RC_ACT not found: not checked",
                     "The check cannot tell what PX4 does when the companion's setpoints stop.")
            return
        action = _OBL_ACTIONS.get(int(v), f"action {_g(v)}")
        msg = f"PL COM_OBL_RC_ACT {_g(v)}: app loss -> {action}"
        if action in ("Terminate", "Disarm"):
            self.add(Severity.ERROR, "COM_OBL_RC_ACT", v, msg,
                     "A stalled or crashed companion (setpoints missing for COM_OF_LOSS_T) would stop the motors "
                     "mid-landing. 4 (Land) ends it in a plain landing.")
        elif action in ("Position", "Altitude", "Stabilized"):
            self.add(Severity.WARNING, "COM_OBL_RC_ACT", v, msg,
                     f"When the companion's setpoints stop, the vehicle goes to {action} mode, which needs a pilot "
                     "on the sticks. 4 (Land) ends it in a plain landing.")
        elif action == "Hold" or (action == "Return" and land_delay is not None and land_delay < 0):
            self.add(Severity.WARNING, "COM_OBL_RC_ACT", v, msg,
                     f"When the companion's setpoints stop, {action} hovers (Return with RTL_LAND_DELAY -1 never "
                     "lands) until a pilot or another failsafe acts. 4 (Land) ends it in a plain landing.")
        else:
            self.add(Severity.INFO, "COM_OBL_RC_ACT", v, msg,
                     "When the companion's setpoints stop, the autopilot lands the vehicle.")

    def px4_link_loss(self, name: str, except_name: str, link: str, actions: Mapping[int, str]) -> None:
        v = self.get(name)
        exc = self.get(except_name)
        if exc is None:
            self.add(Severity.INFO, except_name, None, f"PL {except_name} not found: taken as 0")
        if v is None:
            self.add(Severity.INFO, name, None, f"PL {name} not found: not checked")
        elif int(exc or 0) & PX4_EXCEPT_OFFBOARD:
            self.add(Severity.INFO, name, v, f"PL {name} {_g(v)}: {link} loss ignored in Offboard",
                     f"{except_name} bit 2 (Offboard) keeps the landing going when the {link} link is lost.")
        elif int(v) not in actions:
            self.add(Severity.INFO, name, v, f"PL {name} {_g(v)}: {link} loss keeps Offboard",
                     f"A lost {link} link does not interrupt the landing.")
        else:
            self.add(Severity.WARNING, name, v, f"PL {name} {_g(v)}: {link} loss -> {actions[int(v)]}",
                     f"A lost {link} link switches the vehicle out of Offboard mid-landing; the app then stops and "
                     f"leaves it to the failsafe. {except_name} bit 2 (Offboard, +4) lets the landing go on.")
