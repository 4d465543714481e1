"""Does the simulator predict hardware? The thesis' own algorithm flown where the thesis flew it.

The replica is the shipped `thesis` configuration (companion/assets/configs/thesis.toml: the algorithm
of the thesis' chapter 3, with every addition of this project switched off). It flies
* in the `field` world in Table 4.2's four environments at the thesis' winds, the same seeded flights
  as `companion experiment environments`, with this project's default configuration flown on the same
  seeds beside it; the thesis' hardware means (and AirSim's 17 cm) are the reference;
* in the `ideal` world under Table 4.1's conditions (`companion experiment sim-offsets`: diagonal climb
  to 10 m, last keyframe at 8 m, calm air, the thesis' five start offsets), as the thesis' AirSim did.
The world's parameters are those of docs/world.md, set from their sources; nothing here fits them.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.config import config_path
from companion.experiments import environments, sim_offsets
from companion.experiments.data import ENVIRONMENTS, data_dir
from companion.experiments.runner import Report, TrialSpec, by_group, errors, fmt, mean, std

NAME = "hardware-check"
TITLE = "Does the simulator predict hardware? The thesis' algorithm in the field world"
DEFAULT_TRIALS = 10
#: the shipped configuration that is the thesis' algorithm
REPLICA = "thesis"
#: the thesis' AirSim mean (Table 4.1), cm
AIRSIM_MEAN_CM = 100.0 * sim_offsets.THESIS_MEAN_M
#: the issue's goal: the replica's mean within this factor of the hardware mean
FACTOR = 1.5
#: the ideal-world group (Table 4.1's conditions); flights: at most one per thesis row
IDEAL_GROUP = "table-4.1"
ARMS = ("replica", "default")

#: conditions flown per trial (flights = GROUPS × trials, plus up to five Table 4.1 flights)
GROUPS = len(ENVIRONMENTS) * len(ARMS)


def replica_overrides() -> dict[str, dict[str, Any]]:
    """The thesis configuration as experiment overrides (section -> {key: value})."""
    data = tomllib.loads(config_path(REPLICA).read_text(encoding="utf-8"))
    return {k: dict(v) for k, v in data.items() if isinstance(v, dict)}


def _merge(base: dict[str, dict[str, Any]], extra: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out = {k: dict(v) for k, v in base.items()}
    for k, v in extra.items():
        out.setdefault(k, {}).update(v)
    return out


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    """Field: each environment's trials flown by the replica and by the default configuration on the
    same seeds. Ideal: the replica under Table 4.1's conditions (min(trials, 5) flights)."""
    d = data_dir(data)
    rep = replica_overrides()
    specs: list[TrialSpec] = []
    for i in range(trials):  # trial-major: a run cut short still has every environment and arm
        for env in ENVIRONMENTS:
            sc = replace(environments.scenario(env, i, d), profile="field")
            for arm in ARMS:
                specs.append(TrialSpec(NAME, f"{env.key}/{arm}", i, sc, str(out / NAME / env.key / arm / f"trial_{i:03d}"),
                                       config=rep if arm == "replica" else {}, baseline=False, profile="field",
                                       tags={"environment": env.key, "arm": arm, "path": sc.path}))
    for s in sim_offsets.plan(min(trials, len(sim_offsets.THESIS_ROWS)), out / NAME / IDEAL_GROUP, data):
        specs.insert(0, replace(s, experiment=NAME, group=IDEAL_GROUP, scenario=replace(s.scenario, profile="ideal"),
                                config=_merge(rep, sim_offsets.CONFIG),
                             baseline=False, profile="ideal", tags={**s.tags, "arm": "replica"}))
    return specs


def _fallbacks(rs: list[dict[str, Any]]) -> int:
    return sum("FALLBACK" in r.get("states", []) for r in rs)


def _climbs(rs: list[dict[str, Any]]) -> float:
    return mean(r.get("states", []).count("RECOVERY_CLIMB") for r in rs)


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    groups = by_group(results)
    cols = ["environment", "wind/gust (m/s)", "replica flights", "replica landed", "replica mean ± std (cm)",
            "replica fallbacks", "replica climbs / flight", "thesis hardware mean ± std (cm, n)", "AirSim (cm)",
            "replica / hardware", f"within × {FACTOR:g}", "default landed", "default mean ± std (cm)",
            "default fallbacks"]
    rows, top, far_better = _environment_rows(groups)
    rows.append(_ideal_row(groups, top))
    summary: dict[str, Any] = {**top, "all_within_factor": all(top[e.key]["within_factor"] for e in ENVIRONMENTS),
                               "far_better_than_hardware": far_better}
    tcols, trows = _trial_rows(results)
    report = Report(NAME, TITLE, cols, rows, summary, tcols, trows, [], _notes(summary, far_better, groups),
                    _thesis_table())
    report.top = top
    return report


def _environment_rows(groups: dict[str, list[dict[str, Any]]]) \
        -> tuple[list[list[Any]], dict[str, Any], list[str]]:
    """One row per Table 4.2 environment (replica and default beside the hardware), the summary per
    environment, and the environments where the replica lands far better than the hardware did."""
    rows: list[list[Any]] = []
    top: dict[str, Any] = {}
    far_better: list[str] = []
    for env in ENVIRONMENTS:
        r_rs, d_rs = groups.get(f"{env.key}/replica", []), groups.get(f"{env.key}/default", [])
        r_e, d_e = errors(r_rs), errors(d_rs)
        r_mean, d_mean = 100 * mean(r_e), 100 * mean(d_e)
        ratio = r_mean / env.thesis_mean_cm if math.isfinite(r_mean) else math.nan
        within = math.isfinite(ratio) and 1 / FACTOR <= ratio <= FACTOR
        if math.isfinite(ratio) and ratio < 1 / FACTOR:
            far_better.append(env.thesis_name)
        rows.append([env.thesis_name, f"{env.wind_m_s:g}/{env.gust_m_s:g}", len(r_rs), len(r_e),
                     f"{fmt(r_mean, 1)} ± {fmt(100 * std(r_e), 1)}", _fallbacks(r_rs), _climbs(r_rs),
                     f"{env.thesis_mean_cm:.0f} ± {env.thesis_std_cm:.0f} ({env.thesis_trials})", AIRSIM_MEAN_CM,
                     ratio, within, len(d_e), f"{fmt(d_mean, 1)} ± {fmt(100 * std(d_e), 1)}", _fallbacks(d_rs)])
        top[env.key] = {"replica_mean_cm": r_mean, "replica_std_cm": 100 * std(r_e), "replica_landed": len(r_e),
                        "replica_flights": len(r_rs), "replica_fallbacks": _fallbacks(r_rs),
                        "thesis_hardware_mean_cm": env.thesis_mean_cm, "thesis_hardware_std_cm": env.thesis_std_cm,
                        "airsim_mean_cm": AIRSIM_MEAN_CM, "default_mean_cm": d_mean, "default_std_cm": 100 * std(d_e),
                        "default_landed": len(d_e), "default_fallbacks": _fallbacks(d_rs),
                        "ratio_to_hardware": ratio, "within_factor": within}
    return rows, top, far_better


def _ideal_row(groups: dict[str, list[dict[str, Any]]], top: dict[str, Any]) -> list[Any]:
    """The replica under Table 4.1's conditions beside AirSim's figure (adds its summary to top)."""
    ideal = groups.get(IDEAL_GROUP, [])
    i_e = errors(ideal)
    top["table_4_1"] = {"replica_mean_cm": 100 * mean(i_e), "replica_std_cm": 100 * std(i_e),
                        "replica_landed": len(i_e), "replica_flights": len(ideal), "replica_fallbacks": _fallbacks(ideal),
                        "airsim_mean_cm": AIRSIM_MEAN_CM}
    return ["Table 4.1 conditions (ideal world, calm)", "0/0", len(ideal), len(i_e),
            f"{fmt(100 * mean(i_e), 1)} ± {fmt(100 * std(i_e), 1)}", _fallbacks(ideal), _climbs(ideal),
            "–", AIRSIM_MEAN_CM, 100 * mean(i_e) / AIRSIM_MEAN_CM if i_e else math.nan,
            bool(i_e) and 1 / FACTOR <= 100 * mean(i_e) / AIRSIM_MEAN_CM <= FACTOR, "–", "–", "–"]


def _trial_rows(results: list[dict[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    """Per-flight columns and rows."""
    tcols = ["group", "trial", "seed", "path", "wind", "gust", "error (m)", "success", "recovery climbs",
             "landing NoFix %", "states", "wall (s)"]
    trows = [[r["group"], r["index"], r.get("seed"), r.get("path"), r.get("wind_m_s"), r.get("gust_m_s"),
              r.get("landing_error_m"), r.get("success"), r.get("states", []).count("RECOVERY_CLIMB"),
              r.get("landing_failed_pct"), ">".join(s[:4] for s in r.get("states", [])), r.get("trial_wall_s")]
             for r in results]
    return tcols, trows


def _notes(summary: dict[str, Any], far_better: list[str], groups: dict[str, list[dict[str, Any]]]) -> list[str]:
    """What the table's arms are, what the world stands in for, and whether the goal is met."""
    notes = [
        "Replica: the shipped `thesis` configuration (`--config thesis`; every key and why in "
        "companion/assets/configs/thesis.toml): ORB at OpenCV's defaults on the undistorted fisheye image, "
        "3-point RANSAC at P = 99 %, w = 30 %, small-angle ground projection (eqs. 3.2-3.4), the keyframe just "
        "below the current height, PI control toward the matched keyframe's position, hold at 1 m until "
        "aligned, a final descent on zero horizontal velocity (the autopilot's state estimate alone), a "
        "recovery climb on any frame below 30 % consensus; no Kalman filter, innovation gate, time alignment, "
        "ambiguity checks, disturbance observer or touchdown gate.",
        "Default: this project's default configuration on the same seeds (the same world, wind, EKF error, "
        "takeoff path). Field flights: the Table 4.2 environments of `companion experiment environments` "
        "(the same photographs and seeds), field profile (docs/world.md). Errors are measured after disarm; "
        "a flight that ends in FALLBACK is counted with the error where it came down.",
        "The vehicle and camera are the thesis' as far as its text gives them: the 1100 × 1100 px fisheye "
        "(Lensagon BF10M19828S118C, 185°) at 15 Hz, an SF30 rangefinder (0.2 m minimum), velocity commands at "
        "15 Hz, a Jetson TX2-class core for the charged compute time; the X-Star Premium's mass and propellers "
        "are not in the text, the field profile's ranges (1.5 kg, 8-15 in propellers) stand in for them.",
        "Where the replica lands far better than the hardware did, docs/world.md ('What the hardware check "
        "says') names the effects believed missing from the world.",
        f"Goal: the replica's mean within × {FACTOR:g} of the hardware mean in every environment: "
        + ("met." if summary["all_within_factor"] else "NOT met")
        + (f" (far better than the hardware in: {', '.join(far_better)})." if far_better else "."),
    ]
    flown = [len(groups.get(f"{e.key}/{arm}", [])) for e in ENVIRONMENTS for arm in ARMS]
    if flown and min(flown) < DEFAULT_TRIALS:
        span = f"{min(flown)}" if min(flown) == max(flown) else f"{min(flown)}–{max(flown)}"
        notes.insert(0, f"**Reduced run**: {span} flights per environment and arm, not "
                        f"{DEFAULT_TRIALS} (`--trials`, or a run cut short: each flight's result is journalled as it "
                        "lands); the means carry that much less weight.")
    return notes


def _thesis_table() -> str:
    """The thesis' own figures (Table 4.2 hardware, Table 4.1 AirSim) as a markdown table."""
    return ("| Method | Environment | Trials | Accuracy (cm) | Std (cm) | Wind (m/s) | Max gust (m/s) |\n"
              "|---|---|---|---|---|---|---|\n" +
              "\n".join(f"| Precision Landing (hardware) | {e.thesis_name} | {e.thesis_trials} | {e.thesis_mean_cm:.0f} | "
                        f"{e.thesis_std_cm:.0f} | {e.wind_m_s:g} | {e.gust_m_s:g} |" for e in ENVIRONMENTS) +
              f"\n| Precision Landing (AirSim, Table 4.1) | mountain scene | 5 | {AIRSIM_MEAN_CM:.0f} | – | 0 | 0 |")
