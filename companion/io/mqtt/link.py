"""`GroundLink`: status, events and verified commands between the companion and the ground over one
MQTT v5 connection (aiomqtt), reconnecting on its own and never delaying flight. The package's
docstring (companion.io.mqtt) describes the topics and the rules."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import enum
import json
import logging
import math
import random
import ssl
import time
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import Any

import aiomqtt
import numpy as np
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.subscribeoptions import SubscribeOptions

from companion.config import MqttConfig
from companion.errors import CommandRejected, GroundLinkError
from companion.ground_commands import AbortCommand, GroundCommand
from companion.io.mqtt.broker import (
    PACKET_OVERHEAD_BYTES,
    VEHICLE_ID,
    Topics,
    backoff_delays,
    broker_password,
    check_authentication,
    is_loopback,
    tls_context,
)
from companion.io.mqtt.commands import load_command_key, parse_command
from companion.io.mqtt.nonces import NonceStore

_LOG = logging.getLogger("companion.io.mqtt")

COMMAND_QUEUE_SIZE = 16
"""Accepted commands other than abort buffered for `commands()`; beyond that the oldest is dropped."""
RECENT_COMMAND_IDS = 64
"""Unsigned mode only: command ids remembered to drop QoS 1 redeliveries of the same command."""
REJECT_LOG_INTERVAL_S = 10.0
"""Rejected commands and dropped messages are logged at most this often (with a count)."""
OFFLINE_PUBLISH_TIMEOUT_S = 1.0
"""Time allowed, at shutdown, for the final offline status."""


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


@dataclasses.dataclass
class LinkStats:
    """What the link has done since it was made (counts; `rejected` by reason)."""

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


class GroundLink:
    """Status, events and commands between the companion and the ground over one MQTT connection."""

    def __init__(self, config: MqttConfig, *, logger: logging.Logger | None = None,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time,
                 rng: random.Random | None = None) -> None:
        if not VEHICLE_ID.match(config.vehicle_id):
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
            self._password = broker_password(config)
            check_authentication(config, self._password)
            self._tls = tls_context(config)
            if self._password and not self._tls and not is_loopback(config.host):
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
