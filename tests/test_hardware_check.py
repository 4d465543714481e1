"""The thesis replica (the shipped `thesis` configuration) and `companion experiment hardware-check`: the
configuration loads by name and switches this project's additions off, the switches act, the replica
flies a landing, and the experiment's plan, analysis, document section and --json object hold together."""

from __future__ import annotations

import io
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_experiments import fake_data

from companion.cli import main
from companion.config import CONFIG_DIR, Config, ConfigError, load_config, shipped_configs
from companion.experiments import EXTRA, hardware_check
from companion.experiments.data import ENVIRONMENTS
from companion.experiments.results_doc import SECTION_BEGIN, SECTION_END, write_results_doc
from companion.experiments.runner import TrialSpec, run_spec, run_specs
from companion.landing.estimator import BiasEstimator
from companion.sim.harness import Scenario
from companion.teach.policy import KeyframePolicy
from companion.vision.ground import ground_points_small_angle

ENV_KEYS = ("patio", "grass1", "turf", "grass2")


def test_the_thesis_configuration_ships_with_the_package_and_loads_by_name() -> None:
    assert (CONFIG_DIR / "thesis.toml").is_file() and "thesis" in shipped_configs()
    cfg = load_config("thesis")
    default = Config()
    # the thesis' own values
    assert (cfg.vision.ransac_sample_size, cfg.vision.consensus_floor, cfg.camera.fps) == (3, 0.3, 15.0)
    assert (cfg.teach.fine_step_m, cfg.teach.coarse_step_m, cfg.teach.top_m) == (0.1, 0.25, 7.5)
    assert (cfg.control.landing_start_height_m, cfg.control.hold_height_m) == (8.0, 1.0)
    # this project's additions, off
    assert cfg.vision.projection == "small_angle" and not cfg.vision.ambiguity_checks
    assert cfg.vision.keyframe_choice == "below" and cfg.vision.gate_radius_m_per_m == 0.0
    assert cfg.safety.fix_filter == "latest" and cfg.safety.ekf_jump_m == 0.0 and not cfg.safety.recovery_hold_fresh
    assert cfg.control.final_descent_hold == "none" and cfg.control.target == "keyframe"
    assert cfg.control.touchdown_gate_height_m == 0.0 and not cfg.control.visual_below_hold
    assert cfg.control.disturbance_gain == 0.0 and not cfg.camera.time_align and cfg.teach.fov_shift_fraction == 0.0
    # ... and on in the default configuration
    assert default.vision.projection == "exact" and default.safety.fix_filter == "kalman"
    assert default.control.final_descent_hold == "estimate" and default.camera.time_align
    with pytest.raises(ConfigError, match=r"shipped: .*thesis"):
        load_config("no-such-configuration")
    assert EXTRA["hardware-check"] == "companion.experiments.hardware_check"


def test_a_final_descent_without_horizontal_hold_needs_no_touchdown_gate() -> None:
    with pytest.raises(ConfigError, match="touchdown_gate_height_m"):
        load_config_dict({"control": {"final_descent_hold": "none"}})
    assert load_config_dict({"control": {"final_descent_hold": "none", "touchdown_gate_height_m": 0.0}})


def load_config_dict(data: dict[str, Any]) -> Config:
    from companion.config import config_from_dict

    return config_from_dict(data)


def test_latest_fix_filter_follows_every_fix_ungated() -> None:
    kalman, latest = BiasEstimator(), BiasEstimator(filtered=False)
    for be in (kalman, latest):
        be.update(0.0, np.zeros(2), np.zeros(2), 1e-4, 0.9)
        be.update(0.1, np.zeros(2), np.array([2.0, 0.0]), 1e-4, 0.9)  # a 2 m jump
    assert np.allclose(kalman.position(np.zeros(2)), [0.0, 0.0])  # gated out
    assert np.allclose(latest.position(np.zeros(2)), [2.0, 0.0])  # taken as it is


def test_no_view_shift_keyframes_when_the_fraction_is_zero() -> None:
    base = load_config("thesis").teach
    for frac, extra in ((0.2, True), (0.0, False)):
        pol = KeyframePolicy(base.model_copy(update={"fov_shift_fraction": frac}))
        assert pol.consider(0.25, 0.0, 0.0, 0.0, 0.0, 0.0).take  # the anchor
        assert pol.consider(0.3, 0.0, 0.0, 0.0, 1.0, 0.0).take is extra  # slid 1 m sideways below the next level


def test_small_angle_projection_is_the_thesis_form_in_the_localizer() -> None:
    from companion.vision.camera import load_camera
    from companion.vision.localizer import Localizer

    cfg = load_config("thesis").vision
    small, exact = (Localizer(load_camera("fisheye"), cfg.model_copy(update={"projection": p}))
                    for p in ("small_angle", "exact"))
    px = np.array([[100.0, 400.0], [240.0, 240.0]], np.float32)
    _, g_small, _ = small._ground(px, 0.05, -0.03, 2.0)
    _, g_exact, _ = exact._ground(px, 0.05, -0.03, 2.0)
    ref = ground_points_small_angle(px.astype(float) - small._principal, small.focal_px, 0.05, -0.03, 2.0)
    assert np.allclose(g_small, ref)
    assert np.linalg.norm(g_small[0] - g_exact[0]) > 0.05  # off the axis and tilted the two differ


@pytest.mark.slow
def test_the_replica_flies_a_landing_in_the_ideal_world(tmp_path: Path) -> None:
    from companion.sim.trial import run_trial

    res = run_trial(Scenario(seed=3, wind_m_s=0.0, gust_m_s=0.0, fly_out_m=15.0, path="straight"),
                    load_config("thesis"), tmp_path, report=False, baseline=False)
    assert res["states"][-1] in ("LANDED", "IDLE") and "FALLBACK" not in res["states"]
    assert "HOLD_1M" in res["states"] and "FINAL_DESCENT" in res["states"]
    assert res["landing_error_m"] is not None and res["landing_error_m"] < 0.5


def fake_flight(spec: TrialSpec) -> dict[str, Any]:
    """A flight's result derived from its spec: the replica lands 40 cm off, the default 5 cm."""
    err = (0.40 if spec.tags.get("arm") == "replica" else 0.05) + 0.01 * spec.index
    return {"landing_error_m": err, "success": True, "states": ["IDLE", "LANDED"], "seed": spec.scenario.seed,
            "experiment": spec.experiment, "group": spec.group, "index": spec.index, "tags": spec.tags,
            "profile": spec.profile}


def test_plan_flies_both_arms_on_the_same_seeds_and_table_4_1_in_the_ideal_world(tmp_path: Path) -> None:
    specs = hardware_check.plan(2, tmp_path / "out", fake_data(tmp_path))
    field = [s for s in specs if s.group != hardware_check.IDEAL_GROUP]
    ideal = [s for s in specs if s.group == hardware_check.IDEAL_GROUP]
    assert len(field) == 2 * 2 * len(ENVIRONMENTS) and len(ideal) == 2
    assert {s.profile for s in field} == {s.scenario.profile for s in field} == {"field"}
    assert {s.profile for s in ideal} == {s.scenario.profile for s in ideal} == {"ideal"}
    for key in ENV_KEYS:
        rep = sorted(s.scenario.seed for s in field if s.group == f"{key}/replica")
        dflt = sorted(s.scenario.seed for s in field if s.group == f"{key}/default")
        assert rep == dflt and len(rep) == 2
    rep_spec = next(s for s in field if s.tags["arm"] == "replica")
    assert rep_spec.config["vision"]["projection"] == "small_angle" and not rep_spec.baseline
    assert next(s for s in field if s.tags["arm"] == "default").config == {}
    assert ideal[0].config["teach"]["top_m"] == 8.0 and ideal[0].scenario.wind_m_s == 0.0


def test_cli_json_has_per_environment_means_and_results_md_gets_its_section(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    import companion.cli.experiment as cli_experiment

    monkeypatch.setattr(cli_experiment, "run_specs", lambda specs, **kw: run_specs(specs, fn=fake_flight, **kw))
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "results.md").write_text("# Results\n\n## Other\n\ntext\n", encoding="utf-8")
    out = tmp_path / "out"
    argv = ["experiment", "hardware-check", "--trials", "1", "--out", str(out), "--data", str(fake_data(tmp_path)),
            "--docs", str(docs), "--json", "--jobs", "1"]
    assert main(argv) == 0
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key, env in zip(ENV_KEYS, ENVIRONMENTS, strict=True):
        v = payload[key]
        assert v["replica_mean_cm"] == pytest.approx(40.0)
        assert v["default_mean_cm"] == pytest.approx(5.0)
        assert v["thesis_hardware_mean_cm"] == env.thesis_mean_cm
    assert [payload[k]["thesis_hardware_mean_cm"] for k in ENV_KEYS] == [38.0, 44.0, 34.0, 45.0]
    assert payload["flights"] == 2 * len(ENVIRONMENTS) + 1
    assert (out / "hardware-check.journal.jsonl").read_text().count("\n") == payload["flights"]
    text = (docs / "results.md").read_text(encoding="utf-8")
    assert text.startswith("# Results") and "## Other" in text
    assert text.count(SECTION_BEGIN) == 1 and "Does the simulator predict hardware?" in text
    # flown again: the section is replaced, not repeated; `all` regenerating results.md keeps it
    assert main(argv) == 0
    assert (docs / "results.md").read_text(encoding="utf-8").count(SECTION_BEGIN) == 1
    kept = (docs / "results.md").read_text(encoding="utf-8")
    block = kept[kept.index(SECTION_BEGIN):kept.index(SECTION_END)]
    write_results_doc({}, docs, {}, 0, math.nan, None, out)
    assert block in (docs / "results.md").read_text(encoding="utf-8")


@pytest.mark.slow
def test_two_short_flights_through_the_experiment_runner(tmp_path: Path) -> None:
    """The plumbing with real flights: one replica and one default flight of the plan, shortened."""
    specs = hardware_check.plan(1, tmp_path / "out", fake_data(tmp_path))
    short = []
    for s in specs:
        if s.group in ("patio/replica", "patio/default"):
            sc = replace(s.scenario, surface=None, surface_gsd=None, wind_m_s=1.0, gust_m_s=1.0, fly_out_m=10.0,
                         path="straight", climb_to_m=5.0, rtl_alt_final_m=4.0)
            cfg = {sec: dict(v) for sec, v in s.config.items()}
            cfg.setdefault("teach", {})["top_m"] = 3.0
            cfg.setdefault("control", {})["landing_start_height_m"] = 4.0
            cfg.setdefault("safety", {})["recovery_max_attempts"] = 3  # the plumbing, not the landing, is tested
            short.append(replace(s, scenario=sc, config=cfg))
    results = run_specs(short, jobs=1, fn=run_spec, stream=io.StringIO())
    assert [r["group"] for r in results] == ["patio/replica", "patio/default"]
    assert all("error" not in r for r in results), [r.get("error") for r in results]
    assert all(r["profile"] == "field" for r in results)
    report = hardware_check.analyse(results, tmp_path / "out")
    assert report.top["patio"]["replica_flights"] == 1 and report.top["patio"]["thesis_hardware_mean_cm"] == 38.0


def test_camera_latency_shifts_an_uncompensated_fix_by_speed_times_latency() -> None:
    """With a 100 ms camera latency at 3 m/s, the app pairs a frame with the EKF position of its exposure,
    0.3 m back; with camera.time_align off (the thesis) it takes the newest, and its fix is 0.3 m off."""
    from companion.app.core import App
    from companion.app.history import VehicleHistory
    from companion.types import Attitude, FlightMode, Frame, Ned, VehicleState

    def state(t: float) -> VehicleState:
        return VehicleState(t, True, True, FlightMode.GUIDED, Ned(t, 3.0 * t, 0.0, -5.0), Ned(t, 3.0, 0.0, 0.0),
                            Attitude(t, 0.0, 0.0, 0.0))

    frame = Frame(2.0, np.zeros((2, 2), np.uint8), 1)  # stamped on arrival, exposed 0.1 s earlier
    for align, lag in ((True, 0.3), (False, 0.0)):
        app = object.__new__(App)
        app.cfg = Config().model_copy(update={"camera": Config().camera.model_copy(
            update={"latency_s": 0.1, "time_align": align})})
        app.history = VehicleHistory()
        for i in range(41):
            app.history.add(state(0.05 * i))
        now = state(2.0)
        past, h = app._at_exposure(frame, now, 5.0)
        assert now.position.north - past.position.north == pytest.approx(lag, abs=1e-9)
        assert h == pytest.approx(5.0)
