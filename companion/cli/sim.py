"""`companion sim`: a full simulated flight (teach, fly out, RTL, precision landing) through the app."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.argtypes import finite_float
from companion.config import ConfigError, load_config
from companion.errors import CompanionError
from companion.experiments.campaign import add_campaign_arguments, flight_key, run_campaign, scenario_identity
from companion.landing.machine import LandingState
from companion.sim.field import EFFECTS, PROFILES
from companion.sim.scenario import HARNESS_FAULTS, SCENE_EFFECTS, SCENE_FAULTS, TRIAL_FAULTS, Fault, Scenario
from companion.sim.trial import run_trial, summarise_trials


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="configuration file, or a shipped one by name: thesis (default: built-in defaults)")
    p.add_argument("--world", help="world description file (TOML)")
    p.add_argument("--ground", help="build the world from this single photograph")
    p.add_argument("--gsd", type=finite_float, help="ground sample distance of --ground (m/px)")
    p.add_argument("--surface", help="surface texture over the default site (for experiments)")
    p.add_argument("--surface-gsd", type=finite_float, help="ground sample distance of --surface (m/px)")
    p.add_argument("--wind", type=finite_float, default=3.0, help="mean wind (m/s)")
    p.add_argument("--gust", type=finite_float, default=5.0, help="gust peak (m/s)")
    p.add_argument("--offset", type=finite_float, help="GPS/EKF error at landing (m); random 1-3 m if omitted")
    p.add_argument("--path", choices=("straight", "diagonal", "curved"), default="diagonal")
    p.add_argument("--lens", choices=("fisheye", "pinhole"), default="fisheye")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--trials", type=int, default=1, help="number of seeded trials (a campaign: parallel processes)")
    p.add_argument("--jobs", type=int, default=2, help="parallel processes for --trials (LocalCluster or pool)")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock instead of lockstep")
    p.add_argument("--no-effects", action="store_true", help="render without sensor noise and blur")
    p.add_argument("--profile", choices=PROFILES, default="field",
                   help="world profile: field (latencies, EKF errors, wind profile and turbulence, ground effect, "
                        "gear friction, land detector, rangefinder and lens errors; docs/world.md) or ideal")
    p.add_argument("--field-off", action="append", default=[], metavar="EFFECT[,EFFECT]",
                   help=f"switch field effects off (repeatable): {', '.join((*EFFECTS, *SCENE_EFFECTS))}")
    p.add_argument("--out", default="runs/sim", help="output folder")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    p.add_argument("--mode", choices=("guided", "landing_target"), default=None,
                   help="landing.mode: the companion flies the landing (guided), or streams LANDING_TARGET to the "
                        "simulated autopilot's own precision landing (landing_target); default: the config's")
    p.add_argument("--range-max", type=finite_float, default=40.0, metavar="M",
                   help="maximum range of the simulated rangefinder (e.g. 4 for a VL53L1X, 12 for a TFmini)")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@STATE[:SECONDS]",
                   help="inject a fault when the app enters STATE (repeatable), e.g. link_loss@DESCEND_MATCH:10, "
                        "no_land_detect@FINAL_DESCENT, range_dropout@ASCEND_RECORD:2; kinds: "
                        "companion.sim.scenario.HARNESS_FAULTS and abort, sigterm, disk_full, read_only, kill_app")
    add_campaign_arguments(p)


def _scenario(args: argparse.Namespace, seed: int) -> Scenario:
    return Scenario(seed=seed, world=args.world, ground=args.ground, gsd_m_per_px=args.gsd, surface=args.surface,
                    surface_gsd=args.surface_gsd, wind_m_s=args.wind, gust_m_s=args.gust, offset_m=args.offset,
                    path=args.path, lens=args.lens, effects=not args.no_effects, range_max_m=args.range_max,
                    faults=[parse_fault(f) for f in args.fault], profile=args.profile,
                    field_off=parse_field_off(args.field_off))


def parse_field_off(items: list[str]) -> list[str]:
    """--field-off values (repeatable, comma-separated) -> effect names; ValueError names an unknown one."""
    names = [n.strip() for item in items for n in item.split(",") if n.strip()]
    known = (*EFFECTS, *SCENE_EFFECTS)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(f"--field-off: unknown effect(s) {', '.join(bad)} (known: {', '.join(known)})")
    return names


STATE_NAMES = tuple(s.value for s in LandingState)


def parse_fault(text: str) -> Fault:
    """KIND@STATE[:SECONDS] -> a Fault that starts when the app enters STATE (ValueError names what is wrong)."""
    kind, sep, rest = text.partition("@")
    state, _, dur = rest.partition(":")
    kinds = HARNESS_FAULTS | SCENE_FAULTS | TRIAL_FAULTS
    if not sep or kind not in kinds:
        raise ValueError(f"--fault {text!r}: expected KIND@STATE[:SECONDS] with KIND one of {', '.join(sorted(kinds))}")
    if state not in STATE_NAMES:
        raise ValueError(f"--fault {text!r}: unknown state {state!r} (one of {', '.join(STATE_NAMES)})")
    try:
        seconds = float(dur) if dur else 1e6
    except ValueError:
        raise ValueError(f"--fault {text!r}: SECONDS must be a number") from None
    if not math.isfinite(seconds) or seconds <= 0:
        raise ValueError(f"--fault {text!r}: SECONDS must be finite and > 0")
    return Fault(kind, state=state, duration_s=seconds)


@dataclass(frozen=True)
class SimFlight:
    """One trial of `companion sim --trials`: what `fly_sim` needs in a worker, picklable."""

    scenario: Scenario
    config: str | None
    out: str
    realtime: bool
    mode: str | None

    def key(self) -> str:
        """The campaign key: seed and the hash of the scenario and the effective configuration."""
        cfg = load_config(self.config)
        return flight_key("sim", "trial", self.scenario.seed, scenario_identity(self.scenario), cfg, self.realtime, self.mode)


def fly_sim(job: SimFlight) -> dict[str, Any]:
    """Fly one trial of a campaign (no report, no signal handlers: a worker's flight)."""
    return _one(job.scenario, job.config, job.out, job.realtime, False, False, job.mode)


def _one(sc: Scenario, config: str | None, out: str, realtime: bool, report: bool,
         handle_signals: bool = False, mode: str | None = None) -> dict[str, Any]:
    cfg = load_config(config)
    if mode is not None:
        cfg = cfg.model_copy(update={"landing": cfg.landing.model_copy(update={"mode": mode})})
    return run_trial(sc, cfg, Path(out), realtime=realtime, report=report, handle_signals=handle_signals)


def run(args: argparse.Namespace) -> int:
    try:
        load_config(args.config)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 1
    out = Path(args.out)
    try:
        _scenario(args, args.seed)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    if args.trials <= 1:
        res = _one(_scenario(args, args.seed), args.config, str(out), args.realtime, True, handle_signals=True,
                   mode=args.mode)
        if res.get("interrupted"):
            print(f"interrupted: the landing was handed to LAND; {out / 'landing.json'} says so", file=sys.stderr)
            return 130
        err, base = res["landing_error_m"], res["baseline_error_m"]
        print(f"states: {' -> '.join(res['states'])}")
        print(f"precision landing error: {err if err is not None else 'did not land'} m "
              f"(success: {res['success']})")
        print(f"plain RTL landing error in the same conditions: {base} m")
        print(f"sim time {res['sim_time_s']} s, wall time {res['wall_time_s']} s, vision median "
              f"{res['vision_ms_median']} ms, render median {res['render_ms_median']} ms")
        print(f"report: {out / 'landing.png'}, {out / 'landing.json'}")
        if args.json:
            print(json.dumps({k: res[k] for k in ("landing_error_m", "baseline_error_m", "success", "states")}))
        return 0 if res["success"] else 3
    jobs = [SimFlight(_scenario(args, args.seed + i), args.config, str(out / f"trial_{i:03d}"), args.realtime,
                      args.mode) for i in range(args.trials)]
    journal = out / "sim.journal.jsonl"
    if args.fresh:
        journal.unlink(missing_ok=True)
    try:
        results = run_campaign(jobs, [j.key() for j in jobs], fly_sim, results=journal, engine=args.engine,
                               jobs=max(1, args.jobs), scheduler=args.scheduler, limit=args.limit, label="trials")
    except CompanionError as e:
        print(f"sim: {e}", file=sys.stderr)
        return 1
    if len(results) < len(jobs):
        print(f"sim: {len(jobs) - len(results)} of {len(jobs)} trials still to fly (--limit): run the same command "
              f"again to fly them; {journal} holds the {len(results)} flown", file=sys.stderr)
        return 1
    results.sort(key=lambda r: r["seed"])
    print(f"{'seed':>5} {'path':>9} {'wind':>9} {'error m':>8} {'RTL m':>7} ok  states")
    for r in results:
        print(f"{r['seed']:>5} {r['path']:>9} {r['wind_m_s']:>4.0f}/{r['gust_m_s']:<4.0f} "
              f"{r['landing_error_m'] if r['landing_error_m'] is not None else 'n/a':>8} "
              f"{r['baseline_error_m']:>7} {'y' if r['success'] else 'n'}   {'>'.join(s[:4] for s in r['states'])}")
    s = summarise_trials(results)
    print(f"mean {s['mean_error_m']} m, std {s['std_error_m']} m, max {s['max_error_m']} m, success "
          f"{100 * s['success_rate']:.0f} %, plain RTL mean {s['baseline_mean_error_m']} m")
    (out / "summary.json").write_text(json.dumps({"summary": s, "trials": results}, indent=2))
    if args.json:
        print(json.dumps(s))
    return 0
