"""`companion report DIR`: redraw a flight's landing report from its records."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.report.landing_report import write_report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="flight record folder (frames.jsonl, landing.json)")
    p.add_argument("--out", help="PNG to write (default DIR/landing.png)")


def run(args: argparse.Namespace) -> int:
    d = Path(args.dir)
    try:
        records: list[dict[str, Any]] = [json.loads(line) for line in (d / "frames.jsonl").open(encoding="utf-8")]
    except (OSError, ValueError) as e:
        print(f"{d}: cannot read frames.jsonl ({e})", file=sys.stderr)
        return 1
    result: dict[str, Any] = {}
    if (d / "landing.json").is_file():
        try:
            result = json.loads((d / "landing.json").read_text())
        except ValueError as e:
            print(f"{d / 'landing.json'}: not JSON ({e})", file=sys.stderr)
            return 1
    if not result.get("states"):
        result["states"] = [r["state"] for i, r in enumerate(records) if i == 0 or r["state"] != records[i - 1]["state"]]
    out = Path(args.out) if args.out else d / "landing.png"
    write_report(out, records, result)
    print(out)
    return 0
