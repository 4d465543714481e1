"""A campaign on a real Dask cluster on loopback: a `dask scheduler` and two `dask worker` processes
(127.0.0.1 only, free ports, no dashboard) fly 8 of the shortest flights; each seed lands where it lands
in the local process pool (to 1 mm), and the campaign stopped after 3 flights flies the other 5 only when
started again."""

from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.experiments.runner import run_specs, short_specs

BIN = Path(sys.executable).parent
N = 8


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[str]:
    """tcp://127.0.0.1:PORT of a scheduler with two single-threaded workers, all on loopback."""
    from distributed import Client

    address = f"tcp://127.0.0.1:{free_port()}"
    config = tmp_path / "dask-config"
    config.mkdir()  # the worker set-up docs/campaigns.md asks for
    (config / "companion.yaml").write_text("distributed:\n  nanny:\n    pre-spawn-environ:\n"
                                           "      MALLOC_TRIM_THRESHOLD_: null\n")
    env = {**os.environ, "DASK_CONFIG": str(config)}
    log = (tmp_path / "dask.log").open("w")
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                               "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT, env=env)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--name", f"w{i}", "--local-directory", str(tmp_path / f"w{i}")],
                stdout=log, stderr=subprocess.STDOUT, env=env))
        t0 = time.monotonic()
        with Client(address, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
            assert set(c.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_").values()) == {None}
        print(f"cluster up in {time.monotonic() - t0:.1f} s", file=sys.stderr)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def touchdowns(rows: list[dict]) -> dict[int, tuple[float, float]]:
    return {r["seed"]: tuple(r["touchdown"]) for r in rows}


@pytest.mark.slow
def test_eight_flights_on_a_loopback_cluster_land_as_in_the_local_pool_and_resume(cluster: str, tmp_path: Path) -> None:
    t0 = time.monotonic()
    local = run_specs(short_specs(N, tmp_path / "local"), jobs=2, engine="pool", stream=io.StringIO())
    t_local = time.monotonic() - t0
    assert all(r.get("error") is None for r in local), [r.get("error") for r in local]

    journal = tmp_path / "cluster.jsonl"
    t0 = time.monotonic()
    first = run_specs(short_specs(N, tmp_path / "cluster"), scheduler=cluster, journal=journal, limit=3,
                      stream=io.StringIO())
    assert len(first) == 3 and len(journal.read_text().splitlines()) == 3
    stream = io.StringIO()
    rows = run_specs(short_specs(N, tmp_path / "cluster"), scheduler=cluster, journal=journal, stream=stream)
    t_cluster = time.monotonic() - t0
    assert "3 of 8 flights already in" in stream.getvalue() and "flying the other 5" in stream.getvalue()
    written = [json.loads(line) for line in journal.read_text().splitlines()]
    assert len(written) == N and len({r["key"] for r in written}) == N  # the first 3 were not flown again
    assert len({r["ran_on"] for r in written}) == 2  # both workers flew
    assert all(r.get("error") is None for r in rows)

    here, there = touchdowns(local), touchdowns(rows)
    assert sorted(here) == sorted(there) == list(range(1, N + 1))
    for seed in here:
        assert there[seed] == pytest.approx(here[seed], abs=1e-3), seed
    for a, b in zip(local, rows, strict=True):
        assert b["landing_error_m"] == pytest.approx(a["landing_error_m"], abs=1e-3)
        assert b["states"] == a["states"]
    print(f"8 flights: local pool {t_local:.0f} s, loopback cluster (3 + 5) {t_cluster:.0f} s", file=sys.stderr)
