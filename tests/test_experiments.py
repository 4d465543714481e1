"""The experiment runner, analyses and CLI, driven by fake trial functions (fast), plus the scene faults
the experiments add to the simulator and the lens re-seeing of a small synthetic flight."""

from __future__ import annotations

import io
import itertools
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.cli import main
from companion.config import Config, ConfigError
from companion.experiments import (
    EXPERIMENTS,
    environments,
    failure_cases,
    field_sweeps,
    lens,
    scene_change,
    sim_offsets,
)
from companion.experiments.data import ENVIRONMENTS, FT, DataMissing, climb_bearing, data_dir, lawn_world
from companion.experiments.results_doc import write_results_doc
from companion.experiments.runner import (
    TrialSpec,
    make_config,
    markdown_table,
    run_specs,
    write_report,
)
from companion.sim.harness import SimHarness
from companion.sim.scenario import Fault, Scenario
from companion.sim.world import World
from companion.sim.worldspec import Box, LayerSpec, WorldSpec, parse_world
from companion.vision.camera import camera_from_dict


def fake_data(tmp_path: Path) -> Path:
    """A data folder with (empty) files of the names the environment mapping expects."""
    d = tmp_path / "data"
    d.mkdir()
    for env in ENVIRONMENTS:
        (d / env.texture).write_bytes(b"")
    return d


def fake_trial(spec: TrialSpec) -> dict[str, Any]:
    """Stands in for a flight: results derived from the spec, so analyses have something to chew on."""
    sc = spec.scenario
    err = 0.02 + 0.01 * spec.index
    if spec.group == "grass2":
        err = 0.3  # one environment misses the 10 cm target
    if spec.group == "short-med":
        err = 2.5  # followed the van
    if spec.group.endswith("/off"):
        err += 0.2
    if spec.index == 99:
        raise RuntimeError("boom")
    bearing = math.radians(float(spec.tags.get("van_bearing_deg", 0.0)))
    td = [err * math.cos(bearing), err * math.sin(bearing)]
    res: dict[str, Any] = {
        "landing_error_m": err, "baseline_error_m": 2.0, "success": err <= 0.5, "states": ["IDLE", "LANDED"],
        "transitions": [{"event": "TEACH_DONE", "detail": "30 keyframes"}], "seed": sc.seed, "path": sc.path,
        "wind_m_s": sc.wind_m_s, "gust_m_s": sc.gust_m_s, "touchdown": td, "takeoff": [0.0, 0.0],
        "landing_attempts": 100, "landing_nofix": 5, "landing_failed_pct": 5.0, "lens": "fisheye",
        "track": {"init": [0, 0, 0.2], "top": [2.0, 1.0, 8.0], "start": [0.5, 0.5, 8.0]},
        "experiment": spec.experiment, "group": spec.group, "index": spec.index, "tags": spec.tags,
    }
    if spec.post:
        res["lens"] = {"fisheye": {"frames": 50, "failed": 2, "keyframes": 30, "failed_pct": 4.0,
                                   "per_frame": [[5.0, True], [0.5, False]], "record": "x",
                                   "displaced": {"0.5": [10, 1], "1": [10, 2]}},
                       "pinhole": {"frames": 50, "failed": 20, "keyframes": 30, "failed_pct": 40.0,
                                   "per_frame": [[5.0, True], [0.5, False]], "record": "y",
                                   "displaced": {"0.5": [10, 5], "1": [10, 9]}}}
    return res


def safe_fake_trial(spec: TrialSpec) -> dict[str, Any]:
    try:
        return fake_trial(spec)
    except RuntimeError as e:
        return {"error": str(e), "landing_error_m": None, "experiment": spec.experiment, "group": spec.group,
                "index": spec.index, "states": []}


# ---------------------------------------------------------------------------------------------- runner

def test_run_specs_keeps_order_in_parallel_and_reports_progress(tmp_path: Path) -> None:
    specs = [TrialSpec("t", "g", i, Scenario(seed=i), str(tmp_path / str(i))) for i in (3, 1, 4, 99, 5)]
    stream = io.StringIO()
    res = run_specs(specs, jobs=2, fn=safe_fake_trial, label="test", stream=stream)
    assert [r["index"] for r in res] == [3, 1, 4, 99, 5]
    assert res[3]["error"] == "boom" and res[3]["landing_error_m"] is None
    assert res[0]["landing_error_m"] == pytest.approx(0.05)
    text = stream.getvalue()
    assert "5/5" in text and "ETA" in text
    inline = run_specs(specs, jobs=1, fn=safe_fake_trial, stream=io.StringIO())
    assert [r.get("landing_error_m") for r in inline] == [r.get("landing_error_m") for r in res]


def test_make_config_applies_overrides_and_refuses_bad_ones() -> None:
    cfg = make_config({"safety": {"gate_sigma": 100.0}, "teach": {"max_body_rate_dps": 1000.0}})
    assert cfg.safety.gate_sigma == 100.0 and cfg.teach.max_body_rate_dps == 1000.0
    assert cfg.record.live_frames == "none"
    assert cfg.control == Config().control
    with pytest.raises(ConfigError, match="section"):
        make_config({"nonsense": {}})
    with pytest.raises(ConfigError, match="gate_sigma"):
        make_config({"safety": {"gate_sigma": -1.0}})


def test_markdown_table_formats_missing_values() -> None:
    t = markdown_table(["a", "b"], [[1.23456, None], [math.nan, True]], digits=2)
    assert t.splitlines() == ["| a | b |", "|---|---|", "| 1.23 | – |", "| – | yes |"]


# ---------------------------------------------------------------------------------------------- plans

def test_environment_plan_maps_thesis_environments_to_photographs(tmp_path: Path) -> None:
    d = fake_data(tmp_path)
    specs = environments.plan(2, tmp_path / "out", d)
    assert len(specs) == 2 * len(ENVIRONMENTS)
    winds = {s.group: (s.scenario.wind_m_s, s.scenario.gust_m_s) for s in specs}
    assert winds == {"patio": (3.0, 5.0), "grass1": (3.0, 5.0), "turf": (7.0, 12.0), "grass2": (8.0, 15.0)}
    assert all(Path(s.scenario.surface or "").parent == d for s in specs)
    assert len({s.scenario.seed for s in specs}) == len(specs)
    with pytest.raises(DataMissing, match="--data"):
        environments.plan(1, tmp_path, tmp_path / "missing")
    with pytest.raises(DataMissing, match="not found"):
        data_dir(tmp_path / "nothing")


def test_scene_change_van_geometry_and_move(tmp_path: Path) -> None:
    specs = scene_change.plan(1, tmp_path, None)
    assert [s.group for s in specs] == list(scene_change.CASES)
    for s in specs:
        g0, g1 = scene_change.CASES[s.group]
        sc = s.scenario
        b = climb_bearing(sc) + math.pi  # the van is on the side away from the climb
        (fault,) = sc.faults
        assert fault.kind == "move_box" and fault.state == "PASSIVE" and fault.name == "van"
        d1 = math.hypot(fault.north, fault.east)
        assert d1 == pytest.approx(g1 * FT + 1.0)  # near side at the gap, centre half a van width further
        assert math.cos(math.atan2(fault.east, fault.north) - b) == pytest.approx(1.0)
        (van,) = parse_world(tomllib.loads(s.world_toml)).boxes
        assert math.hypot(van.north, van.east) == pytest.approx(g0 * FT + 1.0)
        assert math.cos(math.atan2(van.east, van.north) - b) == pytest.approx(1.0)
        assert math.cos(math.radians(van.yaw_deg) - b) == pytest.approx(0.0, abs=1e-9)  # long side faces home


def test_failure_cases_pair_arms_on_the_same_seeds(tmp_path: Path) -> None:
    specs = failure_cases.plan(2, tmp_path, None)
    assert len(specs) == 2 * 2 * len(failure_cases.CASES)
    on = {(s.tags["case"], s.index): s for s in specs if s.tags["arm"] == "on"}
    for s in specs:
        if s.tags["arm"] == "off":
            twin = on[(s.tags["case"], s.index)]
            assert twin.scenario == s.scenario and twin.world_toml == s.world_toml
            assert s.config and not twin.config
            make_config(s.config)  # the "off" overrides are valid configuration
    wob = next(s for s in specs if s.tags["case"] == "aggressive-takeoff").scenario.faults
    assert len(wob) >= 6 and all(f.kind == "wobble" and f.t is not None for f in wob)
    assert all(b.t - a.t == pytest.approx(failure_cases.WOBBLE["period_s"]) for a, b in itertools.pairwise(wob))
    deck = next(s for s in specs if s.tags["case"] == "height-step").world_toml
    assert "[[patch]]" in deck and "height_m = 0.6" in deck


def test_sim_offsets_plan_uses_the_thesis_offsets(tmp_path: Path) -> None:
    specs = sim_offsets.plan(6, tmp_path, None)
    assert [s.scenario.offset_m for s in specs][:5] == list(sim_offsets.OFFSETS_M)
    assert specs[5].scenario.offset_m == sim_offsets.OFFSETS_M[0]
    assert pytest.approx(0.172, abs=0.001) == sim_offsets.THESIS_MEAN_M
    assert all(s.scenario.climb_to_m == 10.0 and s.config["teach"]["top_m"] == 8.0 for s in specs)


# ---------------------------------------------------------------------------------------------- analyses

@pytest.fixture(scope="module")
def fake_results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[dict[str, Any]]]:
    """Every experiment's plan "flown" by fake_trial."""
    tmp_path = tmp_path_factory.mktemp("fake")
    d = fake_data(tmp_path)
    env = environments.plan(3, tmp_path, d)
    lens.attach(env, 2)
    specs = [*sim_offsets.plan(2, tmp_path, d), *env, *scene_change.plan(2, tmp_path, d),
             *failure_cases.plan(2, tmp_path, d), *field_sweeps.plan(2, tmp_path, d)]
    out: dict[str, list[dict[str, Any]]] = {}
    for r in run_specs(specs, jobs=1, fn=fake_trial, stream=io.StringIO()):
        out.setdefault(r["experiment"], []).append(r)
    out["lens"] = [r for r in out["environments"] if isinstance(r.get("lens"), dict)]
    return out


def test_analyses_compute_the_tables_and_targets(tmp_path: Path, fake_results: dict[str, Any]) -> None:
    res = fake_results
    env = environments.analyse(res["environments"], tmp_path / "environments")
    s = env.summary["environments"]
    assert s["patio"]["mean_m"] == pytest.approx(0.03) and s["patio"]["mean_target_met"]
    assert not s["grass2"]["mean_target_met"] and not env.summary["all_mean_targets_met"]
    assert env.summary["all_baseline_targets_met"]
    assert all(p.is_file() for p in env.plots)
    ln = lens.analyse(res["lens"], tmp_path / "lens")
    assert len(res["lens"]) == 2 * len(ENVIRONMENTS)
    assert ln.summary["fisheye_better_everywhere"]
    assert ln.rows[0][3] == pytest.approx(4.0) and ln.rows[0][4] == pytest.approx(40.0)
    assert ln.rows[0][7:] == pytest.approx([10.0, 50.0, 20.0, 90.0])  # pushed 0.5 h, then 1 h
    sc = scene_change.analyse(res["scene-change"], tmp_path / "scene")
    assert sc.summary["target_met"]
    assert sc.summary["cases"]["short-med"]["drawn_toward_van"] == 2
    fc = failure_cases.analyse(res["failure-cases"], tmp_path / "fc")
    for v in fc.summary["cases"].values():
        assert v["paired_mean_delta_cm"] == pytest.approx(20.0) and v["pairs_worse_off"] == 2
    fs = field_sweeps.analyse(res["field-sweeps"], tmp_path / "fs")
    assert [r[1] for r in fs.rows][:5] == ["0 ms, configured", "40 ms, configured", "80 ms, configured",
                                           "150 ms, configured", "80 ms, not configured"]
    assert all(r[2] == 2 for r in fs.rows) and fs.summary["latency_0"]["mean_m"] == pytest.approx(0.025)
    assert all(s.scenario.profile == "field" for s in field_sweeps.plan(1, tmp_path))
    so = sim_offsets.analyse(res["sim-offsets"], tmp_path / "so")
    assert so.summary["mean_error_m"] == pytest.approx(0.025)
    md = write_report(so, tmp_path / "so")
    assert "| mean |" in md.read_text()
    assert (tmp_path / "so" / "summary.csv").read_text().startswith("trial,seed,")
    doc = write_results_doc({"environments": env, "lens": ln, "scene-change": sc, "failure-cases": fc,
                             "sim-offsets": so}, tmp_path / "docs", {"environments": 3}, 10, 60.0, None,
                            tmp_path)
    text = doc.read_text()
    assert "## Targets" in text and "Regenerate: `" in text
    assert (tmp_path / "docs" / "results" / "environments_accuracy.png").is_file()
    assert "![environments_accuracy](results/environments_accuracy.png)" in text
    # field-sweeps writes its own section; `all` (write_results_doc) keeps it, once
    from companion.experiments.results_doc import section_begin, write_section

    write_section(fs, tmp_path / "docs", tmp_path / "fs", 60.0)
    write_section(fs, tmp_path / "docs", tmp_path / "fs", 60.0)
    assert doc.read_text().count(section_begin("field-sweeps")) == 1
    (tmp_path / "docs" / "field.md").write_text("# Field landing\n\nbench figures\n")  # kept by hand
    doc = write_results_doc({"sim-offsets": so}, tmp_path / "docs", {}, 2, 60.0, None, tmp_path)
    text = doc.read_text()
    assert "## Field landing\n\nbench figures" in text
    assert text.count(section_begin("field-sweeps")) == 1 and "80 ms, not configured" in text


def test_cli_analyse_only_writes_tables_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                fake_results: dict[str, Any]) -> None:
    out = tmp_path / "out"
    for name, rs in fake_results.items():
        (out / name).mkdir(parents=True)
        (out / name / "trials.json").write_text(json.dumps(rs))
    assert main(["experiment", "sim-offsets", "--out", str(out), "--analyse-only", "--json"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["experiment"] == "sim-offsets" and last["flights"] == 2
    assert last["rows"][-1][0] == "mean" and last["summary"]["mean_error_m"] == pytest.approx(0.025)
    assert (out / "sim-offsets" / "sim_offsets.png").is_file() and (out / "sim-offsets" / "table.md").is_file()
    assert main(["experiment", "all", "--out", str(out), "--analyse-only", "--docs", str(tmp_path / "d"),
                 "--json"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last["experiments"]) == set(EXPERIMENTS)
    assert last["experiments"]["scene-change"]["summary"]["target_met"] is True
    doc = (tmp_path / "d" / "results.md").read_text()
    assert "`companion experiment environments`" in doc and "(results/scene_change.png)" in doc
    assert (tmp_path / "d" / "results" / "lens_failed.png").is_file()


def test_cli_says_what_is_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["experiment", "environments", "--data", str(tmp_path / "none"), "--out", str(tmp_path)]) == 1
    assert "texture folder" in capsys.readouterr().err
    assert main(["experiment", "lens", "--out", str(tmp_path), "--analyse-only"]) == 1
    assert "trials.json" in capsys.readouterr().err
    assert main(["experiment", "lens", "--trials", "0"]) == 2


# ---------------------------------------------------------------------------------------------- scene faults

def small_world(boxes: list[Box] | None = None) -> World:
    spec = WorldSpec(site=LayerSpec("textures/site_park_brighton_DJI_0027_2000.jpg", 0.0342),
                     surface=LayerSpec("textures/grass_lawn_gazebo-cloverleaf.jpg", 0.0025), detail_size_px=512,
                     boxes=boxes or [])
    return World(spec)


def tiny_camera() -> Any:
    """A 64 x 48 pinhole: these tests only step the physics, so rendering set-up should cost nothing."""
    return camera_from_dict({"model": "pinhole", "width": 64, "height": 48, "fx": 40.0, "fy": 40.0, "cx": 32.0,
                             "cy": 24.0, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}, "tiny")


def test_move_box_fault_moves_the_van_once_the_teach_is_over() -> None:
    world = small_world([Box("van", 3.0, 0.0)])
    sc = Scenario(seed=1, faults=[Fault("move_box", state="PASSIVE", duration_s=1.0, name="van", north=12.0,
                                        east=5.0)])
    h = SimHarness(sc, world=world, camera=tiny_camera())
    h.app_state = "ASCEND_RECORD"
    for _ in range(5):
        h.advance()
    assert (world.boxes["van"].north, world.boxes["van"].east) == (3.0, 0.0)
    h.app_state = "PASSIVE"
    h.advance()
    assert (world.boxes["van"].north, world.boxes["van"].east) == (12.0, 5.0)
    assert world.height_at(12.0, 5.0) == 2.0 and world.height_at(3.0, 0.0) == 0.0
    assert [f.split("@")[0] for f in h.fault_log] == ["move_box"]


def test_wobble_fault_rocks_attitude_and_rates_but_not_the_flight_path() -> None:
    def fly(faults: list[Fault]) -> tuple[SimHarness, list[float], list[float]]:
        h = SimHarness(Scenario(seed=2, path="straight", wind_m_s=0.0, gust_m_s=0.0, faults=faults),
                       world=small_world(), camera=tiny_camera())
        tilt, rate = [], []
        while h.vehicle.t < 6.0:
            h.advance()
            v = h.vehicle
            tilt.append(math.degrees(math.hypot(v.roll, v.pitch)))
            rate.append(math.degrees(float(np.linalg.norm(v.rates))))
        return h, tilt, rate

    calm, tilt0, rate0 = fly([])
    rocked, tilt1, rate1 = fly([Fault("wobble", t=4.0, duration_s=1.0, value=12.0, hz=8.0)])
    window = slice(int(4.1 * 15), int(4.9 * 15))
    assert max(tilt1[window]) > 10.0 and max(tilt0[window]) < 3.0
    assert max(rate1[window]) > 400.0 and max(rate0[window]) < 50.0
    assert max(rate1[-10:]) < 50.0  # over after the window
    # the wobble is seen by the sensors only: the vehicle flies the same path
    assert np.allclose(calm.vehicle.pos, rocked.vehicle.pos, atol=1e-6)
    assert [f.split("@")[0] for f in rocked.fault_log] == ["wobble"]


# ---------------------------------------------------------------------------------------------- lens

@pytest.mark.slow
def test_resee_flight_fisheye_keeps_overlap_where_the_pinhole_loses_it(tmp_path: Path) -> None:
    """A synthetic flight record: two keyframes over the takeoff point and landing frames beside it.

    At 1.2 m and 1.5 m sideways the pinhole's keyframe and live views no longer overlap, the fisheye's do."""
    from companion.sim.render import Renderer
    from companion.teach.model import KeyframeInfo
    from companion.teach.store import KeyframeStore, StoredKeyframe
    from companion.vision.camera import calibration_hash, load_camera
    from companion.vision.localizer import Localizer

    flight = tmp_path / "flight"
    flight.mkdir()
    world_file = flight / "world.toml"
    world_file.write_text(lawn_world(3))
    sc = Scenario(seed=3, world=str(world_file))
    world = World.from_file(world_file)
    cam = load_camera("fisheye")
    vision = Config().vision
    loc = Localizer(cam, vision)
    ren = Renderer(cam, world, seed=3)
    store = KeyframeStore.create(flight / "teach.sqlite", calibration_hash(cam), "f")
    records = []
    for k, h in enumerate((1.2, 4.0)):
        t = 1.0 + k
        img = ren.render(np.array([0.0, 0.0, -h]), 0.0, 0.0, 0.0, t=t)  # true yaw 0, IMU reads the 1° bias
        gf = loc.describe(img, 0.0, 0.0, h)
        store.add(StoredKeyframe(KeyframeInfo(k, h, 0.0, 0.0, 0.01745, 0.0, 0.0, -h, t), img, gf.px, gf.rays,
                                 gf.ground, gf.descriptors))
        records.append({"sim_t": t, "state": "ASCEND_RECORD", "truth": [0.0, 0.0, h]})
    store.set_meta("complete", "1")
    store.close()
    for j, (n, h, kf) in enumerate(((0.2, 4.0, 1), (0.2, 1.2, 0), (1.5, 1.2, 0))):
        t = 10.0 + j
        records.append({"sim_t": t, "seq": j + 1, "state": "DESCEND_MATCH", "truth": [n, 0.0, h],
                        "attempt": {"kfs": [kf], "pred": [None], "att": [0.0, 0.0, 0.01745], "h": h, "t": t}})
    (flight / "frames.jsonl").write_text("\n".join(json.dumps(r) for r in records) + "\n")
    (flight / "meta.json").write_text(json.dumps({"camera": "fisheye", "store": "teach.sqlite",
                                                  "vision": vision.model_dump()}))
    sc_dict = {**sc.__dict__, "faults": []}
    (flight / "landing.json").write_text(json.dumps({"scenario": sc_dict}))
    seen = lens.resee_flight(flight, every=1)
    fish, pin = seen["fisheye"], seen["pinhole"]
    assert fish["keyframes"] == 2 and pin["keyframes"] == 2
    assert [ok for _, ok in fish["per_frame"]] == [True, True, True]
    assert [ok for _, ok in pin["per_frame"]][:2] == [True, True]
    assert pin["per_frame"][2][1] is False  # 1.5 m off at 1.2 m: outside the pinhole's view
    assert fish["failed_pct"] == 0.0 and pin["failed_pct"] == pytest.approx(100 / 3, abs=0.1)
    # the first landing frame (4 m) also seen pushed 2 m and 4 m sideways: the fisheye still overlaps
    # its 4 m keyframe, the pinhole (±2.3 m of ground at 4 m) not at 4 m off
    assert fish["displaced"] == {"0.5": [1, 0], "1": [1, 0]}
    assert pin["displaced"]["1"] == [1, 1]
    recorded = [json.loads(x) for x in (Path(pin["record"]) / "frames.jsonl").read_text().splitlines()]
    assert "nofix" in recorded[2] and "fix" in recorded[0]
