"""The unchanged companion application flying PX4 SIH (Offboard), beside the ArduCopter flights of
test_sitl_landing.py.

Every flight has the same conditions: a mission 30 m out, SIH wind 3 m/s from 60 deg and, after the
teach, the EKF put ~2 m off the truth (GPS antenna offset ramped in, px4_rig.py):
(a) Return switched on at the loiter (AUTO.RTL): precision landing on the true takeoff point;
(b) the same, the return triggered by the mission's RTL item (MAV_CMD_NAV_RETURN_TO_LAUNCH);
(c) the pilot switches to Position mode mid-descent: the app lets go at once and never takes it back;
(d) the companion dies mid-descent: PX4's offboard-loss failsafe returns (COM_OBL_RC_ACT 3);
    a restarted companion (new process, same keyframe store) takes over again and lands;
(e) PX4's own Return landing in the same conditions: metres off;
(f) landing_target mode: the app never takes control; it streams LANDING_TARGET (MAV_FRAME_LOCAL_NED)
    while PX4's Return lands with its own precision landing (RTL_PLD_MD 2), which must have received
    the target (its landing_target_pose topic, its precision-landing state changes in its own log).

Each test flies a fresh PX4 (own working folder and instance; parameters from PX4_LANDING_PARAMS and
the test's own). Errors are true positions from HIL_STATE_QUATERNION, never the EKF's.
$PX4_SITL_SPEED sets PX4_SIM_SPEED_FACTOR for the camera flights (default 1: the renderer and the
vision share two cores with PX4); the plain Return flight, without a camera, runs at 4.
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from sitl_tests.landing_rig import Life, Weather, landing_states, transition
from sitl_tests.px4_launcher import Px4Process
from sitl_tests.px4_rig import Px4Rig, sih_wind

pytestmark = [pytest.mark.sitl, pytest.mark.slow]

SPEED = float(os.environ.get("PX4_SITL_SPEED", "1") or 1)
PLAIN_SPEED = 4.0
NOMINAL = ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH", "HOLD_1M", "FINAL_DESCENT", "LANDED"]
PRECISION_LIMIT_M = 0.15
WEATHER = Weather()  # 3 m/s from 60 deg; drift 1.6 m N, -1.3 m E ramped over 12 s
#: PX4's offboard loss: COM_OF_LOSS_T (s) after the last setpoint
OF_LOSS_T_S = 1.0
LANDING_TARGET_LIMIT_M = 0.20
#: PX4's precision landing at the end of Return (units in docs/install.md): required (2), Return lands;
#: MPC_XY_P 1.8 (default 0.95): PX4's position loop holds the target against SIH's EKF velocity error
#: (0.1-0.25 m/s), which at the default gain carried the descent 0.1-0.4 m off its own setpoint
PLD_PARAMS: dict[str, float] = {"RTL_PLD_MD": 2, "RTL_LAND_DELAY": 0, "PLD_HACC_RAD": 0.2, "PLD_FAPPR_ALT": 0.1,
                                "PLD_BTOUT": 5.0, "PLD_SRCH_ALT": 10.0, "PLD_SRCH_TOUT": 10.0, "PLD_MAX_SRCH": 3,
                                "MPC_XY_P": 1.8}
#: PX4's own log line on each state of its precision landing (navigator/precland.cpp)
PRECLAND_LINE = "Precland: switching to "


def first_visits(states: list[str]) -> list[str]:
    """Each state once, in the order it was first entered."""
    return list(dict.fromkeys(states))


async def start_rig(px4: Callable[..., Px4Process], workdir: Path, params: dict[str, float] | None = None, *,
                    speed: float = SPEED, with_camera: bool = True, return_by: str = "mission",
                    mode: str = "guided") -> Px4Rig:
    rig = await Px4Rig.start_px4(px4, workdir, {**sih_wind(WEATHER), **(params or {})}, speed_factor=speed,
                                 with_camera=with_camera, mode=mode)
    rig.return_by = return_by
    return rig


async def start_with_mission(rig: Px4Rig) -> Life:
    """Start the companion, then upload the mission from the test's ground station: the companion must
    notice the mission uploaded after it connected and know its RTL item."""
    life = await rig.start_companion()
    await rig.upload_mission()
    t0 = time.monotonic()
    while life.vehicle.mission_commands.get(rig.rtl_seq) != 20:
        assert time.monotonic() - t0 < 20.0, f"the companion does not know the mission's RTL item: " \
                                            f"{life.vehicle.mission_commands}"
        await asyncio.sleep(0.1)
    return life


async def fly_to_landing(rig: Px4Rig, life: Life) -> float:
    """Mission with teach, cruise (with the GPS offset ramp), return; returns the EKF's error (m) once the
    app has taken over."""
    await rig.start_mission()
    await rig.until(lambda: life.state not in ("IDLE", "ASCEND_RECORD"), 300, "the teach finished (PASSIVE)")
    assert life.states == ["IDLE", "ASCEND_RECORD", "PASSIVE"]
    assert rig.mission_seq() < rig.rtl_seq
    await rig.cruise_then_return(WEATHER, 180)
    await rig.until(lambda: life.state not in ("PASSIVE",), 180, "the companion took over after the return")
    assert life.states[:4] == ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN"], life.states
    await rig.until(lambda: rig.gcs.mode == "OFFBOARD", 10, "Offboard after the takeover")
    return rig.ekf_error()


async def descending_below(rig: Px4Rig, life: Life, height_m: float, timeout_s: float) -> None:
    """Wait until the app is descending (matching, and sinking faster than 0.3 m/s) below height_m."""
    def descending() -> bool:
        sinking = rig.gcs.latest["GLOBAL_POSITION_INT"].vz > 30  # cm/s, down
        return life.state == "DESCEND_MATCH" and rig.true_height() < height_m and sinking

    await rig.until(lambda: descending() or life.state in ("FALLBACK", "LANDED"), timeout_s,
                    f"matched descent below {height_m} m")
    assert life.state == "DESCEND_MATCH", f"{life.states}: {life.app.result.transitions[-1]}"


async def precision_landing(px4: Callable[..., Px4Process], workdir: Path, return_by: str) -> dict[str, float]:
    t_wall = time.monotonic()
    rig = await start_rig(px4, workdir, return_by=return_by)
    try:
        life = await start_with_mission(rig)
        drift_at_takeover = await fly_to_landing(rig, life)
        await rig.finish(life, 400)
        await rig.until(lambda: not rig.gcs.armed, 60, "disarmed after touchdown")
        err = rig.true_error()
        ekf_err = rig.ekf_error()
    finally:
        await rig.close()
    res = life.app.result
    print(f"\nPX4 SITL precision landing (return by {return_by}): true error {err:.3f} m (EKF off by "
          f"{ekf_err:.2f} m at touchdown, {drift_at_takeover:.2f} m at takeover); states {life.states}; "
          f"{life.states.count('RECOVERY_CLIMB')} recovery climbs; fixes {res.fixes}, no-fix {res.nofixes}; "
          f"setpoints {life.vehicle.stats.setpoints_sent}; "
          f"speed factor {SPEED:g}; wall {time.monotonic() - t_wall:.0f} s")
    # the nominal states in order; a recovery climb (from the descent or the hold) goes back to the descent
    assert first_visits(landing_states(life.states)) == NOMINAL and life.states[-1] == "LANDED", res.transitions
    # PX4's landed state, or the app's own evidence first (range at the ground, no vertical motion)
    assert transition(life, "LANDED")["event"] in ("TOUCHDOWN", "GROUND_CONTACT")
    assert "FALLBACK" not in life.states
    assert drift_at_takeover > 1.0  # the GPS offset was on: the EKF put the vehicle metres from where it was
    assert err <= PRECISION_LIMIT_M
    return {"error": err, "ekf": ekf_err}


# ---------------------------------------------------------------------------------------------------- (a)
@pytest.mark.timeout(1200)
async def test_px4_return_mode_precision_landing(px4: Callable[..., Px4Process], tmp_path: Path) -> None:
    await precision_landing(px4, tmp_path, "mode")


# ---------------------------------------------------------------------------------------------------- (b)
@pytest.mark.timeout(1200)
async def test_px4_mission_rtl_item_precision_landing(px4: Callable[..., Px4Process], tmp_path: Path) -> None:
    await precision_landing(px4, tmp_path, "mission")


# ---------------------------------------------------------------------------------------------------- (c)
@pytest.mark.timeout(1200)
async def test_px4_pilot_position_mode_releases_control(px4: Callable[..., Px4Process], tmp_path: Path) -> None:
    t_wall = time.monotonic()
    rig = await start_rig(px4, tmp_path)
    rig.gcs.sticks()  # the pilot's joystick, centred, from the start: PX4's Position mode needs it
    try:
        life = await start_with_mission(rig)
        await fly_to_landing(rig, life)
        await descending_below(rig, life, 5.0, 180)
        sent_earlier = life.vehicle.stats.setpoints_sent
        await rig.sim_sleep(0.5)
        sent_before = life.vehicle.stats.setpoints_sent
        assert sent_before > sent_earlier and life.vehicle.in_control  # the app is flying the vehicle
        t_pilot = time.monotonic()
        await rig.gcs.set_mode("POSCTL")  # the pilot takes over
        await rig.until(lambda: life.state == "FALLBACK", 3, "FALLBACK after the pilot's mode change")
        t_release = time.monotonic() - t_pilot
        tr = transition(life, "FALLBACK")
        assert tr["event"] == "PILOT_OVERRIDE", tr
        assert not life.vehicle.in_control
        assert life.vehicle.control_lost_to is not None and life.vehicle.control_lost_to.value == "POSHOLD"
        sent_at_release = life.vehicle.stats.setpoints_sent
        # the pilot keeps the vehicle: no mode change and no setpoint from the app for 10 s of simulated time
        h_pilot = rig.true_height()
        t_hold = rig.sim_time()
        while rig.sim_time() - t_hold < 10.0:
            assert rig.gcs.mode == "POSCTL", f"mode changed to {rig.gcs.mode} after the pilot chose Position"
            await asyncio.sleep(0.05)
        h_after = rig.true_height()
        sent_after = life.vehicle.stats.setpoints_sent - sent_at_release
        assert sent_after <= 2  # at most what was in flight
        assert life.state == "FALLBACK"
        assert any("PL FALLBACK: pilot changed mode" in t for t in rig.gcs.texts), rig.gcs.texts[-10:]
        await rig.land_and_disarm(180)
        await rig.finish(life, 60)  # FALLBACK and on the ground ends the run
    finally:
        await rig.close()
    assert landing_states(life.states) == ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH",
                                           "FALLBACK"], life.app.result.transitions
    print(f"\nPX4 SITL pilot Position mode mid-descent at {h_pilot:.2f} m: released {t_release:.2f} s (wall) after "
          f"the request; POSCTL kept for 10 s (height then {h_after:.2f} m), {sent_after} setpoints after the "
          f"release; states {life.states}; wall {time.monotonic() - t_wall:.0f} s")


# ---------------------------------------------------------------------------------------------------- (d)
@pytest.mark.timeout(1500)
async def test_px4_killed_companion_restart_resumes(px4: Callable[..., Px4Process], tmp_path: Path) -> None:
    t_wall = time.monotonic()
    # offboard loss -> Return, which hovers at RTL_DESCEND_ALT (RTL_LAND_DELAY -1)
    rig = await start_rig(px4, tmp_path, {"COM_OBL_RC_ACT": 3})
    try:
        first = await start_with_mission(rig)
        await fly_to_landing(rig, first)
        await descending_below(rig, first, 4.5, 180)
        h_kill = rig.true_height()
        t_kill = rig.sim_time()
        await rig.kill(first)
        # PX4 flies the last setpoint until COM_OF_LOSS_T, then its failsafe returns (PX4 may hold for
        # COM_FAIL_ACT_T first; without manual control input it did not)
        await rig.until(lambda: rig.gcs.mode != "OFFBOARD", 30, "PX4 out of Offboard after the companion died")
        t_out = rig.sim_time() - t_kill
        mode_after_loss = rig.gcs.mode
        assert t_out < OF_LOSS_T_S + 1.5, f"left Offboard {t_out:.1f} s after the companion died"
        await rig.until(lambda: rig.gcs.mode == "AUTO.RTL", 60, "Return after the offboard-loss hold")
        t_rtl = rig.sim_time() - t_kill
        assert rig.gcs.armed
        h_rtl = rig.true_height()

        second = await rig.start_companion()  # new process: new link, same store
        await rig.finish(second, 400)
        await rig.until(lambda: not rig.gcs.armed, 60, "disarmed after touchdown")
        err = rig.true_error()
    finally:
        await rig.close()
    print(f"\nPX4 SITL companion killed at {h_kill:.2f} m: out of Offboard after {t_out:.1f} s (to {mode_after_loss}), "
          f"Return after {t_rtl:.1f} s (simulated) at {h_rtl:.2f} m; restarted: {second.states}, true landing "
          f"error {err:.3f} m; wall {time.monotonic() - t_wall:.0f} s")
    assert landing_states(first.states) == ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH"]
    # the restart loaded the completed teach, saw Return near home, and landed again
    assert first_visits(landing_states(second.states)) == ["IDLE", "PASSIVE", "RETURN", "DESCEND_MATCH", "HOLD_1M",
                                                           "FINAL_DESCENT", "LANDED"], second.app.result.transitions
    assert second.states[-1] == "LANDED"
    assert second.app.result.transitions[0]["event"] == "RESUMED"
    assert err <= PRECISION_LIMIT_M


# ---------------------------------------------------------------------------------------------------- (e)
@pytest.mark.timeout(900)
async def test_px4_plain_return_lands_off(px4: Callable[..., Px4Process], tmp_path: Path) -> None:
    """PX4 alone: the same mission, wind and GPS offset, RTL_LAND_DELAY 0 (Return lands)."""
    t_wall = time.monotonic()
    rig = await start_rig(px4, tmp_path, {"RTL_LAND_DELAY": 0}, speed=PLAIN_SPEED, with_camera=False)
    try:
        await rig.upload_mission()
        await rig.start_mission()
        await rig.until(lambda: rig.true_height() > 7.5, 180, "the climb through the teach height")
        await rig.cruise_then_return(WEATHER, 180)
        drift = rig.ekf_error()
        await rig.until(lambda: not rig.gcs.armed, 300, "Return landed and disarmed")
        err, ekf_err = rig.true_error(), rig.ekf_error()
    finally:
        await rig.close()
    print(f"\nPX4 SITL plain Return: true landing error {err:.3f} m (EKF off by {ekf_err:.2f} m at touchdown, "
          f"{drift:.2f} m at the return); speed factor {PLAIN_SPEED:g}; wall {time.monotonic() - t_wall:.0f} s")
    assert drift > 1.0
    assert err >= 1.0


# ---------------------------------------------------------------------------------------------------- (f)
def uorb_field(text: str, name: str) -> str | None:
    """A field's value in px4-listener's output (None if absent)."""
    for line in text.splitlines():
        key, _, value = line.strip().partition(":")
        if key == name:
            return value.strip()
    return None


@pytest.mark.timeout(1200)
async def test_px4_landing_target_mode_feeds_px4_precision_landing(px4: Callable[..., Px4Process],
                                                                  tmp_path: Path) -> None:
    t_wall = time.monotonic()
    rig = await start_rig(px4, tmp_path, PLD_PARAMS, return_by="mode", mode="landing_target")
    pose_seen: list[str] = []
    try:
        life = await start_with_mission(rig)
        await rig.teach_and_return(life, WEATHER, 180)
        await rig.until(lambda: life.state == "TARGET" or not rig.gcs.armed, 180, "LANDING_TARGET streamed")
        while rig.gcs.armed:  # PX4's own view of the target while it lands
            if life.vehicle.stats.landing_targets_sent > 0 and not pose_seen:
                text = await asyncio.to_thread(rig.proc.listener, "landing_target_pose")
                if uorb_field(text, "abs_pos_valid") == "True":
                    pose_seen.append(text)
            await rig.sim_sleep(1.0)
            assert rig.sim_time() < 900, "PX4's precision landing did not land"
        err, ekf_err = rig.true_error(), rig.ekf_error()
        await rig.finish(life, 30)
        px4_log = rig.proc.log_path.read_text(errors="replace")
    finally:
        await rig.close()
    sent = life.vehicle.stats.landing_targets_sent
    precland = [line.split(PRECLAND_LINE, 1)[1].strip() for line in px4_log.splitlines() if PRECLAND_LINE in line]
    pose = "never valid" if not pose_seen else \
        f"x_abs {uorb_field(pose_seen[0], 'x_abs')} y_abs {uorb_field(pose_seen[0], 'y_abs')} " \
        f"timestamp {uorb_field(pose_seen[0], 'timestamp')}"
    print(f"\nPX4 SITL landing_target mode: true error {err:.3f} m (EKF off by {ekf_err:.2f} m), {sent} "
          f"LANDING_TARGET sent; PX4 precision landing states {precland}; landing_target_pose {pose}; "
          f"states {life.states}; setpoints {life.vehicle.stats.setpoints_sent}; wall {time.monotonic() - t_wall:.0f} s")
    assert life.vehicle.stats.setpoints_sent == 0  # PX4 flew: the companion never took control
    assert "TARGET" in life.states and sent > 20
    assert pose_seen, "PX4's landing_target_pose never showed a valid absolute position"
    # PX4's states: horizontal approach, descend (above the target), final approach; fallback: a plain landing
    assert "descend" in precland and "fallback" not in precland, precland
    assert err <= LANDING_TARGET_LIMIT_M
