"""`companion render`: save what the downward camera sees at one pose (raw lens image or undistorted)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2

from companion.argtypes import finite_float
from companion.errors import CompanionError
from companion.sim.render import Renderer, SensorEffects
from companion.sim.world import World


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lens", default="fisheye", help="camera calibration name or .toml path (default: fisheye)")
    p.add_argument("--x", type=finite_float, default=0.0, help="north position of the camera, m")
    p.add_argument("--y", type=finite_float, default=0.0, help="east position of the camera, m")
    p.add_argument("--z", type=finite_float, default=5.0, help="height of the camera above the ground datum, m")
    p.add_argument("--roll", type=finite_float, default=0.0, help="body roll, deg")
    p.add_argument("--pitch", type=finite_float, default=0.0, help="body pitch, deg")
    p.add_argument("--yaw", type=finite_float, default=0.0, help="body yaw (heading from north), deg")
    p.add_argument("--ground", type=Path, help="build the world from this one photograph (needs --gsd)")
    p.add_argument("--gsd", type=finite_float, help="ground sample distance of --ground, m per pixel")
    p.add_argument("--world", help="world description (.toml path, or a shipped name: default, grass, gravel, ...)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--no-effects", action="store_true", help="no noise, vignetting, blur or exposure changes")
    p.add_argument("--exposure", type=finite_float, default=1.0, help="exposure factor (1 = nominal)")
    p.add_argument("--undistort", action="store_true", help="write the virtual pinhole image instead")
    p.add_argument("--out", type=Path, default=Path("view.png"), help="output image (PNG)")


def run(args: argparse.Namespace) -> int:
    from companion.config import VisionConfig
    from companion.vision.camera import load_camera
    from companion.vision.undistort import Undistorter

    try:
        if args.ground is not None and args.world is not None:
            raise CompanionError("give either --ground or --world, not both")
        if args.ground is not None:
            if args.gsd is None or not (args.gsd > 0 and math.isfinite(args.gsd)):
                raise CompanionError("--ground needs --gsd M_PER_PX (> 0)")
            world = World.from_image(args.ground, args.gsd, seed=args.seed)
        elif args.world is not None:
            world = World.from_file(args.world)
        else:
            world = World.default()
        cam = load_camera(args.lens)
        if not (args.z > 0.01 and math.isfinite(args.z)):
            raise CompanionError(f"--z must be above the ground (> 0.01 m), got {args.z}")
        effects = SensorEffects.none() if args.no_effects else SensorEffects()
        ren = Renderer(cam, world, effects, seed=args.seed)
        img = ren.render([args.x, args.y, -args.z], math.radians(args.roll), math.radians(args.pitch),
                         math.radians(args.yaw), exposure=args.exposure)
        if args.undistort:
            vc = VisionConfig()
            img = Undistorter(cam, vc.virtual_width_px, vc.virtual_height_px, vc.virtual_fov_deg).apply(img)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.out), img):
            raise CompanionError(f"cannot write {args.out}")
    except (CompanionError, ValueError) as exc:
        print(f"companion render: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]}, lens {cam.name}, height {args.z:g} m)")
    return 0
