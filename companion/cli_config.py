"""`companion check-config FILE`: print the effective configuration or the errors."""

from __future__ import annotations

import argparse
import sys

from companion.config import ConfigError, load_config, render_toml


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
    sys.stdout.write(render_toml(cfg))
    return 0
