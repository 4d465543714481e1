"""From the bytes of a command message to one verified `GroundCommand`, and back: decoding, the
canonical form a signature covers, HMAC-SHA256 signing and checking, the replay window, the key file."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import stat
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from companion.errors import CommandRejected, GroundLinkError
from companion.ground_commands import GROUND_COMMAND, GroundCommand

KEY_MIN_BYTES = 32
"""Shortest command key accepted (``head -c 32 /dev/urandom`` makes one)."""
KEY_MAX_BYTES = 4096
"""Longest command key file read (a bigger file is the wrong file)."""
_SIG = re.compile(r"^[0-9a-f]{64}$")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise CommandRejected(f"duplicate key {k[:40]!r}", "malformed")
        out[k] = v
    return out


def _no_constant(name: str) -> Any:
    raise CommandRejected(f"{name} is not JSON", "malformed")


def canonical_payload(doc: Mapping[str, Any]) -> bytes:
    """The bytes a command's signature covers: the object without ``sig``, as JSON with sorted keys,
    no spaces, non-ASCII characters as themselves, UTF-8. Raises CommandRejected when the object has
    no such form (a lone surrogate, a non-finite number, something that is not JSON)."""
    body = {k: v for k, v in doc.items() if k != "sig"}
    try:
        text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)
        return text.encode("utf-8")
    except (TypeError, ValueError, RecursionError) as e:  # UnicodeEncodeError is a ValueError
        raise CommandRejected(f"command has no canonical form: {type(e).__name__}", "malformed") from None


def command_signature(doc: Mapping[str, Any], key: bytes) -> str:
    """HMAC-SHA256 of `canonical_payload(doc)` under `key`, as 64 lowercase hex digits."""
    return hmac.new(key, canonical_payload(doc), hashlib.sha256).hexdigest()


def _decode(payload: object, max_bytes: int) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray):
        raise CommandRejected(f"payload is {type(payload).__name__}, not bytes", "malformed")
    if len(payload) > max_bytes:
        raise CommandRejected(f"payload of {len(payload)} bytes exceeds {max_bytes}", "size")
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError:
        raise CommandRejected("payload is not UTF-8", "malformed") from None
    try:
        data = json.loads(text, object_pairs_hook=_unique_keys, parse_constant=_no_constant)
    except (ValueError, RecursionError):  # JSONDecodeError, and int() of a huge number
        raise CommandRejected("payload is not JSON", "malformed") from None
    if not isinstance(data, dict):
        raise CommandRejected("payload is not a JSON object", "malformed")
    return data


def parse_command(payload: object, *, max_bytes: int, key: bytes | None = None, allow_unsigned: bool = False,
                  max_age_s: float = 30.0, now: float | None = None, retained: bool = False) -> GroundCommand:
    """Validate and verify one command message; raise CommandRejected naming what is wrong.

    With `key`, the command must carry ``ts``, ``nonce`` and a correct ``sig`` and ``ts`` must lie
    within `max_age_s` of `now` (Unix s; default the clock). Without a key, commands are refused
    unless `allow_unsigned` (then ``sig`` is ignored, and ``ts``, when given, is still checked).
    Whether the nonce was seen before is the caller's check (`NonceStore`): this function is pure."""
    if retained:
        raise CommandRejected("retained command (stale; commands must be sent live, retain=false)", "retained")
    data = _decode(payload, max_bytes)
    if key is not None:
        sig = data.get("sig")
        if sig is None:
            raise CommandRejected("unsigned command (no sig); every command must be signed", "unsigned")
        if not isinstance(sig, str) or not _SIG.match(sig):
            raise CommandRejected("sig is not 64 lowercase hex digits", "signature")
        if not hmac.compare_digest(command_signature(data, key), sig):
            raise CommandRejected("bad signature (another key, or the command was changed after signing)",
                                  "signature")
    elif not allow_unsigned:
        raise CommandRejected("commands refused: no command key configured (mqtt.command_key_file) and "
                              "mqtt.allow_unsigned_commands is false", "unsigned")
    data.pop("sig", None)
    try:
        command = GROUND_COMMAND.validate_python(data)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(str(p) for p in err['loc']) or 'cmd'}: {err['msg']}"
                             for err in e.errors()[:3])
        raise CommandRejected(f"invalid command: {problems}", "invalid") from None
    if key is not None and (command.ts is None or command.nonce is None):
        raise CommandRejected("a signed command needs ts and nonce", "invalid")
    if command.ts is not None:
        age = (time.time() if now is None else now) - command.ts
        if age > max_age_s:
            raise CommandRejected(f"ts is {age:.0f} s old, beyond the {max_age_s:g} s replay window "
                                  "(replayed, or the clocks disagree)", "stale")
        if age < -max_age_s:
            raise CommandRejected(f"ts is {-age:.0f} s in the future, beyond the {max_age_s:g} s replay "
                                  "window (the clocks disagree)", "stale")
    return command


def sign_command(command: Mapping[str, Any], key: bytes, *, ts: int | None = None,
                 nonce: str | None = None) -> bytes:
    """A signed command message: `command` plus ``ts`` (default now), ``nonce`` (default 128 random
    bits, hex) and ``sig``, as canonical JSON. The command is validated first: a shape the companion
    would refuse raises CommandRejected instead of being signed."""
    doc = {k: v for k, v in command.items() if k != "sig"}
    doc.setdefault("ts", int(time.time()) if ts is None else ts)
    doc.setdefault("nonce", secrets.token_hex(16) if nonce is None else nonce)
    try:
        GROUND_COMMAND.validate_python(doc)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(str(p) for p in err['loc']) or 'cmd'}: {err['msg']}"
                             for err in e.errors()[:3])
        raise CommandRejected(f"invalid command: {problems}", "invalid") from None
    doc["sig"] = command_signature(doc, key)
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def load_command_key(path: str | Path, what: str = "mqtt.command_key_file") -> bytes:
    """The HMAC key: the file's bytes as they are. The file must be a regular file owned by this user
    with no group or world permissions (0600 or stricter), and hold 32 to 4096 bytes."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NOCTTY", 0))
    except OSError as e:
        raise GroundLinkError(f"{what} {str(p)!r}: cannot open: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise GroundLinkError(f"{what} {str(p)!r}: not a regular file")
        if st.st_uid != os.geteuid():
            raise GroundLinkError(f"{what} {str(p)!r}: owned by uid {st.st_uid}, not by this user "
                                  f"(uid {os.geteuid()}); chown it to the service user")
        if st.st_mode & 0o077:
            raise GroundLinkError(f"{what} {str(p)!r}: mode {stat.S_IMODE(st.st_mode):04o} lets group or "
                                  "others read it; chmod 600 it")
        with os.fdopen(fd, "rb", closefd=False) as f:
            key = f.read(KEY_MAX_BYTES + 1)
    except OSError as e:
        raise GroundLinkError(f"{what} {str(p)!r}: cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if not KEY_MIN_BYTES <= len(key) <= KEY_MAX_BYTES:
        raise GroundLinkError(f"{what} {str(p)!r}: {len(key)} bytes; a key has {KEY_MIN_BYTES} to "
                              f"{KEY_MAX_BYTES} (head -c 32 /dev/urandom > FILE)")
    return key
