"""`companion replay DIR`: rerun the vision pipeline on a recorded flight (keyframe store + live frames)
and compare with what was computed in flight; prints the failed-localisation percentage (thesis Fig. 4.2)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.report.replay import replay


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dirs", nargs="+", help="flight record folders (frames.jsonl, meta.json, the keyframe store)")
    p.add_argument("--quiet", action="store_true", help="only the summary lines")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")


def run(args: argparse.Namespace) -> int:
    out = []
    for d in args.dirs:
        try:
            r = replay(Path(d), args.quiet)
        except ValueError as e:
            print(e, file=sys.stderr)
            return 1
        out.append(r)
        print(f"{r['dir']}: lens {r['camera']}: {r['frames']} frames, failed localisations "
              f"{r['failed_pct']} %, reproduced {r['reproduced']}/{r['frames']}")
    by_lens: dict[str, list[dict[str, Any]]] = {}
    for r in out:
        by_lens.setdefault(r["camera"], []).append(r)
    for lens, rs in sorted(by_lens.items()):
        frames = sum(r["frames"] for r in rs)
        failed = sum(r["frames"] * (r["failed_pct"] or 0) / 100 for r in rs)
        print(f"lens {lens}: failed localisations {100 * failed / max(frames, 1):.1f} % of {frames} frames")
    if args.json:
        print(json.dumps({"flights": out}))
    return 0
