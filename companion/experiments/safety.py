"""The fault matrix: every fault, in every phase of the landing, flown through the whole app.

Each cell is one flight of the built-in simulator with one fault injected when the landing enters the
cell's state (RETURN, DESCEND_MATCH, HOLD_1M, FINAL_DESCENT). A cell passes when the flight ends either
LANDED within 0.5 m of the takeoff point, or with the vehicle handed to the autopilot's own LAND/RTL and
the hand-off confirmed (HEARTBEAT showed the mode, or the vehicle was disarmed) — and, in both cases,
the vehicle never spent more than 3 s armed in GUIDED with the link up and no setpoint arriving, the
vehicle is on the ground at the end, and every record file parses line by line.

`companion experiment safety` flies the whole matrix and writes docs/safety.md; tests/test_faults.py flies
a few cells of it. Packaged assets only (the default world).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from companion.experiments.runner import Report, TrialSpec, fmt
from companion.sim.scenario import Fault, Scenario

NAME = "safety"
TITLE = "Fault matrix: every fault × landing state, flown through the whole app"
DEFAULT_TRIALS = 1
STATES = ("RETURN", "DESCEND_MATCH", "HOLD_1M", "FINAL_DESCENT")
#: the longest a vehicle may be armed in GUIDED, link up, without a setpoint arriving (s)
SILENCE_MAX_S = 3.0
#: a precision landing counts as landed within this distance of the takeoff point (m)
LANDED_WITHIN_M = 0.5
#: the cells fly at this camera rate, without sensor effects (a safety matrix, not an accuracy figure)
CELL_FPS = 10.0
#: the FINAL_DESCENT column injects its fault this low (m), inside the last half metre
FINAL_BELOW_M = 0.6

#: fault name -> (what it is, the faults of the cell at state S)
FAULTS: dict[str, tuple[str, Any]] = {
    "link-loss-1s": ("no telemetry and no commands for 1 s",
                     lambda s: [Fault("link_loss", state=s, duration_s=1.0)]),
    "link-loss-10s": ("no telemetry and no commands for 10 s",
                      lambda s: [Fault("link_loss", state=s, duration_s=10.0)]),
    "link-loss-in-handoff": ("abort, and the link lost for 5 s as the hand-off begins",
                             lambda s: [Fault("abort", state=s), Fault("link_loss", state=s, duration_s=5.0)]),
    "mode-refused": ("abort while the autopilot refuses every mode change for 6 s",
                     lambda s: [Fault("abort", state=s), Fault("refuse_mode", state=s, duration_s=6.0)]),
    "mode-refused-long": ("abort while the autopilot refuses every mode change for 60 s",
                          lambda s: [Fault("abort", state=s), Fault("refuse_mode", state=s, duration_s=60.0)]),
    "position-stopped": ("EKF position stream stopped for 5 s, HEARTBEATs alive",
                         lambda s: [Fault("freeze_position", state=s, duration_s=5.0)]),
    "attitude-stopped": ("attitude stream stopped for 5 s, HEARTBEATs alive",
                         lambda s: [Fault("freeze_attitude", state=s, duration_s=5.0)]),
    "range-silent": ("rangefinder silent for 5 s", lambda s: [Fault("range_stall", state=s, duration_s=5.0)]),
    "range-spikes": ("30 % of rangefinder readings wrong for 5 s",
                     lambda s: [Fault("range_spike", state=s, duration_s=5.0)]),
    "camera-stall": ("no camera frame for 3 s", lambda s: [Fault("camera_stall", state=s, duration_s=3.0)]),
    "camera-exception": ("the camera driver raises, then nothing for 2 s",
                         lambda s: [Fault("camera_exception", state=s, duration_s=2.0)]),
    "garbage-frames": ("noise, black, white and torn frames for 3 s",
                       lambda s: [Fault("garbage_frames", state=s, duration_s=3.0)]),
    "disk-full": ("the record disk full for the rest of the flight",
                  lambda s: [Fault("disk_full", state=s, duration_s=1e6)]),
    "read-only": ("the record folder read-only for the rest of the flight",
                  lambda s: [Fault("read_only", state=s, duration_s=1e6)]),
    "ekf-jump-4m": ("the EKF position jumps 4 m and stays there",
                    lambda s: [Fault("ekf_jump", state=s, duration_s=1e6, value=4.0)]),
    "pilot-mode": ("the pilot switches to LOITER", lambda s: [Fault("pilot_mode", state=s, duration_s=0.2)]),
    "abort-in-flood": ("MQTT: 1000 start commands with one abort among them",
                       lambda s: [Fault("command_flood", state=s)]),
    "sigterm": ("the service is stopped (SIGTERM)", lambda s: [Fault("sigterm", state=s)]),
}
GROUPS = len(FAULTS) * len(STATES)


def scenario(fault: str, state: str, seed: int) -> Scenario:
    """A short flight (12 m out) with the cell's faults."""
    faults = FAULTS[fault][1](state)
    if state == "FINAL_DESCENT":
        for f in faults:
            f.below_m = FINAL_BELOW_M
    return Scenario(seed=seed, wind_m_s=3.0, gust_m_s=5.0, path="diagonal", fly_out_m=12.0, faults=faults,
                    time_limit_s=300.0, effects=False)


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    specs = []
    for fault in FAULTS:
        for state in STATES:
            for i in range(trials):
                specs.append(TrialSpec(NAME, f"{fault}@{state}", i, scenario(fault, state, 100 + i),
                                       str(out / NAME / f"{fault}@{state}" / str(i)), baseline=False,
                                       config={"camera": {"fps": CELL_FPS}},
                                       post="companion.experiments.safety:check_records",
                                       tags={"fault": fault, "state": state}))
    return specs


def check_records(spec: TrialSpec, res: dict[str, Any]) -> dict[str, Any]:
    """Every record file parses: frames.jsonl line by line, meta.json and landing.json whole."""
    out = Path(spec.out_dir)
    bad: list[str] = []
    lines = 0
    path = out / "frames.jsonl"
    if path.exists():
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            try:
                json.loads(line)
                lines += 1
            except json.JSONDecodeError:
                bad.append(f"frames.jsonl:{n}")
    for name in ("meta.json", "landing.json"):
        p = out / name
        if p.exists():
            try:
                json.loads(p.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError):
                bad.append(name)
    return {"records_ok": not bad, "records_bad": bad, "record_lines": lines}


def outcome(r: dict[str, Any]) -> tuple[bool, str]:
    """(pass, what happened) of one cell."""
    if "error" in r:
        return False, f"error: {r['error']}"
    states = r.get("states", [])
    err = r.get("landing_error_m")
    handoffs = r.get("handoffs") or []
    last = handoffs[-1] if handoffs else None
    confirmed = last is not None and (" confirmed" in last.get("outcome", "") or "disarmed" in last.get("outcome", "")
                                      or "left alone" in last.get("outcome", "")
                                      or "pilot has the vehicle" in last.get("outcome", ""))
    on_ground = not r.get("in_air", True)
    silence = float(r.get("guided_silence_max_s") or 0.0)
    problems = []
    if silence > SILENCE_MAX_S:
        problems.append(f"{silence:.1f} s in GUIDED without setpoints")
    if not r.get("records_ok", False):
        problems.append("records do not parse: " + ", ".join(r.get("records_bad", [])[:3]))
    if not on_ground:
        problems.append("still in the air at the end")
    if "LANDED" in states and "FALLBACK" not in states and err is not None and err <= LANDED_WITHIN_M:
        what = f"LANDED {100 * err:.0f} cm"
    elif last is not None and confirmed:
        what = f"{last.get('to') or 'pilot'} ({last.get('requests', 0)} req.)"
    else:
        what = "no safe end: " + (last.get("outcome", "") if last else "no hand-off")
        problems.append("no confirmed end")
    return not problems, what + ("; " + "; ".join(problems) if problems else "")


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    cells: dict[tuple[str, str], dict[str, Any]] = {}
    for r in results:
        tags = r.get("tags", {})
        cells[(str(tags.get("fault")), str(tags.get("state")))] = r
    rows = []
    passed = total = 0
    silences = []
    for fault, (what, _) in FAULTS.items():
        row: list[Any] = [fault, what]
        for state in STATES:
            cell = cells.get((fault, state))
            if cell is None:
                row.append("–")
                continue
            ok, text = outcome(cell)
            total += 1
            passed += ok
            silences.append(float(cell.get("guided_silence_max_s") or 0.0))
            row.append(("✓ " if ok else "✗ ") + text)
        rows.append(row)
    notes = [f"{passed}/{total} cells pass. Longest time armed in GUIDED with the link up and no setpoint: "
             f"{fmt(max(silences) if silences else None)} s (limit {SILENCE_MAX_S:g} s)."]
    return Report(NAME, TITLE, ["fault", "what", *STATES], rows,
                  summary={"passed": passed, "cells": total,
                           "guided_silence_max_s": max(silences) if silences else None},
                  notes=notes)


def write_doc(report: Report, docs: Path, wall_s: float) -> Path:
    """docs/safety.md: the matrix and how to read it."""
    from companion.experiments.runner import markdown_table

    text = f"""# Safety: the fault matrix

Generated by `companion experiment safety` ({report.summary.get('cells')} flights, {wall_s / 60:.1f} min here).
Each cell is one flight of the built-in simulator through the whole application (the same app, state
machine, hand-off and vision that fly the vehicle; camera at {CELL_FPS:g} fps without sensor effects, to
keep the matrix affordable), with the fault injected when the landing enters the column's state (FINAL_DESCENT: below {FINAL_BELOW_M} m). A cell passes (✓) when the flight ends LANDED within
{LANDED_WITHIN_M} m, or handed to the autopilot's own mode with the hand-off confirmed (the mode shown by
HEARTBEAT, or the vehicle disarmed; a pilot's mode change is left alone), the vehicle is on the ground at
the end, it never spent more than {SILENCE_MAX_S:g} s armed in GUIDED with the link up and no setpoint
arriving, and every record file parses line by line. "LAND (n req.)" counts the mode requests the
hand-off needed.

{markdown_table(report.columns, report.rows)}

{" ".join(report.notes)}

What the cells mean for a vehicle:
- A link loss longer than `safety.stale_fallback_s` ends the landing; the hand-off to LAND is asked for
  again (0.25 s, doubling to `safety.handoff_backoff_max_s`) until HEARTBEAT shows LAND. While the link is
  down the app sends nothing that could keep the vehicle in GUIDED; ArduCopter's GUID_TIMEOUT then holds
  it in place (it does not land by itself: ArduCopter has no companion-link failsafe; PX4's offboard-loss
  failsafe, COM_OBL_RC_ACT, does act).
- An autopilot that refuses LAND keeps getting a hold; after `safety.handoff_guided_land_s` of refusal with
  the link up the app lands the vehicle itself, straight down in GUIDED, and disarms it on the ground.
- Recording failures (disk full, read-only) are reported once on the GCS and never end the flight.
- SIGTERM hands any landing to LAND and exits once HEARTBEAT shows it.
"""
    docs.mkdir(parents=True, exist_ok=True)
    path = docs / "safety.md"
    path.write_text(text, encoding="utf-8")
    return path
