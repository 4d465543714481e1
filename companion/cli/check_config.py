"""`companion check-config FILE`: print the effective configuration or the errors.

Besides the file itself it checks what `companion run` would otherwise only find at start-up: that the
camera calibration file exists, is readable and parses. Secrets are shown as ***.
"""

from __future__ import annotations

import argparse
import sys

from companion.config import ConfigError, load_config, render_toml
from companion.vision.camera import CalibrationError, load_camera


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", nargs="?", help="TOML configuration file (omit with --template)")
    p.add_argument("--template", action="store_true", help="print the documented default file")


def run(args: argparse.Namespace) -> int:
    if args.template or args.file is None:
        if args.file is None and not args.template:
            print("check-config: give a FILE or --template", file=sys.stderr)
            return 2
        sys.stdout.write(render_toml())
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        print(e, file=sys.stderr)
        return 1
    try:
        load_camera(cfg.camera.calibration)
    except CalibrationError as e:
        print(f"{args.file}: camera.calibration: {e}", file=sys.stderr)
        return 1
    sys.stdout.write(render_toml(cfg))
    return 0
