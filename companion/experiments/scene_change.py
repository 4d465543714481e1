"""Thesis Fig. 4.3: a van parked beside the takeoff point is driven further away before the landing.

The van is a 5 × 2 × 2 m box on the shipped park lawn, textured with stones (more features than a real
van's panels, so being drawn toward it is a strict test), its long side facing the takeoff point
at 4 ft or 16 ft, on the side away from the takeoff climb (so the vehicle never flies over it). When the
app leaves ASCEND_RECORD (the teach is over) the van is moved along the same bearing to 16 ft or 41 ft.
Cases as in the thesis: short-med (4 → 16 ft), short-long (4 → 41 ft), med-long (16 → 41 ft).
Packaged assets only.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.experiments.data import FT, climb_bearing, lawn_world, van_centre
from companion.experiments.plots import figure
from companion.experiments.runner import Report, TrialSpec, by_group, errors, fmt, mean, median, share
from companion.sim.scenario import Fault, Scenario

NAME = "scene-change"
TITLE = "Scene change: the van moved between takeoff and landing (thesis Fig. 4.3)"
DEFAULT_TRIALS = 5
#: case -> (gap at takeoff, gap at landing), feet, between the takeoff point and the van's near side
CASES = {"short-med": (4.0, 16.0), "short-long": (4.0, 41.0), "med-long": (16.0, 41.0)}
WITHIN_M = 0.3
TARGET_SHARE = 0.9


#: the van's texture: stones, richer in features than a real van's panels (a strict test of being drawn)
VAN_TEXTURE = "textures/gravel_stones-on-grass_polyhaven-aerial_rocks_01.jpg"


#: conditions flown per trial (flights = GROUPS × trials)
GROUPS = len(CASES)

def van_setup(sc: Scenario, gap0_ft: float, gap1_ft: float, name: str = "van",
              side_rad: float = math.pi) -> tuple[dict[str, Any], Fault, float]:
    """A van (world file entry) `side_rad` off the climb's bearing (default: opposite it), the fault that
    moves it outward after the teach, and its bearing (rad)."""
    bearing = climb_bearing(sc) + side_rad
    n0, e0 = van_centre(gap0_ft * FT, bearing)
    n1, e1 = van_centre(gap1_ft * FT, bearing)
    box = {"name": name, "north": n0, "east": e0, "yaw_deg": math.degrees(bearing) + 90.0, "texture": VAN_TEXTURE,
           "gsd_m_per_px": 0.004, "brightness": 1.0}
    return box, Fault("move_box", state="PASSIVE", duration_s=1.0, name=name, north=n1, east=e1), bearing


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    specs = []
    for c, (case, (g0, g1)) in enumerate(CASES.items()):
        for i in range(trials):
            seed = 3000 + 100 * c + i
            base = Scenario(seed=seed, wind_m_s=3.0, gust_m_s=5.0, path="diagonal", fly_out_m=20.0)
            box, fault, bearing = van_setup(base, g0, g1)
            sc = replace(base, faults=[fault])
            specs.append(TrialSpec(NAME, case, i, sc, str(out / NAME / case / f"trial_{i:03d}"),
                                   world_toml=lawn_world(seed, boxes=[box]), baseline=False,
                                   tags={"van_bearing_deg": round(math.degrees(bearing), 1), "from_ft": g0,
                                         "to_ft": g1}))
    return specs


def toward_van(r: dict[str, Any]) -> bool:
    """Touchdown off by more than WITHIN_M and displaced toward the van's new side."""
    td, o, err = r.get("touchdown"), r.get("takeoff"), r.get("landing_error_m")
    if td is None or o is None or err is None or err <= WITHIN_M:
        return False
    b = math.radians(float(r.get("tags", {}).get("van_bearing_deg", 0.0)))
    d = np.array(td) - np.array(o)
    return float(d @ np.array([math.cos(b), math.sin(b)])) > 0.5 * err


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    groups = by_group(results)
    cols = ["case", "van (ft)", "trials", "landed", "mean (cm)", "median (cm)", "max (cm)", f"≤ {WITHIN_M * 100:.0f} cm",
            "drawn toward the van", "fallbacks", "recovery climbs"]
    rows: list[list[Any]] = []
    summary: dict[str, Any] = {"cases": {}}
    for case, (g0, g1) in CASES.items():
        rs = groups.get(case, [])
        e = errors(rs)
        within = share((r.get("landing_error_m") is not None and r["landing_error_m"] <= WITHIN_M) for r in rs)
        drawn = sum(toward_van(r) for r in rs)
        rows.append([case, f"{g0:g} → {g1:g}", len(rs), len(e), 100 * mean(e), 100 * median(e),
                     100 * max(e) if e else math.nan, f"{100 * within:.0f} %" if rs else "–", drawn,
                     sum("FALLBACK" in r.get("states", []) for r in rs),
                     sum(r.get("states", []).count("RECOVERY_CLIMB") for r in rs)])
        summary["cases"][case] = {"trials": len(rs), "landed": len(e), "mean_m": mean(e), "median_m": median(e),
                                  "within_share": within, "drawn_toward_van": drawn}
    c = summary["cases"]
    summary["target_met"] = all(c[k]["trials"] > 0 and c[k]["within_share"] >= TARGET_SHARE
                                for k in ("short-long", "med-long"))
    tcols = ["case", "trial", "seed", "van bearing (deg)", "error (m)", "toward van", "success", "states"]
    trows = [[r["group"], r["index"], r.get("seed"), r.get("tags", {}).get("van_bearing_deg"), r.get("landing_error_m"),
              toward_van(r), r.get("success"), ">".join(s[:4] for s in r.get("states", []))] for r in results]
    plots = [_plot(groups, out / "scene_change.png")]
    sm = c["short-med"]
    notes = [f"Target: ≥ {100 * TARGET_SHARE:.0f} % of short-long and med-long landings within {100 * WITHIN_M:.0f} cm: "
             f"{'met' if summary['target_met'] else 'NOT met'}.",
             f"Short-med (the van stays in view, moved by 3.7 m): {fmt(100 * sm['within_share'], 0)} % within "
             f"{100 * WITHIN_M:.0f} cm, {sm['drawn_toward_van']} of {sm['trials']} drawn toward the van's new place "
             f"(median {fmt(100 * sm['median_m'], 1)} cm)."]
    thesis = ("Fig. 4.3 of the thesis (box plots, values not given in the text), five landings per case: in short-med the "
              "drone \"is drawn off course and lands close to the area with the highest number of the original "
              "features\" (it followed the van); short-long and med-long \"resulted in accurate landings\", each with "
              "one edge case of the drone following the van.")
    return Report(NAME, TITLE, cols, rows, summary, tcols, trows, plots, notes, thesis)


def _plot(groups: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    with figure(path, figsize=(6.5, 4)) as ax:
        data = [[100 * x for x in errors(groups.get(k, []))] for k in CASES]
        ax.boxplot([d if d else [math.nan] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(CASES) + 1), [f"{k}\n{a:g} → {b:g} ft" for k, (a, b) in CASES.items()])
        for i, d in enumerate(data, 1):
            ax.plot(np.full(len(d), i) + np.linspace(-0.08, 0.08, len(d)) if d else [], d, "k.", ms=5, alpha=0.6)
        ax.axhline(100 * WITHIN_M, color="0.5", ls="--", lw=0.8)
        ax.set_ylabel("landing error (cm)")
        ax.set_title("landing error after the van moved")
        ax.grid(axis="y", alpha=0.3)
    return path
