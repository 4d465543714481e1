"""The `companion` command line: float options refuse nan/inf, and `run` / `check-config` refuse a
missing calibration with one clear line instead of a traceback."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from companion.argtypes import finite_float
from companion.cli import COMMANDS, build_parser, main


def _float_options() -> list[tuple[str, str, list[str]]]:
    """(subcommand, option, the subcommand's required positionals) for every float option."""
    out = []
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        positionals = [str(a.choices[0]) if a.choices else "x" for a in p._actions
                       if not a.option_strings and (a.nargs is None or a.nargs in ("+", 1))]
        for a in p._actions:
            assert a.type is not float, f"{name} {a.option_strings}: plain float accepts nan"
            if a.type is finite_float:
                out.append((name, a.option_strings[-1], positionals))
    return out


FLOAT_OPTIONS = _float_options()


def test_every_float_option_is_checked() -> None:
    names = {(c, o) for c, o, _ in FLOAT_OPTIONS}
    assert {("sim", "--wind"), ("sim", "--gust"), ("sim", "--offset"), ("sim", "--gsd"),
            ("render", "--z"), ("render", "--exposure"), ("render", "--yaw")} <= names


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "NaN", "1e999"])
@pytest.mark.parametrize(("command", "option", "positionals"), FLOAT_OPTIONS)
def test_float_options_refuse_non_finite(command: str, option: str, positionals: list[str], bad: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([command, *positionals, f"{option}={bad}"])  # "-inf" alone looks like an option
    assert e.value.code == 2
    assert f"argument {option}: not a finite number: {bad!r}" in capsys.readouterr().err
    ok = build_parser().parse_args([command, *positionals, option, "1.5"])
    assert getattr(ok, option.lstrip("-").replace("-", "_")) == 1.5


def test_finite_float() -> None:
    assert finite_float("2") == 2.0 and finite_float("-0.5") == -0.5
    with pytest.raises(argparse.ArgumentTypeError, match="not a number: 'fast'"):
        finite_float("fast")


def test_sim_wind_nan_is_refused_before_flying(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "companion.cli", "sim", "--wind", "nan", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2 and "argument --wind: not a finite number: 'nan'" in r.stderr
    assert not (tmp_path / "landing.json").exists()


BAD_CALIBRATIONS = [
    ("missing.toml", None, "does not exist"),
    ("bad.toml", b"model = [", "cannot read calibration"),
    ("latin1.toml", b"model = '\xe9'", "cannot read calibration"),
    ("wrong.toml", b'model = "pinhole"\n', "missing field"),
]


def _config_with_calibration(tmp_path: Path, calibration: str, content: bytes | None) -> tuple[Path, Path]:
    cal = tmp_path / calibration
    if content is not None:
        cal.write_bytes(content)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[camera]\ncalibration = "{cal}"\n')
    return cfg, cal


@pytest.mark.parametrize(("calibration", "content", "why"), BAD_CALIBRATIONS)
def test_check_config_checks_the_calibration(tmp_path: Path, calibration: str, content: bytes | None, why: str,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    cfg, cal = _config_with_calibration(tmp_path, calibration, content)
    assert main(["check-config", str(cfg)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"{cfg}: camera.calibration: "), err
    assert str(cal) in err and why in err


@pytest.mark.parametrize(("calibration", "content", "why"), [BAD_CALIBRATIONS[0], BAD_CALIBRATIONS[3]])
def test_run_with_a_bad_calibration_is_one_clear_line(tmp_path: Path, calibration: str, content: bytes | None,
                                                      why: str) -> None:
    cfg, cal = _config_with_calibration(tmp_path, calibration, content)
    r = subprocess.run([sys.executable, "-m", "companion.cli", "run", "--config", str(cfg)], capture_output=True,
                       text=True, timeout=60, check=False)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "camera.calibration" in r.stderr and str(cal) in r.stderr and why in r.stderr


def test_every_command_lives_in_the_cli_package() -> None:
    assert COMMANDS, "no subcommands listed"
    for name, (module, _) in COMMANDS.items():
        assert module.startswith("companion.cli."), f"{name}: {module} is outside companion/cli/"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_subcommand_help_runs(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: companion {command}"), out[:200]


def test_python_m_companion_cli_help_runs() -> None:
    r = subprocess.run([sys.executable, "-m", "companion.cli", "--help"], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert "usage: companion" in r.stdout
