"""Thesis Table 4.2: precision landing against the state-estimate (plain RTL) landing, four environments.

Each environment is a real ground photograph from ../shared/data (see `data.ENVIRONMENTS` for which
and why) over the shipped park site photo, flown at the thesis' wind for it. Every trial takes off along
a straight, diagonal or curved path (in turn, as the thesis' pilot varied them), flies out, comes back
on RTL with a 1–3 m GPS/EKF error, and lands; the same conditions are flown again as plain RTL.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from companion.experiments.data import ENVIRONMENTS, THESIS_STATE_ESTIMATE, Environment, data_dir, texture
from companion.experiments.plots import figure
from companion.experiments.runner import Report, TrialSpec, by_group, errors, fmt, mean, share, std
from companion.sim.scenario import Scenario

NAME = "environments"
TITLE = "Precision landing vs state-estimate landing in four environments (thesis Table 4.2)"
DEFAULT_TRIALS = 10
PATHS = ("diagonal", "straight", "curved")
TARGET_MEAN_M = 0.10
TARGET_BASELINE_M = 1.5


#: conditions flown per trial (flights = GROUPS × trials)
GROUPS = len(ENVIRONMENTS)

def scenario(env: Environment, i: int, data: Path) -> Scenario:
    """Trial i of an environment (seeded: the same i gives the same flight)."""
    k = [e.key for e in ENVIRONMENTS].index(env.key)
    return Scenario(seed=1000 * (k + 1) + i, surface=str(texture(data, env.texture)), surface_gsd=env.gsd_m_per_px,
                    wind_m_s=env.wind_m_s, gust_m_s=env.gust_m_s, path=PATHS[i % len(PATHS)], fly_out_m=20.0)


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    d = data_dir(data)
    return [TrialSpec(NAME, env.key, i, scenario(env, i, d), str(out / NAME / env.key / f"trial_{i:03d}"),
                      tags={"texture": env.texture, "path": PATHS[i % len(PATHS)]})
            for env in ENVIRONMENTS for i in range(trials)]


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    groups = by_group(results)
    cols = ["environment", "ground photograph", "wind/gust (m/s)", "trials", "landed", "mean (cm)", "std (cm)",
            "max (cm)", "≤ 10 cm", "fallbacks", "final descent (s)", "plain RTL mean (cm)", "plain RTL std (cm)",
            "thesis PL mean ± std (cm, n)", "thesis state estimate (cm, n)"]
    rows: list[list[Any]] = []
    summary: dict[str, Any] = {"environments": {}}
    for env in ENVIRONMENTS:
        rs = groups.get(env.key, [])
        e, b = errors(rs), errors(rs, "baseline_error_m")
        se = THESIS_STATE_ESTIMATE.get(env.key)
        rows.append([env.thesis_name, f"`{env.texture}`", f"{env.wind_m_s:g}/{env.gust_m_s:g}", len(rs), len(e),
                     100 * mean(e), 100 * std(e), 100 * max(e) if e else math.nan,
                     f"{100 * share(x <= 0.10 for x in e):.0f} %" if e else "–",
                     sum("FALLBACK" in r.get("states", []) for r in rs), mean(final_descent_s(r) for r in rs),
                     100 * mean(b), 100 * std(b),
                     f"{env.thesis_mean_cm:.0f} ± {env.thesis_std_cm:.0f} ({env.thesis_trials})",
                     f"{se[1]:.0f} ± {se[2]:.0f} ({se[0]})" if se else "–"])
        summary["environments"][env.key] = {
            "trials": len(rs), "landed": len(e), "mean_m": mean(e), "std_m": std(e), "baseline_mean_m": mean(b),
            "baseline_std_m": std(b), "mean_target_met": bool(e) and len(e) == len(rs) and mean(e) <= TARGET_MEAN_M,
            "baseline_target_met": bool(b) and mean(b) >= TARGET_BASELINE_M}
    envs = summary["environments"].values()
    summary["all_mean_targets_met"] = all(v["mean_target_met"] for v in envs)
    summary["all_baseline_targets_met"] = all(v["baseline_target_met"] for v in envs)
    tcols = ["environment", "trial", "seed", "path", "wind", "gust", "error (m)", "plain RTL (m)", "success",
             "recovery climbs", "landing NoFix %", "states", "wall (s)"]
    trows = [[r["group"], r["index"], r.get("seed"), r.get("path"), r.get("wind_m_s"), r.get("gust_m_s"),
              r.get("landing_error_m"), r.get("baseline_error_m"), r.get("success"),
              r.get("states", []).count("RECOVERY_CLIMB"), r.get("landing_failed_pct"),
              ">".join(s[:4] for s in r.get("states", [])), r.get("trial_wall_s")] for r in results]
    plots = [_plot_bars(summary, out / "environments_accuracy.png"), _plot_scatter(groups, out / "environments_touchdowns.png")]
    mapping = "; ".join(f"{e.thesis_name} → `{e.texture}` ({e.why}, ~{e.gsd_m_per_px * 1000:g} mm/px)" for e in ENVIRONMENTS)
    notes = [f"Environments: {mapping}. Each photograph is the fine detail layer over the shipped park site photo.",
             f"Target: mean ≤ {100 * TARGET_MEAN_M:.0f} cm in every environment with plain RTL ≥ "
             f"{TARGET_BASELINE_M:g} m: {'met' if summary['all_mean_targets_met'] else 'NOT met'} for the precision "
             f"landing, {'met' if summary['all_baseline_targets_met'] else 'not met'} for the baseline.",
             "Final descent: from the 1 m hold to touchdown, including the wait at the touchdown gate (0.35 m) "
             "for a lull in the gusts (docs/install.md, 'Touchdown in gusts').",
             "The thesis' state-estimate landings were flown in 2 m/s wind without gusts; our plain-RTL baseline is "
             "flown in exactly the same wind and with the same GPS/EKF error as each precision landing."]
    thesis = ("| Method | Environment | Trials | Accuracy (cm) | Std (cm) | Wind (m/s) | Max gust (m/s) |\n"
              "|---|---|---|---|---|---|---|\n" +
              "\n".join(f"| Precision Landing | {e.thesis_name} | {e.thesis_trials} | {e.thesis_mean_cm:.0f} | "
                        f"{e.thesis_std_cm:.0f} | {e.wind_m_s:g} | {e.gust_m_s:g} |" for e in ENVIRONMENTS) + "\n" +
              "\n".join(f"| State Estimate | {next(e.thesis_name for e in ENVIRONMENTS if e.key == k)} | {v[0]} | "
                        f"{v[1]:.0f} | {v[2]:.0f} | {v[3]:g} | {v[4]:g} |" for k, v in THESIS_STATE_ESTIMATE.items()))
    return Report(NAME, TITLE, cols, rows, summary, tcols, trows, plots, notes, thesis)


def final_descent_s(r: dict[str, Any]) -> float | None:
    """Seconds from the start of the final descent to touchdown (the touchdown gate's wait included)."""
    tr = r.get("transitions", [])
    start = [t["t"] for t in tr if t.get("to") == "FINAL_DESCENT"]
    end = [t["t"] for t in tr if t.get("to") == "LANDED"]
    return end[-1] - start[-1] if start and end and end[-1] >= start[-1] else None


def _plot_bars(summary: dict[str, Any], path: Path) -> Path:
    with figure(path, figsize=(9, 4.5)) as ax:
        x = range(len(ENVIRONMENTS))
        w = 0.2
        s = summary["environments"]

        def bar(off: float, vals: list[float], errs: list[float], label: str, color: str) -> None:
            ax.bar([i + off for i in x], vals, w, yerr=errs, capsize=3, label=label, color=color)

        bar(-1.5 * w, [100 * s[e.key]["mean_m"] for e in ENVIRONMENTS], [100 * s[e.key]["std_m"] for e in ENVIRONMENTS],
            "ours: precision landing", "tab:blue")
        bar(-0.5 * w, [e.thesis_mean_cm for e in ENVIRONMENTS], [e.thesis_std_cm for e in ENVIRONMENTS],
            "thesis: precision landing", "tab:cyan")
        bar(0.5 * w, [100 * s[e.key]["baseline_mean_m"] for e in ENVIRONMENTS],
            [100 * s[e.key]["baseline_std_m"] for e in ENVIRONMENTS], "ours: plain RTL (same conditions)", "tab:red")
        se = [THESIS_STATE_ESTIMATE.get(e.key) for e in ENVIRONMENTS]
        bar(1.5 * w, [v[1] if v else 0.0 for v in se], [v[2] if v else 0.0 for v in se], "thesis: state estimate",
            "salmon")
        ax.set_xticks(list(x), [f"{e.thesis_name}\n{e.wind_m_s:g}/{e.gust_m_s:g} m/s" for e in ENVIRONMENTS])
        ax.set_ylabel("landing error (cm)")
        ax.set_yscale("symlog", linthresh=10)
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    return path


def _plot_scatter(groups: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    with figure(path, 1, len(ENVIRONMENTS), figsize=(3.2 * len(ENVIRONMENTS), 3.4), sharex=True,
                sharey=True) as axs:
        from matplotlib.patches import Circle

        for ax, env in zip(axs, ENVIRONMENTS, strict=True):
            for r in groups.get(env.key, []):
                td, o = r.get("touchdown"), r.get("takeoff")
                if td and o:
                    ax.plot(100 * (td[1] - o[1]), 100 * (td[0] - o[0]), "b.", ms=8)
            circle = Circle((0, 0), 10, fill=False, ls="--", color="0.5")
            ax.add_patch(circle)
            ax.plot(0, 0, "k+", ms=10)
            ax.set(title=f"{env.thesis_name} ({fmt(100 * mean(errors(groups.get(env.key, []))), 1)} cm)",
                   xlabel="east (cm)", aspect="equal")
            ax.grid(alpha=0.3)
        axs[0].set_ylabel("north (cm)")
    return path
