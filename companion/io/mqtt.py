"""Ground link over MQTT v5 (aiomqtt): status, events and signed commands. It never delays flight.

Topics, for ``v = MqttConfig.vehicle_id``:

- ``companion/<v>/status`` — retained JSON, the newest status handed to `publish_status`, sent at most
  ``status_rate_hz`` (newer status replaces an unsent one). Every status carries ``"online": true``.
  The MQTT last will is a retained ``{"vehicle": v, "online": false}`` on this same topic, so one
  retained topic tells the ground both what the companion last said and whether it is still there;
  a clean shutdown (cancelling `run`) publishes the same offline status before disconnecting.
- ``companion/<v>/event`` — JSON, QoS 1, one per `publish_event` (state transitions, latched
  faults). Events wait in a bounded queue (``queue_size``); when it is full the oldest is dropped.
- ``companion/<v>/cmd`` — JSON commands from the ground: ``{"cmd": "start"}``,
  ``{"cmd": "abort", "reason": "..."}``, ``{"cmd": "clear-teach", "confirm": true}``, each with an
  optional request ``"id"``, and signed: ``"ts"`` (Unix seconds), ``"nonce"`` and ``"sig"``, the
  HMAC-SHA256 of the canonical payload (`canonical_payload`) under the key in
  ``command_key_file``. A command that is oversized, not UTF-8 JSON, not exactly one of these shapes,
  retained, badly signed, outside the replay window (``command_max_age_s``) or a reuse of a nonce is
  refused, counted (`LinkStats.rejected`) and logged (rate-limited per reason: the first at once, then
  a count at most every 10 s). Seen nonces survive a restart (``nonce_file``).

The broker connection must be authenticated (user name and password, or a TLS client certificate)
unless ``allow_anonymous`` says otherwise; the broker is told not to send packets above
``max_command_bytes`` plus the topic and headers (MQTT v5 Maximum Packet Size), so an oversized
command is never buffered. An accepted ``abort`` is never dropped and comes out of `commands()`
before any queued command, which it supersedes.

`publish_status` and `publish_event` are plain, non-blocking calls for the event-loop thread: they
serialise and enqueue, nothing else, and never raise. `run()` is the only task: it connects,
reconnects with jittered exponential backoff (``reconnect_min_s`` doubling up to ``reconnect_max_s``)
and drains the queue; broker trouble is logged, never raised. Validated commands come out of
`commands()`. ``python -m companion.io.mqtt sign --key FILE '{"cmd": "abort"}'`` signs a command.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import enum
import hashlib
import hmac
import ipaddress
import json
import logging
import math
import os
import random
import re
import secrets
import ssl
import stat
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions
from pydantic import ValidationError

from companion.config import MqttConfig
from companion.errors import CommandRejected, GroundLinkError
from companion.ground_commands import (  # noqa: F401 (re-exported: the ground link's vocabulary)
    GROUND_COMMAND,
    AbortCommand,
    ClearTeachCommand,
    GroundCommand,
    StartCommand,
)

_LOG = logging.getLogger(__name__)

COMMAND_QUEUE_SIZE = 16
"""Accepted commands other than abort buffered for `commands()`; beyond that the oldest is dropped."""
RECENT_COMMAND_IDS = 64
"""Unsigned mode only: command ids remembered to drop QoS 1 redeliveries of the same command."""
MAX_SEEN_NONCES = 4096
"""Nonces remembered at most; beyond that the oldest are forgotten and the replay floor rises to them."""
PACKET_OVERHEAD_BYTES = 512
"""Allowance above payload + topic for the MQTT fixed header, packet id and v5 properties."""
KEY_MIN_BYTES = 32
"""Shortest command key accepted (``head -c 32 /dev/urandom`` makes one)."""
KEY_MAX_BYTES = 4096
"""Longest command key file read (a bigger file is the wrong file)."""
REJECT_LOG_INTERVAL_S = 10.0
"""Rejected commands and dropped messages are logged at most this often (with a count)."""
OFFLINE_PUBLISH_TIMEOUT_S = 1.0
"""Time allowed, at shutdown, for the final offline status."""
NONCE_FILE_VERSION = 1
_VEHICLE_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_SIG = re.compile(r"^[0-9a-f]{64}$")


async def _stop(tasks: list[asyncio.Task[None]], attempts: int = 10, wait_s: float = 0.3) -> None:
    """Cancel the tasks and wait until they have ended (their errors are theirs: not raised here).

    The cancel is repeated: on Python 3.11 `asyncio.wait_for` (inside aiomqtt's publish) can swallow a
    cancel that arrives as its operation completes, and a loop that swallowed one would run on."""
    for _ in range(attempts):
        pending = [t for t in tasks if not t.done()]
        if not pending:
            break
        for t in pending:
            t.cancel()
        await asyncio.wait(pending, timeout=wait_s)
    for t in tasks:  # retrieve the errors of the ended ones (no "exception was never retrieved")
        if t.done() and not t.cancelled():
            t.exception()


# ---------------------------------------------------------------- commands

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


# ---------------------------------------------------------------- seen nonces

class NonceStore:
    """The nonces of accepted commands, each with its ts, and a floor below which every ts is refused.

    Invariant: every nonce ever accepted is listed or has ts ≤ floor, so no accepted command is
    accepted twice, whatever the clock does. Entries older than the replay window are pruned (the
    window refuses them anyway) and raise the floor to their ts; so does eviction beyond `capacity`.
    With a `path` the store is loaded from it and written to it atomically (`write`); an unreadable
    content starts with the floor at now + window, refusing every command signed before the start."""

    def __init__(self, path: Path | None, *, max_age_s: float, now: float, capacity: int = MAX_SEEN_NONCES,
                 logger: logging.Logger | None = None) -> None:
        self.path, self.max_age_s, self.capacity = path, max_age_s, capacity
        self._log = logger or _LOG
        self._seen: dict[str, float] = {}
        self.floor: float = -math.inf
        if path is not None:
            self._load(path, now)
            self.prune(now)

    @property
    def persistent(self) -> bool:
        """True when the nonces are kept in a file (they survive a restart)."""
        return self.path is not None

    def __len__(self) -> int:
        return len(self._seen)

    def _load(self, path: Path, now: float) -> None:
        what = f"mqtt.nonce_file {str(path)!r}"
        parent = path.parent
        if not parent.is_dir():
            raise GroundLinkError(f"{what}: directory {str(parent)!r} does not exist")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise GroundLinkError(f"{what}: directory {str(parent)!r} is not writable by this user")
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return
        except OSError as e:
            raise GroundLinkError(f"{what}: cannot read: {e.strerror or e}") from None
        try:
            doc = json.loads(raw)
            if not isinstance(doc, dict) or doc.get("version") != NONCE_FILE_VERSION:
                raise ValueError("not a version 1 nonce file")
            floor, nonces = doc["floor"], doc["nonces"]
            if not (floor is None or isinstance(floor, int | float)) or not isinstance(nonces, dict) or \
                    not all(isinstance(t, int | float) and math.isfinite(t) for t in nonces.values()):
                raise ValueError("bad floor or nonces")
        except (ValueError, KeyError, RecursionError) as e:
            self.floor = now + self.max_age_s
            self._log.error("MQTT: %s is unreadable (%s); every command signed before %.0f is refused",
                            what, e, self.floor)
            return
        self.floor = -math.inf if floor is None else float(floor)
        self._seen = {str(n): float(t) for n, t in nonces.items()}

    def check(self, nonce: str, ts: float | None) -> None:
        """Raise CommandRejected (kind ``replay``) when this nonce, or a ts this old, may have been
        accepted before."""
        if nonce in self._seen:
            raise CommandRejected(f"nonce {nonce} was used before (a replay)", "replay")
        if ts is not None and ts <= self.floor:
            raise CommandRejected(f"ts {ts:.0f} is not after {self.floor:.0f}, the oldest nonce still "
                                  "remembered (a possible replay)", "replay")

    def add(self, nonce: str, ts: float | None, now: float) -> None:
        """Remember an accepted nonce (with its ts; without one, with now), then prune."""
        self._seen[nonce] = now if ts is None else ts
        self.prune(now)

    def prune(self, now: float) -> None:
        """Forget nonces whose ts left the replay window, and the oldest beyond capacity."""
        limit = now - self.max_age_s
        gone = [n for n, t in self._seen.items() if t < limit]
        excess = len(self._seen) - len(gone) - self.capacity
        if excess > 0:
            cut = sorted(t for t in self._seen.values() if t >= limit)[excess - 1]
            gone += [n for n, t in self._seen.items() if limit <= t <= cut]
        for n in gone:
            self.floor = max(self.floor, self._seen.pop(n))

    def snapshot(self) -> bytes:
        """The file's content now (taken on the event loop; `write` it from any thread)."""
        floor = None if self.floor == -math.inf else self.floor
        return json.dumps({"version": NONCE_FILE_VERSION, "floor": floor, "nonces": self._seen},
                          separators=(",", ":")).encode()

    def write(self, data: bytes) -> None:
        """Replace the file atomically (temporary file, fsync, rename, fsync of the directory)."""
        if self.path is None:
            return
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        with contextlib.suppress(OSError):  # not every file system lets a directory be fsynced
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)


# ---------------------------------------------------------------- helpers

def backoff_delays(min_s: float, max_s: float, rng: random.Random) -> Iterator[float]:
    """Reconnect delays: exponential from min_s to max_s, each drawn uniformly from [d/2, d]."""
    d = min_s
    while True:
        yield rng.uniform(d / 2.0, d)
        d = min(max_s, d * 2.0)


def to_json_value(value: Any, _depth: int = 0) -> Any:
    """A JSON-safe copy: enums by value, numpy by item/list, dataclasses as dicts, non-finite as null."""
    if _depth > 8:
        return str(value)
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, enum.Enum):
        return to_json_value(value.value, _depth + 1)
    if isinstance(value, np.generic):
        return to_json_value(value.item(), _depth + 1)
    if isinstance(value, np.ndarray):
        return to_json_value(value.tolist(), _depth + 1)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_json_value(getattr(value, f.name), _depth + 1) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_json_value(v, _depth + 1) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        items = sorted(value, key=str) if isinstance(value, set | frozenset) else value
        return [to_json_value(v, _depth + 1) for v in items]
    return str(value)


class RateLimitedLog:
    """Logs the first occurrence of a kind at once, then at most once per interval with a count."""

    def __init__(self, logger: logging.Logger, interval_s: float, clock: Callable[[], float]) -> None:
        self._log, self._interval, self._clock = logger, interval_s, clock
        self._next: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def warning(self, kind: str, msg: str, *args: object) -> None:
        now = self._clock()
        if now < self._next.get(kind, -math.inf):
            self._suppressed[kind] += 1
            return
        n = self._suppressed.pop(kind, 0)
        if n:
            self._log.warning(msg + " (and %d more since the last report)", *args, n)
        else:
            self._log.warning(msg, *args)
        self._next[kind] = now + self._interval


@dataclasses.dataclass(frozen=True, slots=True)
class Topics:
    status: str
    event: str
    cmd: str

    @classmethod
    def for_vehicle(cls, vehicle_id: str) -> Topics:
        base = f"companion/{vehicle_id}"
        return cls(f"{base}/status", f"{base}/event", f"{base}/cmd")


@dataclasses.dataclass
class LinkStats:
    connects: int = 0
    status_published: int = 0
    events_published: int = 0
    events_dropped: int = 0
    commands_accepted: int = 0
    commands_rejected: int = 0
    commands_dropped: int = 0
    """Accepted but never handed out: the queue overflowed, an abort superseded them, or the link
    went down before their nonces were saved."""
    unserialisable: int = 0
    rejected: collections.Counter[str] = dataclasses.field(default_factory=collections.Counter)
    """Refused commands by `CommandRejected.kind`."""


def _tls_context(cfg: MqttConfig) -> ssl.SSLContext | None:
    if not cfg.tls:
        return None
    try:
        ctx = ssl.create_default_context(cafile=cfg.tls_ca_file or None)
        if cfg.tls_cert_file:
            ctx.load_cert_chain(cfg.tls_cert_file, cfg.tls_key_file or None)
    except (OSError, ssl.SSLError) as e:
        raise GroundLinkError(f"mqtt TLS files (tls_ca_file / tls_cert_file / tls_key_file): {e}") from None
    return ctx


def _password(cfg: MqttConfig) -> str | None:
    if cfg.password_file:
        try:
            return Path(cfg.password_file).read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as e:
            raise GroundLinkError(f"mqtt.password_file {cfg.password_file!r}: cannot read: {e}") from None
    return cfg.password or None


def _check_authentication(cfg: MqttConfig, password: str | None) -> None:
    """Refuse a broker connection that would be anonymous, unless mqtt.allow_anonymous says so."""
    if cfg.allow_anonymous or (cfg.tls and cfg.tls_cert_file) or (cfg.username and password):
        return
    why = ("mqtt.username is set but there is no password (mqtt.password_file)" if cfg.username else
           "mqtt.tls_cert_file is set but mqtt.tls = false" if cfg.tls_cert_file else
           "no mqtt.username / mqtt.password_file and no TLS client certificate (mqtt.tls_cert_file)")
    raise GroundLinkError(f"MQTT broker connection would be anonymous: {why}. Anyone who can reach the broker "
                          "could then watch and, with a permissive broker, command; configure authentication, "
                          "or set mqtt.allow_anonymous = true on purpose")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ---------------------------------------------------------------- the link

class GroundLink:
    """Status, events and commands between the companion and the ground over one MQTT connection."""

    def __init__(self, config: MqttConfig, *, logger: logging.Logger | None = None,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time,
                 rng: random.Random | None = None) -> None:
        if not _VEHICLE_ID.match(config.vehicle_id):
            raise GroundLinkError(f"mqtt.vehicle_id {config.vehicle_id!r}: use 1-64 letters, digits, '_', '.', '-' "
                                  "(no '/', '+', '#' or spaces)")
        self._cfg = config
        self._log = logger or _LOG
        self._clock, self._wall = clock, wall_clock
        self._rng = rng or random.Random()
        self.topics = Topics.for_vehicle(config.vehicle_id)
        self._key: bytes | None = None
        self._nonces = NonceStore(None, max_age_s=config.command_max_age_s, now=wall_clock())
        self._password: str | None = None
        self._tls: ssl.SSLContext | None = None
        if config.enabled:  # a disabled link reads no file and checks nothing: it never connects
            self._password = _password(config)
            _check_authentication(config, self._password)
            self._tls = _tls_context(config)
            if self._password and not self._tls and not _is_loopback(config.host):
                self._log.warning("MQTT: the broker password goes to %s unencrypted (mqtt.tls = false)", config.host)
            if config.command_key_file:
                self._key = load_command_key(config.command_key_file)
                self._nonces = NonceStore(Path(config.nonce_file), max_age_s=config.command_max_age_s,
                                          now=wall_clock(), logger=self._log)
            elif config.allow_unsigned_commands:
                self._log.warning("MQTT: mqtt.allow_unsigned_commands = true: commands are NOT signed; anyone "
                                  "who can publish to %s commands this vehicle", self.topics.cmd)
            else:
                self._log.warning("MQTT: no mqtt.command_key_file: every command from the ground is refused "
                                  "(status and events still go out)")
        self.max_packet_size = config.max_command_bytes + len(self.topics.cmd.encode()) + PACKET_OVERHEAD_BYTES
        self._limited = RateLimitedLog(self._log, REJECT_LOG_INTERVAL_S, clock)
        self._events: collections.deque[bytes] = collections.deque(maxlen=config.queue_size)
        self._status: bytes | None = None
        self._status_dirty = False
        self._next_status_t = -math.inf
        self._status_seq = 0
        self._event_seq = 0
        self._wakeup = asyncio.Event()
        self._connected = asyncio.Event()
        self._abort: AbortCommand | None = None
        self._queue: collections.deque[GroundCommand] = collections.deque()
        self._held: list[GroundCommand] = []  # accepted, released once their nonces are on disk
        self._aborts = 0  # counts accepted aborts: a held batch older than the newest abort is dropped
        self._command_ready = asyncio.Event()
        self._save_wanted = asyncio.Event()
        self._recent_ids: collections.deque[str] = collections.deque(maxlen=RECENT_COMMAND_IDS)
        self._session_was_up = False
        self.stats = LinkStats()

    @property
    def connected(self) -> bool:
        """True while a broker session is up."""
        return self._connected.is_set()

    @property
    def offline_payload(self) -> bytes:
        """The retained status that says the companion is gone (last will and clean shutdown)."""
        return json.dumps({"vehicle": self._cfg.vehicle_id, "online": False}).encode()

    # ---- the synchronous, non-blocking side (called from the flight loop) ----
    def _encode(self, fields: Mapping[str, Any], extra: dict[str, Any], what: str) -> bytes | None:
        try:
            doc = to_json_value(dict(fields))
            doc.update(extra)
            return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
        except (TypeError, ValueError, RecursionError) as e:
            self.stats.unserialisable += 1
            self._limited.warning("encode-" + what, "MQTT: %s not serialisable, dropped: %s", what, e)
            return None

    def publish_status(self, status: Mapping[str, Any]) -> None:
        """Offer the newest status; it replaces any unsent one and goes out at ≤ status_rate_hz."""
        self._status_seq += 1
        payload = self._encode(status, {"vehicle": self._cfg.vehicle_id, "online": True, "seq": self._status_seq,
                                        "t": self._clock(), "time": self._wall()}, "status")
        if payload is None:
            return
        self._status, self._status_dirty = payload, True
        self._wakeup.set()

    def publish_event(self, event: Mapping[str, Any]) -> None:
        """Queue one event (QoS 1); when the queue is full the oldest event is dropped."""
        self._event_seq += 1
        payload = self._encode(event, {"vehicle": self._cfg.vehicle_id, "seq": self._event_seq,
                                       "t": self._clock(), "time": self._wall()}, "event")
        if payload is None:
            return
        if len(self._events) == self._events.maxlen:
            self.stats.events_dropped += 1
            self._limited.warning("drop-event", "MQTT: event queue full (%d), oldest event dropped",
                                  self._cfg.queue_size)
        self._events.append(payload)
        self._wakeup.set()

    @property
    def queued_events(self) -> int:
        return len(self._events)

    # ---- commands ----
    async def commands(self) -> AsyncIterator[GroundCommand]:
        """Accepted commands from the ground: a pending abort first, then the others in arrival order."""
        while True:
            if self._abort is not None:
                command: GroundCommand = self._abort
                self._abort = None
                yield command
            elif self._queue:
                yield self._queue.popleft()
            else:
                self._command_ready.clear()
                await self._command_ready.wait()

    @property
    def pending_commands(self) -> int:
        """Commands accepted and not yet taken from `commands()` (a pending abort counts)."""
        return len(self._queue) + len(self._held) + (self._abort is not None)

    def _drop(self, n: int, why: str) -> None:
        if n:
            self.stats.commands_dropped += n
            self._limited.warning("cmd-drop-" + why, "MQTT: %d accepted command(s) dropped: %s", n, why)

    def _enqueue(self, command: GroundCommand) -> None:
        if len(self._queue) >= COMMAND_QUEUE_SIZE:
            self._queue.popleft()
            self._drop(1, f"command queue full ({COMMAND_QUEUE_SIZE}), oldest dropped")
        self._queue.append(command)
        self._command_ready.set()

    def _accept_abort(self, command: AbortCommand) -> None:
        """An abort goes ahead of everything and supersedes every command that came before it."""
        self._aborts += 1
        self._drop(len(self._queue) + len(self._held), "superseded by an abort")
        self._queue.clear()
        self._held.clear()
        self._abort = command  # a newer abort replaces a pending one: the app needs to see one
        self._command_ready.set()

    def _on_command(self, payload: object, retained: bool) -> None:
        now = self._wall()
        try:
            command = parse_command(payload, max_bytes=self._cfg.max_command_bytes, key=self._key,
                                    allow_unsigned=self._cfg.allow_unsigned_commands,
                                    max_age_s=self._cfg.command_max_age_s, now=now, retained=retained)
            if command.nonce is not None:
                self._nonces.check(command.nonce, command.ts)
        except CommandRejected as e:
            self.stats.commands_rejected += 1
            self.stats.rejected[e.kind] += 1
            self._limited.warning("reject-" + e.kind, "MQTT: command on %s rejected: %s", self.topics.cmd, e)
            return
        if command.nonce is not None:
            self._nonces.add(command.nonce, command.ts, now)
        elif command.id is not None:  # unsigned mode: drop a QoS 1 redelivery
            if command.id in self._recent_ids:
                self._log.debug("MQTT: duplicate command id %s ignored", command.id)
                return
            self._recent_ids.append(command.id)
        self.stats.commands_accepted += 1
        self._log.info("MQTT: command %s accepted%s", command.cmd, f" (id {command.id})" if command.id else "")
        if isinstance(command, AbortCommand):
            self._accept_abort(command)
        elif self._nonces.persistent:
            self._held.append(command)
        else:
            self._enqueue(command)
        if self._nonces.persistent:
            self._save_wanted.set()

    # ---- the task ----
    async def wait_connected(self, timeout_s: float) -> None:
        """Wait until a broker session is up; GroundLinkError after timeout_s."""
        try:
            async with asyncio.timeout(timeout_s):
                await self._connected.wait()
        except TimeoutError:
            raise GroundLinkError(f"MQTT: not connected to {self._cfg.host}:{self._cfg.port} "
                                  f"within {timeout_s:.1f} s") from None

    async def run(self) -> None:
        """Connect, publish and receive until cancelled; reconnect with jittered backoff on any failure."""
        cfg = self._cfg
        if not cfg.enabled:
            self._log.info("MQTT ground link disabled (mqtt.enabled = false)")
            return
        delays = backoff_delays(cfg.reconnect_min_s, cfg.reconnect_max_s, self._rng)
        failures = 0
        while True:
            try:
                await self._session()
            except* (aiomqtt.MqttError, OSError, TimeoutError) as eg:
                err: BaseException = eg.exceptions[0]
                if self._session_was_up:
                    self._log.warning("MQTT %s:%d: connection lost (%s); reconnecting", cfg.host, cfg.port, err)
                elif failures == 0:
                    self._log.warning("MQTT %s:%d: cannot connect (%s); retrying with backoff up to %.1f s",
                                      cfg.host, cfg.port, err or type(err).__name__, cfg.reconnect_max_s)
                else:
                    self._log.debug("MQTT %s:%d: attempt %d failed: %s", cfg.host, cfg.port, failures + 1, err)
            except* Exception as eg:  # a bug here must not end the side channel, nor reach flight
                self._log.error("MQTT: unexpected error, reconnecting", exc_info=eg.exceptions[0])
            finally:
                self._connected.clear()
            if self._session_was_up:  # a fresh outage: backoff from the start; already reported
                delays = backoff_delays(cfg.reconnect_min_s, cfg.reconnect_max_s, self._rng)
                failures = 1
            else:
                failures += 1
            await asyncio.sleep(next(delays))

    def _client(self) -> aiomqtt.Client:
        cfg = self._cfg
        props = Properties(PacketTypes.CONNECT)
        props.MaximumPacketSize = self.max_packet_size  # the broker drops bigger packets: never buffered here
        client = aiomqtt.Client(
            cfg.host, cfg.port,
            username=cfg.username or None, password=self._password if cfg.username else None,
            identifier=cfg.client_id or f"companion-{cfg.vehicle_id}",
            logger=self._log.getChild("paho"),
            protocol=aiomqtt.ProtocolVersion.V5, properties=props,
            will=aiomqtt.Will(self.topics.status, self.offline_payload, qos=1, retain=True),
            clean_start=True, keepalive=cfg.keepalive_s, timeout=cfg.connect_timeout_s,
            tls_context=self._tls,
        )
        client._client.connect_timeout = cfg.connect_timeout_s  # TCP connect bound inside paho
        return client

    async def _subscribe(self, client: aiomqtt.Client) -> None:
        # retain-as-published: a retained command keeps its flag even when it is delivered live
        options = SubscribeOptions(qos=1, retainAsPublished=True)
        granted = await client.subscribe(self.topics.cmd, options=options, timeout=self._cfg.publish_timeout_s)
        for rc in granted:
            if getattr(rc, "is_failure", False) or (isinstance(rc, int) and rc >= 0x80):
                raise aiomqtt.MqttError(f"broker refused the subscription to {self.topics.cmd}: {rc} "
                                        "(check the broker's ACL)")

    async def _session(self) -> None:
        cfg = self._cfg
        self._session_was_up = False
        client = self._client()
        async with asyncio.timeout(2.0 * cfg.connect_timeout_s):
            await client.__aenter__()
        try:
            await self._subscribe(client)
            self._session_was_up = True
            self.stats.connects += 1
            self._connected.set()
            self._log.info("MQTT: connected to %s:%d as %s%s", cfg.host, cfg.port,
                           cfg.username or "anonymous", " (TLS)" if self._tls else "")
            self._status_dirty = self._status is not None  # refresh the retained status at once
            self._next_status_t = -math.inf
            # separate loops, not a TaskGroup: a group hands back a loop's error in place of a cancel
            # that meets it, and the link would then reconnect instead of stopping (a shutdown that hangs)
            loops = [asyncio.create_task(self._outbound(client), name="mqtt-outbound"),
                     asyncio.create_task(self._inbound(client), name="mqtt-inbound"),
                     asyncio.create_task(self._saver(), name="mqtt-nonce-saver")]
            try:
                done, _ = await asyncio.wait(loops, return_when=asyncio.FIRST_COMPLETED)
            except asyncio.CancelledError:
                self._connected.clear()
                await _stop(loops)
                with contextlib.suppress(aiomqtt.MqttError, OSError):
                    await client.publish(self.topics.status, self.offline_payload, qos=1, retain=True,
                                         timeout=OFFLINE_PUBLISH_TIMEOUT_S)
                raise
            await _stop(loops)
            for t in done:
                if (exc := t.exception()) is not None:
                    raise exc
            raise aiomqtt.MqttError(f"{next(iter(done)).get_name()} ended")
        finally:
            self._connected.clear()
            self._drop(len(self._held), "the link went down before their nonces were saved")
            self._held.clear()
            with contextlib.suppress(aiomqtt.MqttError, OSError):
                await client.__aexit__(None, None, None)

    async def _outbound(self, client: aiomqtt.Client) -> None:
        cfg = self._cfg
        period = 1.0 / cfg.status_rate_hz
        while True:
            self._wakeup.clear()
            if self._events:
                payload = self._events.popleft()
                try:
                    await client.publish(self.topics.event, payload, qos=1, timeout=cfg.publish_timeout_s)
                except BaseException:
                    if len(self._events) < cfg.queue_size:
                        self._events.appendleft(payload)  # resent after the reconnect
                    else:
                        self.stats.events_dropped += 1
                    raise
                self.stats.events_published += 1
                continue
            now = self._clock()
            if self._status_dirty and self._status is not None and now >= self._next_status_t:
                payload, self._status_dirty = self._status, False
                try:
                    await client.publish(self.topics.status, payload, qos=1, retain=True,
                                         timeout=cfg.publish_timeout_s)
                except BaseException:
                    self._status_dirty = True
                    raise
                self._next_status_t = now + period
                self.stats.status_published += 1
                continue
            wait = self._next_status_t - now if self._status_dirty else period
            try:
                async with asyncio.timeout(max(wait, 1e-3)):
                    await self._wakeup.wait()
            except TimeoutError:
                pass

    async def _inbound(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            if message.topic.matches(self.topics.cmd):
                self._on_command(message.payload, bool(message.retain))

    async def _saver(self) -> None:
        """Write the seen nonces off the event loop, then release the commands that waited for it.

        Writes coalesce (commands accepted during a write go out with the next one); an abort does
        not wait for any write: it is acted on at once, its nonce saved with the next write."""
        while True:
            await self._save_wanted.wait()
            self._save_wanted.clear()
            batch, self._held, aborts = self._held, [], self._aborts
            data = self._nonces.snapshot()
            try:
                await asyncio.to_thread(self._nonces.write, data)
            except OSError as e:
                self.stats.commands_rejected += len(batch)
                self.stats.rejected["unsaved"] += len(batch)
                self._limited.warning("nonce-save", "MQTT: cannot write mqtt.nonce_file %s (%s); %d command(s) "
                                      "refused", self._cfg.nonce_file, e.strerror or e, len(batch))
                continue
            except BaseException:
                if aborts == self._aborts:
                    self._held[:0] = batch  # accounted for when the session ends
                raise
            if aborts != self._aborts:  # an abort arrived during the write: it supersedes this batch
                self._drop(len(batch), "superseded by an abort")
                continue
            for command in batch:
                self._enqueue(command)


# ---------------------------------------------------------------- command line

def main(argv: Sequence[str] | None = None) -> int:
    """``python -m companion.io.mqtt sign|verify --key FILE JSON``: sign a command, or check one."""
    ap = argparse.ArgumentParser(prog="python -m companion.io.mqtt",
                                 description="Sign a ground-link command, or check a signed one.")
    sub = ap.add_subparsers(dest="action", required=True)
    sp = sub.add_parser("sign", help="print the command with ts, nonce and sig added")
    vp = sub.add_parser("verify", help="check a signed command's signature, shape and age")
    for p in (sp, vp):
        p.add_argument("--key", required=True, help="the command key file (mode 0600)")
    sp.add_argument("command", help='the command as JSON, e.g. \'{"cmd": "abort", "reason": "test"}\'')
    vp.add_argument("payload", help="the signed command as sent")
    vp.add_argument("--max-age", type=float, default=30.0, help="replay window, s (default 30)")
    args = ap.parse_args(argv)
    try:
        key = load_command_key(args.key, "--key")
        if args.action == "sign":
            try:
                doc = json.loads(args.command)
            except ValueError as e:
                raise CommandRejected(f"not JSON: {e}", "malformed") from None
            if not isinstance(doc, dict):
                raise CommandRejected("not a JSON object", "malformed")
            sys.stdout.write(sign_command(doc, key).decode() + "\n")
        else:
            cmd = parse_command(args.payload.encode(), max_bytes=len(args.payload.encode()), key=key,
                                max_age_s=args.max_age)
            sys.stdout.write(f"ok: {cmd.cmd}, ts {cmd.ts}, nonce {cmd.nonce}\n")
    except GroundLinkError as e:
        sys.stderr.write(f"{ap.prog} {args.action}: {e}\n")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
