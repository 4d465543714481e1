"""Every row of the landing state machine's transition table, plus the behaviour around it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.config import Config, ControlConfig
from companion.landing.machine import (
    ACTIVE,
    FIRST_FIX_GRACE_S,
    TRANSITIONS,
    Action,
    Command,
    Event,
    Inputs,
    LandingMachine,
    LandingState,
    Row,
    Setpoint,
    keyframe_order,
)
from companion.teach.model import KeyframeInfo, TeachSummary
from companion.types import Attitude, Fix, FlightMode, Ned, NoFix, NoFixReason, Range, VehicleState

S = LandingState
CFG = Config()
TARGET_CFG = Config(landing={"mode": "landing_target"})


def teach() -> TeachSummary:
    kfs = []
    for i, h in enumerate([0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0, 7.5]):
        kfs.append(KeyframeInfo(i, h, 0.0, 0.0, 0.0, 0.0, 0.0, -h, float(i), anchor_n=0.0, anchor_e=0.0))
    return TeachSummary(tuple(kfs), 0.0, 0.0, 0.8)


def vs(t: float, *, armed: bool = True, in_air: bool = True, mode: FlightMode = FlightMode.GUIDED,
       ne: tuple[float, float] = (0.0, 0.0), h: float = 5.0, vel: tuple[float, float, float] = (0, 0, 0),
       rtl_item: bool = False) -> VehicleState:
    return VehicleState(t, armed, in_air, mode, Ned(t, ne[0], ne[1], -h), Ned(t, *vel), Attitude(t, 0.0, 0.0, 0.0),
                        Ned(0.0, 0.0, 0.0, 0.0), 3, rtl_item)


def fix(t: float, dx: float = 0.0, dy: float = 0.0, kf: int = 7, consensus: float = 0.8, h: float = 5.0) -> Fix:
    return Fix(t, kf, dx, dy, 0.0, 100, 120, consensus, 0.01, np.eye(3) * 1e-4, h)


def nofix(t: float, kf: int = 7) -> NoFix:
    return NoFix(t, NoFixReason.NO_CONSENSUS, kf, 40, 5, 0.12)


def inp(t: float, h: float = 5.0, **kw: object) -> Inputs:
    v = kw.pop("vehicle", vs(t, h=h))
    rng = kw.pop("range", Range(t, h, True))
    return Inputs(now=t, vehicle=v, range=rng, frame_t=kw.pop("frame_t", t), **kw)  # type: ignore[arg-type]


def machine_in(state: LandingState, t: float = 100.0) -> LandingMachine:
    m = LandingMachine(CFG)
    if state not in (S.IDLE, S.ASCEND_RECORD):
        m.set_teach(teach())
    m.state, m.entered_at = state, t
    if state in ACTIVE:
        m.takeover_at = t
        m.guided_seen = True
        m.step(inp(t, vision=fix(t)))  # a first fix initialises the estimator
        m.state, m.entered_at = state, t
        m.history.clear()
    return m


def drive(row: Row) -> tuple[LandingMachine, list]:
    """Put a machine in row.state and feed it what causes row.event; return it and its outputs."""
    m = machine_in(row.state)
    t = 100.1
    e = row.event
    outs = []
    if row.event is Event.TARGET_START or row.state is S.TARGET:
        m = LandingMachine(TARGET_CFG)
        m.set_teach(teach())
        m.state, m.entered_at = row.state, t - 0.1
    if row.state is S.TARGET and e in (Event.TOUCHDOWN, Event.DISARMED):
        landed = e is Event.TOUCHDOWN
        outs.append(m.step(inp(t, h=0.2, vehicle=vs(t, mode=FlightMode.LAND, in_air=not landed, armed=landed,
                                                     h=0.2))))
    elif e is Event.ARMED:
        outs.append(m.step(inp(t, h=0.2, vehicle=vs(t, in_air=False, h=0.2, mode=FlightMode.LOITER))))
    elif e is Event.RESUMED:
        m.set_teach(teach())
        outs.append(m.step(inp(t, vehicle=vs(t, mode=FlightMode.AUTO))))
        assert m.state is S.PASSIVE or row.state is not S.IDLE
    elif e is Event.DISARMED:
        outs.append(m.step(inp(t, h=0.2, vehicle=vs(t, armed=False, in_air=False, h=0.2))))
    elif e is Event.TEACH_DONE:
        m.set_teach(teach())
        outs.append(m.step(inp(t, vehicle=vs(t, mode=FlightMode.AUTO), teach_done=True)))
    elif e is Event.RTL_NEAR_HOME:
        outs.append(m.step(inp(t, h=8.0, vehicle=vs(t, mode=FlightMode.RTL, h=8.0, ne=(1.0, 1.0)))))
    elif e is Event.NO_TEACH_AT_HOME:
        m.set_teach(None)
        outs.append(m.step(inp(t, h=8.0, vehicle=vs(t, mode=FlightMode.RTL, h=8.0))))
    elif e is Event.START_COMMAND:
        outs.append(m.step(inp(t, vehicle=vs(t, mode=FlightMode.RTL), command=Command.START)))
    elif e in (Event.FIX_ACQUIRED, Event.FIX_REGAINED):
        outs.append(m.step(inp(t, vision=fix(t))))
    elif e is Event.HOLD_HEIGHT_REACHED:
        outs.append(m.step(inp(t, h=1.0, vision=fix(t, kf=3, h=1.0))))
    elif e is Event.CONSENSUS_LOST or (e is Event.RECOVERY_EXHAUSTED and row.state is not S.RECOVERY_CLIMB):
        if e is Event.RECOVERY_EXHAUSTED:
            m.recovery_attempts = CFG.safety.recovery_max_attempts
        h = 1.0 if row.state is S.HOLD_1M else 5.0
        for i in range(40):  # N frames without consensus and no fix for recently_lost_s
            outs.append(m.step(inp(t + 0.07 * i, h=h, vision=nofix(t + 0.07 * i))))
            if outs[-1].transition is not None:
                break
    elif e is Event.RECOVERY_EXHAUSTED:
        outs.append(m.step(inp(t, h=CFG.safety.recovery_ceiling_m + 0.1)))
    elif e is Event.ALIGNED:
        for i in range(CFG.control.align_frames):
            outs.append(m.step(inp(t + 0.07 * i, h=1.0, vision=fix(t + 0.07 * i, kf=3, h=1.0))))
    elif e is Event.TOUCHDOWN:
        outs.append(m.step(inp(t, h=0.2, vehicle=vs(t, in_air=False, h=0.2))))
    elif e is Event.GROUND_CONTACT:  # standing at the takeoff height, the autopilot still says in the air
        for i in range(30):
            outs.append(m.step(inp(t + 0.1 * i, h=0.25, vehicle=vs(t + 0.1 * i, h=0.25))))
            if outs[-1].transition is not None:
                break
    elif e is Event.PILOT_OVERRIDE:
        outs.append(m.step(inp(t, vehicle=vs(t, mode=FlightMode.LOITER))))
    elif e is Event.CONTROL_REFUSED:
        m.guided_seen = False
        outs.append(m.step(inp(t + 3.5, vehicle=vs(t + 3.5, mode=FlightMode.LOITER), vision=fix(t + 3.5))))
    elif e is Event.STALE_SENSOR:
        for i in range(40):
            tt = t + 0.1 * i
            outs.append(m.step(inp(tt, range=None)))
    elif e is Event.FIX_TIMEOUT:
        if row.state in ACTIVE and row.state is not S.RETURN:
            outs.append(m.step(inp(t, vision=fix(t))))  # a second fix: the track is confirmed, no grace
        tt = t + CFG.safety.fix_timeout_s + 1.0 + (FIRST_FIX_GRACE_S if m.bias.support <= 1 else 0.0)
        outs.append(m.step(inp(tt)))
    elif e is Event.GEOFENCE:
        outs.append(m.step(inp(t, vehicle=vs(t, ne=(CFG.safety.geofence_radius_m + 5.0, 0.0)))))
    elif e is Event.LANDING_TIMEOUT:
        m.takeover_at = t - CFG.safety.landing_timeout_s - 1.0
        outs.append(m.step(inp(t, vision=fix(t))))
    elif e is Event.PIPELINE_ERROR:
        outs.append(m.step(inp(t, fault="RuntimeError: boom")))
    elif e is Event.ABORT_COMMAND:
        outs.append(m.step(inp(t, command=Command.ABORT)))
    elif e is Event.TARGET_START:
        outs.append(m.step(inp(t, h=9.0, vehicle=vs(t, mode=FlightMode.RTL, h=9.0, ne=(1.0, 1.0)))))
    elif e is Event.TARGET_LEFT:
        outs.append(m.step(inp(t, vehicle=vs(t, mode=FlightMode.LOITER))))
    else:  # pragma: no cover - a new event without a test fails loudly
        raise AssertionError(f"no driver for {e}")
    return m, outs


@pytest.mark.parametrize("row", TRANSITIONS, ids=lambda r: f"{r.state.value}-{r.event.name}")
def test_every_row(row: Row) -> None:
    m, outs = drive(row)
    trs = [o.transition for o in outs if o.transition is not None]
    assert trs, f"no transition from {row.state} on {row.event}"
    tr = trs[0]
    assert (tr.prev, tr.event, tr.next, tr.action) == (row.state, row.event, row.next, row.action)
    assert m.history[0] == tr
    assert any(row.next.value in text for _, text in outs[len(outs) - 1 if len(trs) else 0].messages) or \
        any(row.next.value in text for o in outs for _, text in o.messages)


def test_table_is_unique_and_complete() -> None:
    keys = [(r.state, r.event) for r in TRANSITIONS]
    assert len(keys) == len(set(keys))
    for s in ACTIVE:
        for e in (Event.PILOT_OVERRIDE, Event.STALE_SENSOR, Event.GEOFENCE, Event.ABORT_COMMAND):
            assert (s, e) in keys
    assert {r.state for r in TRANSITIONS} == set(LandingState)


@pytest.mark.parametrize("state", list(LandingState), ids=lambda s: s.value)
def test_table_walk_every_event_in_every_state(state: LandingState) -> None:
    """Walk the table: each state gets the stimulus of every event. Whatever the machine does must be a
    row: a (state, event) pair it reacts to outside the table raises UnhandledEvent (the suite's machines
    are strict), and every transition it makes is the table's, action included."""
    rows = {(r.state, r.event): r for r in TRANSITIONS}
    for e in Event:
        m, outs = drive(Row(state, e, "", state, Action.NONE))
        assert m.strict
        for o in outs:
            assert "unhandled" not in o.info
            tr = o.transition
            if tr is not None:
                row = rows.get((tr.prev, tr.event))
                assert row is not None and (row.next, row.action) == (tr.next, tr.action), (state, e, tr)


def test_a_single_fix_gets_the_first_fix_grace() -> None:
    """One fix is not yet a track (a weak first fix may be outvoted by the next ones): the fix timeout
    waits FIRST_FIX_GRACE_S longer until a second fix confirms it."""
    m = machine_in(S.DESCEND_MATCH)  # one fix so far
    t = 100.0 + CFG.safety.fix_timeout_s + 1.0
    assert m.step(inp(t)).transition is None
    out = m.step(inp(t + FIRST_FIX_GRACE_S))
    assert out.transition is not None and out.transition.event is Event.FIX_TIMEOUT


def test_an_event_outside_the_table_is_an_error() -> None:
    """The walk can fail: a pair with no row raises in a strict machine and is reported in flight."""
    from companion.errors import UnhandledEvent
    from companion.landing.steps import Outputs

    m = machine_in(S.LANDED)
    with pytest.raises(UnhandledEvent, match="FIX_ACQUIRED"):
        m._switch(Event.FIX_ACQUIRED, "", 100.0, Outputs(state=m.state))
    m.strict = False
    out = Outputs(state=m.state)
    m._switch(Event.FIX_ACQUIRED, "", 100.0, out)
    assert m.state is S.LANDED and "FIX_ACQUIRED" in out.info["unhandled"]


def test_pilot_override_releases_without_mode_change_within_one_frame() -> None:
    m = machine_in(S.DESCEND_MATCH)
    out = m.step(inp(100.07, vehicle=vs(100.07, mode=FlightMode.LOITER), vision=fix(100.07)))
    assert out.transition is not None and out.transition.action is Action.RELEASE_TO_PILOT
    assert out.state is S.FALLBACK and out.setpoint is None


def test_stale_rangefinder_holds_then_falls_back() -> None:
    m = machine_in(S.DESCEND_MATCH)
    out = m.step(inp(100.1, range=None, vision=fix(100.1)))
    assert out.state is S.DESCEND_MATCH
    assert out.setpoint is not None and (out.setpoint.north, out.setpoint.east, out.setpoint.down) == (0, 0, 0)
    t = 100.1
    while out.state is S.DESCEND_MATCH and t < 110:
        t += 0.1
        out = m.step(inp(t, range=None, vision=fix(t)))
    assert out.state is S.FALLBACK
    assert t - 100.1 == pytest.approx(CFG.safety.stale_fallback_s, abs=0.25)


def test_stale_camera_holds_then_falls_back() -> None:
    m = machine_in(S.HOLD_1M)
    out = m.step(inp(100.1, h=1.0, frame_t=99.0))
    assert out.setpoint is not None and out.setpoint.down == 0.0 and out.setpoint.north == 0.0
    t = 100.1
    while out.state is S.HOLD_1M and t < 110:
        t += 0.1
        out = m.step(inp(t, h=1.0, frame_t=99.0))
    assert out.transition is not None and out.transition.event is Event.STALE_SENSOR


def test_single_wrong_fix_is_gated_out() -> None:
    m = machine_in(S.DESCEND_MATCH)
    for i in range(5):
        m.step(inp(100.1 + 0.07 * i, vision=fix(100.1 + 0.07 * i, dx=0.05)))
    ekf = np.array([vs(100.5).position.north, vs(100.5).position.east])
    est = m.bias.position(ekf, 100.5)  # where the estimate will be then (carried at the bias' rate)
    assert est is not None and m.bias.bias is not None
    bias = m.bias.bias.copy()
    out = m.step(inp(100.5, vision=fix(100.5, dx=3.0)))
    assert out.info["gated_out"] == "yes"
    after = m.position_estimate()
    assert after is not None and abs(after[0] - est[0]) < 1e-9
    assert np.array_equal(m.bias.bias, bias)


def test_descends_only_inside_the_cone() -> None:
    m = machine_in(S.DESCEND_MATCH)
    for i in range(8):
        out = m.step(inp(100.1 + 0.07 * i, vision=fix(100.1 + 0.07 * i, dx=0.05)))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(CFG.control.descent_speed_m_s)
    m2 = machine_in(S.DESCEND_MATCH)
    m2.bias.bias = None
    for i in range(8):
        out = m2.step(inp(100.1 + 0.07 * i, vision=fix(100.1 + 0.07 * i, dx=3.0)))
    assert out.setpoint is not None and out.setpoint.down == 0.0
    # the controller drives towards the target (dx > 0: vehicle forward of it, so fly back / south)
    assert out.setpoint.north < 0


def test_speed_limit_scales_with_height() -> None:
    m = machine_in(S.HOLD_1M)
    m.bias.bias = None
    out = m.step(inp(100.1, h=1.0, vision=fix(100.1, dx=5.0, kf=3, h=1.0)))
    assert out.setpoint is not None
    assert math.hypot(out.setpoint.north, out.setpoint.east) <= CFG.control.max_speed_per_m * 1.0 + 1e-6 or \
        math.hypot(out.setpoint.north, out.setpoint.east) <= CFG.control.min_speed_limit_m_s + 1e-6


def test_vision_request_picks_keyframes_next_in_height_on_a_vertical_ladder() -> None:
    m = machine_in(S.DESCEND_MATCH)
    m.step(inp(100.1, h=2.4))
    req = m.vision_request()
    assert req is not None and set(req.keyframes[:2]) == {5, 6}  # 2.0 and 3.0 m, around 2.4 m, first


def test_vision_request_prefers_a_keyframe_that_covers_the_spot_below() -> None:
    # a sideways climb: the keyframes at 0.7-1.2 m were taken 1-1.4 m to the side, the one at 1.8 m
    # is 1.4 m off but sees much more; at 1 m over the takeoff point the 1.8 m keyframe comes first
    heights = [0.2, 0.5, 0.7, 1.0, 1.2, 1.8, 3.0]
    offsets = [0.0, 0.3, 0.9, 1.2, 1.35, 1.4, 1.5]
    kfs = tuple(KeyframeInfo(i, h, 0.0, 0.0, 0.0, 0.0, d, -h, float(i), anchor_n=0.0, anchor_e=d)
                for i, (h, d) in enumerate(zip(heights, offsets, strict=True)))
    order = keyframe_order(kfs, 1.0, np.zeros(2), below=3)
    assert order[0] == 5 and 3 not in order[:1]
    # the same ladder straight up: the keyframe at the live height comes first
    straight = tuple(KeyframeInfo(i, h, 0.0, 0.0, 0.0, 0.0, 0.0, -h, float(i)) for i, h in enumerate(heights))
    assert keyframe_order(straight, 1.0, np.zeros(2), below=3)[0] in (3, 4)


def test_a_keyframe_that_keeps_failing_yields_its_turn() -> None:
    """The coverage model ranks the high keyframes first (they cover the spot, at 2-2.6x the scale). When
    every frame fails on them, the keyframes near the live height taken to the side get their turn after
    a miss or two, and once one of those fixes it stays ahead of the failing ones."""
    heights = [0.5, 1.0, 1.5, 2.0, 2.3, 2.6, 4.5, 4.8, 5.1]
    offsets = [0.0, 0.6, 1.2, 2.2, 2.4, 2.6, 2.5, 2.5, 2.5]
    kfs = tuple(KeyframeInfo(i, h, 0.0, 0.0, 0.0, 0.0, d, -h, float(i), anchor_n=0.0, anchor_e=d)
                for i, (h, d) in enumerate(zip(heights, offsets, strict=True)))
    high = {6, 7, 8}
    assert set(keyframe_order(kfs, 2.1, np.zeros(2), below=3)) == high
    m = machine_in(S.DESCEND_MATCH)
    m.set_teach(TeachSummary(kfs, 0.0, 0.0, 1.0))
    m.bias.bias = None
    t = 100.1
    m.step(inp(t, h=2.1))
    fixed_on = None
    for _ in range(4):  # what locate_in_order does: the first keyframe of the request that fixes
        req = m.vision_request()
        assert req is not None
        low = [j for j in req.keyframes if j not in high]
        t += 0.07
        if low:
            fixed_on = low[0]
            m.step(inp(t, h=2.1, vision=fix(t, kf=fixed_on, h=2.1)))
            break
        m.step(inp(t, h=2.1, vision=nofix(t, kf=req.keyframes[0])))
    assert fixed_on is not None, "the failing keyframes kept every request"
    assert fixed_on not in m.kf_misses and all(m.kf_misses.get(i, 0) >= 1 for i in high)
    req = m.vision_request()
    assert req is not None and req.keyframes[0] not in high


def test_recovery_attempts_are_bounded() -> None:
    m = machine_in(S.DESCEND_MATCH)
    t = 100.1
    for _ in range(CFG.safety.recovery_max_attempts + 1):
        for _ in range(40):
            t += 0.07
            if m.step(inp(t, vision=nofix(t))).transition is not None:
                break
        if m.state is S.RECOVERY_CLIMB:
            t += 0.07
            m.step(inp(t, vision=fix(t)))
    assert m.state is S.FALLBACK
    assert m.recovery_attempts == CFG.safety.recovery_max_attempts


def test_restart_in_the_air_without_teach_never_teaches() -> None:
    m = LandingMachine(CFG)
    out = m.step(inp(1.0, vehicle=vs(1.0, mode=FlightMode.AUTO)))
    assert out.state is S.PASSIVE
    out = m.step(inp(2.0, h=8.0, vehicle=vs(2.0, mode=FlightMode.RTL, h=8.0)))
    assert out.state is S.FALLBACK and out.transition is not None
    assert out.transition.event is Event.NO_TEACH_AT_HOME and out.transition.action is Action.RELEASE_FALLBACK


def test_a_new_flight_drops_the_old_teach_and_teaches_again() -> None:
    m = LandingMachine(CFG)
    m.set_teach(teach())  # loaded from the store of an earlier flight
    out = m.step(inp(1.0, h=0.2, vehicle=vs(1.0, in_air=False, h=0.2, mode=FlightMode.LOITER)))
    assert out.state is S.ASCEND_RECORD and m.teach is None


def test_brief_dropouts_with_a_fresh_estimate_do_not_climb() -> None:
    m = machine_in(S.HOLD_1M)
    t = 100.0
    for i in range(60):  # 6 bad frames, 1 good one, repeatedly: hard ground, estimate stays fresh
        t += 0.07
        v = fix(t, kf=3, h=1.0) if i % 7 == 6 else nofix(t, kf=3)
        out = m.step(inp(t, h=1.0, vision=v))
        assert out.state is not S.RECOVERY_CLIMB


def test_the_apps_step_aware_height_overrides_the_rangefinder() -> None:
    # over a 0.6 m deck at 1.6 m above the takeoff plane the rangefinder reads 1.0 m: with the app's
    # held height the descent goes on; from the rangefinder alone it would stop at the hold height
    m = machine_in(S.DESCEND_MATCH)
    out = m.step(inp(101.0, h=1.0, height_m=1.6, vision=fix(101.0, kf=3, h=1.6)))
    assert out.state is S.DESCEND_MATCH
    m = machine_in(S.DESCEND_MATCH)
    out = m.step(inp(101.0, h=1.0, vision=fix(101.0, kf=3, h=1.0)))
    assert out.state is S.HOLD_1M


def final_at_gate() -> LandingMachine:
    """A machine in FINAL_DESCENT whose estimate is on the spot (a fix at t=100)."""
    m = machine_in(S.FINAL_DESCENT)
    m._final_t = 100.0
    return m


def test_final_descent_goes_down_at_its_speed_above_the_touchdown_gate() -> None:
    m = final_at_gate()
    out = m.step(inp(100.1, h=0.6, vehicle=vs(100.1, h=0.6)))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(CFG.control.final_descent_speed_m_s)


def test_final_descent_slows_for_the_gate_by_the_autopilots_response_time() -> None:
    c = CFG.control
    gate = c.touchdown_gate_height_m
    m = final_at_gate()
    # sinking at the final speed, 0.3 m above the gate: the vehicle would sink that much while the
    # autopilot answers (response_delay_s + response_tau_s), so the command is already near zero
    h = gate + c.final_descent_speed_m_s * (c.response_delay_s + c.response_tau_s)
    out = m.step(inp(100.1, h=h, vehicle=vs(100.1, h=h, vel=(0.0, 0.0, c.final_descent_speed_m_s))))
    assert out.setpoint is not None and abs(out.setpoint.down) < 0.05
    # the same height, not sinking: down toward the gate at the final speed
    m = final_at_gate()
    out = m.step(inp(100.1, h=h, vehicle=vs(100.1, h=h)))
    assert out.setpoint is not None and out.setpoint.down > 0.3


def test_touchdown_gate_waits_while_the_vehicle_is_off_the_spot_and_drops_on_it() -> None:
    c = CFG.control
    m = final_at_gate()
    gate = c.touchdown_gate_height_m
    # a gust has pushed the vehicle 0.2 m north: at the gate height it holds the height and corrects
    out = m.step(inp(100.1, h=gate, vehicle=vs(100.1, h=gate, ne=(0.2, 0.0))))
    assert out.state is S.FINAL_DESCENT and out.setpoint is not None
    assert out.setpoint.down == pytest.approx(0.0, abs=1e-6) and out.setpoint.north < 0.0
    # back on the spot but still swinging through it at 0.4 m/s: the touchdown would miss, so no drop
    out = m.step(inp(100.2, h=gate, vehicle=vs(100.2, h=gate, ne=(0.01, 0.0), vel=(-0.4, 0.0, 0.0))))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(0.0, abs=1e-6)
    # on the spot and steady: the drop starts, and it is said
    out = m.step(inp(100.3, h=gate, vehicle=vs(100.3, h=gate, ne=(0.01, 0.0), vel=(0.01, 0.0, 0.0))))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(c.touchdown_speed_m_s)
    assert any("PL touchdown: on the spot" in text for _, text in out.messages)
    # once dropping it goes on down, even if pushed again (a drop is not taken back near the ground)
    out = m.step(inp(100.4, h=gate - 0.05, vehicle=vs(100.4, h=gate - 0.05, ne=(0.2, 0.0))))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(c.touchdown_speed_m_s)
    out = m.step(inp(100.5, h=0.2, vehicle=vs(100.5, h=0.2, ne=(0.2, 0.0))))
    assert out.setpoint is not None and (out.setpoint.north, out.setpoint.east) == (0.0, 0.0)
    assert out.setpoint.down == pytest.approx(c.touchdown_speed_m_s)


def test_touchdown_gate_lands_anyway_after_its_longest_wait() -> None:
    c = CFG.control
    m = final_at_gate()
    gate, t = c.touchdown_gate_height_m, 100.0
    said: list[str] = []

    def step(t: float) -> Setpoint | None:
        out = m.step(inp(t, h=gate, vehicle=vs(t, h=gate, ne=(0.3, 0.0)), vision=fix(t, dx=0.3, kf=1, h=gate)))
        said.extend(text for _, text in out.messages)
        return out.setpoint

    while t < 100.0 + c.touchdown_wait_max_s - 0.5:  # 0.3 m off all along: more than the grown threshold
        t += 0.1
        sp = step(t)
        assert sp is not None and sp.down == pytest.approx(0.0, abs=1e-6), t
    while t < 100.0 + c.touchdown_wait_max_s + 0.5:
        t += 0.1
        sp = step(t)
    assert sp is not None and sp.down == pytest.approx(c.touchdown_speed_m_s)
    assert any("no lull in" in text for text in said)


def test_touchdown_gate_threshold_grows_with_the_wait() -> None:
    c = CFG.control
    m = final_at_gate()
    gate = c.touchdown_gate_height_m
    off = 1.5 * c.touchdown_gate_m  # never within the first threshold, within it after one align_relax_s
    sp = m.step(inp(100.1, h=gate, vehicle=vs(100.1, h=gate, ne=(off, 0.0)))).setpoint
    assert sp is not None and sp.down == pytest.approx(0.0, abs=1e-6)
    t = 100.1
    while t < 100.0 + c.align_relax_s + 0.2:
        t += 0.1
        sp = m.step(inp(t, h=gate, vehicle=vs(t, h=gate, ne=(off, 0.0)), vision=fix(t, dx=off, kf=1, h=gate))).setpoint
    assert sp is not None and sp.down == pytest.approx(c.touchdown_speed_m_s)


def test_touchdown_gate_does_not_wait_blind() -> None:
    c = CFG.control
    m = final_at_gate()
    gate = c.touchdown_gate_height_m
    out = m.step(inp(100.1, h=gate, vehicle=vs(100.1, h=gate, ne=(0.2, 0.0))))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(0.0, abs=1e-6)
    # the camera stops: hovering near the ground without a view is worse than landing now
    out = m.step(inp(101.0, h=gate, vehicle=vs(101.0, h=gate, ne=(0.2, 0.0)), frame_t=100.1))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(c.touchdown_speed_m_s)
    assert any("no view at the gate" in text for _, text in out.messages)


def test_touchdown_gate_off_goes_straight_down() -> None:
    cfg = Config(control=ControlConfig(touchdown_gate_height_m=0.0))
    m = LandingMachine(cfg)
    m.set_teach(teach())
    m.state, m.entered_at, m.takeover_at, m.guided_seen = S.FINAL_DESCENT, 100.0, 100.0, True
    m.step(inp(100.0, vision=fix(100.0)))
    m.state = S.FINAL_DESCENT
    out = m.step(inp(100.1, h=0.35, vehicle=vs(100.1, h=0.35, ne=(0.2, 0.0))))
    assert out.setpoint is not None and out.setpoint.down == pytest.approx(cfg.control.final_descent_speed_m_s)


def test_touchdown_gate_height_must_leave_room_for_vision() -> None:
    with pytest.raises(ValueError, match="touchdown_gate_height_m"):
        Config(control=ControlConfig(touchdown_gate_height_m=0.2))


def test_start_is_acted_on_only_when_returning_near_home() -> None:
    """docs/mqtt.md: `start` only when the vehicle is home in RTL; elsewhere it is refused, with a reason."""
    t = 100.0
    for mode in (FlightMode.LOITER, FlightMode.AUTO, FlightMode.GUIDED, FlightMode.ALT_HOLD):
        m = machine_in(S.PASSIVE)
        out = m.step(inp(t, vehicle=vs(t, mode=mode), command=Command.START))
        assert m.state is S.PASSIVE and any("start refused" in txt for _, txt in out.messages), mode
    m = machine_in(S.PASSIVE)
    out = m.step(inp(t, vehicle=vs(t, mode=FlightMode.RTL, ne=(CFG.safety.takeover_radius_m + 1, 0.0)),
                     command=Command.START))
    assert m.state is S.PASSIVE and any("not near home" in txt for _, txt in out.messages)
    m = machine_in(S.PASSIVE)
    m.step(inp(t, vehicle=vs(t, mode=FlightMode.GUIDED), command=Command.RESUME))  # the app's own restart
    assert m.state is S.RETURN


def test_ground_contact_needs_stillness_at_the_takeoff_height() -> None:
    """The app's own touchdown evidence: at the takeoff keyframe's height with no vertical motion for
    ground_contact_s; a vehicle still sinking or hovering above it is not down."""
    m = machine_in(S.FINAL_DESCENT)
    t = 100.0
    for i in range(40):  # hovering at 0.6 m: never
        m.step(inp(t + 0.1 * i, h=0.6, vehicle=vs(t + 0.1 * i, h=0.6)))
    assert m.state is S.FINAL_DESCENT
    m = machine_in(S.FINAL_DESCENT)
    for i in range(40):  # at the ground height but still moving down: never
        m.step(inp(t + 0.1 * i, h=0.25, vehicle=vs(t + 0.1 * i, h=0.25, vel=(0.0, 0.0, 0.4))))
    assert m.state is S.FINAL_DESCENT
    m = machine_in(S.FINAL_DESCENT)
    steps = 0
    while m.state is S.FINAL_DESCENT and steps < 40:
        out = m.step(inp(t + 0.1 * steps, h=0.25, vehicle=vs(t + 0.1 * steps, h=0.25)))
        steps += 1
    assert m.state is S.LANDED and out.transition is not None and out.transition.action is Action.RELEASE_LAND
    assert CFG.safety.ground_contact_s <= 0.1 * steps <= CFG.safety.ground_contact_s + 0.25


def test_each_stream_is_judged_on_its_own_clock() -> None:
    """HEARTBEATs renew VehicleState.t; a position or attitude stream that stopped is still stale."""
    t = 100.0
    for field_name, limit in (("position", CFG.safety.position_timeout_s), ("attitude", CFG.safety.attitude_timeout_s)):
        m = machine_in(S.DESCEND_MATCH)
        old = t - limit - 0.1
        v = vs(t)
        if field_name == "position":
            v = VehicleState(t, True, True, FlightMode.GUIDED, Ned(old, 0.0, 0.0, -5.0), Ned(old, 0, 0, 0),
                             Attitude(t, 0.0, 0.0, 0.0), Ned(0.0, 0.0, 0.0, 0.0), 3, False)
        else:
            v = VehicleState(t, True, True, FlightMode.GUIDED, Ned(t, 0.0, 0.0, -5.0), Ned(t, 0, 0, 0),
                             Attitude(old, 0.0, 0.0, 0.0), Ned(0.0, 0.0, 0.0, 0.0), 3, False)
        assert m._stale(inp(t, vehicle=v)) == field_name
        out = m.step(inp(t, vehicle=v))
        assert out.setpoint is not None and (out.setpoint.north, out.setpoint.east) == (0.0, 0.0)  # hold
        assert m._stale(inp(t)) == ""


def test_rangefinder_beyond_its_reach_is_not_a_fault() -> None:
    """No return above what the sensor can measure is expected; below its reach it is stale."""
    m = machine_in(S.RETURN)
    t = 100.0
    m.step(inp(t, h=8.0, vehicle=vs(t, h=8.0), range=Range(t, math.nan, False, 4.0), height_m=8.0))
    assert m._stale(inp(t, h=8.0, vehicle=vs(t, h=8.0), range=Range(t, math.nan, False, 4.0))) == ""
    m.step(inp(t, h=3.0, vehicle=vs(t, h=3.0), range=Range(t, math.nan, False, 4.0), height_m=3.0))
    assert m._stale(inp(t, h=3.0, vehicle=vs(t, h=3.0), range=Range(t, math.nan, False, 4.0))) == "rangefinder"


def test_landing_target_mode_never_takes_control_and_sends_only_accepted_fixes() -> None:
    """landing_target: from RTL near home the machine streams targets for accepted fixes only, never a
    setpoint or a take-over, and stops when the pilot leaves RTL/LAND."""
    m = LandingMachine(TARGET_CFG)
    m.set_teach(teach())
    m.state = S.PASSIVE
    t = 100.0
    out = m.step(inp(t, h=9.0, vehicle=vs(t, mode=FlightMode.RTL, h=9.0)))
    assert out.state is S.TARGET and out.transition is not None and out.transition.action is Action.NONE
    sent = []
    for i in range(1, 30):
        tt = t + 0.07 * i
        v = fix(tt, dx=0.3, dy=-0.2) if i % 3 else None  # every third frame without a fix
        o = m.step(inp(tt, h=9.0, vehicle=vs(tt, mode=FlightMode.RTL, h=9.0), vision=v))
        assert o.setpoint is None
        if o.target is not None:
            sent.append(o.target)
            assert v is not None  # nothing without a fix
    assert len(sent) >= 15
    last = sent[-1]
    assert last.offset_d == pytest.approx(9.0) and math.hypot(last.offset_n, last.offset_e) > 0.2
    out = m.step(inp(t + 3.0, h=9.0, vehicle=vs(t + 3.0, mode=FlightMode.LOITER, h=9.0), vision=fix(t + 3.0)))
    assert out.state is S.PASSIVE and out.target is None


def test_design_doc_shows_the_table_as_the_code_has_it() -> None:
    """docs/design.md is the file the code cites: its copy of the transition table is the code's."""
    from pathlib import Path

    from companion.landing.machine import table_markdown

    doc = (Path(__file__).resolve().parents[1] / "docs" / "design.md").read_text(encoding="utf-8")
    assert table_markdown() in doc


def test_ekf_jump_moves_the_bias_not_the_estimate() -> None:
    """A 4 m GPS/EKF jump near the ground: the estimate relative to the target does not jump, so the
    blind final descent is not driven sideways."""
    m = machine_in(S.FINAL_DESCENT)
    t = 100.0
    m.step(inp(t, h=0.3, vehicle=vs(t, h=0.3)))
    before = m.position_estimate()
    assert before is not None
    out = m.step(inp(t + 0.07, h=0.3, vehicle=vs(t + 0.07, h=0.3, ne=(4.0, 0.0))))
    after = m.position_estimate()
    assert after is not None and float(np.hypot(*(after - before))) < 0.05
    assert any("EKF position jumped 4.0 m" in txt for _, txt in out.messages)
    if out.setpoint is not None:
        assert math.hypot(out.setpoint.north, out.setpoint.east) < 0.3


def test_a_pilot_mode_before_guided_was_seen_is_the_pilots() -> None:
    """The take-over began in RTL; LOITER before the machine saw GUIDED is the pilot's, not a refusal."""
    m = LandingMachine(CFG)
    m.set_teach(teach())
    m.state = S.PASSIVE
    t = 100.0
    m.step(inp(t, h=8.0, vehicle=vs(t, mode=FlightMode.RTL, h=8.0, ne=(1.0, 1.0))))
    assert m.state is S.RETURN
    out = m.step(inp(t + 0.07, h=8.0, vehicle=vs(t + 0.07, mode=FlightMode.LOITER, h=8.0, ne=(1.0, 1.0))))
    assert out.transition is not None and out.transition.event is Event.PILOT_OVERRIDE
    assert out.transition.action is Action.RELEASE_TO_PILOT


def test_the_landing_turns_the_vehicle_to_its_keyframes_heading() -> None:
    """Home with another heading than at takeoff: the setpoints turn the vehicle back to the keyframes'
    heading (shortest way, bounded rate), and stop turning once it is there or on the ground's last
    centimetres; yaw_kp 0 keeps the heading."""
    def heading_step(m: LandingMachine, t: float, yaw: float, h: float = 5.0) -> float:
        v = vs(t, h=h)
        v = dataclasses.replace(v, attitude=Attitude(t, 0.0, 0.0, yaw))
        out = m.step(inp(t, h=h, vehicle=v, vision=fix(t, h=h)))
        assert out.setpoint is not None
        return out.setpoint.yaw_rate

    limit = math.radians(CFG.control.yaw_rate_max_dps)
    m = machine_in(S.DESCEND_MATCH)
    assert heading_step(m, 100.1, math.radians(170.0)) == pytest.approx(-limit)  # 170° left: turn back right
    assert heading_step(m, 100.2, math.radians(-170.0)) == pytest.approx(limit)  # across ±180°: the short way
    assert heading_step(m, 100.3, math.radians(5.0)) == pytest.approx(-CFG.control.yaw_kp * math.radians(5.0))
    assert heading_step(m, 100.4, 0.0) == 0.0
    m = machine_in(S.FINAL_DESCENT)
    assert heading_step(m, 100.1, 1.0, h=0.1) == 0.0  # the last centimetres: no turn into the ground
    still = LandingMachine(Config(control={"yaw_kp": 0.0}))
    still.set_teach(teach())
    still.state, still.takeover_at, still.guided_seen = S.DESCEND_MATCH, 100.0, True
    assert heading_step(still, 100.1, 1.0) == 0.0


def _sideways_teach() -> TeachSummary:
    """A diagonal climb: above 1 m every keyframe was taken 1.5 × its height to the north."""
    kfs = [KeyframeInfo(i, h, 0.0, 0.0, 0.0, 0.0, 0.0, -h, float(i), anchor_n=1.5 * h if h > 1.0 else 0.0)
           for i, h in enumerate([0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 7.5])]
    return TeachSummary(tuple(kfs), 0.0, 0.0, 0.8)


def test_landing_keyframes_fill_the_gap_a_sideways_climb_leaves() -> None:
    """Over the spot at 4 m after a diagonal climb no teach keyframe covers the view below: a strong
    accepted fix asks for this frame as a landing keyframe (anchored where the fix says, heading from the
    fix), which the next frames at 3 m then match; over a vertical climb's keyframes none is asked for."""
    m = machine_in(S.DESCEND_MATCH)
    m.set_teach(_sideways_teach())
    m.state, m.takeover_at = S.DESCEND_MATCH, 100.0
    kf5 = m.teach.keyframes[5]  # 4 m, 6 m north: the fix says the camera is 6 m south of it
    out = m.step(inp(100.1, h=4.0, vision=Fix(100.1, kf5.index, -6.0, 0.0, 0.1, 200, 240, 0.83, 0.01,
                                                np.eye(3) * 1e-4, 4.0)))
    assert out.descent_keyframe is not None
    n, e, yaw = out.descent_keyframe
    assert (n, e, yaw) == pytest.approx((0.0, 0.0, 0.1))
    m.add_keyframe(KeyframeInfo(m.next_keyframe_index(), 4.0, 0.0, 0.0, yaw, 0.0, 0.0, -4.0, 100.1, n, e,
                                chained=True, landing=True))
    assert m.teach.keyframes[0].index == 0 and [k.height_m for k in m.teach.keyframes] == sorted(
        k.height_m for k in m.teach.keyframes)
    m._height = 3.0
    req = m.vision_request()
    assert req is not None and m.teach.keyframes[req.keyframes[0]].landing
    # the next strong fix at 3.9 m is not well below the landing keyframe at 4 m: no second one
    out = m.step(inp(100.2, h=3.9, vision=Fix(100.2, kf5.index, -6.0, 0.0, 0.1, 200, 240, 0.83, 0.01,
                                                np.eye(3) * 1e-4, 3.9)))
    assert out.descent_keyframe is None
    vertical = machine_in(S.DESCEND_MATCH)  # teach(): every keyframe straight above the spot
    out = vertical.step(inp(100.1, h=4.0, vision=fix(100.1, kf=7, h=4.0)))
    assert out.descent_keyframe is None


def test_setpoints_carry_the_ekf_velocity_error() -> None:
    """An EKF that reads 0.2 m/s north while its position (and every fix) stays put: the autopilot's
    velocity loop, flying on that velocity, would carry the vehicle south at 0.2 m/s under a zero
    setpoint. The hold's setpoint carries the error (and the EKF's velocity answering it is no disturbance);
    without the setting it does not."""
    outs = {}
    for window in (0.6, 0.0):
        m = LandingMachine(Config(control={"ekf_velocity_window_s": window, "lead_s": 0.0}))
        m.set_teach(teach())
        m.state, m.entered_at, m.takeover_at, m.guided_seen = S.HOLD_1M, 100.0, 100.0, True
        t, out = 100.0, None
        while t < 101.5:
            out = m.step(inp(t, h=1.0, vehicle=vs(t, h=1.0, vel=(0.2, 0.0, 0.0)), vision=fix(t, h=1.0, kf=3)))
            t += 0.08
        assert out is not None and out.setpoint is not None
        outs[window] = out.setpoint
        if window:
            assert m.ekf_velocity_error(t) == pytest.approx([0.2, 0.0], abs=1e-6)
    assert outs[0.6].north == pytest.approx(0.2, abs=0.03)  # the EKF's velocity answers it: no disturbance left
    assert outs[0.0].north < -0.05  # without: the disturbance estimate pushes against the EKF's velocity
