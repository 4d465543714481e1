"""Flying an experiment's trials in parallel processes, and writing its tables, CSV and plots.

A trial is a `TrialSpec`: a seeded `Scenario`, configuration overrides, an optional world file and an
optional post-processing step that runs in the same worker right after the flight. `run_specs` flies a
list of them as a campaign (companion.experiments.campaign: Dask distributed or the local process pool,
each result journalled as it lands, resumable) with a progress bar on stderr; a trial that raises is
recorded with its error (and counted as not landed) instead of taking the whole batch down.
"""

from __future__ import annotations

import csv
import importlib
import json
import logging
import math
import statistics
import sys
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, Any

from companion.config import Config, ConfigError, config_from_dict
from companion.experiments.campaign import flight_key, json_safe, run_campaign, scenario_identity
from companion.experiments.campaign import json_line as json_line  # re-exported for the experiment modules
from companion.sim.scenario import Scenario

#: states in which the app flies the vehicle (the landing proper)
LANDING_STATES = frozenset({"RETURN", "DESCEND_MATCH", "RECOVERY_CLIMB", "HOLD_1M", "FINAL_DESCENT"})


@dataclass
class TrialSpec:
    """One flight of an experiment. `group` is the condition (environment, case...), `index` the trial."""

    experiment: str
    group: str
    index: int
    scenario: Scenario
    out_dir: str
    config: dict[str, dict[str, Any]] = field(default_factory=dict)  # section -> {key: value}
    world_toml: str = ""  # written to out_dir/world.toml and flown as the scenario's world
    baseline: bool = True  # also fly plain RTL in the same conditions
    record_live: bool = False  # keep every_nth live frames (for `companion replay`)
    post: str = ""  # "module:function(spec, result) -> dict", merged into the result
    keep: bool = False  # keep the keyframe store and saved frames (else removed after the trial: ~25 MB each)
    profile: str = ""  # world profile this flight needs whatever --profile says ("": the command's)
    tags: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.group}#{self.index}"


@dataclass
class Report:
    """What an experiment produced: a summary table, per-trial rows, plots and the words around them."""

    name: str
    title: str
    columns: list[str]
    rows: list[list[Any]]
    summary: dict[str, Any] = field(default_factory=dict)
    trial_columns: list[str] = field(default_factory=list)
    trial_rows: list[list[Any]] = field(default_factory=list)
    plots: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    thesis: str = ""  # markdown: the thesis' own table or figure description
    command: str = ""
    top: dict[str, Any] = field(default_factory=dict)  # figures the JSON object carries at its top level

    def to_json(self) -> dict[str, Any]:
        return {"experiment": self.name, "columns": self.columns, "rows": self.rows, "summary": self.summary,
                **self.top}


# ---------------------------------------------------------------------------------------------- config

def make_config(overrides: dict[str, dict[str, Any]], record_live: bool = False) -> Config:
    """The default configuration with `overrides` applied (validated like a configuration file)."""
    known = Config().model_dump()
    data: dict[str, dict[str, Any]] = {"record": {"live_frames": "every_nth" if record_live else "none"}}
    for section, values in overrides.items():
        if section not in known or not isinstance(known[section], dict):
            raise ConfigError(f"experiment overrides: unknown configuration section {section!r}")
        data.setdefault(section, {}).update(values)
    # only what is overridden is set: the simulator then configures what it owns (the camera's latency)
    return config_from_dict(data, "experiment overrides")


# ---------------------------------------------------------------------------------------------- one trial

def flight_summary(out_dir: Path) -> dict[str, Any]:
    """Landing-phase vision statistics and the key points of the flown path, from frames.jsonl."""
    path = out_dir / "frames.jsonl"
    attempts = nofix = first_miss = 0
    first = top = start = None
    max_h = 0.0
    if path.is_file():
        with path.open(encoding="utf-8") as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                truth, state = rec.get("truth"), rec.get("state")
                if truth is None:
                    continue
                if first is None:
                    first = truth
                if state == "ASCEND_RECORD":
                    top = truth
                if state in LANDING_STATES:
                    if start is None:
                        start = truth
                    max_h = max(max_h, float(truth[2]))
                    if "attempt" in rec:
                        attempts += 1
                        nofix += "nofix" in rec
                        kfs = rec["attempt"].get("kfs") or [None]
                        first_miss += "fix" not in rec or rec["fix"].get("kf") != kfs[0]
    return {"landing_attempts": attempts, "landing_nofix": nofix, "landing_first_kf_missed": first_miss,
            "landing_failed_pct": round(100.0 * nofix / attempts, 2) if attempts else None,
            "track": {"init": first, "top": top, "start": start, "landing_max_height_m": round(max_h, 2)}}


def _tidy(out: Path) -> None:
    """Remove the bulky parts of a flight record (keyframe store with its images, saved frames)."""
    for suffix in ("", "-wal", "-shm"):
        Path(str(out / "teach.sqlite") + suffix).unlink(missing_ok=True)
    live = out / "live"
    if live.is_dir():
        for f in live.glob("*.png"):
            f.unlink()
        live.rmdir()


def run_spec(spec: TrialSpec) -> dict[str, Any]:
    """Fly one trial (in a worker process) and return its result row."""
    from companion.sim.trial import run_trial

    logging.getLogger("companion").setLevel(logging.ERROR)  # the flight's warnings are in its record, not on stderr
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sc = spec.scenario
    if spec.world_toml:
        wp = out / "world.toml"
        wp.write_text(spec.world_toml, encoding="utf-8")
        sc = replace(sc, world=str(wp.resolve()))
    t0 = time.perf_counter()
    try:
        cfg = make_config(spec.config, spec.record_live)
        res = run_trial(sc, cfg, out, report=False, baseline=spec.baseline)
        res.update(flight_summary(out))
        if spec.post:
            mod, fn = spec.post.split(":")
            res.update(getattr(importlib.import_module(mod), fn)(spec, res))
        if not spec.keep:
            _tidy(out)
    except Exception as e:  # one broken trial is reported, the batch goes on
        print(f"\n{spec.experiment} {spec.label}: {type(e).__name__}: {e}", file=sys.stderr)
        res = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(), "landing_error_m": None,
               "baseline_error_m": None, "success": False, "states": [], "seed": sc.seed}
    res.update({"experiment": spec.experiment, "group": spec.group, "index": spec.index, "tags": dict(spec.tags),
                "out_dir": str(out), "trial_wall_s": round(time.perf_counter() - t0, 1)})
    return res


# ---------------------------------------------------------------------------------------------- many trials

def spec_key(spec: TrialSpec) -> str:
    """The flight's campaign key: experiment, case, seed and the hash of all that decides the flight (the
    scenario with its files by content, the effective configuration, the world file and the options);
    not where its records go."""
    try:
        config: Any = make_config(spec.config, spec.record_live)
    except ConfigError:
        config = spec.config
    return flight_key(spec.experiment, spec.label, spec.scenario.seed, scenario_identity(spec.scenario), config, spec.world_toml, spec.baseline,
                      spec.post, spec.profile, spec.tags)


def run_specs(specs: Sequence[TrialSpec], jobs: int = 2, fn: Callable[[TrialSpec], dict[str, Any]] = run_spec,
              label: str = "trials", stream: IO[str] | None = None, journal: Path | None = None,
              engine: str = "dask", scheduler: str | None = None, limit: int | None = None) -> list[dict[str, Any]]:
    """Fly every spec on `engine` (campaign.run_campaign: a Dask LocalCluster of `jobs` processes, the
    cluster at `scheduler`, or the local process pool; jobs <= 1: in this process); results in the order
    of `specs`. With `journal`, each result is appended to that file as one JSON line when it comes in,
    and the specs already there (by key) are not flown again: a campaign cut short resumes."""
    return run_campaign(specs, [spec_key(s) for s in specs], fn, results=journal, engine=engine, jobs=jobs,
                        scheduler=scheduler, limit=limit, label=label, stream=stream)


#: the shortest complete flight the simulator offers (ideal world, calm, 2.5 m climb, 1 m out and back,
#: landing from 2 m at 4 frames/s; about 20 s of simulated time): for campaign tests and benchmarks
SHORT_SCENARIO = Scenario(profile="ideal", fly_out_m=1.0, wind_m_s=0.0, gust_m_s=0.0, path="straight", climb_to_m=2.5,
                          rtl_alt_final_m=2.0, effects=False, offset_m=0.3, time_limit_s=90.0)
SHORT_CONFIG = {"camera": {"fps": 4.0}, "teach": {"top_m": 1.5, "fine_until_m": 1.0},
                "control": {"landing_start_height_m": 2.0, "hold_height_m": 0.6, "touchdown_wait_max_s": 0.5}}


def short_specs(n: int, out: Path, first_seed: int = 1, experiment: str = "short") -> list[TrialSpec]:
    """`n` of the shortest flights, seeds first_seed.., without the plain-RTL baseline."""
    return [TrialSpec(experiment, "short", i, replace(SHORT_SCENARIO, seed=first_seed + i), str(out / f"short_{i:03d}"),
                      config=SHORT_CONFIG, baseline=False) for i in range(n)]


# ---------------------------------------------------------------------------------------------- statistics

def finite(xs: Iterable[Any]) -> list[float]:
    return [float(x) for x in xs if isinstance(x, int | float) and math.isfinite(x)]


def mean(xs: Iterable[Any]) -> float:
    v = finite(xs)
    return statistics.fmean(v) if v else math.nan


def std(xs: Iterable[Any]) -> float:
    """Sample standard deviation (n - 1), as a table of trials reports it."""
    v = finite(xs)
    return statistics.stdev(v) if len(v) > 1 else (0.0 if v else math.nan)


def median(xs: Iterable[Any]) -> float:
    v = finite(xs)
    return statistics.median(v) if v else math.nan


def share(flags: Iterable[bool]) -> float:
    f = list(flags)
    return sum(f) / len(f) if f else math.nan


def errors(results: Iterable[dict[str, Any]], key: str = "landing_error_m") -> list[float]:
    return finite(r.get(key) for r in results)


def by_group(results: Iterable[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        out.setdefault(str(r.get("group")), []).append(r)
    return out


# ---------------------------------------------------------------------------------------------- output

def fmt(v: Any, digits: int | None = None) -> str:
    """A table cell: fixed `digits` decimals, or by magnitude (0.004, 2.89, 17.8, 193) when None."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "–"
        if digits is None:
            a = abs(v)
            digits = 3 if a < 1 else 2 if a < 10 else 1 if a < 100 else 0
        out = f"{v:.{digits}f}"
        return out.lstrip("-") if float(out) == 0 else out
    return str(v)


def markdown_table(columns: Sequence[str], rows: Sequence[Sequence[Any]], digits: int | None = None) -> str:
    head = "| " + " | ".join(columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(fmt(v, digits) for v in row) + " |" for row in rows]
    return "\n".join([head, sep, *body])


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for row in rows:
            w.writerow(["" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v for v in row])


def write_report(report: Report, out_dir: Path) -> Path:
    """table.md, summary.csv, trials.csv and results.json in out_dir; returns the markdown path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md = [f"# {report.title}", "", markdown_table(report.columns, report.rows), ""]
    md += [n + "\n" for n in report.notes]
    md += [f"![]({p.name})\n" for p in report.plots]
    if report.command:
        md.append(f"Regenerate: `{report.command}`\n")
    path = out_dir / "table.md"
    path.write_text("\n".join(md), encoding="utf-8")
    write_csv(out_dir / "summary.csv", report.columns, report.rows)
    if report.trial_columns:
        write_csv(out_dir / "trials.csv", report.trial_columns, report.trial_rows)
    (out_dir / "results.json").write_text(json.dumps(json_safe(report.to_json()), indent=2), encoding="utf-8")
    return path


def save_results(results: list[dict[str, Any]], path: Path) -> None:
    """Every trial's full result (for re-analysis without flying again)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_safe(results), indent=1), encoding="utf-8")
