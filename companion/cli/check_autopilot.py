"""`companion check-autopilot URL`: read the autopilot's settings and say what would stop the landing.

Connects with the same adapter the service uses (MavsdkVehicle), reads the parameter table once and
prints one line per finding (companion.io.preflight), then the summary line the app sends to the GCS.
Exit status: 0 when nothing is an error, 1 when something is, 2 when the check could not run (bad
configuration, no autopilot at URL, no parameter table).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from typing import Any

from companion.config import Config, ConfigError, load_config
from companion.errors import CompanionError
from companion.types import Severity

EXIT_OK, EXIT_ERRORS, EXIT_NOT_CHECKED = 0, 1, 2


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("url", help="MAVSDK connection URL of the autopilot, e.g. udpin://127.0.0.1:14551 or "
                               "serial:///dev/ttyTHS1:921600")
    p.add_argument("--config", help="TOML configuration file whose heights, radius and setpoint rate the settings "
                                    "are checked against (default: the built-in defaults)")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"),
                   help="autopilot flavour (default: vehicle.autopilot of the configuration)")
    p.add_argument("--json", action="store_true", help="print the findings as one JSON document")


def run(args: argparse.Namespace) -> int:
    # MAVSDK's core logs through Python logging: its retries and connection errors stay off the output
    # (the one error line below says why a check could not run)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("mavsdk").setLevel(logging.CRITICAL)
    try:
        cfg = load_config(args.config)
    except ConfigError as e:
        print(f"check-autopilot: {e}", file=sys.stderr)
        return EXIT_NOT_CHECKED
    update: dict[str, Any] = {"url": args.url}
    if args.autopilot:
        update["autopilot"] = args.autopilot
    cfg = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update=update)})
    try:
        return asyncio.run(_check(cfg, as_json=args.json))
    except KeyboardInterrupt:
        print("check-autopilot: interrupted", file=sys.stderr)
        return EXIT_NOT_CHECKED


async def _check(cfg: Config, *, as_json: bool) -> int:
    from companion.io.mavsdk_vehicle import MavsdkVehicle
    from companion.io.preflight import evaluate, summarise

    vehicle = MavsdkVehicle(cfg.vehicle)
    try:
        await vehicle.connect()
        params = await vehicle.get_all_params()
        name = vehicle.autopilot_name
    except CompanionError as e:
        print(f"check-autopilot: cannot check {cfg.vehicle.url}: {_one_line(e)}", file=sys.stderr)
        return EXIT_NOT_CHECKED
    finally:
        await vehicle.close()
    findings = evaluate(params, cfg)
    n_errors = sum(1 for f in findings if f.severity <= Severity.ERROR)
    n_warnings = sum(1 for f in findings if f.severity == Severity.WARNING)
    summary = summarise(findings)[-1][1]
    if as_json:
        doc = {"url": cfg.vehicle.url, "autopilot": cfg.vehicle.autopilot, "parameters": len(params),
               "errors": n_errors, "warnings": n_warnings, "summary": summary,
               "findings": [f.as_dict() for f in findings]}
        print(json.dumps(doc, indent=2))
    else:
        print(f"{name} at {cfg.vehicle.url}: {len(params)} parameters read")
        for f in findings:
            print(f"{f.severity.name:<7} {f.message}" + (f" -- {f.advice}" if f.advice else ""))
        print(summary)
    return EXIT_ERRORS if n_errors else EXIT_OK

def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
