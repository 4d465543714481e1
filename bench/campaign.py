"""Campaign engine benchmark: the same seeded flights (the shortest the simulator offers, or the
default `companion sim` flight with --full) flown by the local process pool and by a Dask LocalCluster of
as many worker processes, alternately, a few times each; prints flights per minute per engine (median
and spread over the repetitions, LocalCluster start-up included), each flight's own time in its worker
(the per-flight cost, without start-up) and what the engine costs.

    python bench/campaign.py [--flights 4] [--jobs 2] [--reps 3] [--full] [--json]

The figure moves with whatever else the machine runs; the engines alternate so that both see the same.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.experiments.runner import TrialSpec, run_specs, short_specs


def specs(n: int, out: Path, full: bool) -> list[TrialSpec]:
    ss = short_specs(n, out)
    if full:  # the default flight of `companion sim --profile ideal`
        from companion.sim.scenario import Scenario

        ss = [replace(s, scenario=Scenario(seed=s.scenario.seed, profile="ideal"), config={}, baseline=True) for s in ss]
    return ss


def one(engine: str, n: int, jobs: int, full: bool) -> tuple[float, list[dict[str, Any]]]:
    """Wall time of flying `n` flights on `engine`, and their results."""
    out = Path(tempfile.mkdtemp(prefix=f"bench_campaign_{engine}_"))
    try:
        t0 = time.perf_counter()
        rows = run_specs(specs(n, out, full), jobs=jobs, engine=engine, stream=io.StringIO())
        return time.perf_counter() - t0, rows
    finally:
        shutil.rmtree(out, ignore_errors=True)


def startup_s() -> float:
    """Seconds to start and stop a LocalCluster of two workers (no flight)."""
    from companion.experiments.campaign import dask_client

    t0 = time.perf_counter()
    with dask_client(2):
        pass
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flights", type=int, default=4, help="flights per repetition and engine")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes of either engine")
    ap.add_argument("--reps", type=int, default=3, help="repetitions per engine (alternating)")
    ap.add_argument("--full", action="store_true", help="the default ideal-world flight instead of the shortest")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    a = ap.parse_args()
    rates: dict[str, list[float]] = {"pool": [], "dask": []}
    flight_s: dict[str, list[float]] = {"pool": [], "dask": []}  # each flight's own wall time, in its worker
    landed: dict[str, list[Any]] = {}
    for rep in range(a.reps):
        for engine in (("pool", "dask") if rep % 2 == 0 else ("dask", "pool")):
            wall, rows = one(engine, a.flights, a.jobs, a.full)
            rates[engine].append(60.0 * len(rows) / wall)
            flight_s[engine] += [float(r["trial_wall_s"]) for r in rows]
            landed.setdefault(engine, [r.get("touchdown") for r in rows])
            print(f"rep {rep + 1} {engine:>4}: {len(rows)} flights in {wall:6.1f} s = {rates[engine][-1]:5.2f} flights/min",
                  file=sys.stderr)
    start = startup_s()
    med = {k: statistics.median(v) for k, v in rates.items()}
    spread = {k: (min(v), max(v)) for k, v in rates.items()}
    cost = 100.0 * (1.0 - med["dask"] / med["pool"])
    print(f"\n{a.flights} {'default' if a.full else 'shortest'} flights x {a.reps} repetitions, {a.jobs} worker processes")
    print(f"{'engine':<22} {'flights/min median':>18} {'min':>6} {'max':>6} {'one flight s, median':>21}")
    for k, name in (("pool", "process pool"), ("dask", "Dask LocalCluster")):
        print(f"{name:<22} {med[k]:>18.2f} {spread[k][0]:>6.2f} {spread[k][1]:>6.2f} "
              f"{statistics.median(flight_s[k]):>21.1f}")
    print(f"engine cost: {cost:+.1f} % throughput (LocalCluster start and stop alone: {start:.1f} s); "
          f"same touchdowns on both engines: {landed['pool'] == landed['dask']}")
    if a.json:
        print(json.dumps({"flights": a.flights, "reps": a.reps, "jobs": a.jobs, "flights_per_min": rates,
                          "median": med, "cost_pct": round(cost, 2),
                          "flight_s_median": {k: statistics.median(v) for k, v in flight_s.items()}, "localcluster_start_s": round(start, 2)}))


if __name__ == "__main__":
    main()
