"""Closed-loop landings on the built-in simulator, through the real app (lockstep, deterministic).

Each test flies a whole flight (teach, fly out, RTL, precision landing) and asserts the landing error
against the true takeoff point, the states visited, and for faults the safe outcome.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from mqtt_broker import MOSQUITTO, Broker

from companion.config import MqttConfig
from companion.io.mqtt import GroundLink
from companion.report.replay import replay
from companion.sim.scenario import Fault, Scenario
from companion.sim.trial import run_trial

pytestmark = pytest.mark.slow

NOMINAL = ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH", "HOLD_1M", "FINAL_DESCENT", "LANDED"]


def fly(tmp_path: Path, name: str, **kw: object) -> dict:
    sc = Scenario(**{"seed": 1, "fly_out_m": 20.0, **kw})  # type: ignore[arg-type]
    return run_trial(sc, out_dir=tmp_path / name, report=False)


def test_lands_on_takeoff_point_deterministic_mqtt_independent_and_replayable(tmp_path: Path) -> None:
    a = fly(tmp_path, "a")
    assert a["states"] == NOMINAL
    assert a["success"]
    assert a["landing_error_m"] < 0.15
    assert a["baseline_error_m"] > 1.0
    # the same flight again, this time with a ground link whose broker is killed mid-flight
    b_kw: dict = {}
    broker = None
    if MOSQUITTO is not None:
        broker = Broker(tmp_path / "broker").start()
        link = GroundLink(MqttConfig(enabled=True, port=broker.port, vehicle_id="sim", allow_anonymous=True))
        seen: list[str] = []

        def kill_in_descent(rec: dict) -> None:
            if rec["state"] == "DESCEND_MATCH" and not seen:
                seen.append("killed")
                broker.kill()

        b_kw = {"ground_link": link, "on_frame": kill_in_descent}
    try:
        b = run_trial(Scenario(seed=1, fly_out_m=20.0), out_dir=tmp_path / "b", report=False, **b_kw)
    finally:
        if broker is not None:
            broker.kill()
    assert abs(a["landing_error_m"] - b["landing_error_m"]) < 0.001  # deterministic, and MQTT never matters
    assert a["states"] == b["states"]
    # the recorded flight replays to exactly the live fixes
    r = replay(tmp_path / "a")
    assert r["frames"] > 20 and r["reproduced"] == r["frames"]


def test_gust_push_triggers_recovery_climb_and_still_lands(tmp_path: Path) -> None:
    # a hard push at 2 m carries the view off the keyframes: consensus is lost, the vehicle climbs
    r = fly(tmp_path, "gust", faults=[Fault("gust", state="DESCEND_MATCH", below_m=2.0, duration_s=1.0, value=10.0)])
    assert "RECOVERY_CLIMB" in r["states"], r["states"]
    assert r["states"][-1] == "LANDED"
    assert r["landing_error_m"] < 0.3


def test_pilot_mode_change_releases_control(tmp_path: Path) -> None:
    r = fly(tmp_path, "pilot", faults=[Fault("pilot_mode", state="DESCEND_MATCH", below_m=5.0, duration_s=0.1)])
    assert "FALLBACK" in r["states"] and "LANDED" not in r["states"]
    tr = next(t for t in r["transitions"] if t["to"] == "FALLBACK")
    assert tr["event"] == "PILOT_OVERRIDE"
    fault_t = float(r["faults"][0].split("@")[1])
    assert tr["t"] - fault_t <= 1.0 / 15 + 1e-3  # within one frame (fault time logged to the ms)
    # the pilot's mode stays: the app never switches it; the scripted pilot lands it himself later
    assert r["modes"][-2:] == ["LOITER", "LAND"] and r["handoffs"][-1]["to"] is None


def test_stale_camera_holds_then_falls_back_to_autopilot_land(tmp_path: Path) -> None:
    r = fly(tmp_path, "stale", faults=[Fault("camera_stall", state="DESCEND_MATCH", below_m=5.0, duration_s=30.0)])
    tr = next(t for t in r["transitions"] if t["to"] == "FALLBACK")
    assert tr["event"] == "STALE_SENSOR" and "camera" in tr["detail"]
    assert r["modes"][-1] == "LAND"
    assert r["landing_error_m"] is not None  # the autopilot landed it


def test_killed_and_restarted_app_resumes_and_lands(tmp_path: Path) -> None:
    r = fly(tmp_path, "kill", faults=[Fault("kill_app", state="DESCEND_MATCH", below_m=4.0, duration_s=4.0)])
    assert r["restarts"] == 1
    assert r["states"].count("RETURN") == 2 and r["states"][-1] == "LANDED", r["states"]
    assert r["landing_error_m"] < 0.2


def test_corrupt_store_after_restart_falls_back_to_autopilot_landing(tmp_path: Path) -> None:
    r = fly(tmp_path, "corrupt", faults=[Fault("corrupt_store", state="PASSIVE", duration_s=1.0)])
    assert r["restarts"] == 1
    assert any("teach store refused" in t for t in r["gcs"]), r["gcs"]
    assert "ASCEND_RECORD" not in r["states"][3:]  # never a teach from the air
    tr = [t for t in r["transitions"] if t["to"] == "FALLBACK"]
    assert tr and tr[0]["event"] == "NO_TEACH_AT_HOME", r["transitions"]
    assert r["modes"][-1] == "LAND"
    assert r["landing_error_m"] is not None


def test_a_deck_beside_the_takeoff_point_keeps_the_ladder_chained(tmp_path: Path) -> None:
    # the thesis' first failure case: the climb passes over a 0.6 m deck, the rangefinder jumps; the
    # step-aware height keeps every keyframe's true height, so the ladder chains and the landing works
    import re
    from dataclasses import replace

    from companion.experiments.failure_cases import case_setup

    sc, world = case_setup("height-step", 5000)
    wp = tmp_path / "world.toml"
    wp.write_text(world, encoding="utf-8")
    res = run_trial(replace(sc, world=str(wp)), out_dir=tmp_path / "deck", report=False, baseline=False)
    assert res["states"] == NOMINAL
    assert res["landing_error_m"] < 0.3
    m = next(re.search(r"(\d+)/(\d+) chained", t) for t in res["gcs"] if "chained" in t)
    assert m is not None and m.group(1) == m.group(2)
