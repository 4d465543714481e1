"""Thesis Table 4.1: diagonal climb to 10 m, last keyframe at 8 m, landing started from an offset point.

The thesis flew AirSim (pinhole camera, ground-truth attitude and height, no wind) over a mountain
scene. Here: the fisheye app in the built-in simulator over bare dirt and stones (a packaged texture,
so this experiment needs no ../shared/data), calm air, sensor noise on, and the autopilot's position
error at landing set to the thesis' five offsets between the top of the climb and the landing start.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from companion.experiments.data import packaged_texture
from companion.experiments.plots import figure
from companion.experiments.runner import Report, TrialSpec, errors, fmt, mean, std
from companion.sim.scenario import Scenario

NAME = "sim-offsets"
TITLE = "Simulated landings from an offset start (thesis Table 4.1)"
DEFAULT_TRIALS = 5

#: thesis Table 4.1: X_init, Y_init, X_takeoff, Y_takeoff, X_landing, Y_landing, X_final, Y_final, error (m)
THESIS_ROWS = (
    (0.054, -0.001, 2.400, 1.600, 3.00, 2.00, 0.225, 0.131, 0.216),
    (0.024, 0.002, 2.400, 1.600, 1.00, 0.00, 0.053, 0.139, 0.139),
    (0.014, 0.029, 4.000, 4.000, 5.00, 5.00, -0.104, 0.277, 0.275),
    (-0.007, 0.008, 2.400, 3.200, 3.00, 4.00, 0.102, -0.063, 0.130),
    (0.000, 0.000, 2.400, 3.200, 2.00, 2.00, 0.075, -0.064, 0.099),
)
THESIS_MEAN_M = sum(r[8] for r in THESIS_ROWS) / len(THESIS_ROWS)
#: the thesis' landing-start offsets from the top of the climb (m)
OFFSETS_M = tuple(round(math.hypot(r[4] - r[2], r[5] - r[3]), 3) for r in THESIS_ROWS)
SURFACE = "soil_dirt-twigs_polyhaven-aerial_ground_rock.jpg"
SURFACE_GSD = 0.004
CONFIG = {"teach": {"top_m": 8.0}, "control": {"landing_start_height_m": 10.0}}


#: conditions flown per trial (flights = GROUPS × trials)
GROUPS = 1

def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    """`trials` flights cycling through the thesis' five start offsets."""
    tex = str(packaged_texture(SURFACE))
    specs = []
    for i in range(trials):
        sc = Scenario(seed=100 + i, surface=tex, surface_gsd=SURFACE_GSD, wind_m_s=0.0, gust_m_s=0.0,
                      offset_m=OFFSETS_M[i % len(OFFSETS_M)], path="diagonal", climb_to_m=10.0, fly_out_m=20.0,
                      rtl_alt_final_m=10.0)
        specs.append(TrialSpec(NAME, "offset", i, sc, str(out / NAME / f"trial_{i:03d}"), config=CONFIG,
                               tags={"offset_m": sc.offset_m}))
    return specs


def _ne(p: Any, origin: list[float] | None) -> tuple[float, float] | None:
    if p is None or origin is None:
        return None
    return float(p[0]) - origin[0], float(p[1]) - origin[1]


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    cols = ["trial", "seed", "N_last_kf (m)", "E_last_kf (m)", "N_start (m)", "E_start (m)", "start offset (m)",
            "N_final (m)", "E_final (m)", "final error (m)", "plain RTL (m)", "states"]
    rows: list[list[Any]] = []
    for r in results:
        tr = r.get("track") or {}
        o = r.get("takeoff")
        top, start, fin = _ne(tr.get("top"), o), _ne(tr.get("start"), o), _ne(r.get("touchdown"), o)
        off = math.hypot(start[0] - top[0], start[1] - top[1]) if top and start else None
        rows.append([r["index"], r.get("seed"), *(top or (None, None)), *(start or (None, None)), off,
                     *(fin or (None, None)), r.get("landing_error_m"), r.get("baseline_error_m"),
                     ">".join(s[:4] for s in r.get("states", []))])
    errs = errors(results)
    rows.append(["mean", "", None, None, None, None, mean(row[6] for row in rows), None, None, mean(errs),
                 mean(errors(results, "baseline_error_m")), ""])
    summary = {"trials": len(results), "landed": len(errs), "mean_error_m": mean(errs), "std_error_m": std(errs),
               "max_error_m": max(errs) if errs else math.nan, "thesis_mean_m": THESIS_MEAN_M,
               "baseline_mean_m": mean(errors(results, "baseline_error_m"))}
    plots = [_plot(results, out / "sim_offsets.png")]
    thesis = ["| X_init | Y_init | X_takeoff | Y_takeoff | X_landing | Y_landing | X_final | Y_final | Final error (m) |",
              "|---|---|---|---|---|---|---|---|---|"]
    thesis += ["| " + " | ".join(f"{v:.3f}" for v in row) + " |" for row in THESIS_ROWS]
    thesis.append(f"| mean | | | | | | | | {THESIS_MEAN_M:.3f} |")
    notes = [f"Thesis: AirSim, pinhole camera, ground-truth attitude and height, mean {100 * THESIS_MEAN_M:.0f} cm. "
             f"Here: fisheye, simulated IMU/rangefinder noise, ground `{SURFACE}` ({SURFACE_GSD * 1000:g} mm/px), calm "
             "air, last keyframe at 8 m, landing started at 10 m; 'start offset' is where the autopilot's own "
             "return put the vehicle, relative to the last keyframe (the rest of the climb plus the GPS/EKF error).",
             f"Mean final error {fmt(100 * summary['mean_error_m'], 1)} cm over {len(errs)} landings "
             f"(thesis {100 * THESIS_MEAN_M:.1f} cm); plain RTL in the same conditions "
             f"{fmt(100 * summary['baseline_mean_m'], 0)} cm."]
    return Report(NAME, TITLE, cols, rows, summary, plots=plots, notes=notes, thesis="\n".join(thesis))


def _plot(results: list[dict[str, Any]], path: Path) -> Path:
    with figure(path, 1, 2, figsize=(10, 4.2)) as ax:
        for r in results:
            o = r.get("takeoff")
            tr = r.get("track") or {}
            top, start, fin = _ne(tr.get("top"), o), _ne(tr.get("start"), o), _ne(r.get("touchdown"), o)
            if top and start:
                ax[0].plot([0, top[1]], [0, top[0]], color="0.7", lw=0.8)
                ax[0].plot([top[1], start[1]], [top[0], start[0]], "b--", lw=0.8)
                ax[0].plot(start[1], start[0], "b^", ms=5)
            if fin:
                ax[0].plot(fin[1], fin[0], "r.", ms=8)
                ax[1].plot(100 * fin[1], 100 * fin[0], "r.", ms=9)
        for row in THESIS_ROWS:
            ax[1].plot(100 * row[7], 100 * row[6], "kx", ms=7)
        ax[0].plot(0, 0, "k+", ms=12)
        ax[0].set(xlabel="east (m)", ylabel="north (m)", title="climb to the last keyframe (grey), landing start (▲), touchdown (•)",
                  aspect="equal")
        ax[1].plot(0, 0, "k+", ms=12)
        ax[1].set(xlabel="east (cm)", ylabel="north (cm)", title="touchdown: ours (•) vs thesis AirSim (×)", aspect="equal")
        ax[1].grid(alpha=0.3)
    return path
