"""Thesis Fig. 4.2: the same landings seen through the fisheye and through a pinhole lens.

The thesis flew with the fisheye and recorded a second, pinhole camera beside it, then ran the algorithm
offline on both recordings; a frame where RANSAC found no consensus counts as a failed localisation.
Here likewise: each environment flight is flown by the fisheye app; afterwards its takeoff and landing
are rendered again, from the recorded true poses, through both lens models (each with its own keyframes
from the same takeoff), and every requested landing frame is localised exactly as in flight
(`locate_in_order`, the same keyframes and predictions the app used). The pinhole works on a 60° virtual
view (its own field of view is 68° × 57°) instead of the fisheye's 120°, so its pixels are not wasted.
The re-seen flight is written as a normal flight record, so `companion replay DIR` reruns it
(with `--keep` the frames stay on disk).

The thesis explains the fisheye's advantage by its field of view: pushed off course by wind near the
ground, or starting the landing far off, it still overlaps the takeoff views. Landings flown well by the
fisheye app rarely leave the pinhole's view, so every DISPLACE_EVERY-th landing frame is also seen
displaced sideways by half and by one height (seeded directions, the same poses for both lenses; the
prediction moves with the displacement, as the EKF would follow a gust).
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from companion.config import VisionConfig
from companion.experiments import environments
from companion.experiments.data import ENVIRONMENTS, data_dir
from companion.experiments.plots import figure
from companion.experiments.runner import LANDING_STATES, Report, TrialSpec, by_group, fmt
from companion.geometry import rot_2d
from companion.sim.render import Renderer
from companion.sim.scenario import Fault, Scenario, build_world, sensor_effects
from companion.sim.vehicle import VehicleParams
from companion.teach.store import KeyframeStore, StoredKeyframe
from companion.types import Attitude, Fix, Frame
from companion.vision.attempt import locate_in_order
from companion.vision.camera import calibration_hash, load_camera
from companion.vision.localizer import Localizer

NAME = "lens"
TITLE = "Failed localisations during landing: fisheye vs pinhole (thesis Fig. 4.2)"
DEFAULT_TRIALS = 3  # flights per environment
EVERY = 1  # every landing frame is re-seen
LENSES = ("fisheye", "pinhole")
VIRTUAL_FOV_DEG = {"pinhole": 60.0}
POST = "companion.experiments.lens:resee"
#: "pushed off course": every DISPLACE_EVERY-th landing frame is also seen displaced sideways by these
#: fractions of the height (seeded directions; the same poses for both lenses)
DISPLACE_EVERY = 4
DISPLACE_FRACTIONS = (0.5, 1.0)
HEIGHT_BINS = (0.0, 1.0, 2.0, 4.0, 6.0, 13.0)


#: conditions flown per trial (flights = GROUPS × trials)
GROUPS = len(ENVIRONMENTS)

def attach(specs: list[TrialSpec], per_group: int) -> None:
    """Mark the first `per_group` flights of each group to be re-seen through both lenses."""
    seen: dict[str, int] = {}
    for s in specs:
        if seen.get(s.group, 0) < per_group:
            seen[s.group] = seen.get(s.group, 0) + 1
            s.post = POST


def plan(trials: int, out: Path, data: Path | None = None) -> list[TrialSpec]:
    """`trials` environment flights per environment (no baseline), each re-seen through both lenses."""
    d = data_dir(data)
    return [TrialSpec(NAME, env.key, i, environments.scenario(env, i, d), str(out / NAME / env.key / f"trial_{i:03d}"),
                      baseline=False, post=POST, tags={"texture": env.texture})
            for env in ENVIRONMENTS for i in range(trials)]


def resee(spec: TrialSpec, result: dict[str, Any]) -> dict[str, Any]:
    """Post-flight step (in the worker): the flight seen through every lens."""
    return {"lens": resee_flight(Path(spec.out_dir), keep_frames=spec.keep)}


def _scenario(d: dict[str, Any]) -> Scenario:
    d = dict(d)
    faults = [Fault(**f) for f in d.pop("faults", [])]
    return Scenario(**d, faults=faults)


def resee_flight(flight: Path, lenses: tuple[str, ...] = LENSES, every: int = EVERY,
                 keep_frames: bool = False) -> dict[str, Any]:
    """Render a recorded flight's keyframes and landing frames again through each lens and localise them.

    Returns per lens: frames tried, failed, failed_pct and (height_m, ok) per frame. Raises ValueError if
    the flight record is incomplete."""
    rec = _Recorded.load(flight)
    return {lens: rec.resee(lens, every, keep_frames) for lens in lenses}


class _Recorded:
    """One recorded flight, as the re-seeing needs it: its world (as it was during the landing), its
    keyframes, the landing attempts with their true poses and body rates, and the displaced poses."""

    def __init__(self, flight: Path, sc: Scenario, vision: VisionConfig, records: list[dict[str, Any]],
                 meta: dict[str, Any]) -> None:
        self.flight, self.sc, self.vision = flight, sc, vision
        world = self.world = build_world(sc)
        for f in sc.faults:  # the scene as it was during the landing
            if f.kind == "move_box":
                world.move_object(f.name, f.north, f.east)
        src = KeyframeStore.open(flight / meta.get("store", "teach.sqlite"))
        self.kfs, self.ground = src.load(), src.meta("ground")
        src.close()
        self.truth = {round(float(r["sim_t"]), 6): r["truth"] for r in records if "sim_t" in r and "truth" in r}
        self.landing = [r for r in records if r.get("state") in LANDING_STATES and "attempt" in r and "truth" in r]
        self.bias = VehicleParams().yaw_bias_rad
        self.rates = _body_rates(self.landing)
        self.kf_yaw = {kf.info.index: kf.info.yaw for kf in self.kfs}
        drng = np.random.default_rng([sc.seed, 0xD15])
        self.displaced = {k: [(frac, float(drng.uniform(-math.pi, math.pi))) for frac in DISPLACE_FRACTIONS]
                          for k in range(0, len(self.landing), DISPLACE_EVERY)}

    @classmethod
    def load(cls, flight: Path) -> _Recorded:
        """Read landing.json, meta.json and frames.jsonl; ValueError names an incomplete record."""
        try:
            land = json.loads((flight / "landing.json").read_text())
            meta = json.loads((flight / "meta.json").read_text())
            sc = _scenario(land["scenario"])
            vision = VisionConfig.model_validate(meta["vision"])
            records = [json.loads(line) for line in (flight / "frames.jsonl").read_text().splitlines() if line.strip()]
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise ValueError(f"{flight}: incomplete flight record ({e})") from None
        return cls(flight, sc, vision, records, meta)

    def pose(self, tr: list[float]) -> np.ndarray:
        n, e, h = (float(x) for x in tr)
        return np.array([n, e, -(h + self.world.height_at(n, e))])

    def resee(self, lens: str, every: int, keep_frames: bool) -> dict[str, Any]:
        """Teach and land again through `lens`; the result of that lens (see resee_flight)."""
        cam = load_camera(lens)
        vision = self.vision
        vcfg = vision.model_copy(update={"virtual_fov_deg": VIRTUAL_FOV_DEG[lens]}) if lens in VIRTUAL_FOV_DEG else vision
        loc = Localizer(cam, vcfg)
        renderer = Renderer(cam, self.world, sensor_effects(self.sc), seed=self.sc.seed)
        rdir = self.flight / f"seen_{lens}"
        shutil.rmtree(rdir, ignore_errors=True)
        (rdir / "live").mkdir(parents=True)
        chash = calibration_hash(cam)
        feats = self._reteach(lens, rdir, chash, loc, renderer)
        rows: list[tuple[float, bool]] = []
        moved: dict[str, list[int]] = {f"{frac:g}": [0, 0] for frac in DISPLACE_FRACTIONS}  # tried, failed
        with (rdir / "frames.jsonl").open("w", encoding="utf-8") as fh:
            for k in range(0, len(self.landing), max(1, every)):
                ok, rec = self._relocate(k, loc, renderer, feats, rdir, keep_frames, moved)
                rows.append((float(self.landing[k]["truth"][2]), ok))
                fh.write(json.dumps(rec) + "\n")
        (rdir / "meta.json").write_text(json.dumps({"camera": lens, "calibration_hash": chash,
                                                    "store": "teach.sqlite", "vision": vcfg.model_dump()}, indent=2))
        if not keep_frames:
            for suffix in ("", "-wal", "-shm"):
                Path(str(rdir / "teach.sqlite") + suffix).unlink(missing_ok=True)
        failed = sum(not ok for _, ok in rows)
        return {"frames": len(rows), "failed": failed, "keyframes": len(feats),
                "failed_pct": round(100.0 * failed / len(rows), 2) if rows else None,
                "per_frame": [[round(h, 2), ok] for h, ok in rows], "record": str(rdir), "displaced": moved}

    def _reteach(self, lens: str, rdir: Path, chash: str, loc: Localizer, renderer: Renderer) -> dict[int, Any]:
        """Each recorded keyframe rendered again at its true pose through this lens, into a new store."""
        store = KeyframeStore.create(rdir / "teach.sqlite", chash, f"seen-{lens}")
        if self.ground:
            store.set_meta("ground", self.ground)
        feats = {}
        for kf in self.kfs:
            i = kf.info
            tr = self.truth.get(round(float(i.t), 6))
            if tr is None:
                continue
            img = renderer.render(self.pose(tr), i.roll, i.pitch, i.yaw - self.bias, t=float(i.t))
            try:
                gf = loc.describe(img, i.roll, i.pitch, i.height_m)
            except ValueError:
                continue
            store.add(StoredKeyframe(i, img, gf.px, gf.rays, gf.ground, gf.descriptors))
            feats[i.index] = gf
        store.set_meta("complete", "1")
        store.close()
        return feats

    def _relocate(self, k: int, loc: Localizer, renderer: Renderer, feats: dict[int, Any], rdir: Path,
                  keep_frames: bool, moved: dict[str, list[int]]) -> tuple[bool, dict[str, Any]]:
        """Landing attempt k seen again (and at its displaced poses, counted in `moved`): whether it
        localised, and its record line."""
        r = self.landing[k]
        a = r["attempt"]
        att = Attitude(float(a["t"]), *(float(x) for x in a["att"]))
        t_render = float(r.get("sim_t", a["t"]))
        img = renderer.render(self.pose(r["truth"]), att.roll, att.pitch, att.yaw - self.bias,
                              body_rates=self.rates[k], t=t_render)
        pred = [None if p is None else (float(p[0]), float(p[1])) for p in a["pred"]]
        res = locate_in_order(loc, Frame(att.t, img, int(r.get("seq") or 0)), att, float(a["h"]), a["kfs"], pred, feats)
        name = f"live/{int(r.get('seq') or k):07d}.png"
        if keep_frames:
            cv2.imwrite(str(rdir / name), img)
        rec: dict[str, Any] = {"t": a["t"], "seq": r.get("seq"), "state": r.get("state"), "attempt": a,
                               "image": name if keep_frames else None}
        if isinstance(res, Fix):
            rec["fix"] = {"kf": res.keyframe, "dx": res.dx, "dy": res.dy, "dyaw": res.dyaw, "inliers": res.inliers}
        else:
            rec["nofix"] = {"kf": res.keyframe, "reason": res.reason.name}
        for frac, phi in self.displaced.get(k, []):
            h = float(r["truth"][2])
            d = frac * h * np.array([math.cos(phi), math.sin(phi)])
            tr = [float(r["truth"][0]) + d[0], float(r["truth"][1]) + d[1], h]
            dimg = renderer.render(self.pose(tr), att.roll, att.pitch, att.yaw - self.bias, body_rates=self.rates[k],
                                   t=t_render)
            dpred = [None if p is None else _moved(p, rot_2d(-self.kf_yaw.get(i, 0.0)) @ d)
                     for p, i in zip(pred, a["kfs"], strict=True)]
            dres = locate_in_order(loc, Frame(att.t, dimg, 0), att, float(a["h"]), a["kfs"], dpred, feats)
            moved[f"{frac:g}"][0] += 1
            moved[f"{frac:g}"][1] += not isinstance(dres, Fix)
        return isinstance(res, Fix), rec


def _body_rates(landing: list[dict[str, Any]]) -> list[tuple[float, float, float]]:
    """Body rates of each landing attempt by finite differences of the recorded attitude (0 at a gap)."""
    rates: list[tuple[float, float, float]] = []
    for k, r in enumerate(landing):
        p = landing[k - 1] if k else None
        dt = float(r["attempt"]["t"]) - float(p["attempt"]["t"]) if p else 0.0
        if p and 0.0 < dt <= 0.15:
            a, b = r["attempt"]["att"], p["attempt"]["att"]
            rates.append(((a[0] - b[0]) / dt, (a[1] - b[1]) / dt, math.remainder(a[2] - b[2], 2 * math.pi) / dt))
        else:
            rates.append((0.0, 0.0, 0.0))
    return rates


def _moved(pred: tuple[float, float], d: np.ndarray) -> tuple[float, float]:
    """A predicted fix (dx, dy) moved by a displacement d in keyframe axes."""
    return (pred[0] + float(d[0]), pred[1] + float(d[1]))


def _displaced_pct(rs: list[dict[str, Any]], lens: str, frac: float) -> float:
    tried = failed = 0
    for r in rs:
        t, f = r["lens"][lens].get("displaced", {}).get(f"{frac:g}", (0, 0))
        tried, failed = tried + t, failed + f
    return 100.0 * failed / tried if tried else math.nan


def analyse(results: list[dict[str, Any]], out: Path) -> Report:
    seen = [r for r in results if isinstance(r.get("lens"), dict)]
    groups = by_group(seen)
    cols = ["environment", "flights", "frames per lens", "fisheye failed %", "pinhole failed %",
            "fisheye in flight NoFix %", "fisheye < pinhole",
            *(f"{lens} failed %, pushed {frac:g} h" for frac in DISPLACE_FRACTIONS for lens in LENSES)]
    rows: list[list[Any]] = []
    summary: dict[str, Any] = {"environments": {}}
    for env in ENVIRONMENTS:
        rs = groups.get(env.key, [])
        pct: dict[str, float] = {}
        n = 0
        for lens in LENSES:
            fr = sum(r["lens"][lens]["frames"] for r in rs)
            fa = sum(r["lens"][lens]["failed"] for r in rs)
            pct[lens] = 100.0 * fa / fr if fr else math.nan
            n = max(n, fr)
        att = sum(r.get("landing_attempts") or 0 for r in rs)
        nof = sum(r.get("landing_nofix") or 0 for r in rs)
        better = bool(rs) and pct["fisheye"] < pct["pinhole"]
        moved = {(lens, frac): _displaced_pct(rs, lens, frac) for frac in DISPLACE_FRACTIONS for lens in LENSES}
        rows.append([env.thesis_name, len(rs), n, pct["fisheye"], pct["pinhole"],
                     100.0 * nof / att if att else math.nan, better,
                     *(moved[(lens, frac)] for frac in DISPLACE_FRACTIONS for lens in LENSES)])
        summary["environments"][env.key] = {"flights": len(rs), "fisheye_failed_pct": pct["fisheye"],
                                            "pinhole_failed_pct": pct["pinhole"], "fisheye_better": better,
                                            "displaced_failed_pct": {f"{lens}@{frac:g}h": v
                                                                     for (lens, frac), v in moved.items()}}
    summary["fisheye_better_everywhere"] = all(v["fisheye_better"] for v in summary["environments"].values())
    tcols = ["environment", "trial", "seed", "lens", "keyframes", "frames", "failed", "failed %", "record"]
    trows = [[r["group"], r["index"], r.get("seed"), lens, r["lens"][lens]["keyframes"], r["lens"][lens]["frames"],
              r["lens"][lens]["failed"], r["lens"][lens]["failed_pct"], r["lens"][lens]["record"]]
             for r in seen for lens in LENSES]
    plots = [_plot_bars(rows, out / "lens_failed.png"), _plot_height(seen, out / "lens_by_height.png")]
    example = seen[0]["lens"]["pinhole"]["record"] if seen else "DIR/seen_pinhole"
    notes = ["Each landing is flown once, by the fisheye app; both lenses then see the same poses (rendered from the "
             "recorded truth) with keyframes from the same takeoff. A frame counts as failed when no Fix comes out "
             "(no consensus, too few features or matches, ambiguous). 'In flight' is the fisheye app's own NoFix share "
             "during the landing.",
             f"Fisheye below pinhole in every environment: {'yes' if summary['fisheye_better_everywhere'] else 'NO'}.",
             f"'Pushed' columns: every {DISPLACE_EVERY}th landing frame seen again displaced sideways by "
             + " and by ".join(f"{frac:g}" for frac in DISPLACE_FRACTIONS) + " × its height in a seeded direction "
             "(the same poses for both lenses, the prediction moved with it): the thesis' case of a gust pushing the "
             "vehicle off course near the ground.",
             f"Every re-seen flight is a flight record: `companion replay {example}` reruns it "
             "(after `companion experiment lens --keep`, which keeps the frames)."]
    thesis = ("Fig. 4.2 of the thesis (bar chart, values not given in the text): the percentage of bad position "
              "estimates during landing in each environment is lower for the fisheye than for the pinhole in every "
              "environment; the fisheye \"can localize well even when close to the ground\".")
    return Report(NAME, TITLE, cols, rows, summary, tcols, trows, plots, notes, thesis)


def _plot_bars(rows: list[list[Any]], path: Path) -> Path:
    with figure(path, figsize=(7, 4)) as ax:
        x = np.arange(len(rows))
        ax.bar(x - 0.18, [r[3] for r in rows], 0.36, label="fisheye", color="tab:blue")
        ax.bar(x + 0.18, [r[4] for r in rows], 0.36, label="pinhole", color="tab:orange")
        for i, r in enumerate(rows):
            for off, v in ((-0.18, r[3]), (0.18, r[4])):
                if math.isfinite(v):
                    ax.text(i + off, v, fmt(v, 1), ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, [r[0] for r in rows])
        ax.set_ylabel("failed localisations during landing (%)")
        ax.legend()
        ax.grid(axis="y", alpha=0.3)
    return path


def _plot_height(seen: list[dict[str, Any]], path: Path) -> Path:
    with figure(path, figsize=(7, 4)) as ax:
        labels = [f"{a:g}–{b:g}" for a, b in itertools.pairwise(HEIGHT_BINS)]
        x = np.arange(len(labels))
        for off, lens, color in ((-0.18, "fisheye", "tab:blue"), (0.18, "pinhole", "tab:orange")):
            tot = np.zeros(len(labels))
            bad = np.zeros(len(labels))
            for r in seen:
                for h, ok in r["lens"][lens]["per_frame"]:
                    b = int(np.clip(np.searchsorted(HEIGHT_BINS, h, side="right") - 1, 0, len(labels) - 1))
                    tot[b] += 1
                    bad[b] += not ok
            pct = np.where(tot > 0, 100 * bad / np.maximum(tot, 1), np.nan)
            ax.bar(x + off, pct, 0.36, label=lens, color=color)
        ax.set_xticks(x, labels)
        ax.set(xlabel="height above ground (m)", ylabel="failed localisations (%)",
               title="failed localisations by height, all environments")
        ax.legend()
        ax.grid(axis="y", alpha=0.3)
    return path
