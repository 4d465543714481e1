"""SF30 rangefinder: the pure parser (examples, properties, fuzz) and the serial driver through a pty."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import tty
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import RangefinderConfig
from companion.io.sf30 import SF30Parser, SF30Rangefinder
from companion.ports import Rangefinder, SensorError
from companion.types import Range

MIN_M, MAX_M = 0.2, 100.0


def binary(cm: int) -> bytes:
    """Encode a distance the way the SF30 serial port sends it."""
    assert 0 <= cm < 1 << 14
    return bytes([0x80 | (cm >> 7), cm & 0x7F])


def parser(protocol: str = "binary") -> SF30Parser:
    return SF30Parser(min_m=MIN_M, max_m=MAX_M, protocol=protocol)  # type: ignore[arg-type]


def values(readings: list) -> list[tuple[float, bool]]:
    return [(round(r.metres, 4), r.valid) for r in readings]


# ---------------------------------------------------------------- parser examples

def test_binary_frames_decode_per_manual_formula() -> None:
    p = parser("binary")
    # 1234 cm: high = 0x80 | 9, low = 82  ->  (9 * 128 + 82) / 100 = 12.34 m
    assert binary(1234) == b"\x89\x52"
    assert values(p.feed(b"\x89\x52" + binary(150) + binary(9999))) == [(12.34, True), (1.5, True), (99.99, True)]


def test_binary_framing_errors_are_dropped() -> None:
    p = parser("binary")
    # orphan low byte, then a high byte that loses its low byte to a second high byte
    out = p.feed(b"\x12" + b"\x85" + binary(300))
    assert values(out) == [(3.0, True)]
    assert p.garbage_bytes == 2


def test_binary_rejects_out_of_range_and_zero() -> None:
    p = parser("binary")
    out = p.feed(binary(0) + binary(10) + binary(13000) + binary(16383) + binary(20))
    assert [r.valid for r in out] == [False, False, False, False, True]
    assert [r.reason for r in out[:4]] == ["not positive", "below min_m", "above max_m", "above max_m"]
    assert p.accepted == 1 and sum(p.rejected.values()) == 4


def test_ascii_lines_with_and_without_unit() -> None:
    p = parser("ascii")
    out = p.feed(b"12.34 m\r\n5.00\r\n7.5m\n 42.1 m \r3\r\n")
    assert values(out) == [(12.34, True), (5.0, True), (7.5, True), (42.1, True), (3.0, True)]


def test_ascii_garbage_and_non_finite_lines_give_no_reading() -> None:
    p = parser("ascii")
    out = p.feed(b"nan m\r\ninf\r\n1e3\r\n12,5\r\nhello\r\n\xff\xfe1.0\r\n" + b"9" * 40 + b"\r\n-1.00\r\n2.50 m\r\n")
    # only "-1.00" (lost-signal style, rejected) and "2.50 m" are readings
    assert values(out) == [(-1.0, False), (2.5, True)]
    assert p.garbage_bytes > 40


def test_ascii_partial_lines_across_chunks() -> None:
    p = parser("ascii")
    got = []
    for b in b"12.34 m\r\n":
        got += p.feed(bytes([b]))
    assert values(got) == [(12.34, True)]


def test_auto_detects_each_format_and_switches() -> None:
    p = parser("auto")
    assert p.active is None
    out = p.feed(b"".join(binary(cm) for cm in (100, 200, 300, 400)))
    assert p.active == "binary"
    assert values(out) == [(3.0, True), (4.0, True)]  # the first frames only served recognition
    # the leading CRLF ends the "line" of leftover binary bytes the ASCII decoder has been collecting
    out = p.feed(b"\r\n1.00\r\n2.00\r\n3.00\r\n4.00\r\n")
    assert p.active == "ascii"
    assert values(out) == [(3.0, True), (4.0, True)]


def test_invalid_limits_refused() -> None:
    with pytest.raises(SensorError, match="min_m"):
        SF30Parser(min_m=5.0, max_m=1.0)
    with pytest.raises(SensorError, match="protocol"):
        SF30Parser(min_m=0.1, max_m=1.0, protocol="morse")  # type: ignore[arg-type]


# ---------------------------------------------------------------- parser properties and fuzz

chunkings = st.lists(st.integers(min_value=1, max_value=64), min_size=1, max_size=50)


def feed_in_chunks(p: SF30Parser, data: bytes, sizes: list[int]) -> list:
    out, i, k = [], 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        out += p.feed(data[i:i + n])
        i, k = i + n, k + 1
    return out


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=600), sizes=chunkings, protocol=st.sampled_from(["binary", "ascii", "auto"]),
       limits=st.tuples(st.floats(0.0, 10.0), st.floats(0.5, 200.0)).filter(lambda t: t[0] < t[1]))
def test_fuzz_no_exception_and_no_invalid_range_passed_on(data: bytes, sizes: list[int], protocol: str,
                                                           limits: tuple[float, float]) -> None:
    lo, hi = limits
    p = SF30Parser(min_m=lo, max_m=hi, protocol=protocol)  # type: ignore[arg-type]
    out = feed_in_chunks(p, data, sizes)
    for r in out:
        ok = math.isfinite(r.metres) and r.metres > 0.0 and lo <= r.metres <= hi
        assert r.valid == ok, r
    assert p.accepted == sum(r.valid for r in out)


@settings(max_examples=200, deadline=None)
@given(cms=st.lists(st.integers(0, (1 << 14) - 1), max_size=80), sizes=chunkings)
def test_binary_round_trip_is_independent_of_chunking(cms: list[int], sizes: list[int]) -> None:
    data = b"".join(binary(c) for c in cms)
    out = feed_in_chunks(parser("binary"), data, sizes)
    assert [round(r.metres * 100) for r in out] == cms
    assert [r.valid for r in out] == [MIN_M <= c / 100 <= MAX_M and c > 0 for c in cms]


@settings(max_examples=200, deadline=None)
@given(cms=st.lists(st.integers(0, 99999), max_size=40), sizes=chunkings,
       junk=st.lists(st.binary(max_size=20).filter(lambda b: b"\r" not in b and b"\n" not in b), max_size=40))
def test_ascii_round_trip_with_garbage_lines(cms: list[int], sizes: list[int], junk: list[bytes]) -> None:
    lines = []
    for i, c in enumerate(cms):
        if i < len(junk):
            lines.append(b"x" + junk[i] + b"\r\n")  # a leading letter makes it garbage whatever follows
        lines.append(b"%d.%02d%s\r\n" % (c // 100, c % 100, b" m" if i % 2 else b""))
    out = feed_in_chunks(parser("ascii"), b"".join(lines), sizes)
    assert [round(r.metres * 100) for r in out] == cms


# ---------------------------------------------------------------- driver through a pty

class FakeSF30:
    """A pty pair standing in for the sensor. `path` is a symlink that survives unplug/replug."""

    def __init__(self, tmp_path: Path) -> None:
        self.path = tmp_path / "ttySF30"
        self.master: int | None = None
        self.slave: int | None = None

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self.path.symlink_to(os.ttyname(self.slave))

    def unplug(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def write(self, data: bytes) -> None:
        assert self.master is not None
        os.write(self.master, data)


@pytest.fixture
def sensor(tmp_path: Path) -> AsyncIterator[FakeSF30]:
    s = FakeSF30(tmp_path)
    s.plug()
    yield s  # type: ignore[misc]
    s.unplug()


class Consumer:
    """Iterates ranges() in a task and hands the readings to the test."""

    def __init__(self, rf: SF30Rangefinder) -> None:
        self.rf = rf
        self.q: asyncio.Queue[Range] = asyncio.Queue()
        self.all: list[Range] = []
        self.task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        async for r in self.rf.ranges():
            self.all.append(r)
            self.q.put_nowait(r)

    async def next(self, pred: Callable[[Range], bool] = lambda r: r.valid, timeout: float = 3.0) -> Range:
        async with asyncio.timeout(timeout):
            while True:
                r = await self.q.get()
                if pred(r):
                    return r

    def drain(self) -> None:
        while not self.q.empty():
            self.q.get_nowait()

    async def stop(self) -> None:
        await self.rf.close()
        async with asyncio.timeout(3.0):
            await self.task


async def until(cond: Callable[[], bool], timeout: float = 3.0) -> None:
    async with asyncio.timeout(timeout):
        while not cond():
            await asyncio.sleep(0.01)


def make(sensor: FakeSF30, **kw: object) -> SF30Rangefinder:
    cfg = RangefinderConfig(kind="sf30", port=str(sensor.path), min_m=MIN_M, max_m=MAX_M,
                            **{"silence_s": 0.15, "reconnect_s": 2.0, **kw})  # type: ignore[arg-type]
    return SF30Rangefinder(cfg)


pytestmark = pytest.mark.timeout(30)


async def test_driver_implements_the_port(sensor: FakeSF30) -> None:
    rf = make(sensor)
    assert isinstance(rf, Rangefinder)
    await rf.close()


@pytest.mark.parametrize("protocol", ["binary", "ascii", "auto"])
async def test_clean_stream(sensor: FakeSF30, protocol: str) -> None:
    c = Consumer(make(sensor, protocol=protocol))
    await until(lambda: c.rf.connected)
    frame = binary if protocol == "binary" else (lambda cm: b"%d.%02d m\r\n" % (cm // 100, cm % 100))
    if protocol == "auto":
        sensor.write(b"1.00\r\n2.00\r\n3.00\r\n")  # recognition
        await c.next()
    for cm in (150, 1234, 9999, 20):
        before = c.rf._clock()
        sensor.write(frame(cm))
        r = await c.next()
        assert r.metres == pytest.approx(cm / 100) and r.valid and r.usable
        assert before <= r.t <= c.rf._clock()
    await c.stop()


async def test_garbage_bytes_never_pass_as_readings(sensor: FakeSF30) -> None:
    c = Consumer(make(sensor, protocol="ascii"))
    await until(lambda: c.rf.connected)
    sensor.write(b"\xff\xfe\x00garbage\r\nnan m\r\n1e9\r\n" + b"7" * 100 + b"\r\n")
    sensor.write(b"3.21 m\r\n")
    r = await c.next()
    assert r.metres == pytest.approx(3.21)
    assert all(x.usable == x.valid and (not x.valid or MIN_M <= x.metres <= MAX_M) for x in c.all)
    await c.stop()


async def test_binary_garbage_then_valid(sensor: FakeSF30) -> None:
    c = Consumer(make(sensor, protocol="binary"))
    await until(lambda: c.rf.connected)
    sensor.write(b"\x01\x02\x03\x81\x82" + binary(4321))
    r = await c.next()
    assert r.metres == pytest.approx(43.21)
    await c.stop()


async def test_partial_lines_are_assembled(sensor: FakeSF30) -> None:
    c = Consumer(make(sensor, protocol="ascii", silence_s=1.0))
    await until(lambda: c.rf.connected)
    for b in b"12.34 m\r\n":
        sensor.write(bytes([b]))
        await asyncio.sleep(0.005)
    r = await c.next()
    assert r.metres == pytest.approx(12.34)
    assert [x.metres for x in c.all if x.valid] == [pytest.approx(12.34)]
    await c.stop()


@pytest.mark.parametrize("protocol", ["binary", "ascii"])
async def test_burst_gives_newest_not_backlog(sensor: FakeSF30, protocol: str) -> None:
    c = Consumer(make(sensor, protocol=protocol))
    await until(lambda: c.rf.connected)
    cms = list(range(300, 400))
    if protocol == "binary":
        data = b"".join(binary(cm) for cm in cms)
    else:
        data = b"".join(b"%d.%02d\r\n" % (cm // 100, cm % 100) for cm in cms)
    sensor.write(data)
    await c.next(lambda r: r.valid and r.metres == pytest.approx(3.99))
    valid = [x for x in c.all if x.valid]
    assert len(valid) < len(cms) // 4  # one reading per received chunk, not one per frame
    assert [round(x.metres * 100) for x in valid] == sorted(round(x.metres * 100) for x in valid)
    await c.stop()


async def test_out_of_range_values_passed_on_as_invalid(sensor: FakeSF30) -> None:
    c = Consumer(make(sensor, protocol="binary", silence_s=5.0))
    await until(lambda: c.rf.connected)
    for cm in (13000, 5, 0):
        sensor.write(binary(cm))
        r = await c.next(lambda r: True)
        assert not r.valid and not r.usable and math.isnan(r.metres)
    sensor.write(binary(250))
    assert (await c.next()).metres == pytest.approx(2.5)
    await c.stop()


async def test_silence_gives_invalid_ranges_then_recovers(sensor: FakeSF30, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="companion.io.sf30")
    c = Consumer(make(sensor, protocol="binary", silence_s=0.1))
    await until(lambda: c.rf.connected)
    sensor.write(binary(500))
    await c.next()
    c.drain()
    invalid = [await c.next(lambda r: not r.valid, timeout=1.0) for _ in range(3)]
    assert all(math.isnan(r.metres) for r in invalid)
    assert invalid[0].t < invalid[1].t < invalid[2].t
    sensor.write(binary(600))
    assert (await c.next()).metres == pytest.approx(6.0)
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("no reading for" in m for m in msgs) == 1  # said once, not per invalid range
    assert sum("readings resumed" in m for m in msgs) == 1
    await c.stop()


async def test_disconnect_and_reconnect(sensor: FakeSF30, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="companion.io.sf30")
    c = Consumer(make(sensor, protocol="ascii", reconnect_s=0.2, silence_s=0.1))
    await until(lambda: c.rf.connected)
    sensor.write(b"1.50\r\n")
    assert (await c.next()).metres == pytest.approx(1.5)
    sensor.unplug()
    await until(lambda: not c.rf.connected)
    await c.next(lambda r: not r.valid, timeout=1.0)  # the consumer keeps getting (invalid) ranges
    await asyncio.sleep(0.5)  # a few failed reopen attempts
    sensor.plug()
    await until(lambda: c.rf.connects == 2)
    c.drain()
    sensor.write(b"2.75 m\r\n")
    assert (await c.next()).metres == pytest.approx(2.75)
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("connection lost" in m for m in msgs) == 1
    assert sum("cannot open" in m for m in msgs) == 1  # repeated failures are logged once
    await c.stop()


async def test_port_absent_at_start(tmp_path: Path) -> None:
    s = FakeSF30(tmp_path)
    c = Consumer(make(s, reconnect_s=0.1))
    r = await c.next(lambda r: True, timeout=1.0)
    assert not r.valid and not c.rf.connected
    s.plug()
    try:
        await until(lambda: c.rf.connected)
        s.write(binary(777))
        assert (await c.next()).metres == pytest.approx(7.77)
        await c.stop()
    finally:
        s.unplug()


async def test_port_without_data_is_reopened(sensor: FakeSF30) -> None:
    c = Consumer(make(sensor, reconnect_s=0.2))
    await until(lambda: c.rf.connected)
    await until(lambda: c.rf.connects >= 3, timeout=3.0)
    await until(lambda: c.rf.connected)
    sensor.write(binary(1000))
    assert (await c.next()).metres == pytest.approx(10.0)
    await c.stop()


async def test_close_ends_iteration_and_releases_port(sensor: FakeSF30) -> None:
    c = Consumer(make(sensor))
    await until(lambda: c.rf.connected)
    await c.stop()
    assert c.task.done() and not c.rf.connected


async def test_single_consumer(sensor: FakeSF30) -> None:
    rf = make(sensor)
    it = rf.ranges().__aiter__()
    first = asyncio.create_task(it.__anext__())
    await asyncio.sleep(0.05)
    with pytest.raises(SensorError, match="already"):
        await rf.ranges().__anext__()
    await rf.close()
    with contextlib.suppress(StopAsyncIteration):
        await asyncio.wait_for(first, 2.0)
