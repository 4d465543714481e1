"""What each hard part of the field costs a landing: camera latency, camera mount tilt, the heading the
vehicle comes home with, rotor downwash on the grass and the light, each swept on the same seeds in the
`field` world (everything else of the field profile on and drawn as usual).

- latency: the camera's exposure-to-stamp latency set to 0, 40, 80 and 150 ms and configured in the app
  (camera.latency_s, the compensated case), and 80 ms left unconfigured (camera.latency_s = 0);
- mount: the camera tilted 0, 1 and 2° off the body axis (unknown to the app);
- heading: a vertical takeoff facing north and a fly-out leg towards 0, 90 and 180°, so the vehicle comes
  home facing that way (ArduCopter's default yaw behaviour);
- downwash on the grass on and off;
- light: the field's light (sun course, cloud shadows, auto-exposure, cast shadows) on and off.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from companion.experiments.runner import Report, TrialSpec, by_group, errors, fmt, mean, share
from companion.sim.harness import Scenario

NAME = "field-sweeps"
TITLE = "What the field costs: latency, mount tilt, heading, downwash and light swept on the same seeds"
DEFAULT_TRIALS = 4
#: flown in the field world whatever --profile says (the sweeps set the field's own parameters)
FIXED_PROFILE = "field"
LIGHT = ["light", "clouds", "sun_motion", "exposure", "shadows"]

#: group -> (sweep, value label, scenario keywords, configuration overrides)
CASES: dict[str, tuple[str, str, dict[str, Any], dict[str, dict[str, Any]]]] = {
    **{f"latency_{ms}": ("camera latency", f"{ms} ms, configured",
                         {"field_set": {"timing.camera_latency_s": ms / 1000, "timing.camera_jitter_s": 0.001}},
                         {"camera": {"latency_s": ms / 1000}}) for ms in (0, 40, 80, 150)},
    "latency_80_unknown": ("camera latency", "80 ms, not configured",
                           {"field_set": {"timing.camera_latency_s": 0.08, "timing.camera_jitter_s": 0.001}},
                           {"camera": {"latency_s": 0.0}}),
    **{f"mount_{d}": ("mount tilt", f"{d}°", {"field_set": {"mount.tilt_deg": float(d)}}, {}) for d in (0, 1, 2)},
    **{f"heading_{d}": ("home heading", f"{d}°", {"path": "straight", "start_yaw_deg": 0.0, "fly_bearing_deg": float(d)},
                        {}) for d in (0, 90, 180)},
    "downwash_on": ("downwash", "on", {}, {}),
    "downwash_off": ("downwash", "off", {"field_off": ["downwash"]}, {}),
    "light_on": ("light", "on", {}, {}),
    "light_off": ("light", "off", {"field_off": LIGHT}, {}),
}

#: conditions flown per trial (flights = GROUPS × trials)
GROUPS = len(CASES)


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    """Every case on the same seeds (trial i: seed 7000 + i), the default lawn, 3 m/s gusting 5."""
    specs = []
    for group, (_, _, kw, cfg) in CASES.items():
        for i in range(trials):
            sc = Scenario(seed=7000 + i, profile="field", wind_m_s=3.0, gust_m_s=5.0, fly_out_m=20.0,
                          **({"path": ("diagonal", "straight", "curved")[i % 3]} | kw))
            specs.append(TrialSpec(NAME, group, i, sc, str(out / NAME / group / f"trial_{i:03d}"), config=cfg,
                                   baseline=False))
    return specs


def fix_rate(r: dict[str, Any]) -> float:
    n = (r.get("fixes") or 0) + (r.get("nofixes") or 0)
    return (r.get("fixes") or 0) / n if n else math.nan


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    groups = by_group(results)
    cols = ["sweep", "case", "trials", "landed", "mean (cm)", "max (cm)", "success", "fix rate",
            "fix error median (cm)", "wrong fixes accepted"]
    rows: list[list[Any]] = []
    summary: dict[str, Any] = {}
    for group, (sweep, label, _, _) in CASES.items():
        rs = groups.get(group, [])
        e = errors(rs)
        fe = [r["accepted_fix_error_median_m"] for r in rs if r.get("accepted_fix_error_median_m") is not None]
        row = [sweep, label, len(rs), len(e), 100 * mean(e), 100 * max(e) if e else math.nan,
               f"{100 * share(bool(r.get('success')) for r in rs):.0f} %" if rs else "–",
               fmt(mean(fix_rate(r) for r in rs), 2), 100 * mean(fe), sum(int(r.get("wrong_fixes_accepted", 0)) for r in rs)]
        rows.append(row)
        summary[group] = {"mean_m": mean(e), "success_rate": share(bool(r.get("success")) for r in rs) if rs else None,
                          "fix_rate": mean(fix_rate(r) for r in rs)}
    lat0, lat80 = summary.get("latency_0", {}).get("mean_m"), summary.get("latency_80", {}).get("mean_m")
    notes = ["Each case flies the same seeds (so the same drawn field, takeoff path, wind and EKF error); the "
             "field profile is not exactly repeatable (the charged compute time is measured), so a few flights "
             "per case rank large effects only.",
             f"Latency: 80 ms configured costs {fmt(100 * (lat80 - lat0), 1) if lat0 is not None and lat80 is not None else '–'}"
             " cm mean against 0 ms (target ≤ 2 cm)."]
    return Report(NAME, TITLE, cols, rows, summary, notes=notes)
