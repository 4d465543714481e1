"""The project's own errors, in one place. Every one that can stop the service derives from
`CompanionError`, so the command line catches one type and prints one line; the modules that raise them
re-export their own (e.g. `companion.config.ConfigError`) so either import path works."""

from __future__ import annotations


class CompanionError(Exception):
    """Base of the project's own errors."""


class ConfigError(CompanionError):
    """The configuration file is unreadable or invalid; the message names each bad key."""


class CalibrationError(CompanionError):
    """A calibration file is missing, unreadable or invalid; the message names the field."""


class VehicleError(CompanionError):
    """The autopilot refused, timed out, or the link is down."""


class SensorError(CompanionError):
    """A sensor is missing, silent or delivers garbage."""


class StoreError(CompanionError):
    """The keyframe store is missing, corrupt, from another camera, or from a newer version."""


class GroundLinkError(CompanionError):
    """The ground link is misconfigured, or not connected in time."""


class CommandRejected(GroundLinkError):
    """A command from the ground was refused; the message says why, `kind` is the reason's class.

    Kinds: ``retained``, ``size``, ``malformed`` (not a UTF-8 JSON object), ``unsigned``,
    ``signature``, ``invalid`` (not one of the command shapes), ``stale`` (outside the replay window),
    ``replay`` (a nonce seen before), ``unsaved`` (its nonce could not be recorded)."""

    def __init__(self, message: str, kind: str = "invalid") -> None:
        super().__init__(message)
        self.kind = kind


class WorldError(CompanionError):
    """A world description or texture is missing or invalid; the message names what is wrong."""


class DataMissing(CompanionError):
    """A texture folder or file the experiment needs is not there."""


class CampaignError(CompanionError):
    """A campaign cannot run (no scheduler at the address, no workers) or some flights did not come back."""


class UnhandledEvent(RuntimeError):
    """The landing machine met a (state, event) pair its transition table has no row for (a programming
    error: every landing behaviour is a row of companion.landing.table)."""


class UnsupportedModeError(ValueError):
    """The autopilot has no mode for this FlightMode (a programming error, hence a ValueError)."""


class UnknownParameter(ValueError):
    """The autopilot has no parameter of this name in either generation."""
