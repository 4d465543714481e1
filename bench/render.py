"""Render benchmark: milliseconds per 1100×1100 fisheye frame on one thread (median and p95).

    python bench/render.py [--frames 60] [--world default] [--json]
    python bench/render.py --docs docs/renders     # regenerate the documentation renders

With --json the last line printed is one JSON object with median_ms and p95_ms.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from companion.sim.render import Renderer, SensorEffects
from companion.sim.world import World
from companion.vision.camera import load_camera
from companion.vision.undistort import Undistorter

DOC_WORLDS = (("grass", "default"), ("gravel", "gravel"), ("patio", "patio"))
DOC_HEIGHTS = (0.5, 2.0, 10.0)


def bench(frames: int, world_name: str, lens: str, effects: bool) -> dict[str, float]:
    """Render `frames` random poses (0.5–10 m, roll/pitch ±8°, any yaw) after 5 warm-up frames."""
    cv2.setNumThreads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    world = World.from_file(world_name) if world_name != "default" else World.default()
    world_s, world_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    cam = load_camera(lens)
    t0, c0 = time.perf_counter(), time.process_time()
    ren = Renderer(cam, world, SensorEffects() if effects else SensorEffects.none(), seed=1)
    setup_s, setup_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    rng = np.random.default_rng(0)
    times = []
    cpu = []
    for i in range(frames + 5):
        h = float(rng.uniform(0.5, 10.0))
        pos = [float(rng.uniform(-2, 2)), float(rng.uniform(-2, 2)), -h]
        roll, pitch = np.radians(rng.uniform(-8, 8, 2))
        yaw = float(rng.uniform(-math.pi, math.pi))
        t0, c0 = time.perf_counter(), time.process_time()
        ren.render(pos, float(roll), float(pitch), yaw, t=i / 15.0)
        if i >= 5:  # warm-up frames excluded
            times.append((time.perf_counter() - t0) * 1000.0)
            cpu.append((time.process_time() - c0) * 1000.0)
    a = np.array(times)
    # cpu_*: process CPU time, less sensitive than wall time to other jobs on a busy machine
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "frames": frames,
            "cpu_median_ms": float(np.median(cpu)), "cpu_p95_ms": float(np.percentile(cpu, 95)),
            "world_s": world_s, "world_cpu_s": world_cpu_s, "setup_s": setup_s, "setup_cpu_s": setup_cpu_s,
            "width": cam.width, "height": cam.height}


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
    for stem, n in lines:
        print(f"{stem}: ORB(1000) keypoints on the undistorted 480x480 view: {n}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--world", default="default", help="world file or shipped name")
    ap.add_argument("--lens", default="fisheye")
    ap.add_argument("--no-effects", action="store_true")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ap.add_argument("--docs", type=Path, help="write the documentation renders into this folder instead")
    args = ap.parse_args()
    if args.docs is not None:
        docs(args.docs)
        return
    r = bench(max(50, args.frames), args.world, args.lens, not args.no_effects)
    print(f"render {r['width']}x{r['height']} {args.lens}, 1 thread, {r['frames']} frames: "
          f"median {r['median_ms']:.1f} ms, p95 {r['p95_ms']:.1f} ms "
          f"(CPU time: median {r['cpu_median_ms']:.1f} ms, p95 {r['cpu_p95_ms']:.1f} ms)")
    print(f"setup: world {r['world_s']:.2f} s (CPU {r['world_cpu_s']:.2f} s), "
          f"renderer {r['setup_s']:.2f} s (CPU {r['setup_cpu_s']:.2f} s)")
    if args.json:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
