"""MavsdkVehicle against a scripted MAVLink peer (pymavlink on 127.0.0.1 UDP).

The peer plays an ArduCopter: heartbeats with a mode number, telemetry, command acks by a script,
a mission. It covers what SITL cannot do on demand: link loss mid-landing, every mode number,
commands refused or never answered, a pilot taking over.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator
from typing import Any

import pytest

pytest.importorskip("mavsdk")
from mavlink_peer import FakeArduCopter, free_udp_port

from companion.config import RangefinderConfig, VehicleConfig
from companion.io import ardupilot_modes as modes
from companion.io.mavlink_rangefinder import MavlinkRangefinder
from companion.io.mavsdk_vehicle import MavsdkVehicle, chunk_text
from companion.ports import Vehicle, VehicleError
from companion.types import FlightMode, Severity

pytestmark = pytest.mark.timeout(60)

ACCEPTED, DENIED, FAILED = 0, 2, 4
NO_ANSWER = None


def vehicle_config(port: int, **kw: Any) -> VehicleConfig:
    base: dict[str, Any] = dict(url=f"udpin://127.0.0.1:{port}", connect_timeout_s=5.0, command_timeout_s=1.0,
                                link_timeout_s=0.5, setpoint_rate_hz=20.0, setpoint_watchdog_s=0.3,
                                mission_timeout_s=3.0)
    base.update(kw)
    return VehicleConfig(**base)


@pytest.fixture
async def rig() -> AsyncIterator[tuple[FakeArduCopter, MavsdkVehicle]]:
    port = free_udp_port()
    peer = FakeArduCopter(port, mission=[16, 16, 16, 20]).start()
    vehicle = MavsdkVehicle(vehicle_config(port))
    try:
        await vehicle.connect()
        yield peer, vehicle
    finally:
        await vehicle.close()
        peer.stop()


async def eventually(pred: Any, timeout_s: float = 3.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s} s")
        await asyncio.sleep(0.01)


# ---------------------------------------------------------------- mode tables (no link)

EXPECTED_COPTER = {
    0: FlightMode.STABILIZE, 1: FlightMode.ACRO, 2: FlightMode.ALT_HOLD, 3: FlightMode.AUTO, 4: FlightMode.GUIDED,
    5: FlightMode.LOITER, 6: FlightMode.RTL, 7: FlightMode.CIRCLE, 9: FlightMode.LAND, 11: FlightMode.OTHER,
    13: FlightMode.OTHER, 14: FlightMode.OTHER, 15: FlightMode.OTHER, 16: FlightMode.POSHOLD,
    17: FlightMode.BRAKE, 18: FlightMode.OTHER, 19: FlightMode.OTHER, 20: FlightMode.OTHER,
    21: FlightMode.SMART_RTL, 22: FlightMode.OTHER, 23: FlightMode.OTHER, 24: FlightMode.OTHER,
    25: FlightMode.OTHER, 26: FlightMode.OTHER, 27: FlightMode.AUTO_RTL, 28: FlightMode.OTHER,
}


def test_every_arducopter_mode_number_maps() -> None:
    for number in range(40):
        want = EXPECTED_COPTER.get(number, FlightMode.UNKNOWN)
        assert modes.copter_mode(number) is want, number
        if want not in (FlightMode.OTHER, FlightMode.UNKNOWN):
            assert modes.copter_number(want) == number
    assert set(modes.ARDUCOPTER_MODE_NAMES) == set(EXPECTED_COPTER)
    with pytest.raises(modes.UnsupportedModeError):
        modes.copter_number(FlightMode.TAKEOFF)


def test_px4_modes_round_trip() -> None:
    for mode in (FlightMode.GUIDED, FlightMode.RTL, FlightMode.LAND, FlightMode.AUTO, FlightMode.LOITER,
                 FlightMode.POSHOLD, FlightMode.ALT_HOLD, FlightMode.TAKEOFF):
        main, sub = modes.px4_numbers(mode)
        assert modes.px4_mode((sub << 24) | (main << 16)) is mode
    assert modes.px4_mode((4 << 16) | (99 << 24)) is FlightMode.UNKNOWN
    decoded = modes.decode_heartbeat_mode(modes.MAV_AUTOPILOT_PX4, 2, 1, (5 << 24) | (4 << 16))
    assert decoded.mode is FlightMode.RTL
    # without the custom-mode flag the number means nothing
    assert modes.decode_heartbeat_mode(3, 2, 0, 4).mode is FlightMode.UNKNOWN
    # ArduPilot numbers of another vehicle type are not copter numbers
    assert modes.decode_heartbeat_mode(3, 1, 1, 4).mode is FlightMode.UNKNOWN


def test_chunk_text_splits_at_spaces_and_keeps_everything() -> None:
    text = "precision landing: fallback to LAND because the camera stalled for 2.3 s at 4.1 m height"
    chunks = chunk_text(text)
    assert all(0 < len(c) <= 50 for c in chunks)
    assert " ".join(chunks) == text
    assert chunk_text("x" * 120) == ["x" * 50, "x" * 50, "x" * 20]
    assert chunk_text("") == [""]


# ---------------------------------------------------------------- against the peer

async def test_connect_reads_telemetry_and_requests_rates(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    assert isinstance(v, Vehicle)
    s = v.state()
    assert s is not None
    assert s.armed
    await _settle_in_air(v)
    assert s.mode is FlightMode.LOITER and v.mode_name == "LOITER"
    assert (s.position.north, s.position.east, s.position.down) == pytest.approx(peer.position, abs=1e-5)
    assert (s.velocity.north, s.velocity.east, s.velocity.down) == pytest.approx(peer.velocity, abs=1e-5)
    await eventually(lambda: v.state() is not None and v.state().attitude.r != 0.0, what="body rates")  # type: ignore[union-attr]
    a = v.state().attitude  # type: ignore[union-attr]
    assert (a.roll, a.pitch, a.yaw, a.p, a.q, a.r) == pytest.approx(peer.attitude, abs=1e-4)
    await eventually(lambda: v.state().home is not None, what="home")  # type: ignore[union-attr]
    home = v.state().home  # type: ignore[union-attr]
    assert (home.north, home.east, home.down) == pytest.approx((0.5, -0.5, 0.0))  # type: ignore[union-attr]
    await eventually(lambda: v.distance_sensor() is not None, what="distance sensor")
    r = v.distance_sensor()
    assert r is not None and r.valid and r.metres == pytest.approx(3.21, abs=1e-5)
    intervals = {int(c.param1): c.param2 for c in peer.commands(511)}
    for msg_id in (30, 32, 42, 132, 242, 245):
        assert msg_id in intervals, msg_id
    assert intervals[30] == pytest.approx(1e6 / 25.0)
    assert intervals[132] == pytest.approx(1e6 / 20.0)


async def _settle_in_air(v: MavsdkVehicle) -> bool:
    await eventually(lambda: v.state() is not None and v.state().in_air, what="in_air")  # type: ignore[union-attr]
    return True


async def test_every_mode_number_through_the_link(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    for number in [*EXPECTED_COPTER, 8, 10, 12, 99]:
        peer.custom_mode = number
        want = EXPECTED_COPTER.get(number, FlightMode.UNKNOWN)
        await eventually(lambda n=number: v.state().extra["custom_mode"] == n,  # type: ignore[misc,union-attr]
                         what=f"mode {number}")
        assert v.state().mode is want, number  # type: ignore[union-attr]


async def test_take_control_streams_setpoints_and_watchdog_sends_zero(
        rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    await v.take_control()
    assert peer.custom_mode == 4 and v.in_control and v.state().mode is FlightMode.GUIDED  # type: ignore[union-attr]
    t0 = time.monotonic()
    await v.send_velocity(1.0, -2.0, 0.5, 0.1)
    await asyncio.sleep(0.25)  # below the 0.3 s watchdog: the stream repeats the setpoint
    sps = peer.got("SET_POSITION_TARGET_LOCAL_NED", t0)
    assert len(sps) >= 4
    for r in sps:
        m = r.msg
        assert (m.vx, m.vy, m.vz, m.yaw_rate) == pytest.approx((1.0, -2.0, 0.5, 0.1), abs=1e-6)
        assert m.coordinate_frame == 1 and m.type_mask == 1479
        assert (m.target_system, m.target_component) == (1, 1)
    # the core stops producing: within the watchdog the stream turns to zero velocity and keeps going
    await asyncio.sleep(0.8)
    window = peer.got("SET_POSITION_TARGET_LOCAL_NED", time.monotonic() - 0.4)
    assert len(window) >= 5  # 8 at 20 Hz nominal: the stream never stalls
    assert all((r.msg.vx, r.msg.vy, r.msg.vz, r.msg.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for r in window)
    assert v.stats.watchdog_trips == 1
    # the core resumes
    await v.send_velocity(0.0, 0.3, 0.0, 0.0)
    await asyncio.sleep(0.1)
    assert peer.got("SET_POSITION_TARGET_LOCAL_NED")[-1].msg.vy == pytest.approx(0.3)
    await v.release_control(FlightMode.LOITER)
    assert peer.custom_mode == 5 and not v.in_control
    t_rel = time.monotonic()
    await asyncio.sleep(0.3)
    assert peer.got("SET_POSITION_TARGET_LOCAL_NED", t_rel + 0.05) == []
    with pytest.raises(VehicleError, match="take_control"):
        await v.send_velocity(0.0, 0.0, 0.0, 0.0)


async def test_mode_refused_is_an_error_and_stops_the_stream(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    peer.acks[176] = DENIED
    with pytest.raises(VehicleError, match="DENIED"):
        await v.take_control()
    assert not v.in_control
    t = time.monotonic()
    await asyncio.sleep(0.3)
    assert peer.got("SET_POSITION_TARGET_LOCAL_NED", t + 0.05) == []
    assert peer.custom_mode == 5


async def test_commands_refused_or_unanswered(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    peer.armed = False
    peer.acks[400] = FAILED
    with pytest.raises(VehicleError, match="arm"):
        await v.arm()
    peer.acks[400] = NO_ANSWER
    t = time.monotonic()
    with pytest.raises(VehicleError, match="arm"):
        await v.arm()
    assert time.monotonic() - t < 1.0 + 0.5  # bounded by command_timeout_s
    peer.acks[176] = NO_ANSWER
    t = time.monotonic()
    with pytest.raises(VehicleError, match="set mode LAND"):
        await v.set_mode(FlightMode.LAND)
    assert time.monotonic() - t < 1.5
    with pytest.raises(VehicleError, match="no mode"):
        await v.set_mode(FlightMode.TAKEOFF)
    peer.acks[400] = peer.acks[176] = ACCEPTED
    await v.arm()
    assert v.state().armed  # type: ignore[union-attr]
    await v.takeoff(4.0)
    takeoff = peer.commands(22)
    assert takeoff and takeoff[-1].param7 == pytest.approx(4.0)
    with pytest.raises(VehicleError, match="outside"):
        await v.takeoff(math.nan)


async def test_link_loss_mid_landing(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    await v.take_control()
    await v.send_velocity(0.0, 0.0, 0.5, 0.0)
    states = v.states()
    first = await asyncio.wait_for(anext(states), 1.0)
    assert first.mode is FlightMode.GUIDED
    peer.silent = True
    t_loss = time.monotonic()
    with pytest.raises(VehicleError, match=r"link .* lost"):
        async with asyncio.timeout(2.0):
            while True:
                await anext(states)
    detected = time.monotonic() - t_loss
    assert 0.4 <= detected <= 1.5  # link_timeout_s = 0.5
    assert not v.link_ok
    last = v.state()
    assert last is not None and time.monotonic() - last.t >= 0.4  # the snapshot shows its age
    with pytest.raises(VehicleError, match="lost"):
        await v.send_velocity(0.0, 0.0, 0.5, 0.0)
    t = time.monotonic()
    with pytest.raises(VehicleError, match="lost"):
        await v.release_control(FlightMode.LAND)
    assert time.monotonic() - t < 0.5  # fails at once, not after MAVSDK's ~2 s of retries
    # the link comes back: telemetry flows again and commands work
    peer.silent = False
    await eventually(lambda: v.link_ok, 2.0, "link regained")
    s = await asyncio.wait_for(anext(v.states()), 1.0)
    assert s.t > last.t
    await v.set_mode(FlightMode.LAND)
    assert peer.custom_mode == 9


async def test_pilot_mode_change_releases_control(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    await v.take_control()
    await v.send_velocity(0.2, 0.0, 0.4, 0.0)
    peer.custom_mode = 2  # the pilot flips to ALT_HOLD
    await eventually(lambda: not v.in_control, 2.0, "control released")
    assert v.control_lost_to is FlightMode.ALT_HOLD
    t = time.monotonic()
    with pytest.raises(VehicleError, match="control lost"):
        await v.send_velocity(0.2, 0.0, 0.4, 0.0)
    await v.release_control(FlightMode.LAND)  # the app's fallback must not override the pilot
    await v.release_control(None)
    await asyncio.sleep(0.3)
    assert peer.commands(176, t) == []
    assert peer.custom_mode == 2
    assert peer.got("SET_POSITION_TARGET_LOCAL_NED", t + 0.1) == []


async def test_land_stops_stream_and_commands_land(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    await v.take_control()
    await v.land()
    assert peer.commands(21) and not v.in_control
    await eventually(lambda: v.state().mode is FlightMode.LAND, what="LAND")  # type: ignore[union-attr]
    t = time.monotonic()
    await asyncio.sleep(0.3)
    assert peer.got("SET_POSITION_TARGET_LOCAL_NED", t + 0.05) == []


async def test_mission_rtl_item_is_flagged(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    await eventually(lambda: v.mission_commands == {0: 16, 1: 16, 2: 16, 3: 20}, what="mission download")
    peer.mission_current = 2
    await eventually(lambda: v.state().mission_item == 2, what="item 2")  # type: ignore[union-attr]
    assert not v.state().mission_item_is_rtl  # type: ignore[union-attr]
    peer.mission_current = 3
    await eventually(lambda: v.state().mission_item == 3, what="item 3")  # type: ignore[union-attr]
    assert v.state().mission_item_is_rtl  # type: ignore[union-attr]


async def test_mission_uploaded_after_connect_is_downloaded_and_rtl_flagged() -> None:
    port = free_udp_port()
    peer = FakeArduCopter(port, mission=[16, 16], mission_current=1).start()
    v = MavsdkVehicle(vehicle_config(port))
    try:
        await v.connect()
        await eventually(lambda: v.mission_commands == {0: 16, 1: 16}, what="first mission download")
        # another ground station uploads a longer mission with an RTL item, and the vehicle reaches it
        peer.mission = [16, 22, 16, 16, 20]
        peer.mission_current = 4
        await eventually(lambda: v.mission_commands == {0: 16, 1: 22, 2: 16, 3: 16, 4: 20}, timeout_s=6.0,
                         what="mission downloaded again")
        await eventually(lambda: v.state().mission_item_is_rtl, what="RTL item flagged")  # type: ignore[union-attr]
        await asyncio.sleep(0.5)  # (MAVSDK may still be finishing its own exchange)
        downloads = len(peer.got("MISSION_REQUEST_LIST"))
        await asyncio.sleep(1.0)  # the totals agree now: no further downloads
        assert len(peer.got("MISSION_REQUEST_LIST")) == downloads
    finally:
        await v.close()
        peer.stop()


async def test_mission_changed_during_the_first_download_is_downloaded_again() -> None:
    port = free_udp_port()
    peer = FakeArduCopter(port, mission=[16, 16], mission_current=1, mission_list_delay_s=0.6).start()
    v = MavsdkVehicle(vehicle_config(port))
    try:
        await v.connect()
        # uploaded while the first download is still waiting for its answer (which has the old mission)
        peer.mission = [16, 22, 16, 16, 20]
        peer.mission_current = 4
        await eventually(lambda: v.mission_commands == {0: 16, 1: 22, 2: 16, 3: 16, 4: 20}, timeout_s=8.0,
                         what="the new mission downloaded")
        await eventually(lambda: v.state().mission_item_is_rtl, what="RTL item flagged")  # type: ignore[union-attr]
    finally:
        await v.close()
        peer.stop()


async def test_mission_with_a_new_total_is_downloaded_before_the_vehicle_reaches_its_items() -> None:
    """A mission uploaded while the vehicle is still at item 1: only MISSION_CURRENT.total shows it."""
    port = free_udp_port()
    peer = FakeArduCopter(port, mission=[16, 16, 16], mission_current=1).start()
    v = MavsdkVehicle(vehicle_config(port))
    try:
        await v.connect()
        await eventually(lambda: v.mission_commands == {0: 16, 1: 16, 2: 16}, what="first mission download")
        peer.mission = [16, 16, 22, 16, 20]
        await eventually(lambda: v.mission_commands == {0: 16, 1: 16, 2: 22, 3: 16, 4: 20}, timeout_s=6.0,
                         what="the new mission downloaded while at item 1")
    finally:
        await v.close()
        peer.stop()


async def test_mission_without_totals_is_downloaded_when_the_current_item_is_unknown() -> None:
    """An autopilot whose MISSION_CURRENT has no total: an unknown current item still shows the change."""
    port = free_udp_port()
    peer = FakeArduCopter(port, mission=[16, 16], mission_current=1, report_total=False).start()
    v = MavsdkVehicle(vehicle_config(port))
    try:
        await v.connect()
        await eventually(lambda: v.mission_commands == {0: 16, 1: 16}, what="first mission download")
        peer.mission = [16, 22, 16, 16, 20]
        await asyncio.sleep(1.0)
        assert v.mission_commands == {0: 16, 1: 16}, "a total of 0 means 'not supported', not 'no mission'"
        peer.mission_current = 4
        await eventually(lambda: v.state().mission_item_is_rtl, timeout_s=6.0,  # type: ignore[union-attr]
                         what="the new mission downloaded and its RTL item flagged")
    finally:
        await v.close()
        peer.stop()


async def test_status_text_chunked_and_named_float(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    text = "PL: fallback to LAND, no fix for 6.0 s at 3.2 m; consensus 0.12 below the floor"
    await v.status_text(text, Severity.WARNING)
    await v.send_named_float("pl_err", 0.42)
    await eventually(lambda: len(peer.got("STATUSTEXT")) >= 2 and peer.got("NAMED_VALUE_FLOAT"),
                     what="messages")
    texts = peer.got("STATUSTEXT")
    assert " ".join(r.msg.text for r in texts) == text
    assert all(r.msg.severity == 4 for r in texts)
    nvf = peer.got("NAMED_VALUE_FLOAT")[-1].msg
    assert nvf.name == "pl_err" and nvf.value == pytest.approx(0.42)
    with pytest.raises(ValueError, match="name"):
        await v.send_named_float("much_too_long_name", 1.0)
    peer.silent = True
    await eventually(lambda: not v.link_ok, 2.0, "link lost")
    await v.status_text("dropped, never raises")  # side channel: no exception on a dead link


async def test_mavlink_rangefinder_judges_range(rig: tuple[FakeArduCopter, MavsdkVehicle]) -> None:
    peer, v = rig
    rf = MavlinkRangefinder(v, RangefinderConfig(kind="mavlink", min_m=0.2, max_m=3.0))
    it = rf.ranges()
    r = await asyncio.wait_for(anext(it), 1.0)
    assert r.metres == pytest.approx(3.21, abs=1e-5) and not r.valid  # beyond max_m of the config
    peer.distance_cm = 150
    await eventually(lambda: v.distance_sensor() is not None and v.distance_sensor().metres < 2,  # type: ignore[union-attr]
                     what="new range")
    r = await asyncio.wait_for(anext(it), 1.0)
    assert r.metres == pytest.approx(1.5, abs=1e-5) and r.valid and r.usable
    await rf.close()


async def test_px4_is_not_asked_for_a_mission_current_rate() -> None:
    port = free_udp_port()
    peer = FakeArduCopter(port, autopilot=modes.MAV_AUTOPILOT_PX4, custom_mode=(4 << 16) | (3 << 24)).start()
    v = MavsdkVehicle(vehicle_config(port, autopilot="px4"))
    try:
        await v.connect()
        asked = {int(c.param1) for c in peer.commands(511)}  # MAV_CMD_SET_MESSAGE_INTERVAL
        assert 132 in asked and 42 not in asked  # DISTANCE_SENSOR asked for; MISSION_CURRENT is PX4's own
        assert "MISSION_CURRENT" not in v.stats.rate_requests_refused
    finally:
        await v.close()
        peer.stop()


async def test_wrong_autopilot_flavour_is_refused() -> None:
    port = free_udp_port()
    peer = FakeArduCopter(port).start()
    v = MavsdkVehicle(vehicle_config(port, autopilot="px4"))
    try:
        with pytest.raises(VehicleError, match="px4"):
            await v.connect()
    finally:
        await v.close()
        peer.stop()


async def test_no_autopilot_times_out() -> None:
    v = MavsdkVehicle(vehicle_config(free_udp_port(), connect_timeout_s=0.5))
    t = time.monotonic()
    with pytest.raises(VehicleError, match="no autopilot"):
        await v.connect()
    assert time.monotonic() - t < 3.0
    await v.close()


async def test_refused_rate_requests_are_not_fatal() -> None:
    port = free_udp_port()
    peer = FakeArduCopter(port, acks={511: 3}).start()  # MAV_RESULT_UNSUPPORTED for every rate request
    v = MavsdkVehicle(vehicle_config(port))
    try:
        await v.connect()  # telemetry flows anyway, so the link is usable
        assert {"DISTANCE_SENSOR", "MISSION_CURRENT", "HOME_POSITION"} <= set(v.stats.rate_requests_refused)
        assert v.state() is not None
    finally:
        await v.close()
        peer.stop()
