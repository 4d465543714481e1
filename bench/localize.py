"""Localisation bench: accuracy, fix rate and latency of the Localizer against the thesis-like
configuration and three peer estimators, on rendered frame pairs over every ground texture.

    .venv/bin/python bench/localize.py [--pairs 232] [--json] [--data ../shared/data]

Each pair is a keyframe and a live frame rendered by the simulator over one texture (round robin over
every image in the data folder): keyframe heights from the teach schedule between 1 and 8 m, the live
frame up to one keyframe step higher, offset up to 40 % of the footprint (the ground width of a 120°
view, 2·h·tan 60°), yaw up to ±45° apart, roll and pitch up to ±15° on each frame independently.
Sensor effects (noise, vignetting, exposure wobble) are on; heights and attitudes are exact.

Rows, all on the same pairs in the same run, one thread (cv2.setNumThreads(1)):
  default   — the Localizer with the shipped VisionConfig;
  thesis    — the thesis' choices: 1000 ORB features, 8 pyramid levels (OpenCV's 1.2 step and FAST
              threshold 20), 3-point RANSAC, with the full 1100 px sensor resolution kept in the
              undistorted image;
  thesis_at_default_size — the same, but at the default's virtual image size (shows where the time goes);
  affine_partial, homography, essential — peers run on the default pipeline's matches; their latency is
              the default front end (undistortion, ORB, matching) plus the peer's own estimation;
  default_outliers70 — the default RANSAC after 70 % of each pair's matches are replaced by random
              ones (the consensus floor is not applied: it would, by design, refuse such a frame).
Latency is per live frame, from the raw 1100×1100 fisheye image to the answer; each configuration runs a
texture's frames back to back (as in a landing) and a frame's latency is the best of --repeats runs, so
other processes on a shared machine do not inflate it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from companion.config import TeachConfig, VisionConfig  # noqa: E402
from companion.sim.render import Renderer, SensorEffects  # noqa: E402
from companion.sim.world import World  # noqa: E402
from companion.sim.worldspec import LayerSpec, WorldSpec  # noqa: E402
from companion.types import Attitude, Fix, Frame  # noqa: E402
from companion.vision.camera import load_camera  # noqa: E402
from companion.vision.localizer import GroundFeatures, LiveFeatures, Localizer  # noqa: E402
from companion.vision.peers import PEERS, PeerInput  # noqa: E402

#: Estimated ground sample distance (m/px) per texture file prefix, mid-range of ../shared/data/SOURCES.md.
GSD = {
    "asphalt_closeup": 0.0005, "asphalt_cracked": 0.00125, "asphalt_smooth": 0.0015,
    "asphalt_weathered": 0.004, "concrete_brushed": 0.0015, "concrete_pavement": 0.003,
    "grass_closeup": 0.00075, "grass_dry-patchy": 0.005, "grass_lawn": 0.0025, "grass_moss-leaves": 0.0025,
    "grass_moss-pebbles": 0.0045, "grass_sand-stones": 0.004, "gravel_closeup": 0.001,
    "gravel_dirt-trail": 0.00125, "gravel_stones-on-grass": 0.004, "paving_granite-setts": 0.0011,
    "paving_brick-herringbone": 0.001, "paving_concrete-pavers": 0.0013, "paving_square-tiles": 0.002,
    "paving_dark-tiles": 0.00175, "paving_flagstones": 0.0025, "soil_dirt-twigs": 0.004,
    "soil_mud-pebbles": 0.001, "soil_mud-leaves": 0.00175, "soil_dry-cracked-mud": 0.00125,
    "site_park_drone": 0.0171, "site_park_orthophoto": 0.15,
}
LOW_TEXTURE = ("asphalt_smooth", "concrete_pavement")
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


def thesis_config(default: VisionConfig, full_size: bool = True) -> VisionConfig:
    """The thesis-like configuration (see the module docstring)."""
    upd: dict[str, Any] = {"orb_features": 1000, "orb_levels": 8, "orb_scale_factor": 1.2,
                           "orb_fast_threshold": 20, "ransac_sample_size": 3}
    if full_size:
        upd |= {"virtual_width_px": 1100, "virtual_height_px": 1100}
    return default.model_copy(update=upd)


def textures(data: Path) -> list[Path]:
    return sorted(p for p in data.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.name != "contact_sheet.jpg")


def gsd_of(path: Path) -> float:
    for prefix, g in GSD.items():
        if path.name.startswith(prefix):
            return g
    print(f"warning: no GSD known for {path.name}, assuming 2 mm/px", file=sys.stderr)
    return 0.002


def keyframe_heights(teach: TeachConfig, lo: float = 1.0, hi: float = 8.0) -> list[tuple[float, float]]:
    """(height, step to the next keyframe) of the teach schedule between lo and hi."""
    out = []
    h = teach.fine_step_m
    while h <= teach.top_m + 1e-9:
        step = teach.fine_step_m if h < teach.fine_until_m - 1e-9 else teach.coarse_step_m
        if lo - 1e-9 <= h <= hi:
            out.append((round(h, 3), step))
        h += step
    return out


@dataclass(frozen=True)
class Pose:
    north: float
    east: float
    height: float
    roll: float
    pitch: float
    yaw: float


@dataclass(frozen=True)
class PairSpec:
    texture: Path
    kf: Pose
    cur: Pose

    def truth(self) -> tuple[float, float, float]:
        """(dx, dy, dyaw) of the live frame relative to the keyframe (Fix semantics)."""
        dn, de = self.cur.north - self.kf.north, self.cur.east - self.kf.east
        c, s = math.cos(self.kf.yaw), math.sin(self.kf.yaw)
        return c * dn + s * de, -s * dn + c * de, math.remainder(self.cur.yaw - self.kf.yaw, 2 * math.pi)


def make_pairs(n: int, texs: list[Path], seed: int = 0, heights: tuple[float, float] = (1.0, 8.0),
               max_offset_frac: float = 0.4, max_dyaw_deg: float = 45.0, max_tilt_deg: float = 15.0) -> list[PairSpec]:
    """n pair specifications, round robin over the textures."""
    rng = np.random.default_rng(seed)
    sched = keyframe_heights(TeachConfig(), *heights)
    tilt = math.radians(max_tilt_deg)
    out = []
    for i in range(n):
        hk, step = sched[int(rng.integers(len(sched)))]
        h = min(hk + float(rng.uniform(0.0, step)), heights[1])
        foot = 2.0 * h * math.tan(math.radians(60.0))
        ang = float(rng.uniform(0, 2 * math.pi))
        r = max_offset_frac * foot * math.sqrt(float(rng.uniform(0, 1)))
        n0, e0 = rng.uniform(-20, 20, 2)
        yk = float(rng.uniform(-math.pi, math.pi))
        kf = Pose(float(n0), float(e0), hk, *map(float, rng.uniform(-tilt, tilt, 2)), yk)
        cur = Pose(float(n0 + r * math.cos(ang)), float(e0 + r * math.sin(ang)), h,
                   *map(float, rng.uniform(-tilt, tilt, 2)), yk + math.radians(float(rng.uniform(-max_dyaw_deg, max_dyaw_deg))))
        out.append(PairSpec(texs[i % len(texs)], kf, cur))
    return out


def world_for(path: Path, seed: int) -> World:
    return World.from_image(path, gsd_of(path), seed=seed)


def tiled_world(path: Path, tile_m: float = 1.0, gsd: float = 0.02, extent_m: float = 40.0) -> World:
    """Repetitive ground: a `tile_m` square of a texture, tiled with no variation (no detail layer)."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(path)
    s = min(img.shape)
    side_src = min(s, round(tile_m / gsd_of(path)))
    tile = cv2.resize(img[:side_src, :side_src], (round(tile_m / gsd), round(tile_m / gsd)),
                      interpolation=cv2.INTER_AREA)
    reps = math.ceil(extent_m / tile_m)
    site = np.ascontiguousarray(np.tile(tile, (reps, reps)))
    spec = WorldSpec(site=LayerSpec(str(path), gsd), surface=None, seed=0)
    return World(spec, site_image=site)


def render(r: Renderer, p: Pose) -> np.ndarray:
    return r.render((p.north, p.east, -p.height), p.roll, p.pitch, p.yaw)


def pose_error(res: tuple[float, float, float], truth: tuple[float, float, float]) -> tuple[float, float]:
    return (math.hypot(res[0] - truth[0], res[1] - truth[1]),
            math.degrees(abs(math.remainder(res[2] - truth[2], 2 * math.pi))))


class Row:
    """Accumulates one method's results."""

    def __init__(self) -> None:
        self.ms: list[np.ndarray] = []
        self.err: list[float] = []
        self.rel: list[float] = []
        self.yaw: list[float] = []
        self.fixes = 0
        self.n = 0
        self.by_texture: dict[str, list[float]] = defaultdict(list)
        self.fix_by_texture: dict[str, list[int]] = defaultdict(list)

    def add(self, tex: str, ms: np.ndarray, est: tuple[float, float, float] | None, truth: tuple[float, float, float],
            h: float) -> None:
        self.n += 1
        self.ms.append(ms)
        self.fix_by_texture[tex].append(int(est is not None))
        if est is None:
            return
        self.fixes += 1
        e, y = pose_error(est, truth)
        self.err.append(e)
        self.rel.append(e / h)
        self.yaw.append(y)
        self.by_texture[tex].append(e)

    def summary(self) -> dict[str, float]:
        def q(v: list[float], p: float) -> float:
            return float(np.percentile(v, p)) if v else math.nan
        cpu = [float(m[0]) for m in self.ms]
        wall = [float(m[1]) for m in self.ms]
        return {"median_ms": q(cpu, 50), "p95_ms": q(cpu, 95), "median_wall_ms": q(wall, 50),
                "p95_wall_ms": q(wall, 95), "median_err_m": q(self.err, 50),
                "p95_err_m": q(self.err, 95), "median_yaw_err_deg": q(self.yaw, 50),
                "p95_yaw_err_deg": q(self.yaw, 95), "median_err_pct_h": 100 * q(self.rel, 50),
                "p95_err_pct_h": 100 * q(self.rel, 95), "fix_rate": self.fixes / self.n if self.n else math.nan,
                "pairs": self.n}


def _short(path: Path) -> str:
    return path.name.split("_")[0] + "_" + path.name.split("_")[1]


def run(args: argparse.Namespace) -> dict[str, Any]:
    cv2.setNumThreads(1)
    data = Path(args.data)
    texs = textures(data)
    if not texs:
        raise SystemExit(f"no textures in {data}")
    cam = load_camera("fisheye")
    cfg = VisionConfig()
    locs = {"default": Localizer(cam, cfg), "thesis": Localizer(cam, thesis_config(cfg)),
            "thesis_at_default_size": Localizer(cam, thesis_config(cfg, full_size=False))}
    main = locs["default"]
    rows: dict[str, Row] = defaultdict(Row)
    keyframes: dict[str, list[GroundFeatures]] = defaultdict(list)
    specs = make_pairs(args.pairs, texs, seed=args.seed)
    by_tex: dict[Path, list[tuple[int, PairSpec]]] = defaultdict(list)
    for i, s in enumerate(specs):
        by_tex[s.texture].append((i, s))
    rng = np.random.default_rng(args.seed + 1)
    t_start = time.perf_counter()
    reps = max(1, args.repeats)

    def best_of(fn: Any) -> tuple[np.ndarray, Any]:
        """(thread CPU ms, wall-clock ms), each the best of `reps` runs, and the first run's result.
        The CPU time of the one thread doing the work is what the frame costs on a core of its own;
        on a shared machine the wall clock also counts time spent waiting for other processes."""
        cpu = wall = math.inf
        out = None
        for r in range(reps):
            c0, w0 = time.thread_time_ns(), time.perf_counter_ns()
            res = fn()
            c1, w1 = time.thread_time_ns(), time.perf_counter_ns()
            cpu, wall = min(cpu, (c1 - c0) / 1e6), min(wall, (w1 - w0) / 1e6)
            if r == 0:
                out = res
        return np.array([cpu, wall]), out

    for ti, (tex, items) in enumerate(by_tex.items()):
        rend = Renderer(cam, world_for(tex, seed=ti), SensorEffects(), seed=ti)
        name = _short(tex)
        batch = []
        for i, s in items:
            kimg, cimg = render(rend, s.kf), render(rend, s.cur)
            batch.append((i, s, kimg, Frame(float(i), cimg, i), Attitude(float(i), s.cur.roll, s.cur.pitch, s.cur.yaw)))
        # each configuration runs the batch's frames back to back, as in a landing (warm caches)
        for key, loc in locs.items():
            kfs = [loc.describe(kimg, s.kf.roll, s.kf.pitch, s.kf.height) for _, s, kimg, _, _ in batch]
            keyframes[key].extend(kfs)
            for (_, s, _, frame, att), kf in zip(batch, kfs, strict=True):
                ms, res = best_of(lambda frame=frame, att=att, s=s, kf=kf, loc=loc:
                                  loc.locate(frame, att, s.cur.height, kf, 0))
                rows[key].add(name, ms, (res.dx, res.dy, res.dyaw) if isinstance(res, Fix) else None, s.truth(),
                              s.cur.height)
        # peers and the contaminated fit, on the default pipeline's matches
        kfs = keyframes["default"][-len(batch):]
        for (i, s, _, frame, att), kf in zip(batch, kfs, strict=True):
            truth = s.truth()

            def front(frame: Frame = frame, att: Attitude = att, s: PairSpec = s,
                      kf: GroundFeatures = kf) -> tuple[Any, Any]:
                live = main.prepare(frame, att, s.cur.height)
                if not isinstance(live, LiveFeatures):
                    return live, None
                return live, main.match(live.ground, live.descriptors, kf, s.cur.height)

            front_ms, (live, matches) = best_of(front)
            if not isinstance(live, LiveFeatures) or matches is None or len(matches) < cfg.min_matches:
                for key in (*PEERS, "default_outliers70"):
                    rows[key].add(name, front_ms, None, truth, s.cur.height)
                continue
            qi, tj = matches.query, matches.train
            inp = PeerInput(px_cur=live.px[qi].astype(np.float64), px_kf=kf.px[tj].astype(np.float64),
                            ground_cur=live.ground[qi], ground_kf=kf.ground[tj], k=np.asarray(main.undistorter.K),
                            roll_cur=s.cur.roll, pitch_cur=s.cur.pitch, roll_kf=s.kf.roll, pitch_kf=s.kf.pitch,
                            height_kf_m=s.kf.height, threshold_m=main.threshold_m(s.cur.height))
            for key, peer in PEERS.items():
                ms, pr = best_of(lambda peer=peer, inp=inp: peer(inp))
                ok = pr is not None and pr.inliers >= cfg.min_inliers and pr.inliers / len(qi) >= cfg.consensus_floor
                rows[key].add(name, front_ms + ms, (pr.dx, pr.dy, pr.dyaw) if ok else None, truth, s.cur.height)
            # 70 % of the matches replaced by random correspondences
            bad = rng.random(len(qi)) < 0.7
            tj2 = tj.copy()
            tj2[bad] = rng.integers(0, len(kf), int(bad.sum()))
            ms, fit = best_of(lambda live=live, qi=qi, kf=kf, tj2=tj2, s=s, i=i:
                              main.fit(live.ground[qi], kf.ground[tj2], s.cur.height, seed=i))
            ok = fit is not None and fit.n_inliers >= cfg.min_inliers
            rows["default_outliers70"].add(name, front_ms + ms, (float(fit.t[0]), float(fit.t[1]), fit.yaw) if ok else None,
                                           truth, s.cur.height)
        if not args.json:
            print(f"  [{ti + 1}/{len(by_tex)}] {tex.name}: {len(items)} pairs, {time.perf_counter() - t_start:.0f} s",
                  file=sys.stderr)
    out: dict[str, Any] = {k: rows[k].summary() for k in
                           ("default", "thesis", "affine_partial", "homography", "essential",
                            "thesis_at_default_size", "default_outliers70")}
    low: dict[str, Any] = {}
    for key in ("default", "thesis"):
        for lt in LOW_TEXTURE:
            fx = [v for t, vs in rows[key].fix_by_texture.items() if t.startswith(lt) for v in vs]
            er = [v for t, vs in rows[key].by_texture.items() if t.startswith(lt) for v in vs]
            low[f"{key}:{lt}"] = {"pairs": len(fx), "fix_rate": float(np.mean(fx)) if fx else math.nan,
                                  "median_err_m": float(np.median(er)) if er else math.nan,
                                  "p95_err_m": float(np.percentile(er, 95)) if er else math.nan}
    out["low_texture"] = low
    per_tex = {}
    for tname, fx in sorted(rows["default"].fix_by_texture.items()):
        er = rows["default"].by_texture.get(tname, [])
        per_tex[tname] = {"pairs": len(fx), "fix_rate": float(np.mean(fx)),
                          "median_err_m": float(np.median(er)) if er else math.nan}
    out["default_by_texture"] = per_tex
    mem = {}
    for key in ("default", "thesis"):
        kfs = keyframes[key][:60]
        per = float(np.mean([k.nbytes for k in kfs]))
        mem[key] = {"keyframes": 60, "mb": 60 * per / 1e6, "mean_features": float(np.mean([len(k) for k in kfs]))}
    out["memory_60_keyframes"] = mem
    out["ambiguity"] = ambiguity(cam, main, data, args.ambiguity_pairs, args.seed)
    out["settings"] = {"pairs": args.pairs, "textures": len(texs), "seed": args.seed, "repeats": reps,
                       "load_average": os.getloadavg()[0], "cpus": os.cpu_count(),
                       "default_config": {k: v for k, v in cfg.model_dump().items()
                                          if k.startswith(("virtual", "orb", "ransac_sample"))}}
    return out


def ambiguity(cam: Any, loc: Localizer, data: Path, n: int, seed: int) -> dict[str, Any]:
    """Repetitive ground: a 1 m texture tiled to fill the view, pairs seen from 4–8 m."""
    names = ("paving_brick-herringbone", "gravel_closeup", "grass_lawn", "soil_dry-cracked-mud")
    paths = [p for p in textures(data) if p.name.startswith(names)]
    if not paths:
        return {}
    specs = make_pairs(n, paths, seed=seed + 7, heights=(4.0, 8.0))
    counts: dict[str, int] = defaultdict(int)
    wrong_confident = 0
    by_tex: dict[Path, list[PairSpec]] = defaultdict(list)
    for s in specs:
        by_tex[s.texture].append(s)
    for ti, (tex, items) in enumerate(by_tex.items()):
        rend = Renderer(cam, tiled_world(tex), SensorEffects(), seed=100 + ti)
        for i, s in enumerate(items):
            kimg, cimg = render(rend, s.kf), render(rend, s.cur)
            kf = loc.describe(kimg, s.kf.roll, s.kf.pitch, s.kf.height)
            res = loc.locate(Frame(float(i), cimg, i), Attitude(0.0, s.cur.roll, s.cur.pitch, s.cur.yaw),
                             s.cur.height, kf, 0)
            if isinstance(res, Fix):
                e, _ = pose_error((res.dx, res.dy, res.dyaw), s.truth())
                if e <= 0.03 * s.cur.height:
                    counts["correct_fix"] += 1
                else:
                    counts["wrong_fix"] += 1
                    wrong_confident += int(res.consensus >= 0.3)
            else:
                counts[res.reason.name.lower()] += 1
    total = sum(counts.values())
    return {"pairs": total, "ambiguous_rate": counts.get("ambiguous", 0) / total,
            "wrong_fix_consensus30_rate": wrong_confident / total,
            "outcomes": dict(sorted(counts.items()))}


def print_table(out: dict[str, Any]) -> None:
    st = out["settings"]
    print(f"\nLocalisation bench: {st['pairs']} pairs over {st['textures']} textures. Latency per frame from the raw "
          f"fisheye image, one thread: CPU time of that thread (wall clock in brackets), best of {st['repeats']} runs; "
          f"load average {st['load_average']:.1f} on {st['cpus']} CPUs")
    print(f"{'method':24s} {'med ms':>13s} {'p95 ms':>13s} {'med err':>8s} {'p95 err':>8s} {'med %h':>7s} "
          f"{'p95 %h':>7s} {'yaw med':>8s} {'yaw p95':>8s} {'fix rate':>8s}")
    for key in ("default", "thesis", "thesis_at_default_size", "affine_partial", "homography", "essential",
                "default_outliers70"):
        r = out[key]
        print(f"{key:24s} {r['median_ms']:5.1f} ({r['median_wall_ms']:5.1f}) {r['p95_ms']:5.1f} ({r['p95_wall_ms']:5.1f}) "
              f"{100 * r['median_err_m']:6.1f}cm {100 * r['p95_err_m']:6.1f}cm {r['median_err_pct_h']:6.2f}% "
              f"{r['p95_err_pct_h']:6.2f}% {r['median_yaw_err_deg']:7.2f}° {r['p95_yaw_err_deg']:7.2f}° {r['fix_rate']:8.2f}")
    d, t = out["default"], out["thesis"]
    print(f"speed-up default vs thesis (median): {t['median_ms'] / d['median_ms']:.1f}x CPU, "
          f"{t['median_wall_ms'] / d['median_wall_ms']:.1f}x wall clock")
    print("\nlow-texture surfaces:")
    for key, v in out["low_texture"].items():
        print(f"  {key:36s} pairs {v['pairs']:3d}  fix rate {v['fix_rate']:.2f}  median err "
              f"{100 * v['median_err_m']:.1f} cm  p95 {100 * v['p95_err_m']:.1f} cm")
    print("\ndefault pipeline per texture:")
    for k, v in out["default_by_texture"].items():
        print(f"  {k:28s} pairs {v['pairs']:3d}  fix rate {v['fix_rate']:.2f}  median err {100 * v['median_err_m']:.1f} cm")
    print("\nmemory of 60 keyframes' GroundFeatures:")
    for k, v in out["memory_60_keyframes"].items():
        print(f"  {k:8s} {v['mb']:.2f} MB ({v['mean_features']:.0f} features per keyframe)")
    a = out.get("ambiguity") or {}
    if a:
        print(f"\nrepetitive ground (1 m tile, 4–8 m, {a['pairs']} pairs): AMBIGUOUS {100 * a['ambiguous_rate']:.0f} %, "
              f"wrong fix with consensus ≥ 30 % {100 * a['wrong_fix_consensus30_rate']:.0f} %; outcomes {a['outcomes']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=232, help="number of rendered pairs (default 232: 8 per texture)")
    ap.add_argument("--ambiguity-pairs", type=int, default=40, help="pairs on repetitive ground")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs per frame; the best is its latency (removes other processes' interference)")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="folder of ground photographs")
    ap.add_argument("--json", action="store_true", help="print the results as one JSON object on the last line")
    args = ap.parse_args()
    if args.pairs < 1:
        ap.error("--pairs must be at least 1")
    out = run(args)
    print_table(out)
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
