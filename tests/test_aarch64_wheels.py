"""Every runtime dependency installs from wheels on a Jetson (aarch64, JetPack's Ubuntu).

Needs PyPI, so it runs only when COMPANION_CHECK_WHEELS is set (`make check-aarch64`). It resolves the
whole dependency tree for the target with `pip install --dry-run --only-binary=:all:` (no wheel is
installed; pip reads wheel metadata). pip matches --platform tags exactly, so every manylinux tag the
target's glibc accepts is passed: COMPANION_WHEEL_GLIBC (default 2.31, Ubuntu 20.04 of JetPack 5;
JetPack 6 is 2.35) and COMPANION_WHEEL_PYTHON (default 3.11).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

needs_pypi = pytest.mark.skipif(not os.environ.get("COMPANION_CHECK_WHEELS"),
                                reason="set COMPANION_CHECK_WHEELS=1 to check aarch64 wheels (needs PyPI)")


def aarch64_platforms(glibc: str) -> list[str]:
    """pip --platform tags a glibc `major.minor` aarch64 system accepts."""
    major, minor = (int(x) for x in glibc.split("."))
    assert major == 2 and minor >= 17, f"glibc {glibc} is older than manylinux2014"
    return ["manylinux2014_aarch64"] + [f"manylinux_2_{m}_aarch64" for m in range(17, minor + 1)]


def test_aarch64_platform_tags() -> None:
    tags = aarch64_platforms("2.31")
    assert tags[0] == "manylinux2014_aarch64" and "manylinux_2_28_aarch64" in tags
    assert tags[-1] == "manylinux_2_31_aarch64"


@pytest.mark.slow
@needs_pypi
def test_every_runtime_dependency_has_an_aarch64_wheel(tmp_path: Path) -> None:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["dependencies"]
    glibc = os.environ.get("COMPANION_WHEEL_GLIBC", "2.31")
    python = os.environ.get("COMPANION_WHEEL_PYTHON", "3.11")
    report = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
           "--target", str(tmp_path / "target"), "--python-version", python, "--implementation", "cp",
           "--only-binary=:all:", "--report", str(report)]
    for tag in aarch64_platforms(glibc):
        cmd += ["--platform", tag]
    res = subprocess.run(cmd + deps, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f"no aarch64 wheel for some dependency (glibc {glibc}, Python {python}):\n" \
                                f"{res.stderr[-3000:]}"
    resolved = {i["metadata"]["name"].lower().replace("_", "-"): i["metadata"]["version"]
                for i in json.loads(report.read_text())["install"]}
    for dep in deps:
        name = dep.split(">")[0].split("=")[0].split("<")[0].strip().lower().replace("_", "-")
        assert name in resolved, f"{name} missing from the aarch64 resolution"
    print("aarch64 wheels:", " ".join(f"{k}=={v}" for k, v in sorted(resolved.items())))
