"""Faults end with the vehicle safe and the records whole.

Units: the hand-off process (companion.landing.handoff), the recorder on a failing disk, the camera and
rangefinder readers that come back, abort ahead of a flood. Flights: a few cells of the fault matrix
(companion.experiments.safety; `companion experiment safety` flies all of them into docs/safety.md), and
a real SIGTERM to `companion sim`.
"""

from __future__ import annotations

import asyncio
import errno
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from companion.app import CommandIntake, Liveness, NewestFrame
from companion.app.recorder import FlightRecorder, open_file
from companion.config import Config, RecordConfig
from companion.experiments import safety
from companion.experiments.runner import run_spec
from companion.ground_commands import AbortCommand, ClearTeachCommand, StartCommand
from companion.landing.handoff import Do, HandOff
from companion.landing.machine import Command
from companion.types import Attitude, FlightMode, Frame, Ned, VehicleState

ROOT = Path(__file__).resolve().parents[1]
CFG = Config()


def vs(t: float, mode: FlightMode = FlightMode.GUIDED, armed: bool = True, in_air: bool = True) -> VehicleState:
    return VehicleState(t, armed, in_air, mode, Ned(t, 0, 0, -5), Ned(t, 0, 0, 0), Attitude(t, 0, 0, 0))


# ---------------------------------------------------------------- the hand-off process

def test_handoff_repeats_with_backoff_until_the_mode_is_shown() -> None:
    ho = HandOff(CFG, FlightMode.LAND, "abort", 0.0)
    assert ho.step(0.0, vs(0.0)).do is Do.REQUEST
    waits = []
    t = 0.0
    for _ in range(6):
        ho.request_failed(t, "DENIED", link_up=True)
        waits.append(round(ho.next_t - t, 3))
        assert ho.step(t + 0.01, vs(t + 0.01)).do is Do.HOLD  # a hold between tries: never without setpoints
        t = ho.next_t
        assert ho.step(t, vs(t)).do is Do.REQUEST
    assert waits == [0.25, 0.5, 1.0, 2.0, 2.0, 2.0]  # doubling up to safety.handoff_backoff_max_s
    st = ho.step(t + 0.1, vs(t + 0.1, mode=FlightMode.LAND))
    assert ho.done and "LAND confirmed after 6 requests" in st.message


def test_handoff_stops_streaming_while_the_link_is_down_then_asks_again() -> None:
    ho = HandOff(CFG, FlightMode.LAND, "link", 0.0)
    stale = vs(0.0)
    st = ho.step(5.0, stale)  # telemetry 5 s old
    assert st.do is Do.STOP_STREAM and "GUIDED timeout" in st.message and not ho.streaming
    assert ho.step(5.1, stale).do is Do.REQUEST  # asking costs nothing; it fails at once while down
    ho.request_failed(5.1, "link lost", link_up=False)
    assert ho.refused_since is None  # a dead link is not a refusal
    assert ho.step(9.0, vs(9.0, mode=FlightMode.LAND)).do is Do.NOTHING and ho.done


def test_handoff_lands_by_itself_when_the_autopilot_keeps_refusing() -> None:
    ho = HandOff(CFG, FlightMode.LAND, "abort", 0.0)
    t = 0.0
    seen = set()
    while t < CFG.safety.handoff_guided_land_s + 5.0:
        st = ho.step(t, vs(t))
        seen.add(st.do)
        if st.do is Do.REQUEST:
            ho.request_failed(t, "DENIED", link_up=True)
        t += 0.1
    assert Do.DESCEND in seen
    assert ho.step(t, vs(t, in_air=False)).do is Do.DISARM
    assert ho.step(t + 0.1, vs(t + 0.1, armed=False, in_air=False)).do is Do.NOTHING and ho.done


def test_handoff_leaves_a_pilot_mode_alone() -> None:
    ho = HandOff(CFG, FlightMode.LAND, "abort", 0.0)
    ho.step(0.0, vs(0.0))
    st = ho.step(0.2, vs(0.2, mode=FlightMode.LOITER))
    assert ho.done and "left alone" in st.message


# ---------------------------------------------------------------- records on a failing disk

class Disk:
    """An opener whose files fail with `errno` while `full` is set (after `after` bytes of a write)."""

    def __init__(self) -> None:
        self.full = False
        self.code = errno.ENOSPC

    def open(self, path: Path, mode: str) -> IO[Any]:
        return _Half(open_file(path, mode), self)  # type: ignore[return-value]


class _Half:
    def __init__(self, f: IO[Any], disk: Disk) -> None:
        self.f, self.disk = f, disk

    def write(self, data: Any) -> int:
        if self.disk.full:  # half the line reaches the disk, then it is full
            self.f.write(data[: len(data) // 2])
            self.f.flush()
            raise OSError(self.disk.code, os.strerror(self.disk.code))
        return self.f.write(data)

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        self.f.close()

    def __enter__(self) -> _Half:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.mark.parametrize("code,text", [(errno.ENOSPC, "disk full"), (errno.EROFS, "read-only file system")])
def test_recorder_survives_a_failing_disk_and_keeps_whole_lines(tmp_path: Path, code: int, text: str) -> None:
    disk = Disk()
    disk.code = code
    rec = FlightRecorder(tmp_path, RecordConfig(live_frames="all"), disk.open)
    frame = Frame(1.0, np.zeros((8, 8), np.uint8), 1)
    for i in range(5):
        rec.record({"i": i})
    disk.full = True
    for i in range(5, 10):
        rec.record({"i": i})  # never raises
        assert rec.save_frame(frame) is None
    assert rec.problem is not None and text in rec.problem and rec.failures >= 10
    disk.full = False
    rec.record({"i": 10})
    rec.close()
    lines = (tmp_path / "frames.jsonl").read_text().splitlines()
    assert [json.loads(x)["i"] for x in lines] == [0, 1, 2, 3, 4, 10]  # every line parses; none is half
    assert not list((tmp_path / "live").glob("*.tmp")) if (tmp_path / "live").exists() else True


# ---------------------------------------------------------------- readers that come back

class FlakyCamera:
    """Raises a driver bug once, ends its iterator once (a device must not end), then delivers."""

    def __init__(self) -> None:
        self.calls = 0

    async def frames(self) -> AsyncIterator[Frame]:
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("driver bug")
        if self.calls == 2:
            return
        for i in range(1000):
            yield Frame(float(i), np.zeros((4, 4), np.uint8), i)
            await asyncio.sleep(0.001)

    async def close(self) -> None:
        return None


async def test_camera_is_listened_to_again_after_an_exception_or_an_end() -> None:
    cam = FlakyCamera()
    src = NewestFrame(cam, retry_min_s=0.01, retry_max_s=0.02)  # type: ignore[arg-type]
    task = asyncio.get_running_loop().create_task(src.pump())
    try:
        frame = await src.next_frame(2.0)
        assert frame is not None and cam.calls == 3 and src.failures == 2
    finally:
        task.cancel()


def test_liveness_pings_across_a_bounded_wait_but_not_a_hung_loop() -> None:
    pings: list[float] = []
    lv = Liveness(lambda: pings.append(1.0), loop_stale_s=0.05)
    assert lv.healthy()
    time.sleep(0.08)
    assert not lv.healthy()  # a loop that stopped stepping
    with lv.waiting(0.2):
        time.sleep(0.08)
        assert lv.healthy()  # ... is fine inside a wait that ends by itself
    time.sleep(0.08)
    assert not lv.healthy()


def test_abort_goes_ahead_of_a_full_queue_of_starts() -> None:
    intake = CommandIntake(asyncio.Queue(maxsize=4))
    for _ in range(50):
        intake.offer(Command.START)
    intake.offer(Command.ABORT)
    assert intake.dropped == 46
    assert intake.next() is Command.ABORT
    assert intake.next() is Command.START


class _Link:
    """A ground link that yields the given commands, then ends."""

    def __init__(self, *items: object) -> None:
        self.items = items

    def publish_status(self, status: dict[str, object]) -> None:
        return None

    def publish_event(self, event: dict[str, object]) -> None:
        return None

    async def commands(self) -> AsyncIterator[Any]:
        for c in self.items:
            yield c

    async def run(self) -> None:
        return None


async def test_typed_ground_commands_reach_the_intake_by_their_type() -> None:
    intake = CommandIntake(asyncio.Queue(maxsize=4))
    cleared: list[bool] = []
    link = _Link(StartCommand(cmd="start"), ClearTeachCommand(cmd="clear-teach", confirm=True),
                 AbortCommand(cmd="abort", reason="people on the pad"))
    await intake.read(link, lambda: cleared.append(True))
    assert cleared == [True]
    assert intake.next() is Command.ABORT
    assert intake.next() is Command.START
    assert intake.next() is None


async def test_an_untyped_ground_command_is_an_error_not_ignored() -> None:
    intake = CommandIntake()
    with pytest.raises(TypeError, match="not a GroundCommand"):
        await intake.read(_Link({"cmd": "abort"}), lambda: None)
    assert not intake.abort_pending


# ---------------------------------------------------------------- cells of the matrix, through the whole app

@pytest.mark.slow
@pytest.mark.parametrize("cell", ["link-loss-in-handoff@HOLD_1M", "disk-full@DESCEND_MATCH", "sigterm@RETURN"])
def test_fault_matrix_cell(tmp_path: Path, cell: str) -> None:
    spec = next(s for s in safety.plan(1, tmp_path) if s.group == cell)
    res = run_spec(spec)
    ok, what = safety.outcome(res)
    assert ok, (cell, what, res.get("states"), res.get("handoffs"), res.get("error"))
    assert res["guided_silence_max_s"] <= safety.SILENCE_MAX_S
    if cell.startswith("disk-full"):
        assert res["record_failures"] > 0 and "LANDED" in res["states"]
        assert any("recording failed" in t for t in res["gcs"])
    else:  # handed to LAND: confirmed by HEARTBEAT, or the vehicle already down and disarmed by it
        out = res["handoffs"][-1]["outcome"]
        assert res["handoffs"] and ("LAND confirmed" in out or out == "vehicle disarmed"), out
        assert res["final_mode"] == "LAND" and not res["armed"]
    if cell.startswith("link-loss"):
        assert res["handoffs"][-1]["requests"] >= 2  # the first requests met a dead link


@pytest.mark.slow
def test_sigterm_to_companion_sim_hands_off_and_marks_the_result(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "sim", "--out", str(out), "--seed", "3"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "frames.jsonl").exists() or (out / "frames.jsonl").stat().st_size < 20000:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    res = json.loads((out / "landing.json").read_text())
    assert res["interrupted"] is True
    for line in (out / "frames.jsonl").read_text().splitlines():
        json.loads(line)


def test_handoff_from_the_autopilots_own_mode_still_asks() -> None:
    """NO_TEACH_AT_HOME: the app never had control and RTL hovers at its final altitude; the hand-off
    asks for LAND instead of leaving RTL alone (only a change during the hand-off is someone else's)."""
    ho = HandOff(CFG, FlightMode.LAND, "no teach", 0.0)
    assert ho.step(0.0, vs(0.0, mode=FlightMode.RTL)).do is Do.REQUEST
    ho.request_failed(0.0, "DENIED", link_up=True)
    assert ho.step(0.1, vs(0.1, mode=FlightMode.RTL)).do is not Do.NOTHING and not ho.done
    st = ho.step(0.3, vs(0.3, mode=FlightMode.LOITER))
    assert ho.done and "left alone" in st.message
