"""Does a changed renderer draw the same images? Seeded field and ideal sequences, saved by one version
and compared by another, pixel by pixel.

    python bench/render_same.py --save before.npz      # with the old renderer
    python bench/render_same.py --against before.npz   # with the new one; --json: last line one object

The sequences are the field bench's (`bench/render.py --profile field`): the landing path and random
poses, each pose rendered with a seeded `FieldScene` and with the ideal world, frame after frame (the
auto-exposure and the noise follow the sequence), on the default lawn, the herringbone pavers and
gravel. Per sequence it prints the share of identical pixels, of pixels off by more than 1 and by more
than 2 grey levels (overall and in the worst frame), the largest difference and the mean difference.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from render import _pose, landing_path  # noqa: E402  (bench/render.py, beside this script)

from companion.sim.render import Renderer, SensorEffects  # noqa: E402
from companion.sim.scene import FieldScene  # noqa: E402
from companion.sim.world import World  # noqa: E402
from companion.vision.camera import load_camera  # noqa: E402

#: (world, field scene seed, frames, path)
SEQUENCES = (("default", 1, 65, "landing"), ("default", 2, 40, "random"), ("pavers", 3, 30, "landing"),
             ("gravel", 4, 20, "landing"))


def render_all() -> dict[str, np.ndarray]:
    """Every sequence's frames, field and ideal, keyed "world-seed-path-field" / "...-ideal"."""
    cv2.setNumThreads(1)
    cam = load_camera("fisheye")
    out = {}
    for wname, seed, n, path in SEQUENCES:
        def load(name: str = wname) -> World:
            return World.default() if name == "default" else World.from_file(name)
        fw = load()
        field = Renderer(cam, fw, SensorEffects(), seed=1, scene=FieldScene.from_seed(seed, fw))
        ideal = Renderer(cam, load(), SensorEffects(), seed=1)
        if path == "landing":
            poses = landing_path(n)
        else:
            rng = np.random.default_rng(0)
            poses = [(*_pose(rng), (0.05, -0.03, 0.2)) for _ in range(n)]
        frames: dict[str, list[np.ndarray]] = {"field": [], "ideal": []}
        for i, (pos, roll, pitch, yaw, rates) in enumerate(poses):
            fpos = [pos[0], pos[1], pos[2] - fw.plane_height(pos[0], pos[1])]
            frames["field"].append(field.render(fpos, roll, pitch, yaw, body_rates=rates, t=i / 15.0))
            frames["ideal"].append(ideal.render(pos, roll, pitch, yaw, body_rates=rates, t=i / 15.0))
        for kind, imgs in frames.items():
            out[f"{wname}-{seed}-{path}-{kind}"] = np.stack(imgs)
    return out


def compare(before: dict[str, np.ndarray], after: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per sequence: shares (%) of identical pixels and of pixels off by > 1 and > 2 grey levels (over
    all frames and in the worst frame), the largest and the mean difference."""
    res = {}
    for key, a in before.items():
        d = after[key].astype(np.int16) - a.astype(np.int16)
        ad = np.abs(d)
        res[key] = {"frames": len(a), "identical_pct": 100.0 * float(np.mean(ad == 0)),
                    "over1_pct": 100.0 * float(np.mean(ad > 1)),
                    "over1_worst_frame_pct": 100.0 * float(max(np.mean(f > 1) for f in ad)),
                    "over2_pct": 100.0 * float(np.mean(ad > 2)),
                    "over2_worst_frame_pct": 100.0 * float(max(np.mean(f > 2) for f in ad)),
                    "max_abs": int(ad.max()), "mean_diff": float(d.mean())}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path, help="render the sequences and save them here (.npz)")
    g.add_argument("--against", type=Path, help="render the sequences and compare them with this file")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    args = ap.parse_args()
    frames = render_all()
    if args.save is not None:
        np.savez_compressed(args.save, **frames)
        print(f"saved {sum(len(v) for v in frames.values())} frames of {len(frames)} sequences to {args.save}")
        return
    with np.load(args.against) as f:
        res = compare({k: f[k] for k in f.files}, frames)
    for key, r in res.items():
        print(f"{key:28s} {r['frames']:3d} frames: identical {r['identical_pct']:8.4f} %, off > 1: "
              f"{r['over1_pct']:.4f} % (worst frame {r['over1_worst_frame_pct']:.4f} %), off > 2: {r['over2_pct']:.4f} % "
              f"(worst frame {r['over2_worst_frame_pct']:.4f} %), largest {r['max_abs']}, mean {r['mean_diff']:+.4f}")
    if args.json:
        print(json.dumps(res))


if __name__ == "__main__":
    main()
