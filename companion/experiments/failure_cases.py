"""The thesis' three observed failure cases (§5.1), each flown with our mitigation on and off.

* height-step — a sudden change of ground height: a 0.6 m raised deck (3 × 3 m) whose edge is 0.3 m from
  the takeoff point, on the side of the takeoff climb, so keyframes and landing frames see two ground
  levels and the rangefinder jumps between them. Mitigation: the step-aware height above the takeoff
  plane (companion.landing.height: over the deck the rangefinder disagrees with the EKF height, which
  then holds the height, so keyframes keep their true heights and the takeoff ladder stays chained;
  off: rangefinder.step_m 100 m, i.e. the raw rangefinder, as in the thesis).
* aggressive-takeoff — roll/pitch rocked by ±8° at 5 Hz (body rates up to 250–330 °/s) in bursts of
  0.75 s every 1.5 s through the climb, under a 20 ms exposure (overcast light), so frames taken in a
  burst are blurred. (With the renderer's default 4 ms exposure, blur only breaks matching above about
  800 °/s.) Mitigation: the teach gates that skip frames taken at high body rate or tilt
  (teach.max_body_rate_dps, teach.max_tilt_deg at their defaults; off: 1000 °/s, 60°).
* large-scene-change — three vans 4 ft from the takeoff point (behind and on both sides of the climb)
  all driven out to 16 ft (still in view: the thesis' short-med case, three times over). Mitigations: ambiguity rejection in the fit (vision.ambiguity_ratio 0.7; off: 1.0),
  the innovation gate on visual fixes (safety.gate_sigma 4 σ; off: 100 σ) and the recovery climb (safety.recovery_max_attempts 3; off: 0).

On and off fly the same seeds, so each pair differs only in the mitigation. Packaged assets only.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.experiments.data import FT, VAN, climb_bearing, lawn_world
from companion.experiments.plots import figure
from companion.experiments.runner import Report, TrialSpec, by_group, errors, fmt, mean, median, share
from companion.experiments.scene_change import van_setup
from companion.sim.scenario import Fault, Scenario

NAME = "failure-cases"
TITLE = "The thesis' failure cases, with our mitigations on and off"
DEFAULT_TRIALS = 3  # per case and arm
CASES: dict[str, dict[str, Any]] = {
    "height-step": {
        "what": "0.6 m raised deck beside the takeoff point",
        "mitigation": "step-aware height (rangefinder held by the EKF height over the deck)",
        "off": {"rangefinder": {"step_m": 100.0}},
    },
    "aggressive-takeoff": {
        "what": "±8° roll/pitch wobble at 5 Hz in bursts during the climb, 20 ms exposure (blurred frames)",
        "mitigation": "teach skips frames at high body rate or tilt",
        "off": {"teach": {"max_body_rate_dps": 1000.0, "max_tilt_deg": 60.0}},
    },
    "large-scene-change": {
        "what": "three vans moved from 4 ft to 16 ft after takeoff",
        "mitigation": "ambiguity rejection + innovation gate + recovery climb",
        "off": {"vision": {"ambiguity_ratio": 1.0}, "safety": {"gate_sigma": 100.0, "recovery_max_attempts": 0}},
    },
}
ARMS = ("on", "off")
DECK = {"length_m": 3.0, "width_m": 3.0, "height_m": 0.6, "gap_m": 0.3}
WOBBLE = {"amplitude_deg": 8.0, "hz": 5.0, "burst_s": 0.75, "period_s": 1.5, "from_s": 2.5, "until_s": 16.0,
          "exposure_s": 0.02}


#: conditions flown per trial (flights = GROUPS × trials)
GROUPS = len(CASES) * len(ARMS)

def wobble_faults(seed: int) -> list[Fault]:
    """Bursts of wobble through the climb (times seeded so bursts fall at different heights per trial)."""
    w = WOBBLE
    t = w["from_s"] + float(np.random.default_rng(seed).uniform(0, w["period_s"]))
    out = []
    while t < w["until_s"]:
        out.append(Fault("wobble", t=t, duration_s=w["burst_s"], value=w["amplitude_deg"], hz=w["hz"]))
        t += w["period_s"]
    return out


def three_vans(sc: Scenario) -> tuple[list[dict[str, Any]], list[Fault]]:
    """Vans 4 ft behind and on both sides of the takeoff climb (the side ones beside its first metres,
    long sides facing it), and the faults that drive each 12 ft further out after the teach."""
    back, move, _ = van_setup(sc, 4.0, 16.0, "van0")
    boxes, faults = [back], [move]
    b = climb_bearing(sc)
    fwd, side = np.array([math.cos(b), math.sin(b)]), np.array([-math.sin(b), math.cos(b)])
    for k, sign in ((1, 1.0), (2, -1.0)):
        for gap_ft, out in ((4.0, boxes), (16.0, None)):
            c = 1.5 * fwd + sign * (gap_ft * FT + VAN["width_m"] / 2) * side
            if out is not None:
                out.append({**back, "name": f"van{k}", "north": float(c[0]), "east": float(c[1]),
                            "yaw_deg": math.degrees(b)})
            else:
                faults.append(Fault("move_box", state="PASSIVE", duration_s=1.0, name=f"van{k}", north=float(c[0]),
                                    east=float(c[1])))
    return boxes, faults


def case_setup(case: str, seed: int) -> tuple[Scenario, str]:
    """The scenario and world file of one trial of a case."""
    base = Scenario(seed=seed, wind_m_s=3.0, gust_m_s=5.0, path="diagonal", fly_out_m=20.0)
    if case == "height-step":
        b = climb_bearing(base)
        d = DECK["gap_m"] + DECK["length_m"] / 2
        patch = {"name": "deck", "north": d * math.cos(b), "east": d * math.sin(b), "yaw_deg": math.degrees(b),
                 "length_m": DECK["length_m"], "width_m": DECK["width_m"], "height_m": DECK["height_m"]}
        return base, lawn_world(seed, patches=[patch])
    if case == "aggressive-takeoff":
        return replace(base, faults=wobble_faults(seed), exposure_s=WOBBLE["exposure_s"]), lawn_world(seed)
    if case == "large-scene-change":
        boxes, faults = three_vans(base)
        return replace(base, faults=faults), lawn_world(seed, boxes=boxes)
    raise ValueError(f"unknown failure case {case!r} ({', '.join(CASES)})")


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    specs = []
    for c, case in enumerate(CASES):
        for i in range(trials):
            seed = 5000 + 100 * c + i
            sc, world = case_setup(case, seed)
            for arm in ARMS:
                cfg = CASES[case]["off"] if arm == "off" else {}
                specs.append(TrialSpec(NAME, f"{case}/{arm}", i, sc, str(out / NAME / case / arm / f"trial_{i:03d}"),
                                       config=cfg, world_toml=world, baseline=False,
                                       tags={"case": case, "arm": arm}))
    return specs


def keyframes(r: dict[str, Any]) -> int | None:
    for t in r.get("transitions", []):
        if t.get("event") == "TEACH_DONE":
            m = re.match(r"(\d+)", str(t.get("detail", "")))
            return int(m.group(1)) if m else None
    return None


def chained_share(r: dict[str, Any]) -> float | None:
    """Share of keyframes the teach could register to their neighbours (its "k/n chained" message)."""
    for text in r.get("gcs", []):
        m = re.search(r"(\d+)/(\d+) chained", str(text))
        if m and int(m.group(2)):
            return int(m.group(1)) / int(m.group(2))
    return None


def first_missed_pct(rs: list[dict[str, Any]]) -> float:
    """Landing frames whose first-choice keyframe gave no fix (a neighbour had to step in, or none did)."""
    rs = [r for r in rs if "landing_first_kf_missed" in r]
    att = sum(r.get("landing_attempts") or 0 for r in rs)
    return 100.0 * sum(r["landing_first_kf_missed"] for r in rs) / att if att else math.nan


#: differences below these are not called measurable (a few trials per arm)
MEASURABLE_CM = 1.0
MEASURABLE_PCT = 1.0


def verdict(s: dict[str, Any]) -> str:
    """One honest sentence on whether the mitigation made a measurable difference, and where."""
    found = []
    d = s["paired_mean_delta_cm"]
    if math.isfinite(d) and abs(d) >= MEASURABLE_CM:
        found.append(f"landing error {'lower' if d > 0 else 'higher'} with the mitigation by {abs(d):.1f} cm on average")
    if s["on_fallbacks"] != s["off_fallbacks"]:
        found.append(f"fallbacks {s['on_fallbacks']} with vs {s['off_fallbacks']} without")
    for key, what in (("nofix_pct", "landing frames without a fix"), ("first_missed_pct", "first-choice keyframe misses")):
        a, b = s[f"on_{key}"], s[f"off_{key}"]
        if math.isfinite(a) and math.isfinite(b) and abs(a - b) >= MEASURABLE_PCT:
            found.append(f"{what} {a:.1f} % with vs {b:.1f} % without")
    if found:
        return "measurable difference: " + "; ".join(found) + "."
    tail = ""
    if s["on_fallbacks"] == s["off_fallbacks"] == s["pairs"] > 0:
        tail = " Both arms failed the same way: every flight fell back to the autopilot's own landing."
    elif s.get("on_within_30cm") == s.get("off_within_30cm") == 1.0:
        tail = " The failure itself did not occur here: every landing of both arms ended within 30 cm."
    return (f"no measurable difference (under {MEASURABLE_CM:g} cm in error and {MEASURABLE_PCT:g} point in the "
            "vision rates)." + tail)


def _pct(share: float) -> str:
    return f"{100 * share:.0f} %" if math.isfinite(share) else "–"


def _nofix_pct(rs: list[dict[str, Any]]) -> float:
    att = sum(r.get("landing_attempts") or 0 for r in rs)
    return 100.0 * sum(r.get("landing_nofix") or 0 for r in rs) / att if att else math.nan


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    groups = by_group(results)
    cols = ["case", "mitigation", "arm", "trials", "landed", "mean (cm)", "median (cm)", "max (cm)", "≤ 10 cm",
            "≤ 30 cm", "fallbacks", "keyframes", "chained", "first-choice keyframe missed %", "landing NoFix %",
            "paired Δ off − on (cm)"]
    rows: list[list[Any]] = []
    summary: dict[str, Any] = {"cases": {}}
    for case, info in CASES.items():
        on, off = groups.get(f"{case}/on", []), groups.get(f"{case}/off", [])
        pairs = {r["index"]: r for r in on}
        deltas = [100 * (r["landing_error_m"] - pairs[r["index"]]["landing_error_m"]) for r in off
                  if r["index"] in pairs and r.get("landing_error_m") is not None
                  and pairs[r["index"]].get("landing_error_m") is not None]
        worse_off = sum(d > 0 for d in deltas)
        for arm, rs in (("on", on), ("off", off)):
            e = errors(rs)
            att = sum(r.get("landing_attempts") or 0 for r in rs)
            nof = sum(r.get("landing_nofix") or 0 for r in rs)
            kf = [k for k in (keyframes(r) for r in rs) if k is not None]
            rows.append([case, info["mitigation"], arm, len(rs), len(e), 100 * mean(e), 100 * median(e),
                         100 * max(e) if e else math.nan, f"{100 * share(x <= 0.1 for x in e):.0f} %" if e else "–",
                         f"{100 * share(x <= 0.3 for x in e):.0f} %" if e else "–",
                         sum("FALLBACK" in r.get("states", []) for r in rs), mean(kf),
                         _pct(mean(chained_share(r) for r in rs)), first_missed_pct(rs),
                         100.0 * nof / att if att else math.nan, mean(deltas) if arm == "off" else None])
        e_on, e_off = errors(on), errors(off)
        summary["cases"][case] = {
            "on_mean_m": mean(e_on), "off_mean_m": mean(e_off), "on_landed": len(e_on), "off_landed": len(e_off),
            "on_fallbacks": sum("FALLBACK" in r.get("states", []) for r in on),
            "off_fallbacks": sum("FALLBACK" in r.get("states", []) for r in off),
            "paired_mean_delta_cm": mean(deltas), "pairs": len(deltas), "pairs_worse_off": worse_off,
            "on_first_missed_pct": first_missed_pct(on), "off_first_missed_pct": first_missed_pct(off),
            "on_nofix_pct": _nofix_pct(on), "off_nofix_pct": _nofix_pct(off),
            "on_within_30cm": share(x <= 0.3 for x in e_on) if len(e_on) == len(on) else math.nan,
            "off_within_30cm": share(x <= 0.3 for x in e_off) if len(e_off) == len(off) else math.nan}
    tcols = ["case", "arm", "trial", "seed", "error (m)", "keyframes", "landing NoFix %", "states", "faults"]
    trows = [[r.get("tags", {}).get("case"), r.get("tags", {}).get("arm"), r["index"], r.get("seed"),
              r.get("landing_error_m"), keyframes(r), r.get("landing_failed_pct"),
              ">".join(s[:4] for s in r.get("states", [])), len(r.get("faults", []))] for r in results]
    plots = [_plot(groups, out / "failure_cases.png")]
    notes = []
    for case, info in CASES.items():
        s = summary["cases"][case]
        notes.append(f"**{case}** ({info['what']}; mitigation: {info['mitigation']}): mean "
                     f"{fmt(100 * s['on_mean_m'], 1)} cm with it, {fmt(100 * s['off_mean_m'], 1)} cm without; paired "
                     f"difference {fmt(s['paired_mean_delta_cm'], 1)} cm over {s['pairs']} pairs "
                     f"({s['pairs_worse_off']} worse without); fallbacks {s['on_fallbacks']} with, "
                     f"{s['off_fallbacks']} without; landing frames whose first-choice keyframe failed "
                     f"{fmt(s['on_first_missed_pct'], 1)} % with, {fmt(s['off_first_missed_pct'], 1)} % without, "
                     f"with no fix at all {fmt(s['on_nofix_pct'], 1)} % with, {fmt(s['off_nofix_pct'], 1)} % without. "
                     f"Verdict: {verdict(s)}")
    thesis = ("Thesis §5.1: \"There have been three observed failure cases, if the ground plane has a sudden large change "
              "in height, when there is an aggressive roll or pitch during the takeoff and an image is recorded, and "
              "when the scene has a large amount of change.\" No figures are given for them.")
    return Report(NAME, TITLE, cols, rows, summary, tcols, trows, plots, notes, thesis)


def _plot(groups: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    with figure(path, 1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]}) as (ax, bx):
        pos, labels, data, nofix = [], [], [], []
        for c, case in enumerate(CASES):
            for a, arm in enumerate(ARMS):
                rs = groups.get(f"{case}/{arm}", [])
                pos.append(3 * c + a + 1)
                labels.append(f"{case.replace('-', chr(10))}\n({arm})")
                data.append([100 * x for x in errors(rs)])
                nofix.append(_nofix_pct(rs))
        ax.boxplot([d if d else [math.nan] for d in data], positions=pos, widths=0.6)
        for p, d in zip(pos, data, strict=True):
            ax.plot([p] * len(d), d, "k.", ms=5, alpha=0.6)
        ax.set_xticks(pos, labels, fontsize=7)
        ax.set_yscale("symlog", linthresh=10)
        ax.set_ylim(bottom=0)
        ax.set_ylabel("landing error (cm)")
        ax.set_title("landing error, mitigation on vs off (same seeds)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        colors = ["tab:blue" if i % 2 == 0 else "tab:orange" for i in range(len(pos))]
        bx.bar(pos, [v if math.isfinite(v) else 0.0 for v in nofix], color=colors)
        bx.set_xticks(pos, labels, fontsize=6)
        bx.set_ylabel("landing frames without a fix (%)")
        bx.set_title("vision failures during the landing", fontsize=10)
        bx.grid(axis="y", alpha=0.3)
    return path
