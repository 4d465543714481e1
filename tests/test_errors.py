"""The project's errors live in one module, companion/errors.py; the old import paths still work."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import companion
from companion import errors


def _modules() -> list[str]:
    return [m.name for m in pkgutil.walk_packages(companion.__path__, "companion.")
            if m.name != "companion.errors" and not m.name.endswith("__main__")]


def test_every_exception_class_is_defined_in_companion_errors() -> None:
    elsewhere = []
    for name in _modules():
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == name:
                elsewhere.append(f"{name}.{attr}")
    assert not elsewhere, f"exception classes outside companion/errors.py: {elsewhere}"


def test_the_old_import_paths_name_the_same_classes() -> None:
    from companion.config import ConfigError
    from companion.io.mqtt import CommandRejected, GroundLinkError
    from companion.ports import CompanionError, SensorError, VehicleError
    from companion.teach.store import StoreError
    from companion.vision.camera import CalibrationError
    assert (ConfigError, CommandRejected, GroundLinkError, CompanionError, SensorError, VehicleError, StoreError,
            CalibrationError) == (errors.ConfigError, errors.CommandRejected, errors.GroundLinkError,
                                  errors.CompanionError, errors.SensorError, errors.VehicleError, errors.StoreError,
                                  errors.CalibrationError)
    assert issubclass(errors.CommandRejected, errors.GroundLinkError)
    assert errors.CommandRejected("no", kind="stale").kind == "stale"
