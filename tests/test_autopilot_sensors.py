"""The sensors and autopilot a user has, flown through the whole app on the built-in simulator: a
rangefinder that tops out below the top keyframe, one that drops out during the climb, and a touchdown
the autopilot's land detector does not see."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import Config
from companion.sim.scenario import Fault, Scenario
from companion.sim.trial import run_trial


def fly(tmp_path: Path, **kw: object) -> dict:
    sc = Scenario(seed=2, fly_out_m=12.0, time_limit_s=300.0, **kw)  # type: ignore[arg-type]
    return run_trial(sc, Config(), tmp_path, report=False, baseline=False)


@pytest.mark.slow
def test_short_range_rangefinder_teach_ends_and_lands(tmp_path: Path) -> None:
    """A 4 m rangefinder (VL53L1X class) under a 7.5 m top keyframe and an 8 m landing start: above its
    reach the teach and the landing use the EKF-held height."""
    res = fly(tmp_path, range_max_m=4.0)
    assert res["states"][:3] == ["IDLE", "ASCEND_RECORD", "PASSIVE"], res["states"]
    assert res["success"] and res["landing_error_m"] <= 0.15, res


@pytest.mark.slow
def test_rangefinder_dropout_in_the_climb_teach_ends_and_lands(tmp_path: Path) -> None:
    res = fly(tmp_path, faults=[Fault("range_dropout", state="ASCEND_RECORD", duration_s=2.0)])
    assert "range_dropout" in " ".join(res["faults"])
    assert res["success"] and res["landing_error_m"] <= 0.15, res


@pytest.mark.slow
def test_touchdown_the_autopilot_does_not_see_is_handed_to_land(tmp_path: Path) -> None:
    """The land detector misses the touchdown: within 5 s of the contact the app hands over to LAND
    (which disarms once its detector fires) and ends; the error is reported at contact and at disarm."""
    res = fly(tmp_path, faults=[Fault("no_land_detect", state="FINAL_DESCENT", duration_s=1e6)])
    tr = [t for t in res["transitions"] if t["event"] == "GROUND_CONTACT"]
    assert tr, res["transitions"]
    ho = res["handoffs"][-1]
    assert ho["to"] == "LAND" and ho["t"] - tr[0]["t"] < 1.0
    assert tr[0]["t"] - res["touchdown_t"] < 5.0  # handed over within 5 s of the first contact
    assert not res["armed"] and res["final_mode"] == "LAND"
    assert res["landing_error_m"] <= 0.15 and res["landing_error_at_disarm_m"] <= 0.15, res
    assert res["guided_silence_max_s"] <= 3.0
