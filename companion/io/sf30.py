"""LightWare SF30 laser rangefinder on a serial port (the `Rangefinder` port).

Two output formats are understood (RangefinderConfig.protocol):

- ``binary``: the SF30 serial port's native output. Each reading is two bytes, high byte first;
  the high byte has bit 7 set, the low byte has bit 7 clear, and the remaining 7 + 7 bits form a
  14-bit distance in centimetres: ``cm = (high & 0x7F) * 128 + (low & 0x7F)`` (0 … 163.83 m).
  A low byte without a preceding high byte, or a high byte followed by another high byte, is a
  framing error and is dropped.
- ``ascii``: LightWare's text distance stream, one reading per line in metres, e.g. ``12.34\\r\\n``
  or ``12.34 m\\r\\n`` (the unit is optional; CR, LF or CRLF end a line). Anything else on a line
  (letters, ``nan``, exponents, bytes above 0x7F, lines longer than 32 bytes) is garbage.
- ``auto``: both decoders watch the stream; the one that decodes 3 frames in a row while the other
  decodes none is used until the other one does the same.

Validation: a decoded distance that is non-finite, not above zero, or outside
[RangefinderConfig.min_m, RangefinderConfig.max_m] is *rejected*: it is passed on as
``Range(valid=False, metres=nan)`` (the sensor is alive but has no usable reading, e.g. the
lost-signal values the SF30 sends beyond its range). A valid Range is always finite and in range.

Silence: when no reading arrives for ``silence_s``, ``ranges()`` yields ``Range(valid=False)``
once per ``silence_s`` for as long as the silence lasts, so the consumer's staleness logic keeps
running; the iterator itself never raises for a silent or missing sensor. When no byte at all
arrives for ``reconnect_s`` the port is closed and reopened; a port that fails to open (or
disappears, e.g. a USB adapter unplugged) is retried every ``reconnect_s``. Each condition is
logged once when it starts and once when it ends, plus a rate summary every ``summary_s``.

Bursts: every serial chunk is decoded as it arrives (timestamped with ``time.monotonic()`` at
arrival); only the newest reading is kept, so a slow consumer gets the newest value, never a
backlog.
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Literal

import serial
import serial_asyncio

from companion.config import RangefinderConfig
from companion.errors import SensorError
from companion.types import Range

_LOG = logging.getLogger(__name__)

Sf30Format = Literal["binary", "ascii", "auto"]

MAX_LINE_BYTES = 32
"""An ASCII line longer than this is garbage (a real reading is at most ~10 bytes)."""
AUTO_LOCK_FRAMES = 3
"""Consecutive frames one decoder must decode (and the other none) before auto mode uses it."""
OPEN_TIMEOUT_S = 2.0
"""Time allowed for opening the serial port."""
_ASCII_READING = re.compile(rb"^\s*([+-]?\d{1,5}(?:\.\d{1,4})?)\s*(?:m)?\s*$")


@dataclass(frozen=True, slots=True)
class Sf30Reading:
    """One decoded frame. `metres` is the decoded value (also when rejected); `reason` says why not valid."""

    metres: float
    valid: bool
    reason: str = ""


class _BinaryDecoder:
    def __init__(self) -> None:
        self.high: int | None = None
        self.garbage = 0

    def reset(self) -> None:
        self.high = None

    def byte(self, b: int) -> int | None:
        """Feed one byte; return a distance in cm when a frame completes."""
        if b & 0x80:
            if self.high is not None:
                self.garbage += 1  # two high bytes in a row: the first one lost its low byte
            self.high = b
            return None
        if self.high is None:
            self.garbage += 1  # low byte without a high byte
            return None
        cm = ((self.high & 0x7F) << 7) | b
        self.high = None
        return cm


class _AsciiDecoder:
    def __init__(self) -> None:
        self.buf = bytearray()
        self.overflow = False
        self.garbage = 0

    def reset(self) -> None:
        self.buf.clear()
        self.overflow = False

    def byte(self, b: int) -> float | None:
        """Feed one byte; return a distance in metres when a well-formed line completes."""
        if b in (0x0A, 0x0D):
            line, overflow = bytes(self.buf), self.overflow
            self.reset()
            if overflow:
                return None
            if not line.strip():
                return None  # empty line, e.g. the LF of a CRLF
            m = _ASCII_READING.match(line)
            if m is None:
                self.garbage += len(line)
                return None
            return float(m.group(1))
        if self.overflow:
            self.garbage += 1
            return None
        self.buf.append(b)
        if len(self.buf) > MAX_LINE_BYTES:
            self.garbage += len(self.buf)
            self.buf.clear()
            self.overflow = True
        return None


class SF30Parser:
    """Pure decoder of the SF30 byte stream: bytes in, validated readings out. No I/O, no clock."""

    def __init__(self, *, min_m: float, max_m: float, protocol: Sf30Format = "binary",
                 logger: logging.Logger | None = None) -> None:
        if not (math.isfinite(min_m) and math.isfinite(max_m) and 0.0 <= min_m < max_m):
            raise SensorError(f"SF30: invalid range limits min_m={min_m!r} max_m={max_m!r}")
        if protocol not in ("binary", "ascii", "auto"):
            raise SensorError(f"SF30: unknown protocol {protocol!r} (binary, ascii or auto)")
        self.min_m = float(min_m)
        self.max_m = float(max_m)
        self.protocol: Sf30Format = protocol
        self._log = logger or _LOG
        self._bin = _BinaryDecoder()
        self._asc = _AsciiDecoder()
        self._active: Literal["binary", "ascii"] | None = None if protocol == "auto" else protocol
        self._streak = {"binary": 0, "ascii": 0}
        self.accepted = 0
        self.rejected: Counter[str] = Counter()

    @property
    def active(self) -> Literal["binary", "ascii"] | None:
        """The format being decoded (None while `auto` has not yet recognised one)."""
        return self._active

    @property
    def garbage_bytes(self) -> int:
        """Bytes dropped because they did not form a frame of the format in use."""
        if self._active == "binary":
            return self._bin.garbage
        if self._active == "ascii":
            return self._asc.garbage
        return min(self._bin.garbage, self._asc.garbage)

    def reset(self) -> None:
        """Forget partial frames (after a reconnect); keeps the statistics and the detected format."""
        self._bin.reset()
        self._asc.reset()

    def validate(self, metres: float) -> Sf30Reading:
        """Judge one decoded distance against the configured limits."""
        if not math.isfinite(metres):
            reason = "non-finite"
        elif metres <= 0.0:
            reason = "not positive"
        elif metres < self.min_m:
            reason = "below min_m"
        elif metres > self.max_m:
            reason = "above max_m"
        else:
            self.accepted += 1
            return Sf30Reading(metres, True)
        self.rejected[reason] += 1
        return Sf30Reading(metres, False, reason)

    def feed(self, data: bytes) -> list[Sf30Reading]:
        """Decode a chunk (any split of the stream is fine); return its readings, oldest first."""
        out: list[Sf30Reading] = []
        mode = self.protocol
        for b in data:
            if mode == "binary":
                cm = self._bin.byte(b)
                if cm is not None:
                    out.append(self.validate(cm / 100.0))
            elif mode == "ascii":
                m = self._asc.byte(b)
                if m is not None:
                    out.append(self.validate(m))
            else:
                cm = self._bin.byte(b)
                if cm is not None:
                    self._detected("binary", cm / 100.0, out)
                m = self._asc.byte(b)
                if m is not None:
                    self._detected("ascii", m, out)
        return out

    def _detected(self, kind: Literal["binary", "ascii"], metres: float, out: list[Sf30Reading]) -> None:
        other: Literal["binary", "ascii"] = "ascii" if kind == "binary" else "binary"
        self._streak[kind] += 1
        self._streak[other] = 0
        if self._active != kind and self._streak[kind] >= AUTO_LOCK_FRAMES:
            self._log.info("SF30: %s output recognised", kind)
            self._active = kind
        if self._active == kind:
            out.append(self.validate(metres))


class _SerialProtocol(asyncio.Protocol):
    """Forwards one serial connection's events to its SF30Rangefinder."""

    def __init__(self, owner: SF30Rangefinder) -> None:
        self._owner = owner

    def data_received(self, data: bytes) -> None:
        self._owner._on_data(self, data)

    def connection_lost(self, exc: Exception | None) -> None:
        self._owner._on_lost(self, exc)


class SF30Rangefinder:
    """The SF30 on a serial port, as an async iterator of `Range` (see the module docstring).

    One consumer iterates `ranges()`; `close()` ends the iteration and releases the port.
    """

    def __init__(self, config: RangefinderConfig, *, port: str | None = None,
                 logger: logging.Logger | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._cfg = config
        self._port = port if port is not None else config.port
        self._log = logger or _LOG
        self._clock = clock
        self.parser = SF30Parser(min_m=config.min_m, max_m=config.max_m, protocol=config.protocol,
                                 logger=self._log)
        self._transport: asyncio.BaseTransport | None = None
        self._proto: _SerialProtocol | None = None
        self._lost = asyncio.Event()
        self._new = asyncio.Event()
        self._latest: Range | None = None
        self._last_byte_t = -math.inf
        self._next_open_t = -math.inf
        self._closed = False
        self._iterating = False
        # latched conditions, each logged once when entered and once when left
        self._open_failing = False
        self._no_data = False
        self._silent_since: float | None = None
        # statistics
        self.connects = 0
        self.disconnects = 0
        self.bytes_received = 0
        self._summary_t = clock()
        self._summary_counts = (0, 0)

    @property
    def connected(self) -> bool:
        """True while the serial port is open."""
        return self._transport is not None

    # ---- serial callbacks (run on the event loop) ----
    def _on_data(self, proto: _SerialProtocol, data: bytes) -> None:
        if proto is not self._proto:
            return
        now = self._clock()
        self._last_byte_t = now
        self.bytes_received += len(data)
        if self._no_data:
            self._no_data = False
            self._log.info("SF30 %s: data again", self._port)
        readings = self.parser.feed(data)
        if readings:
            r = readings[-1]
            self._latest = Range(now, r.metres if r.valid else math.nan, r.valid, self._cfg.max_m)
            self._new.set()

    def _on_lost(self, proto: _SerialProtocol, exc: Exception | None) -> None:
        if proto is not self._proto:
            self._lost.set()
            return
        self._transport = None
        self._proto = None
        self.disconnects += 1
        self._next_open_t = self._clock()  # try again at once, then every reconnect_s
        if not self._closed:
            self._log.warning("SF30 %s: connection lost (%s); reconnecting", self._port, exc or "closed")
        self._lost.set()
        self._new.set()

    # ---- connection management ----
    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(OPEN_TIMEOUT_S):
                transport, proto = await serial_asyncio.create_serial_connection(
                    loop, lambda: _SerialProtocol(self), self._port, baudrate=self._cfg.baud)
        except (serial.SerialException, OSError, ValueError, TimeoutError) as e:
            self._next_open_t = self._clock() + self._cfg.reconnect_s
            if not self._open_failing:
                self._log.warning("SF30 %s: cannot open (%s); retrying every %.1f s",
                                  self._port, e, self._cfg.reconnect_s)
                self._open_failing = True
            return
        if self._closed:
            transport.close()
            return
        self._transport, self._proto = transport, proto
        self.parser.reset()
        self._last_byte_t = self._clock()
        self.connects += 1
        self._open_failing = False
        self._log.log(logging.DEBUG if self._no_data else logging.INFO, "SF30 %s: open at %d baud (%s output)",
                      self._port, self._cfg.baud, self._cfg.protocol)

    def _drop(self) -> None:
        """Close the current connection (its connection_lost is then ignored)."""
        transport, self._transport, self._proto = self._transport, None, None
        if transport is not None:
            self._lost.clear()
            transport.close()

    # ---- the port ----
    async def ranges(self) -> AsyncIterator[Range]:
        """Newest reading as it arrives; Range(valid=False) once per silence_s while silent."""
        if self._iterating:
            raise SensorError("SF30: ranges() is already being iterated")
        self._iterating = True
        try:
            last_yield_t = self._clock()
            while not self._closed:
                now = self._clock()
                if self._transport is None and now >= self._next_open_t:
                    await self._open()
                    continue
                if self._transport is not None and now - self._last_byte_t > self._cfg.reconnect_s:
                    if not self._no_data:
                        self._log.warning("SF30 %s: no data for %.1f s; reopening the port every %.1f s",
                                          self._port, now - self._last_byte_t, self._cfg.reconnect_s)
                        self._no_data = True
                    self.disconnects += 1
                    self._drop()
                    self._next_open_t = now
                    continue
                deadline = last_yield_t + self._cfg.silence_s
                if self._transport is not None:
                    deadline = min(deadline, self._last_byte_t + self._cfg.reconnect_s + 1e-3)
                else:
                    deadline = min(deadline, self._next_open_t)
                if self._latest is None:
                    # callbacks run only while we await, so clear-then-wait cannot miss a reading
                    self._new.clear()
                    try:
                        async with asyncio.timeout(max(0.0, deadline - now)):
                            await self._new.wait()
                    except TimeoutError:
                        pass
                now = self._clock()
                r, self._latest = self._latest, None
                self._new.clear()
                if r is not None:
                    if self._silent_since is not None:
                        self._log.info("SF30 %s: readings resumed after %.1f s", self._port,
                                       now - self._silent_since)
                        self._silent_since = None
                    last_yield_t = now
                    self._maybe_summary(now)
                    yield r
                elif now - last_yield_t >= self._cfg.silence_s and not self._closed:
                    if self._silent_since is None:
                        self._silent_since = last_yield_t
                        self._log.warning("SF30 %s: no reading for %.2f s; reporting invalid ranges",
                                          self._port, now - last_yield_t)
                    last_yield_t = now
                    self._maybe_summary(now)
                    yield Range(now, math.nan, False, self._cfg.max_m)
        finally:
            self._iterating = False

    def _maybe_summary(self, now: float) -> None:
        dt = now - self._summary_t
        if dt < self._cfg.summary_s:
            return
        acc, rej = self.parser.accepted, sum(self.parser.rejected.values())
        a0, r0 = self._summary_counts
        self._log.info("SF30 %s: %.1f valid/s, %.1f rejected/s %s, %d garbage bytes, %d reconnects",
                       self._port, (acc - a0) / dt, (rej - r0) / dt, dict(self.parser.rejected),
                       self.parser.garbage_bytes, self.disconnects)
        self._summary_t = now
        self._summary_counts = (acc, rej)

    async def close(self) -> None:
        """Stop the iteration and release the serial port."""
        self._closed = True
        had = self._transport is not None
        self._drop()
        self._new.set()
        if had:
            try:
                async with asyncio.timeout(1.0):
                    await self._lost.wait()
            except TimeoutError:
                self._log.warning("SF30 %s: port did not close within 1 s", self._port)
