"""`companion experiment NAME`: the thesis' chapter-4 experiments in the built-in simulator.

NAME is one of sim-offsets, environments, lens, scene-change, failure-cases, or all (every experiment
in one pool of worker processes, then docs/results.md), or safety (the fault matrix, then docs/safety.md), or
hardware-check (the thesis' algorithm against its hardware) or field-sweeps (latency, mount tilt, heading,
downwash and light in the field world), each then its own section of docs/results.md. Each writes a
markdown table, CSV files and PNG plots into --out/NAME; --json prints the table as one JSON object on
the last line.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

from companion.errors import CompanionError
from companion.experiments import EXPERIMENTS, EXTRA
from companion.experiments.campaign import add_campaign_arguments
from companion.experiments.runner import (
    Report,
    json_line,
    markdown_table,
    run_specs,
    save_results,
    write_report,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=[*EXPERIMENTS, *EXTRA, "all"], help="experiment to run")
    p.add_argument("--trials", type=int, help="trials per condition (default: each experiment's own)")
    p.add_argument("--out", default="runs/experiments", help="output folder (one subfolder per experiment)")
    p.add_argument("--jobs", type=int, default=2, help="parallel worker processes (LocalCluster or pool)")
    p.add_argument("--data", help="folder of ground photographs (default: ../shared/data beside the repository)")
    p.add_argument("--docs", default="docs", help="with `all`: folder receiving results.md and results/*.png")
    p.add_argument("--keep", action="store_true", help="keep keyframe stores and frames of every flight (~25 MB each)")
    p.add_argument("--analyse-only", action="store_true",
                   help="rebuild tables and plots from the trials.json of an earlier run in --out (no flying)")
    p.add_argument("--json", action="store_true", help="print the table(s) as one JSON object on the last line")
    p.add_argument("--profile", choices=("field", "ideal"), default="field",
                   help="world profile of every flight (docs/world.md)")
    add_campaign_arguments(p)


def _module(name: str) -> ModuleType:
    return importlib.import_module({**EXPERIMENTS, **EXTRA}[name])


def _command(name: str, trials: int | None) -> str:
    return f"companion experiment {name}" + (f" --trials {trials}" if trials else "")


def run(args: argparse.Namespace) -> int:
    if args.trials is not None and args.trials < 1:
        print("--trials must be at least 1", file=sys.stderr)
        return 2
    names = list(EXPERIMENTS) if args.name == "all" else [args.name]
    out = Path(args.out)
    counts = {n: args.trials or _module(n).DEFAULT_TRIALS for n in names}
    t0 = time.monotonic()
    trials = args.trials
    try:
        info = _run_info(out)
        if args.analyse_only:
            results = _load(names, out)
            counts = {n: int(info.get(n, {}).get("count", counts[n])) for n in names}
            flags = {info.get(n, {}).get("trials") for n in names}
            if args.trials is None and len(flags) == 1:
                trials = flags.pop()
            wall = float(info.get(names[0], {}).get("wall_s", math.nan))
        else:
            results = _fly(names, counts, out, args)
            wall = time.monotonic() - t0
            info.update({n: {"count": counts[n], "trials": args.trials, "wall_s": round(wall, 1)} for n in names})
            (out / "run.json").write_text(json.dumps(info, indent=1), encoding="utf-8")
    except (CompanionError, ValueError, OSError) as e:
        print(f"experiment: {e}", file=sys.stderr)
        return 1
    reports = _report(names, results, out, trials, args, wall)
    flights = sum(len(v) for n, v in results.items() if not (n == "lens" and "environments" in results))
    # a re-seen flight carries the per-lens results (a dict); every flight's own "lens" names its camera
    resees = sum(isinstance(r.get("lens"), dict) for r in results.get("environments", results.get("lens", [])))
    if args.name == "all":
        from companion.experiments.results_doc import write_results_doc

        defaults = {n: _module(n).DEFAULT_TRIALS for n in names}
        doc = write_results_doc(reports, Path(args.docs), counts, flights, wall, trials, out,
                                analysed_only=args.analyse_only, resees=resees,
                                default_flights=_flights(names, defaults))
        print(f"\nwrote {doc}")
    if args.json:
        payload: dict[str, Any] = reports[names[0]].to_json() if len(names) == 1 else \
            {"experiments": {n: r.to_json() for n, r in reports.items()}}
        payload["flights"] = flights
        payload["wall_time_s"] = round(wall, 1)
        print(json_line(payload))
    return 0


def _report(names: list[str], results: dict[str, list[dict[str, Any]]], out: Path, trials: int | None,
            args: argparse.Namespace, wall: float) -> dict[str, Report]:
    """Analyse each experiment's flights, print its table and notes, write its files and doc sections."""
    reports: dict[str, Report] = {}
    for n in names:
        rep = _module(n).analyse(results[n], out / n)
        rep.command = _command(n, trials)
        write_report(rep, out / n)
        reports[n] = rep
        print(f"\n## {rep.title}\n\n{markdown_table(rep.columns, rep.rows)}\n")
        for note in rep.notes:
            print(note)
        print(f"(tables, CSV and plots in {out / n})")
    if "safety" in reports:
        from companion.experiments.safety import write_doc

        print(f"\nwrote {write_doc(reports['safety'], Path(args.docs), wall)}")
    from companion.experiments.results_doc import SECTION_EXPERIMENTS, write_section

    for name in SECTION_EXPERIMENTS:
        if name in reports:
            print(f"\nwrote {write_section(reports[name], Path(args.docs), out / name, wall)}")
    return reports


def _fly(names: list[str], counts: dict[str, int], out: Path, args: argparse.Namespace) -> dict[str, list[dict[str, Any]]]:
    data = Path(args.data) if args.data else None
    plans = {}
    for n in names:
        if n == "lens" and "environments" in names:
            continue  # in `all` the lens study re-sees the first environment flights instead of flying its own
        plans[n] = _module(n).plan(counts[n], out, data)
    if "lens" in names and "environments" in names:
        from companion.experiments import lens

        lens.attach(plans["environments"], min(counts["lens"], counts["environments"]))
    specs = [s for ss in plans.values() for s in ss]
    for s in specs:
        s.keep = args.keep
        s.scenario = replace(s.scenario, profile=s.profile or getattr(_module(s.experiment), "FIXED_PROFILE", args.profile))
    # the lens re-seen flights are the longest: start them first so the pool ends evenly
    specs.sort(key=lambda s: not s.post)
    journal = out / f"{args.name}.journal.jsonl"
    if args.fresh or not journal.is_file():  # a fresh campaign; else the flights in the journal are kept
        journal.unlink(missing_ok=True)
        for n in plans:
            shutil.rmtree(out / n, ignore_errors=True)
    where = f"on the Dask cluster at {args.scheduler}" if args.scheduler else \
        f"in {args.jobs} {'Dask worker processes' if args.engine == 'dask' else 'processes'}"
    print(f"{len(specs)} flights {where}: " + ", ".join(f"{n} {len(p)}" for n, p in plans.items()), file=sys.stderr)
    flown = run_specs(specs, jobs=args.jobs, label=args.name, journal=journal, engine=args.engine,
                      scheduler=args.scheduler, limit=args.limit)
    if len(flown) < len(specs):
        raise CompanionError(f"{len(specs) - len(flown)} of {len(specs)} flights still to fly (--limit): run the "
                             f"same command again to fly them; {journal} holds the {len(flown)} flown")
    results: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for r in flown:
        results[r["experiment"]].append(r)
    if "lens" in names and "environments" in names:
        results["lens"] = [r for r in results["environments"] if isinstance(r.get("lens"), dict)]
    for n, rs in results.items():
        rs.sort(key=lambda r: (str(r.get("group")), int(r.get("index", 0))))
        save_results(rs, out / n / "trials.json")
    return results


def _flights(names: list[str], counts: dict[str, int]) -> tuple[int, int]:
    """Flights, and lens re-seeings of environment flights, that `names` at `counts` take."""
    both = "lens" in names and "environments" in names
    flights = sum(_module(n).GROUPS * counts[n] for n in names if not (both and n == "lens"))
    resees = _module("lens").GROUPS * min(counts["lens"], counts["environments"]) if both else 0
    return flights, resees


def _run_info(out: Path) -> dict[str, Any]:
    """Per experiment, the trial count and --trials flag of the run that saved its results (empty if unknown)."""
    try:
        info = json.loads((out / "run.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    return info if isinstance(info, dict) else {}


def _load(names: list[str], out: Path) -> dict[str, list[dict[str, Any]]]:
    results = {}
    for n in names:
        p = out / n / "trials.json"
        try:
            results[n] = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: no results of an earlier run ({e})") from None
    return results
