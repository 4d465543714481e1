"""ArduCopter parameters whose name and unit changed between releases.

Copter 4.6 and earlier (and 4.7.0-dev builds before the change) name lengths and speeds in centimetres
(`RTL_ALT_FINAL` 800 cm, `WPNAV_SPEED` 500 cm/s, `RNGFND1_MAX_CM` 4000 cm); recent master uses metres and
new names (`RTL_ALT_FINAL_M` 8 m, `WP_SPD` 5 m/s, `RNGFND1_MAX` 40 m). A build knows one generation and,
given the other's name (in a .parm file or a PARAM_SET), ignores it without a word. Everything here
speaks the metre names; `for_build` puts each setting under the name the autopilot has, in its unit.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from companion.errors import UnknownParameter

#: metre-generation name -> (centimetre-generation name, centimetre value per metre value)
RENAMED: dict[str, tuple[str, float]] = {
    "RTL_ALT_M": ("RTL_ALT", 100.0),
    "RTL_ALT_FINAL_M": ("RTL_ALT_FINAL", 100.0),
    "RTL_CLIMB_MIN_M": ("RTL_CLIMB_MIN", 100.0),
    "RTL_SPEED_MS": ("RTL_SPEED", 100.0),
    "WP_SPD": ("WPNAV_SPEED", 100.0),
    "WP_SPD_UP": ("WPNAV_SPEED_UP", 100.0),
    "WP_SPD_DN": ("WPNAV_SPEED_DN", 100.0),
    "RNGFND1_MAX": ("RNGFND1_MAX_CM", 100.0),
    "RNGFND1_MIN": ("RNGFND1_MIN_CM", 100.0),
}
#: centimetre-generation name -> metre-generation name
OLD_TO_NEW: dict[str, str] = {old: new for new, (old, _) in RENAMED.items()}


def canonical(name: str, value: float) -> tuple[str, float]:
    """The metre-generation name and value of a setting given under either name."""
    if name in OLD_TO_NEW:
        new = OLD_TO_NEW[name]
        return new, value / RENAMED[new][1]
    return name, value


def name_in_build(name: str, known: Iterable[str]) -> tuple[str, float]:
    """(the name this build knows for setting `name`, the factor from metres to its unit)."""
    have = set(known)
    new, _ = canonical(name, 1.0)
    if new in have:
        return new, 1.0
    if new in RENAMED and RENAMED[new][0] in have:
        return RENAMED[new]
    raise UnknownParameter(f"the autopilot has no parameter {name}" + (
        f" (nor {RENAMED[new][0]})" if new in RENAMED and RENAMED[new][0] != name else
        f" (nor {new})" if new != name else ""))


def for_build(params: Mapping[str, float], known: Iterable[str]) -> dict[str, float]:
    """Every setting under the name this build knows, converted to its unit (either generation's
    names accepted on input); UnknownParameter names the first setting the autopilot does not have."""
    have = set(known)
    out: dict[str, float] = {}
    for name, value in params.items():
        new, metres = canonical(name, float(value))
        target, factor = name_in_build(new, have)
        out[target] = metres * factor
    return out


def read_setting(values: Mapping[str, float], name: str) -> tuple[str, float] | None:
    """A setting read from an autopilot's parameter values under either generation's name, as
    (the name found, the value in metre units); None when it has neither."""
    new, _ = canonical(name, 1.0)
    if new in values:
        return new, float(values[new])
    if new in RENAMED and RENAMED[new][0] in values:
        old, factor = RENAMED[new]
        return old, float(values[old]) / factor
    return None
