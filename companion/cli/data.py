"""`companion data fetch|list`: the experiments' ground photographs, fetched with checksums into the user
cache (from their public sources, or from a local mirror folder with --mirror), and their sources and
licences."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.errors import DataMissing
from companion.experiments.dataset import cache_dir, fetch, registry


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("fetch", "list"),
                   help="fetch: download (or copy from --mirror) and check every photograph; list: sources and licences")
    p.add_argument("--mirror", metavar="DIR",
                   help="copy the files from this folder (laid out like the data set) instead of downloading them")
    p.add_argument("--dest", metavar="DIR", help="target folder (default: $COMPANION_DATA or the user cache)")


def run(args: argparse.Namespace) -> int:
    if args.action == "list":
        for f in registry():
            print(f"{f.name}\t{f.licence}\t{f.source}\tGSD {f.gsd_m_per_px or '–'} m/px")
        print(f"cache: {cache_dir()}")
        return 0
    mirror = Path(args.mirror) if args.mirror else None
    if mirror is not None and not mirror.is_dir():
        print(f"data fetch: mirror folder {mirror} not found", file=sys.stderr)
        return 2
    try:
        dest = fetch(mirror, Path(args.dest) if args.dest else None,
                     progress=lambda line: print(line, file=sys.stderr))
    except (DataMissing, OSError, ValueError) as e:  # pooch raises ValueError on a checksum mismatch
        print(f"data fetch: {e}", file=sys.stderr)
        return 1
    print(f"{len(registry())} files in {dest} (sources and licences: {dest / 'SOURCES.md'})")
    return 0
