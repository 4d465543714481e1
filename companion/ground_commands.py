"""Commands from the ground, typed: what the ground link (companion.io.mqtt) hands to the app.

A message on the wire is validated into exactly one of these (`GroundCommand`, tagged by ``cmd``);
the app dispatches on the type, never on a string. They are the operator's words; the landing state
machine's own `companion.landing.machine.Command` is what the app makes of them.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"
NONCE_PATTERN = r"^[A-Za-z0-9_-]{16,64}$"
TS_MAX = 2**40  # year 36812: far beyond any clock, small enough for every JSON number type


class _GroundCommandBase(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    id: str | None = Field(None, pattern=ID_PATTERN, description="request id chosen by the ground")
    ts: int | None = Field(None, ge=0, le=TS_MAX, description="Unix time of signing, s (signed commands)")
    nonce: str | None = Field(None, pattern=NONCE_PATTERN, description="random, never reused (signed commands)")


class StartCommand(_GroundCommandBase):
    """Begin the precision landing now (acted on only in RTL near home: the app decides)."""

    cmd: Literal["start"]


class AbortCommand(_GroundCommandBase):
    """Stop the precision landing and hand the vehicle to the autopilot's fallback."""

    cmd: Literal["abort"]
    reason: str | None = Field(None, max_length=200)


class ClearTeachCommand(_GroundCommandBase):
    """Delete the recorded keyframes; destructive, so it must say confirm: true."""

    cmd: Literal["clear-teach"]
    confirm: Literal[True]


GroundCommand = StartCommand | AbortCommand | ClearTeachCommand
"""Every command the ground may send."""
GROUND_COMMAND: TypeAdapter[GroundCommand] = TypeAdapter(Annotated[GroundCommand, Field(discriminator="cmd")])
"""Validates a decoded JSON object into the one command its ``cmd`` names (pydantic ValidationError if none)."""
