"""Landing benchmark: seeded simulated flights through the real app over every surface in ../shared/data
(except the two low-texture ones), all three takeoff paths, GPS/EKF offsets of 1–3 m, wind up to 8 m/s
gusting 15. Prints each trial, then mean / std / max landing error, success rate and the plain-RTL
baseline from the same runs; with --json the last line is one JSON object.

    python bench/landing.py [--trials 50] [--jobs 2] [--profile field|ideal] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from companion.sim.scenario import Scenario
from companion.sim.surfaces import shared_surfaces
from companion.sim.trial import run_trial, summarise_trials

WINDS = [(0.0, 0.0), (3.0, 5.0), (5.0, 8.0), (7.0, 12.0), (8.0, 15.0)]
PATHS = ["straight", "diagonal", "curved"]


def scenarios(n: int, seed0: int, profile: str = "field") -> list[Scenario]:
    surfaces = shared_surfaces(include_low_texture=False)
    if not surfaces:
        raise SystemExit("bench/landing.py needs ../shared/data (the development ground photographs)")
    out = []
    for i in range(n):
        rng = np.random.default_rng(seed0 + i)
        surf, gsd = surfaces[i % len(surfaces)]
        wind, gust = WINDS[i % len(WINDS)]
        out.append(Scenario(seed=seed0 + i, surface=str(surf), surface_gsd=gsd, path=PATHS[i % 3],
                            offset_m=float(rng.uniform(1.0, 3.0)), wind_m_s=wind, gust_m_s=gust, profile=profile))
    return out


def _one(sc: Scenario, out: str) -> dict[str, Any]:
    return run_trial(sc, out_dir=Path(out), report=False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", default="runs/bench_landing")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--profile", choices=("field", "ideal"), default="field", help="world profile (docs/world.md)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    results = []
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        futs = [ex.submit(_one, sc, f"{a.out}/trial_{i:03d}") for i, sc in enumerate(scenarios(a.trials, a.seed, a.profile))]
        for n, f in enumerate(as_completed(futs), 1):
            results.append(f.result())
            print(f"\r{n}/{a.trials}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    results.sort(key=lambda r: r["seed"])
    print(f"{'seed':>5} {'surface':<44} {'path':>8} {'wind':>6} {'error m':>8} {'RTL m':>7} ok")
    for r in results:
        e = r["landing_error_m"]
        print(f"{r['seed']:>5} {Path(r['surface']).name[:44]:<44} {r['path']:>8} {r['wind_m_s']:>2.0f}/{r['gust_m_s']:<3.0f}"
              f" {e if e is not None else 'n/a':>8} {r['baseline_error_m']:>7} {'y' if r['success'] else 'n'}"
              + ("" if r["success"] else f"  {'>'.join(s[:4] for s in r['states'])}"))
    s = summarise_trials(results)
    errs = [r["landing_error_m"] for r in results if r["landing_error_m"] is not None]
    s["median_error_m"] = round(float(np.median(errs)), 4) if errs else None
    s["p95_error_m"] = round(float(np.percentile(errs, 95)), 4) if errs else None
    s["wall_s"] = round(time.perf_counter() - t0, 1)
    print(f"precision landing: mean {s['mean_error_m']} m, median {s['median_error_m']} m, std {s['std_error_m']} m, "
          f"p95 {s['p95_error_m']} m, max {s['max_error_m']} m, success {100 * s['success_rate']:.0f} % "
          f"({s['fallbacks']} fallbacks)")
    print(f"plain RTL (same runs): mean {s['baseline_mean_error_m']} m")
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "summary.json").write_text(json.dumps({"summary": s, "trials": results}, indent=2))
    if a.json:
        print(json.dumps(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
