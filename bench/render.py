"""Render benchmark: milliseconds per 1100×1100 fisheye frame on one thread (median and p95).

    python bench/render.py [--frames 60] [--world default] [--naive-every 10] [--json]
    python bench/render.py --profile field [--seed 1] [--path landing]  # the field scene beside the ideal world
    python bench/render.py --docs docs/renders     # regenerate the documentation renders

With --json the last line printed is one JSON object with median_ms and p95_ms. Beside it, in the
same run, the baseline: a naive per-point renderer on every 10th of the same poses.

--profile field renders every pose twice, interleaved: with the seeded `FieldScene` (light, shadows,
clouds, auto-exposure, relief, objects, people, downwash; simulation time advancing 1/15 s a frame)
and with the ideal world, so both medians and spreads come from the same machine state. The poses
follow a landing from 10 m to 0.3 m (`landing_path`; `--path random`: the random poses above).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

# one thread means one thread: BLAS worker threads (the baseline's matrix products) would otherwise
# keep spinning on the second core after each product and steal time from the next measured frame
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2
import numpy as np

from companion.geometry import r_world_cam
from companion.sim.render import Renderer, SensorEffects, pixel_rays
from companion.sim.world import SKY_GREY, World
from companion.vision.camera import CameraModel, load_camera
from companion.vision.undistort import Undistorter

DOC_WORLDS = (("grass", "default"), ("gravel", "gravel"), ("patio", "patio"))
DOC_HEIGHTS = (0.5, 2.0, 10.0)


class NaiveRenderer:
    """The baseline: the straightforward per-pixel renderer that `Renderer` replaces. Every lens ray
    (unprojected once) is rotated, intersected with the ground in float64 and sampled through the
    world's own per-point sampler (`World.sample_ground`); no objects, no sensor effects."""

    def __init__(self, cam: CameraModel, world: World) -> None:
        self.cam, self.world = cam, world
        self.vv, self.uu = np.nonzero(cam.valid_mask())
        self.rays, self.alpha = pixel_rays(cam, np.stack([self.uu, self.vv], 1).astype(np.float64))

    def render(self, pos: list[float], roll: float, pitch: float, yaw: float) -> np.ndarray:
        d = self.rays @ r_world_cam(roll, pitch, yaw).T
        img = np.zeros((self.cam.height, self.cam.width), np.uint8)
        ground = d[:, 2] > 1e-5
        h = -pos[2]
        t = h / d[ground, 2]
        vals = self.world.sample_ground(pos[0] + d[ground, 0] * t, pos[1] + d[ground, 1] * t,
                                        self.alpha[ground] * t / d[ground, 2])
        img[self.vv, self.uu] = SKY_GREY
        img[self.vv[ground], self.uu[ground]] = vals
        return img


def _pose(rng: np.random.Generator) -> tuple[list[float], float, float, float]:
    h = float(rng.uniform(0.5, 10.0))
    pos = [float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)), -h]
    roll, pitch = np.radians(rng.uniform(-8, 8, 2))
    return pos, float(roll), float(pitch), float(rng.uniform(-math.pi, math.pi))


def bench(frames: int, world_name: str, lens: str, effects: bool, naive_every: int = 10) -> dict[str, float]:
    """Render `frames` random poses (0.5–10 m, roll/pitch ±8°, any yaw) after 5 warm-up frames; every
    `naive_every`-th pose is also rendered by the naive baseline (interleaved, so both see the same
    machine: on a shared machine the ratio is the steadier figure)."""
    cv2.setNumThreads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    world = World.from_file(world_name) if world_name != "default" else World.default()
    world_s, world_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    cam = load_camera(lens)
    t0, c0 = time.perf_counter(), time.process_time()
    ren = Renderer(cam, world, SensorEffects() if effects else SensorEffects.none(), seed=1)
    setup_s, setup_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    naive = NaiveRenderer(cam, world) if naive_every > 0 else None
    rng = np.random.default_rng(0)
    times, cpu, base = [], [], []
    for i in range(frames + 5):
        pos, roll, pitch, yaw = _pose(rng)
        t0, c0 = time.perf_counter(), time.process_time()
        ren.render(pos, roll, pitch, yaw, t=i / 15.0)
        if i >= 5:  # warm-up frames excluded
            times.append((time.perf_counter() - t0) * 1000.0)
            cpu.append((time.process_time() - c0) * 1000.0)
            if naive is not None and (i - 5) % naive_every == 0:
                t0 = time.perf_counter()
                naive.render(pos, roll, pitch, yaw)
                base.append((time.perf_counter() - t0) * 1000.0)
    a = np.array(times)
    # cpu_*: process CPU time, less sensitive than wall time to other jobs on a busy machine
    r = {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "frames": frames,
         "q1_ms": float(np.percentile(a, 25)), "q3_ms": float(np.percentile(a, 75)),
         "cpu_median_ms": float(np.median(cpu)), "cpu_p95_ms": float(np.percentile(cpu, 95)),
         "world_s": world_s, "world_cpu_s": world_cpu_s, "setup_s": setup_s, "setup_cpu_s": setup_cpu_s,
         "width": cam.width, "height": cam.height}
    if base:
        r.update(naive_median_ms=float(np.median(base)), naive_p95_ms=float(np.percentile(base, 95)),
                 naive_frames=len(base))
    return r


def landing_path(frames: int, seed: int = 0) -> list[tuple[list[float], float, float, float, tuple[float, float, float]]]:
    """Camera poses along a landing as the app flies one, a frame every 1/15 s of simulated time: from
    10 m down to 0.3 m with a height falling geometrically (equal frames per halving, as the descent
    slows near the ground: a real landing spends about half its frames below 2 m), the horizontal
    offset from the target shrinking with the height (0.3·h, circling), heading drifting by a few
    degrees, roll/pitch wobbling ±3° and body rates of airframe vibration (0.3 rad/s RMS per axis, seeded)."""
    rng = np.random.default_rng([seed, 0x1A4D])
    out = []
    for i in range(frames):
        s = i / max(frames - 1, 1)
        h = 10.0 * (0.3 / 10.0) ** s
        a = 2.0 * math.pi * 1.5 * s
        pos = [0.3 * h * math.cos(a), 0.3 * h * math.sin(a), -h]
        roll, pitch = math.radians(3.0 * math.sin(7.0 * a)), math.radians(3.0 * math.cos(5.0 * a))
        yaw = math.radians(30.0 + 5.0 * math.sin(a))
        rates = tuple(float(v) for v in rng.normal(0.0, 0.3, 3))
        out.append((pos, roll, pitch, yaw, (rates[0], rates[1], rates[2])))
    return out


def bench_field(frames: int, world_name: str, lens: str, seed: int = 1, path: str = "landing") -> dict[str, float]:
    """Paired timing: each pose rendered with the field scene (`FieldScene.from_seed(seed)`) and with
    the ideal world, interleaved (alternating which goes first), after 5 warm-up frames. `path`:
    "landing" (`landing_path`) or "random" (random poses, fixed body rates)."""
    from companion.sim.scene import FieldScene

    cv2.setNumThreads(1)
    def load() -> World:
        return World.from_file(world_name) if world_name != "default" else World.default()
    cam = load_camera(lens)
    ideal = Renderer(cam, load(), SensorEffects(), seed=1)
    fw = load()
    t0 = time.perf_counter()
    scene = FieldScene.from_seed(seed, fw)
    field = Renderer(cam, fw, SensorEffects(), seed=1, scene=scene)
    setup_s = time.perf_counter() - t0
    if path == "landing":
        poses = landing_path(frames + 5)
    elif path == "random":
        rng = np.random.default_rng(0)
        poses = [(*_pose(rng), (0.05, -0.03, 0.2)) for _ in range(frames + 5)]
    else:
        raise ValueError(f"unknown path {path!r} (landing or random)")
    times: dict[str, list[float]] = {"field": [], "ideal": []}
    cpu: dict[str, list[float]] = {"field": [], "ideal": []}
    for i, (pos, roll, pitch, yaw, rates) in enumerate(poses):
        # the field's ground is tilted: the same height above the plane below the camera
        fpos = [pos[0], pos[1], pos[2] - fw.plane_height(pos[0], pos[1])]
        order = (("field", field, fpos), ("ideal", ideal, pos))
        for name, ren, p in (order if i % 2 else order[::-1]):
            t0, c0 = time.perf_counter(), time.process_time()
            ren.render(p, roll, pitch, yaw, body_rates=rates, t=i / 15.0)
            if i >= 5:
                times[name].append((time.perf_counter() - t0) * 1000.0)
                cpu[name].append((time.process_time() - c0) * 1000.0)
    r: dict[str, float] = {"frames": frames, "setup_s": setup_s, "width": cam.width, "height": cam.height}
    for name in ("field", "ideal"):
        a = np.array(times[name])
        c = np.array(cpu[name])
        r.update({f"{name}_median_ms": float(np.median(a)), f"{name}_q1_ms": float(np.percentile(a, 25)),
                  f"{name}_q3_ms": float(np.percentile(a, 75)), f"{name}_p95_ms": float(np.percentile(a, 95)),
                  f"{name}_cpu_median_ms": float(np.median(c)), f"{name}_cpu_q1_ms": float(np.percentile(c, 25)),
                  f"{name}_cpu_q3_ms": float(np.percentile(c, 75))})
    r["ratio"] = float(np.median(np.array(times["field"]) / np.array(times["ideal"])))
    r["cpu_ratio"] = float(np.median(np.array(cpu["field"]) / np.array(cpu["ideal"])))
    return r


def docs(out: Path) -> None:
    """Small PNGs of what the camera sees (raw fisheye and undistorted) for docs/renders.md."""
    out.mkdir(parents=True, exist_ok=True)
    cam = load_camera("fisheye")
    und = Undistorter(cam, 480, 480, 120.0)
    orb = cv2.ORB_create(1000)
    lines = []
    for label, wname in DOC_WORLDS:
        world = World.default() if wname == "default" else World.from_file(wname)
        if wname == "default":
            world.remove_object("van")
        ren = Renderer(cam, world, seed=2)
        for h in DOC_HEIGHTS:
            img = ren.render([0.0, 0.0, -h], math.radians(3), math.radians(-2), math.radians(30))
            view = und.apply(img)
            n = len(orb.detect(view, None))
            stem = f"{label}_{h:g}m"
            cv2.imwrite(str(out / f"{stem}.png"), cv2.resize(img, (400, 400), interpolation=cv2.INTER_AREA))
            cv2.imwrite(str(out / f"{stem}_undistorted.png"), cv2.resize(view, (400, 400), interpolation=cv2.INTER_AREA))
            lines.append((stem, n))
    world = World.default()
    ren = Renderer(cam, world, seed=3)
    van = world.boxes["van"]
    for stem, pos in (("van_4m", [van.north - 3.0, van.east + 2.0, -4.0]),
                      ("van_8m", [van.north - 1.0, van.east + 1.0, -8.0])):
        img = ren.render(pos, math.radians(2), math.radians(1), math.radians(10))
        view = und.apply(img)
        n = len(orb.detect(view, None))
        cv2.imwrite(str(out / f"{stem}.png"), cv2.resize(img, (400, 400), interpolation=cv2.INTER_AREA))
        cv2.imwrite(str(out / f"{stem}_undistorted.png"), cv2.resize(view, (400, 400), interpolation=cv2.INTER_AREA))
        lines.append((stem, n))
    lines += docs_field(out)
    for stem, n in lines:
        print(f"{stem}: ORB(1000) keypoints on the undistorted 480x480 view: {n}")


def docs_field(out: Path) -> list[tuple[str, int]]:
    """Field-scene renders (FieldScene.from_seed(3)) for docs/renders.md: low over the lawn in the sun
    (downwash, the vehicle's shadow), higher up (people, kerb, shadows), under a cloud's shadow, and
    the herringbone pavers."""
    from companion.sim.scene import FieldScene

    cam = load_camera("fisheye")
    und = Undistorter(cam, 480, 480, 120.0)
    orb = cv2.ORB_create(1000)
    lines = []
    for wname, stem, h, sunny in (("default", "field_lawn_0.5m", 0.5, True), ("default", "field_lawn_3m", 3.0, True),
                                  ("default", "field_lawn_8m_cloud", 8.0, False), ("pavers", "field_pavers_1m", 1.0, True)):
        world = World.default() if wname == "default" else World.from_file(wname)
        scene = FieldScene.from_seed(3, world)
        clouds = scene.lighting.clouds if scene.lighting is not None else None
        t0 = clouds.shadow_time(0.0, 0.0, shaded=not sunny) if clouds is not None else 0.0
        ren = Renderer(cam, world, seed=2, scene=scene)
        pos = [0.2, -0.1, -(h + world.plane_height(0.2, -0.1))]
        for k in range(12):  # the auto-exposure settles
            img = ren.render(pos, math.radians(3), math.radians(-2), math.radians(30), t=t0 + k / 15.0)
        view = und.apply(img)
        n = len(orb.detect(view, None))
        cv2.imwrite(str(out / f"{stem}.png"), cv2.resize(img, (400, 400), interpolation=cv2.INTER_AREA))
        cv2.imwrite(str(out / f"{stem}_undistorted.png"), cv2.resize(view, (400, 400), interpolation=cv2.INTER_AREA))
        lines.append((stem, n))
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--world", default="default", help="world file or shipped name")
    ap.add_argument("--lens", default="fisheye")
    ap.add_argument("--no-effects", action="store_true")
    ap.add_argument("--naive-every", type=int, default=10,
                    help="also render every N-th pose with the naive baseline (0: none)")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ap.add_argument("--docs", type=Path, help="write the documentation renders into this folder instead")
    ap.add_argument("--profile", choices=("ideal", "field"), default="ideal",
                    help="field: time the field scene, paired pose by pose with the ideal world")
    ap.add_argument("--seed", type=int, default=1, help="seed of the field scene (--profile field)")
    ap.add_argument("--path", choices=("landing", "random"), default="landing",
                    help="poses of --profile field: along a landing (default) or random")
    args = ap.parse_args()
    if args.docs is not None:
        docs(args.docs)
        return
    if args.profile == "field":
        f = bench_field(max(50, args.frames), args.world, args.lens, args.seed, args.path)
        print(f"render {f['width']}x{f['height']} {args.lens}, 1 thread, {f['frames']} poses ({args.path} path), each "
              f"rendered twice (interleaved); field scene seed {args.seed}; target: field median <= 25 ms")
        for name in ("field", "ideal"):
            print(f"  {name:5s}: median {f[name + '_median_ms']:5.1f} ms (quartiles {f[name + '_q1_ms']:.1f}-"
                  f"{f[name + '_q3_ms']:.1f}), p95 {f[name + '_p95_ms']:.1f} ms; CPU time median "
                  f"{f[name + '_cpu_median_ms']:.1f} ms (quartiles {f[name + '_cpu_q1_ms']:.1f}-{f[name + '_cpu_q3_ms']:.1f})")
        print(f"  field / ideal, median of the per-pose ratios: wall {f['ratio']:.2f}, CPU {f['cpu_ratio']:.2f}; "
              f"scene setup {f['setup_s']:.2f} s")
        if args.json:
            print(json.dumps(f))
        return
    r = bench(max(50, args.frames), args.world, args.lens, not args.no_effects, args.naive_every)
    budget = 1000.0 / 15.0
    print(f"render {r['width']}x{r['height']} {args.lens}, 1 thread, {r['frames']} frames: "
          f"median {r['median_ms']:.1f} ms (quartiles {r['q1_ms']:.1f}-{r['q3_ms']:.1f}), p95 {r['p95_ms']:.1f} ms "
          f"(CPU time: median {r['cpu_median_ms']:.1f} ms, p95 {r['cpu_p95_ms']:.1f} ms); target 15 ms")
    if "naive_median_ms" in r:
        print(f"baseline, naive per-point renderer (ground only, no effects), {r['naive_frames']} of the same "
              f"poses: median {r['naive_median_ms']:.1f} ms, p95 {r['naive_p95_ms']:.1f} ms "
              f"({r['naive_median_ms'] / r['median_ms']:.1f}x slower); camera frame interval {budget:.1f} ms")
    print(f"setup: world {r['world_s']:.2f} s (CPU {r['world_cpu_s']:.2f} s), "
          f"renderer {r['setup_s']:.2f} s (CPU {r['setup_cpu_s']:.2f} s)")
    if args.json:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
