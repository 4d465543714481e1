"""Campaigns (companion.experiments.campaign): deterministic flight keys, the results file written as
flights land and resumed after a stop or a kill (a cut-short last line included), and the clear error
of a scheduler that does not answer. Flights are stood in for by fast fake functions; the real flights
on a real Dask cluster are in test_campaign_cluster.py."""

from __future__ import annotations

import io
import json
import socket
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main
from companion.experiments import campaign
from companion.experiments.campaign import CampaignError, load_results, run_campaign
from companion.experiments.runner import TrialSpec, run_specs, spec_key
from companion.sim.scenario import Scenario


def specs(tmp_path: Path, n: int = 8) -> list[TrialSpec]:
    return [TrialSpec("t", "g", i, Scenario(seed=100 + i), str(tmp_path / f"f{i}")) for i in range(n)]


class Recorder:
    """A fake flight that remembers which seeds it flew (in this process: jobs=1)."""

    def __init__(self) -> None:
        self.flown: list[int] = []

    def __call__(self, spec: TrialSpec) -> dict[str, Any]:
        self.flown.append(spec.scenario.seed)
        return {"landing_error_m": 0.001 * spec.scenario.seed, "seed": spec.scenario.seed,
                "experiment": spec.experiment, "group": spec.group, "index": spec.index}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_flight_keys_are_deterministic_and_name_what_decides_the_flight(tmp_path: Path) -> None:
    a, b = specs(tmp_path, 2)
    assert spec_key(a) == spec_key(TrialSpec("t", "g", 0, Scenario(seed=100), str(tmp_path / "elsewhere")))
    assert spec_key(a).startswith("t/g#0/100/") and spec_key(a) != spec_key(b)
    assert spec_key(a) != spec_key(TrialSpec("t", "g", 0, Scenario(seed=100), "x", config={"safety": {"gate_sigma": 9.0}}))
    # the same photograph in two folders is the same flight
    for d in ("one", "two"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "ground.png").write_bytes(b"same pixels")
    k1, k2 = (spec_key(TrialSpec("t", "g", 0, Scenario(seed=1, surface=str(tmp_path / d / "ground.png")), "x"))
              for d in ("one", "two"))
    assert k1 == k2


def test_a_campaign_stopped_after_3_flights_flies_only_the_other_5_when_started_again(tmp_path: Path) -> None:
    journal = tmp_path / "campaign.jsonl"
    fly = Recorder()
    first = run_specs(specs(tmp_path), jobs=1, fn=fly, journal=journal, limit=3, stream=io.StringIO())
    assert len(first) == 3 and len(journal.read_text().splitlines()) == 3
    stream = io.StringIO()
    again = run_specs(specs(tmp_path), jobs=1, fn=fly, journal=journal, stream=stream)
    assert fly.flown == list(range(100, 108))  # each seed flown once over the two runs
    assert "3 of 8 flights already in" in stream.getvalue() and "flying the other 5" in stream.getvalue()
    assert [r["seed"] for r in again] == list(range(100, 108))
    rows = [json.loads(line) for line in journal.read_text().splitlines()]
    assert len(rows) == 8 and len({r["key"] for r in rows}) == 8 and all("ran_on" in r for r in rows)
    # once complete, nothing is flown again
    run_specs(specs(tmp_path), jobs=1, fn=fly, journal=journal, stream=io.StringIO())
    assert len(fly.flown) == 8


def test_a_line_cut_short_by_a_kill_is_flown_again_and_the_other_rows_are_kept(tmp_path: Path) -> None:
    journal = tmp_path / "campaign.jsonl"
    run_specs(specs(tmp_path, 4), jobs=1, fn=Recorder(), journal=journal, stream=io.StringIO())
    text = journal.read_text()
    journal.write_text(text[:-25])  # the last row half written when the process died
    stream = io.StringIO()
    assert len(load_results(journal, stream)) == 3
    assert "1 unreadable line(s)" in stream.getvalue()
    assert all(json.loads(line) for line in journal.read_text().splitlines())  # readable as JSON lines again
    assert (tmp_path / "campaign.jsonl.corrupt").read_text().count("\n") == 1
    fly = Recorder()
    rows = run_specs(specs(tmp_path, 4), jobs=1, fn=fly, journal=journal, stream=io.StringIO())
    assert fly.flown == [103] and [r["seed"] for r in rows] == [100, 101, 102, 103]
    assert len(journal.read_text().splitlines()) == 4


def test_a_flight_that_raises_is_not_written_and_is_retried_on_the_next_run(tmp_path: Path) -> None:
    journal = tmp_path / "campaign.jsonl"

    def broken(spec: TrialSpec) -> dict[str, Any]:
        if spec.index == 1:
            raise RuntimeError("worker lost")
        return Recorder()(spec)

    with pytest.raises(CampaignError, match=r"1 flight.*did not come back.*worker lost"):
        run_specs(specs(tmp_path, 3), jobs=1, fn=broken, journal=journal, stream=io.StringIO())
    assert len(journal.read_text().splitlines()) == 2
    fly = Recorder()
    run_specs(specs(tmp_path, 3), jobs=1, fn=fly, journal=journal, stream=io.StringIO())
    assert fly.flown == [101]


def test_a_scheduler_that_does_not_answer_is_a_clear_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(campaign, "CONNECT_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{free_port()}"
    with pytest.raises(CampaignError, match=rf"no Dask scheduler answers at {address}.*dask scheduler"):
        run_campaign([1], ["k"], str, scheduler=address, stream=io.StringIO())
    code = main(["sim", "--trials", "2", "--scheduler", address, "--out", str(tmp_path / "sim")])
    assert code == 1 and f"no Dask scheduler answers at {address}" in capsys.readouterr().err


def test_unknown_engine_and_shared_keys_are_refused() -> None:
    with pytest.raises(ValueError, match="engine"):
        run_campaign([1], ["k"], str, engine="threads")
    with pytest.raises(ValueError, match="share a key"):
        run_campaign([1, 2], ["k", "k"], str, jobs=1)


def fake_sim_flight(job: Any) -> dict[str, Any]:
    sc = job.scenario
    return {"seed": sc.seed, "path": sc.path, "wind_m_s": sc.wind_m_s, "gust_m_s": sc.gust_m_s,
            "landing_error_m": 0.01 * sc.seed, "baseline_error_m": 2.0, "success": True,
            "states": ["IDLE", "LANDED"]}


def test_companion_sim_trials_is_a_resumable_campaign(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    import companion.cli.sim as cli_sim

    monkeypatch.setattr(cli_sim, "fly_sim", fake_sim_flight)
    argv = ["sim", "--trials", "3", "--jobs", "1", "--seed", "5", "--out", str(tmp_path)]
    assert main([*argv, "--limit", "2"]) == 1
    assert "1 of 3 trials still to fly" in capsys.readouterr().err
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert "2 of 3 flights already in" in err and "flying the other 1" in err
    assert [line.split()[0] for line in out.splitlines()[1:4]] == ["5", "6", "7"]
    rows = [json.loads(line) for line in (tmp_path / "sim.journal.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == [5, 6, 7] and all(r["key"].startswith("sim/trial/") for r in rows)
    assert json.loads((tmp_path / "summary.json").read_text())["summary"]["trials"] == 3
    assert main([*argv, "--fresh"]) == 0 and "already in" not in capsys.readouterr().err
