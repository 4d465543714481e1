"""Campaigns: many seeded flights on an engine, each result written the moment it lands, resumable.

The flights run on Dask distributed (`engine="dask"`): a LocalCluster of `jobs` single-threaded worker
processes on this machine, or the cluster whose scheduler is at `scheduler` (workers started with Dask's
own `dask scheduler` / `dask worker ADDRESS`, docs/campaigns.md). A well-kept engine does the
scheduling, retries a flight whose worker died and spreads over machines, instead of scheduling code of
our own; the local process pool (`engine="pool"`) stays for comparison (bench/campaign.py).

Each flight has a deterministic key (experiment, case, seed and a hash of its whole configuration) and
its result is appended as one JSON line, with its key, to the campaign's results file as soon as it
comes back (the file a notebook reads with `pandas.read_json(path, lines=True)`). A campaign started
again with the same file flies only the keys that are not in it; a line cut short by a kill is dropped
(and its flight flown again) without losing the others.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, TypeVar

from companion.errors import CampaignError as CampaignError  # raised here; defined with the others
from companion.experiments.dataset import sha256

T = TypeVar("T")

ENGINES = ("dask", "pool")
#: seconds to wait for a scheduler given by address to answer, and then for its first worker
CONNECT_TIMEOUT_S = 10.0
WORKER_TIMEOUT_S = 60.0


#: Dask configuration of the LocalCluster's workers. Dask's nanny sets MALLOC_TRIM_THRESHOLD_ in the
#: processes it spawns, which turns off glibc's adaptive mmap threshold: every large temporary array is
#: then mapped and unmapped afresh, and the simulator's image arithmetic (texture blending, rendering)
#: ran up to 4x slower; unset, a flight costs what it costs in the process pool. Workers started with
#: `dask worker` need the same setting (docs/campaigns.md).
WORKER_CONFIG: dict[str, Any] = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


# ---------------------------------------------------------------------------------------------- keys

def _canonical(obj: Any) -> Any:
    if isinstance(obj, float):
        return repr(obj) if not math.isfinite(obj) else obj
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, list | tuple):
        return [_canonical(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "__dataclass_fields__"):
        return _canonical({k: getattr(obj, k) for k in obj.__dataclass_fields__})
    if hasattr(obj, "model_dump"):
        return _canonical(obj.model_dump())
    return obj if obj is None or isinstance(obj, bool | int | str) else repr(obj)


def config_hash(*parts: Any) -> str:
    """A short hash of everything that decides a flight (scenario, configuration, options)."""
    text = json.dumps(_canonical(list(parts)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _file_digest(path: str | None) -> str | None:
    if not path or not Path(path).is_file():
        return path
    st = Path(path).stat()
    return _digest_of(str(Path(path).resolve()), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _digest_of(path: str, size: int, mtime_ns: int) -> str:
    """sha256 of a file, once per version of it (size and mtime in the key): every flight of a campaign on
    the same photograph names it, and reading it for each key would read it once per flight."""
    del size, mtime_ns  # part of the cache key only
    return sha256(Path(path))


def scenario_identity(sc: Any) -> dict[str, Any]:
    """A scenario's fields for its key, with the files it names (world, ground, surface) by content: the
    same photograph is the same flight wherever it lies (the cache, ../shared/data, --data)."""
    return {**{k: getattr(sc, k) for k in sc.__dataclass_fields__},
            **{k: _file_digest(getattr(sc, k, None)) for k in ("world", "ground", "surface")}}


def flight_key(experiment: str, case: str, seed: int, *config: Any) -> str:
    """The deterministic key of one flight: experiment/case/seed/config-hash."""
    return f"{experiment}/{case}/{seed}/{config_hash(*config)}"


# ---------------------------------------------------------------------------------------------- results file

def json_safe(v: Any) -> Any:
    """`v` with non-finite floats as None and paths as strings (JSON has neither)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


def json_line(obj: Any) -> str:
    """One JSON line; non-finite numbers become null."""
    return json.dumps(json_safe(obj))


def load_results(path: Path, stream: IO[str] | None = None) -> dict[str, dict[str, Any]]:
    """The rows of a results file by key. Lines that do not parse (a line cut short when the campaign was
    killed) are set aside in PATH.corrupt and the file is rewritten with the good rows only, so that it
    stays readable as JSON lines and those flights are flown again."""
    if not path.is_file():
        return {}
    rows: dict[str, dict[str, Any]] = {}
    bad: list[str] = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            bad.append(line)
            continue
        if isinstance(row, dict) and isinstance(row.get("key"), str):
            rows[row["key"]] = row
        else:
            bad.append(line)
    if bad:
        with path.with_name(path.name + ".corrupt").open("a", encoding="utf-8") as fh:
            fh.writelines(b + "\n" for b in bad)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json_line(r) + "\n" for r in rows.values()), encoding="utf-8")
        tmp.replace(path)
        (stream or sys.stderr).write(f"{path}: {len(bad)} unreadable line(s) set aside in {path.name}.corrupt; "
                                     "their flights are flown again\n")
    return rows


def append_result(path: Path, row: dict[str, Any]) -> None:
    """Append one row and make it durable before the next flight is counted."""
    with path.open("a", encoding="utf-8") as fh:
        fh.write(json_line(row) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


# ---------------------------------------------------------------------------------------------- engines

def _where(fn: Callable[[T], dict[str, Any]], item: T) -> dict[str, Any]:
    """Run one flight and say where it ran (host and process), for the record."""
    res = fn(item)
    return {**res, "ran_on": f"{socket.gethostname()}:{os.getpid()}"}


@contextmanager
def dask_client(jobs: int, scheduler: str | None = None) -> Iterator[Any]:
    """A Dask client: of the scheduler at `scheduler`, else of a LocalCluster of `jobs` worker processes
    (one thread each, loopback only, no dashboard)."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as e:
            raise CampaignError(f"no Dask scheduler answers at {scheduler} within {CONNECT_TIMEOUT_S:.0f} s ({e}); "
                                f"start one with `dask scheduler` and workers with `dask worker {scheduler}` "
                                "(docs/campaigns.md)") from None
        try:
            client.wait_for_workers(1, timeout=WORKER_TIMEOUT_S)
        except (TimeoutError, OSError):
            client.close()
            raise CampaignError(f"the Dask scheduler at {scheduler} has no worker after {WORKER_TIMEOUT_S:.0f} s: "
                                f"start some with `dask worker {scheduler}`") from None
        with client:
            yield client
        return
    with dask.config.set(WORKER_CONFIG), \
            LocalCluster(n_workers=max(1, jobs), threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def _fly_dask(todo: Sequence[tuple[str, T]], fn: Callable[[T], dict[str, Any]], jobs: int,
              scheduler: str | None) -> Iterator[tuple[str, dict[str, Any] | BaseException]]:
    from distributed import as_completed as dask_completed

    with dask_client(jobs, scheduler) as client:
        futs = {client.submit(_where, fn, item, pure=False): key for key, item in todo}
        try:
            for f in dask_completed(futs):
                try:
                    yield futs[f], f.result()
                except Exception as e:  # a flight whose function raised, or whose workers kept dying
                    yield futs[f], e
        finally:
            client.cancel(list(futs))


def _fly_pool(todo: Sequence[tuple[str, T]], fn: Callable[[T], dict[str, Any]],
              jobs: int) -> Iterator[tuple[str, dict[str, Any] | BaseException]]:
    ex = ProcessPoolExecutor(max_workers=max(1, jobs))
    try:
        futs: dict[Future[dict[str, Any]], str] = {ex.submit(_where, fn, item): key for key, item in todo}
        for f in as_completed(futs):
            try:
                yield futs[f], f.result()
            except Exception as e:
                yield futs[f], e
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _fly_inline(todo: Sequence[tuple[str, T]],
                fn: Callable[[T], dict[str, Any]]) -> Iterator[tuple[str, dict[str, Any] | BaseException]]:
    for key, item in todo:
        try:
            yield key, _where(fn, item)
        except Exception as e:
            yield key, e


# ---------------------------------------------------------------------------------------------- a campaign

def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{int(s // 60)}m{int(s % 60):02d}s"


def progress(stream: IO[str], label: str, n: int, total: int, t0: float, last: dict[str, Any], flown: int) -> None:
    """The one-line progress bar: flights done of the campaign, the last result, elapsed and ETA."""
    el = time.monotonic() - t0
    eta = el / flown * (total - n) if flown else 0.0
    err = last.get("landing_error_m")
    what = "error" if "error" in last else ("no landing" if err is None else f"{err:.3f} m")
    bar = "#" * (24 * n // max(total, 1))
    which = f"{last.get('experiment', '')} {last['group']}#{last.get('index', '')}" if "group" in last else \
        f"seed {last.get('seed', '')}"
    stream.write(f"\r{label} [{bar:<24}] {n}/{total} last {which}: {what}; {_fmt_s(el)} elapsed, "
                 f"ETA {_fmt_s(eta)}  ")
    stream.flush()


def run_campaign(items: Sequence[T], keys: Sequence[str], fn: Callable[[T], dict[str, Any]], *,
                 results: Path | None = None, engine: str = "dask", jobs: int = 2, scheduler: str | None = None,
                 limit: int | None = None, label: str = "trials", stream: IO[str] | None = None) -> list[dict[str, Any]]:
    """Fly `fn(item)` for every item whose key is not yet in `results`, appending each row (with its
    "key") to `results` as it comes back; returns the rows of every item present, in the order of
    `items`. jobs <= 1 without a scheduler flies in this process. `limit` stops after that many new
    flights (a campaign cut short on purpose). CampaignError lists flights that raised instead of
    returning a row (they are not written, so a restart tries them again)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r} (one of {', '.join(ENGINES)})")
    if len(set(keys)) != len(keys):
        raise ValueError("campaign: two flights share a key")
    stream = stream or sys.stderr
    done: dict[str, dict[str, Any]] = {}
    if results is not None:
        results.parent.mkdir(parents=True, exist_ok=True)
        wanted = set(keys)
        done = {k: r for k, r in load_results(results, stream).items() if k in wanted}
    todo = [(k, it) for k, it in zip(keys, items, strict=True) if k not in done]
    if done:
        stream.write(f"{label}: {len(done)} of {len(items)} flights already in {results}; flying the other "
                     f"{len(todo)}\n")
    if limit is not None:
        todo = todo[:max(0, limit)]
    t0 = time.monotonic()
    failed: list[str] = []
    if todo:
        if scheduler or (engine == "dask" and jobs > 1):
            flights = _fly_dask(todo, fn, jobs, scheduler)
        elif engine == "pool" and jobs > 1:
            flights = _fly_pool(todo, fn, jobs)
        else:
            flights = _fly_inline(todo, fn)
        for n, (key, res) in enumerate(flights, 1):
            if isinstance(res, BaseException):
                failed.append(f"{key}: {type(res).__name__}: {res}")
                stream.write(f"\n{label} {key}: {type(res).__name__}: {res}\n")
                continue
            row = {**res, "key": key}
            done[key] = row
            if results is not None:
                append_result(results, row)
            progress(stream, label, len(done), len(items), t0, row, n)
        stream.write("\n")
    if failed:
        raise CampaignError(f"{len(failed)} flight(s) did not come back (run the campaign again to retry them): "
                            + "; ".join(failed[:5]))
    return [done[k] for k in keys if k in done]


def add_campaign_arguments(p: Any) -> None:
    """The engine options that `companion sim --trials` and `companion experiment` share."""
    p.add_argument("--engine", choices=ENGINES, default="dask",
                   help="dask: Dask distributed (a LocalCluster of --jobs processes, or --scheduler's cluster); "
                        "pool: the local process pool")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="fly on the Dask cluster of this scheduler (e.g. tcp://10.0.0.5:8786; docs/campaigns.md)")
    p.add_argument("--fresh", action="store_true",
                   help="fly every flight again (default: flights already in the results file are kept)")
    p.add_argument("--limit", type=int, metavar="N", help="stop after N new flights (the rest on a later run)")
