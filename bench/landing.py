"""Landing benchmark: seeded simulated flights through the real app, each flown twice on the same seed
(this project's configuration and a comparison configuration, by default the thesis replica), in the
thesis' Table 4.2 environments (ground photographs of ../shared/data) plus the shipped paver, gravel and
asphalt worlds, winds up to 8 m/s gusting 15 in turn, every takeoff path in turn, GPS/EKF errors of
1–3 m. Prints each flight, then per configuration the mean, median, p95 and max landing error, the
success rate (within 0.5 m, LANDED, no FALLBACK), the accepted wrong fixes (an accepted fix more than
0.5 m from the truth at its exposure) and the plain-RTL baseline of the same runs; with --json the last
line is one JSON object (mean_error_m, p95_error_m, success_rate, wrong_fixes_accepted,
thesis_mean_error_m, ...).

    python bench/landing.py [--trials 10] [--jobs 2] [--profile field|ideal] [--compare thesis|FILE|none] [--json]

--trials is per environment (7 environments). The field profile is not exactly repeatable (the compute
time it charges is measured), so figures of a few flights move between runs.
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

from companion.config import Config, ConfigError, load_config
from companion.experiments.data import ENVIRONMENTS, DataMissing, data_dir, texture
from companion.sim.harness import Scenario
from companion.sim.trial import run_trial

WINDS = [(0.0, 0.0), (3.0, 5.0), (5.0, 8.0), (7.0, 12.0), (8.0, 15.0)]
PATHS = ["straight", "diagonal", "curved"]
#: shipped worlds flown beside the Table 4.2 photographs (companion/assets/worlds)
WORLDS = ("pavers", "gravel", "asphalt")


def environments(data: Path | None) -> list[tuple[str, dict[str, Any]]]:
    """(name, Scenario keywords) of every environment; the photographs need the data folder."""
    out: list[tuple[str, dict[str, Any]]] = []
    try:
        d = data_dir(data)
        out += [(e.key, {"surface": str(texture(d, e.texture)), "surface_gsd": e.gsd_m_per_px}) for e in ENVIRONMENTS]
    except DataMissing as e:
        print(f"bench/landing.py: {e}; flying the shipped worlds only", file=sys.stderr)
    return out + [(w, {"world": w}) for w in WORLDS]


def scenarios(trials: int, seed0: int, profile: str, data: Path | None) -> list[tuple[str, Scenario]]:
    out = []
    for k, (name, kw) in enumerate(environments(data)):
        for i in range(trials):
            seed = seed0 + 100 * k + i
            rng = np.random.default_rng(seed)
            wind, gust = WINDS[i % len(WINDS)]
            out.append((name, Scenario(seed=seed, path=PATHS[i % 3], offset_m=float(rng.uniform(1.0, 3.0)),
                                       wind_m_s=wind, gust_m_s=gust, profile=profile, **kw)))
    return out


def _one(sc: Scenario, cfg: Config, out: str) -> dict[str, Any]:
    return run_trial(sc, cfg, out_dir=Path(out), report=False)


def summary(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, median, p95, max, success rate, wrong fixes and the baseline of one configuration's flights."""
    errs = [r["landing_error_m"] for r in results if r["landing_error_m"] is not None]
    base = [r["baseline_error_m"] for r in results if r.get("baseline_error_m") is not None]

    def fig(f: Any, xs: list[float]) -> float | None:
        return round(float(f(xs)), 4) if xs else None

    return {"trials": len(results), "landed": len(errs), "mean_error_m": fig(np.mean, errs),
            "median_error_m": fig(np.median, errs), "p95_error_m": fig(lambda x: np.percentile(x, 95), errs),
            "max_error_m": fig(np.max, errs), "std_error_m": fig(np.std, errs),
            "success_rate": round(sum(bool(r["success"]) for r in results) / max(1, len(results)), 4),
            "fallbacks": sum("FALLBACK" in r["states"] for r in results),
            "wrong_fixes_accepted": sum(int(r.get("wrong_fixes_accepted", 0)) for r in results),
            "fixes_accepted": sum(int(r.get("fixes_accepted", 0)) for r in results),
            "baseline_mean_error_m": fig(np.mean, base)}


def _comparison(name: str) -> Config | None:
    if name == "none":
        return None
    try:
        return load_config(name)
    except ConfigError as e:
        raise SystemExit(f"--compare {name}: {e}") from None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10, help="flights per environment and configuration")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--out", default="runs/bench_landing")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--profile", choices=("field", "ideal"), default="field", help="world profile (docs/world.md)")
    ap.add_argument("--config", default=None, help="this project's configuration (default: the built-in defaults)")
    ap.add_argument("--compare", default="thesis", help="configuration flown beside it on the same seeds "
                    "(a file or a shipped name; 'none' flies only --config)")
    ap.add_argument("--data", default=None, help="ground photographs (default ../shared/data)")
    a = ap.parse_args()
    try:
        ours = load_config(a.config)
    except ConfigError as e:
        raise SystemExit(f"--config: {e}") from None
    configs = {"default": ours}
    other = _comparison(a.compare)
    if other is not None:
        configs["compare"] = other
    plan = scenarios(a.trials, a.seed, a.profile, Path(a.data) if a.data else None)
    t0 = time.perf_counter()
    results: dict[str, list[dict[str, Any]]] = {k: [] for k in configs}
    with ProcessPoolExecutor(max_workers=a.jobs) as ex:
        futs = {ex.submit(_one, sc, cfg, f"{a.out}/{key}/{env}_{sc.seed}"): (key, env)
                for env, sc in plan for key, cfg in configs.items()}
        for n, f in enumerate(as_completed(futs), 1):
            key, env = futs[f]
            results[key].append(f.result() | {"environment": env})
            print(f"\r{n}/{len(futs)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    for key, rs in results.items():
        rs.sort(key=lambda r: r["seed"])
        print(f"\n{key} ({a.config or 'built-in defaults'})" if key == "default" else f"\n{key} ({a.compare})")
        print(f"{'seed':>5} {'environment':<10} {'path':>8} {'wind':>6} {'error m':>8} {'RTL m':>7} {'wrong':>5} ok")
        for r in rs:
            e = r["landing_error_m"]
            print(f"{r['seed']:>5} {r['environment']:<10} {r['path']:>8} {r['wind_m_s']:>2.0f}/{r['gust_m_s']:<3.0f}"
                  f" {e if e is not None else 'n/a':>8} {r['baseline_error_m']:>7} {r.get('wrong_fixes_accepted', 0):>5}"
                  f" {'y' if r['success'] else 'n'}" + ("" if r["success"] else f"  {'>'.join(s[:4] for s in r['states'])}"))
    s = summary(results["default"])
    per_env = {env: summary([r for r in results["default"] if r["environment"] == env])
               for env in dict.fromkeys(r["environment"] for r in results["default"])}
    print(f"\n{'configuration':<14} {'mean m':>7} {'median':>7} {'p95':>7} {'max':>7} {'success':>8} {'wrong fixes':>11}"
          f" {'RTL mean':>8}")
    for key, rs in results.items():
        q = summary(rs)
        print(f"{key:<14} {q['mean_error_m']!s:>7} {q['median_error_m']!s:>7} {q['p95_error_m']!s:>7} "
              f"{q['max_error_m']!s:>7} {100 * q['success_rate']:>7.0f}% {q['wrong_fixes_accepted']:>11} "
              f"{q['baseline_mean_error_m']!s:>8}")
    if "compare" in results:
        c = summary(results["compare"])
        s["thesis_mean_error_m"] = c["mean_error_m"]
        s["compare_success_rate"] = c["success_rate"]
        if c["mean_error_m"] and s["mean_error_m"]:
            s["ratio_to_compare"] = round(s["mean_error_m"] / c["mean_error_m"], 3)
            print(f"default / compare mean error: {s['ratio_to_compare']}")
    s["environments"] = per_env
    s["profile"] = a.profile
    s["wall_s"] = round(time.perf_counter() - t0, 1)
    Path(a.out).mkdir(parents=True, exist_ok=True)
    (Path(a.out) / "summary.json").write_text(json.dumps({"summary": s, "trials": results}, indent=2, default=str))
    if a.json:
        print(json.dumps(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
