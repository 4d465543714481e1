"""The `companion` command. Each subcommand lives in its own module of this package exposing
`add_arguments(parser)` and `run(args) -> int`; this file only lists them. Library code lives elsewhere:
a command module parses arguments, calls the library and prints."""

from __future__ import annotations

import argparse
import importlib

#: subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "check-autopilot": ("companion.cli.check_autopilot", "read the autopilot's settings and say what would stop the landing"),
    "check-config": ("companion.cli.check_config", "validate a configuration file and print the effective config"),
    "data": ("companion.cli.data", "fetch the experiments' ground photographs (checksummed) into the user cache"),
    "experiment": ("companion.cli.experiment", "run the thesis' chapter-4 experiments in simulation (tables, CSV, plots)"),
    "render": ("companion.cli.render", "save what the downward camera sees at one pose"),
    "run": ("companion.cli.run", "run the companion service (real vehicle, camera and rangefinder)"),
    "report": ("companion.cli.report", "redraw a flight's landing report from its records"),
    "replay": ("companion.cli.replay", "rerun the vision pipeline on recorded flights; failed-localisation rate"),
    "sim": ("companion.cli.sim", "fly a complete simulated precision landing (or --trials N of them)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description="Markerless precision landing companion")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    code: int = args._module.run(args)
    return code

