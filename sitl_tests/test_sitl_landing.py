"""The unchanged companion application flying ArduCopter SITL (issue 5, item 3).

(a) takeoff teach: keyframes recorded into the store while the app is in ASCEND_RECORD;
(b) a mission 30 m out with an RTL item, GPS drift and wind: precision landing on the true takeoff
    point, against the autopilot's own RTL in the same conditions;
(c) the pilot changes mode mid-descent: control released at once, the pilot's mode stays;
(d) the companion dies mid-descent: ArduCopter's GUIDED timeout stops the vehicle; a restarted
    companion (new process, same keyframe store) resumes and lands.

Each test flies a fresh SITL instance (parameters from copter.parm + landing.parm + the test's own),
so no parameter outlives its test. Errors are true positions from SIM_STATE, never the EKF's.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from sitl_tests.landing_rig import (
    RTL_SEQ,
    Life,
    Rig,
    Weather,
    landing_states,
    store_complete,
    store_count,
    store_keyframes,
    transition,
)
from sitl_tests.launcher import SitlProcess

pytestmark = [pytest.mark.sitl, pytest.mark.slow]

#: SITL speed while the app uses its camera (takeoff teach, landing), and otherwise
VISION_SPEEDUP = 1.0
CRUISE_SPEEDUP = 5.0
NOMINAL = ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH", "HOLD_1M", "FINAL_DESCENT", "LANDED"]
PRECISION_LIMIT_M = 0.3
GUID_TIMEOUT_S = 3.0  # copter.parm
#: no EKF drift (a short ramp to nothing), the default wind: for tests of what the app does, not of how
#: precisely it lands
CALM = Weather(drift_north_m=0.0, drift_east_m=0.0, drift_ramp_s=0.5)


async def calm_rig(sitl: Callable[..., SitlProcess], workdir: Path, **params: float) -> Rig:
    """ArduPilot SITL in CALM weather (plus `params`), at the landing tests' camera and cruise speeds."""
    return await Rig.start(sitl, workdir, {**CALM.params(), **params}, vision_speedup=VISION_SPEEDUP,
                           cruise_speedup=CRUISE_SPEEDUP)


async def start_with_mission(rig: Rig) -> Life:
    """Start the companion, then upload the mission from the test's ground station: the companion must
    notice the mission uploaded after it connected (MISSION_CURRENT's total changes) and know its RTL item."""
    life = await rig.start_companion()
    await rig.upload_mission()
    assert await _mission_known(life), f"the companion does not know the mission's RTL item: " \
                                       f"{life.vehicle.mission_commands}"
    return life


async def _mission_known(life: Life, timeout_s: float = 20.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if life.vehicle.mission_commands.get(RTL_SEQ) == 20:
            return True
        await asyncio.sleep(0.1)
    return False


async def fly_to_landing(rig: Rig, life: Life, weather: Weather | None) -> None:
    """Mission with teach, cruise (with the drift ramp), RTL item; returns once the app has taken over."""
    await rig.start_mission()
    await rig.until(lambda: life.state not in ("IDLE", "ASCEND_RECORD"), 300, "the teach finished (PASSIVE)")
    assert life.states == ["IDLE", "ASCEND_RECORD", "PASSIVE"]
    assert rig.mission_seq() < RTL_SEQ
    await rig.cruise_then_return(weather or CALM, 120)
    await rig.until(lambda: life.state not in ("PASSIVE",), 120, "the companion took over after RTL")
    assert life.states[:4] == ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN"], life.states


async def descending_in_calm(rig: Rig, height_m: float) -> Life:
    """Companion started, the mission flown in CALM weather, the app descending below height_m."""
    life = await start_with_mission(rig)
    await fly_to_landing(rig, life, CALM)
    await descending_below(rig, life, height_m, 120)
    return life


async def descending_below(rig: Rig, life: Life, height_m: float, timeout_s: float) -> None:
    """Wait until the app is descending (matching, and sinking faster than 0.3 m/s) below height_m."""
    def descending() -> bool:
        sinking = rig.gcs.latest["GLOBAL_POSITION_INT"].vz > 30  # cm/s, down
        return life.state == "DESCEND_MATCH" and rig.true_height() < height_m and sinking

    await rig.until(lambda: descending() or life.state in ("FALLBACK", "LANDED"), timeout_s,
                    f"matched descent below {height_m} m")
    assert life.state == "DESCEND_MATCH", f"{life.states}: {life.app.result.transitions[-1]}"


# ---------------------------------------------------------------------------------------------------- (a)
@pytest.mark.timeout(360)
async def test_takeoff_records_keyframes(sitl: Callable[..., SitlProcess], tmp_path: Path) -> None:
    t_wall = time.monotonic()
    rig = await Rig.start(sitl, tmp_path, {}, vision_speedup=VISION_SPEEDUP, cruise_speedup=CRUISE_SPEEDUP)
    try:
        life = await rig.start_companion()
        assert life.state == "IDLE" and life.vehicle.link_ok
        assert not rig.store_path.exists()
        await rig.guided_takeoff(10.0)
        await rig.until(lambda: life.state == "ASCEND_RECORD", 10, "ASCEND_RECORD on arming")
        await rig.until(lambda: rig.store_path.exists(), 60, "the keyframe store created")
        # keyframes are on disk the moment they are taken, while the app is still recording
        await rig.until(lambda: store_count(rig.store_path) >= 10 or life.state != "ASCEND_RECORD", 120,
                        "10 keyframes stored")
        assert life.state == "ASCEND_RECORD" and not store_complete(rig.store_path)
        await rig.until(lambda: life.state != "ASCEND_RECORD", 240, "the teach finished")
        assert life.states == ["IDLE", "ASCEND_RECORD", "PASSIVE"]
        # the chain registration runs beside the control loop: the store is complete once it is done
        t_chain = await rig.until(lambda: store_complete(rig.store_path), 120, "the teach chain done")
        assert life.state == "PASSIVE"
        assert transition(life, "PASSIVE")["event"] == "TEACH_DONE"

        kfs = store_keyframes(rig.store_path)
        heights = [k.info.height_m for k in kfs]
        fine = [h for h in heights if h <= 2.0]
        assert len(kfs) >= 30, heights
        assert len(fine) >= 12, heights
        assert heights == sorted(heights)
        assert heights[0] <= 0.3 and heights[-1] >= 7.2, heights  # the anchor: the frame at arming, on the ground
        assert all(k.descriptors.shape[0] >= 30 for k in kfs)
        # no drift yet: the anchor (first keyframe) is where the vehicle took off
        anchor = kfs[0].info
        assert rig.takeoff_truth is not None
        assert math.hypot(anchor.north - rig.takeoff_truth[0], anchor.east - rig.takeoff_truth[1]) < 0.3
        await rig.until(lambda: any(t.startswith("PL teach done") for t in rig.gcs.texts), 10,
                        "'PL teach done' at the ground station")

        await rig.land_and_disarm(120)
        await rig.until(lambda: life.state == "IDLE", 10, "the app back in IDLE after disarming")
        await rig.stop(life)
        assert life.states == ["IDLE", "ASCEND_RECORD", "PASSIVE", "IDLE"]
        assert life.vehicle.stats.setpoints_sent == 0  # it only watched
    finally:
        await rig.close()
    print(f"\nSITL (a) teach: {len(kfs)} keyframes ({len(fine)} at or below 2 m), "
          f"heights {heights[0]:.2f}..{heights[-1]:.2f} m, chain done {t_chain:.0f} s (wall) after PASSIVE, "
          f"wall {time.monotonic() - t_wall:.0f} s")


# ---------------------------------------------------------------------------------------------------- (b)
WEATHER = Weather()


async def plain_rtl_error(sitl: Callable[..., SitlProcess], workdir: Path, weather: Weather) -> tuple[float, float]:
    """The autopilot alone: same mission, drift and wind, RTL_ALT_FINAL_M 0 (it lands). Returns
    (true landing error, EKF error at touchdown)."""
    params = {**weather.params(), "RTL_ALT_FINAL_M": 0}
    rig = await Rig.start(sitl, workdir, params, vision_speedup=CRUISE_SPEEDUP, cruise_speedup=CRUISE_SPEEDUP,
                          with_camera=False)
    try:
        await rig.upload_mission()
        await rig.start_mission()
        await rig.until(lambda: rig.true_height() > 7.5, 120, "the climb through the teach height")
        await rig.cruise_then_return(weather, 120)
        await rig.until(lambda: not rig.gcs.armed, 180, "RTL landed and disarmed")
        assert rig.gcs.mode == "AUTO"  # the RTL item lands inside AUTO
        return rig.true_error(), rig.ekf_error()
    finally:
        await rig.close()


@pytest.mark.timeout(900)
async def test_precision_landing_beats_plain_rtl_with_drift_and_wind(sitl: Callable[..., SitlProcess],
                                                                    tmp_path: Path) -> None:
    t_wall = time.monotonic()
    base_err, base_ekf = await plain_rtl_error(sitl, tmp_path / "plain", WEATHER)
    t_base = time.monotonic() - t_wall

    rig = await Rig.start(sitl, tmp_path / "pl", WEATHER.params(), vision_speedup=VISION_SPEEDUP,
                          cruise_speedup=CRUISE_SPEEDUP)
    try:
        life = await start_with_mission(rig)
        await fly_to_landing(rig, life, WEATHER)
        drift_at_takeover = rig.ekf_error()
        await rig.finish(life, 300)
        await rig.until(lambda: not rig.gcs.armed, 30, "disarmed after touchdown")
        err = rig.true_error()
        ekf_err = rig.ekf_error()
    finally:
        await rig.close()
    states = life.states
    res = life.app.result
    print(f"\nSITL (b) precision landing error {err:.3f} m (EKF off by {ekf_err:.2f} m at touchdown, "
          f"{drift_at_takeover:.2f} m at takeover); plain RTL error {base_err:.3f} m (EKF off by {base_ekf:.2f} m); "
          f"states {states}; fixes {res.fixes}, no-fix {res.nofixes}; wall {time.monotonic() - t_wall:.0f} s "
          f"(plain RTL {t_base:.0f} s)")
    assert landing_states(states) == NOMINAL, res.transitions
    # ArduCopter's land detector, or the app's own evidence when that is slower (then LAND disarms it)
    assert transition(life, "LANDED")["event"] in ("TOUCHDOWN", "GROUND_CONTACT")
    assert "FALLBACK" not in states
    # the drift was on: the EKF put the vehicle metres from where it was
    assert drift_at_takeover > 1.0 and base_ekf > 1.0
    assert err < PRECISION_LIMIT_M
    assert base_err > max(1.0, 3 * err)


# ---------------------------------------------------------------------------------------------------- (c)
@pytest.mark.timeout(600)
async def test_pilot_mode_change_mid_descent_releases_control(sitl: Callable[..., SitlProcess],
                                                             tmp_path: Path) -> None:
    t_wall = time.monotonic()
    rig = await calm_rig(sitl, tmp_path)
    try:
        life = await descending_in_calm(rig, 5.0)
        sent_earlier = life.vehicle.stats.setpoints_sent
        await rig.sim_sleep(0.5)
        sent_before = life.vehicle.stats.setpoints_sent
        assert sent_before > sent_earlier and life.vehicle.in_control  # the app is flying the vehicle
        t_pilot = time.monotonic()
        await rig.gcs.set_mode("LOITER")  # the pilot takes over
        await rig.until(lambda: life.state == "FALLBACK", 3, "FALLBACK after the pilot's mode change")
        t_release = time.monotonic() - t_pilot
        tr = transition(life, "FALLBACK")
        assert tr["event"] == "PILOT_OVERRIDE" and "LOITER" in tr["detail"], tr
        assert not life.vehicle.in_control
        assert life.vehicle.control_lost_to is not None and life.vehicle.control_lost_to.value == "LOITER"
        sent_at_release = life.vehicle.stats.setpoints_sent
        # the pilot keeps the vehicle: no mode change and no setpoint from the app for 10 s of SITL time
        # (without an RC transmitter LOITER reads the throttle stick low and descends: the pilot's choice)
        h_pilot = rig.true_height()
        t_hold = rig.sim_time()
        while rig.sim_time() - t_hold < 10.0:
            assert rig.gcs.mode == "LOITER", f"mode changed to {rig.gcs.mode} after the pilot chose LOITER"
            await asyncio.sleep(0.05)
        h_after = rig.true_height()
        assert life.vehicle.stats.setpoints_sent - sent_at_release <= 2  # at most what was in flight
        assert life.state == "FALLBACK"
        assert any("PL FALLBACK: pilot changed mode" in t for t in rig.gcs.texts), rig.gcs.texts[-10:]
        await rig.land_and_disarm(120)
        await rig.finish(life, 30)  # FALLBACK and on the ground ends the run
    finally:
        await rig.close()
    assert life.states == ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH", "FALLBACK"], \
        life.app.result.transitions
    print(f"\nSITL (c) pilot LOITER mid-descent at {h_pilot:.2f} m: released {t_release:.2f} s (wall) after the "
          f"mode showed LOITER; LOITER kept for 10 s (height then {h_after:.2f} m); states {life.states}, "
          f"wall {time.monotonic() - t_wall:.0f} s")


# ---------------------------------------------------------------------------------------------------- (d)
@pytest.mark.timeout(720)
async def test_killed_companion_guided_timeout_then_restart_resumes(sitl: Callable[..., SitlProcess],
                                                                   tmp_path: Path) -> None:
    t_wall = time.monotonic()
    rig = await calm_rig(sitl, tmp_path)
    try:
        first = await descending_in_calm(rig, 4.5)
        h_kill = rig.true_height()
        t_kill = rig.sim_time()
        await rig.kill(first)
        # ArduCopter flies the last setpoint until GUID_TIMEOUT, then stops and holds
        still_moving_at = -1.0
        while True:
            gp = rig.gcs.latest["GLOBAL_POSITION_INT"]
            speed = math.sqrt(gp.vx**2 + gp.vy**2 + gp.vz**2) / 100.0
            dt = rig.sim_time() - t_kill
            if speed > 0.25:
                still_moving_at = dt
            elif dt > GUID_TIMEOUT_S + 0.5:
                break
            assert dt < GUID_TIMEOUT_S + 4.0, f"still moving {dt:.1f} s after the companion died ({speed:.2f} m/s)"
            await asyncio.sleep(0.02)
        assert still_moving_at > GUID_TIMEOUT_S - 1.0, "stopped before GUID_TIMEOUT: not the timeout's work"
        assert rig.gcs.mode == "GUIDED" and rig.gcs.armed
        await rig.sim_sleep(2.0)
        h_hold = rig.true_height()
        gp = rig.gcs.latest["GLOBAL_POSITION_INT"]
        assert math.sqrt(gp.vx**2 + gp.vy**2 + gp.vz**2) / 100.0 < 0.25  # hovering
        assert 1.0 < h_hold < h_kill, (h_kill, h_hold)

        second = await rig.start_companion()  # new process: new link, same store
        await rig.finish(second, 300)
        await rig.until(lambda: not rig.gcs.armed, 30, "disarmed after touchdown")
        err = rig.true_error()
    finally:
        await rig.close()
    assert first.states == ["IDLE", "ASCEND_RECORD", "PASSIVE", "RETURN", "DESCEND_MATCH"]
    # the restart loaded the completed teach, saw RTL's mission item still current, and landed again
    assert landing_states(second.states) == ["IDLE", "PASSIVE", "RETURN", "DESCEND_MATCH", "HOLD_1M",
                                             "FINAL_DESCENT", "LANDED"], second.app.result.transitions
    assert second.app.result.transitions[0]["event"] == "RESUMED"
    assert err < PRECISION_LIMIT_M
    print(f"\nSITL (d) companion killed at {h_kill:.2f} m: the vehicle flew the last setpoint for "
          f"{still_moving_at:.1f} s (SITL time; GUID_TIMEOUT {GUID_TIMEOUT_S:g} s), then held at {h_hold:.2f} m in "
          f"GUIDED; restarted: {second.states}, "
          f"landing error {err:.3f} m; wall {time.monotonic() - t_wall:.0f} s")


# ---------------------------------------------------------------------------------------------------- (e)
#: ArduCopter's own precision landing fed by the companion's LANDING_TARGET (docs/install.md); RTL lands
PLND_PARAMS = {"PLND_ENABLED": 1, "PLND_TYPE": 1, "PLND_EST_TYPE": 1, "PLND_LAG": 0.05, "PLND_STRICT": 1,
               "PLND_RET_MAX": 4, "PLND_XY_DIST_MAX": 2.5, "RTL_ALT_FINAL_M": 0}
LANDING_TARGET_LIMIT_M = 0.15


def precland_log_records(workdir: Path) -> tuple[int, int]:
    """(PL records, PL records with a target acquired) in the autopilot's own dataflash logs: the proof
    that its precision landing used the companion's target."""
    from pymavlink import mavutil

    total = acquired = 0
    for log_path in sorted(workdir.rglob("*.BIN")):
        mlog = mavutil.mavlink_connection(str(log_path))
        while (m := mlog.recv_match(type="PL")) is not None:
            total += 1
            acquired += int(getattr(m, "TAcq", 0) or 0)
    return total, acquired


@pytest.mark.timeout(900)
async def test_landing_target_mode_feeds_arducopter_precision_landing(sitl: Callable[..., SitlProcess],
                                                                     tmp_path: Path) -> None:
    t_wall = time.monotonic()
    rig = await Rig.start(sitl, tmp_path, {**WEATHER.params(), **PLND_PARAMS}, vision_speedup=VISION_SPEEDUP,
                          cruise_speedup=CRUISE_SPEEDUP, mode="landing_target")
    try:
        life = await start_with_mission(rig)
        await rig.teach_and_return(life, WEATHER, 120)
        await rig.until(lambda: life.state == "TARGET" or not rig.gcs.armed, 180, "LANDING_TARGET streamed")
        await rig.until(lambda: not rig.gcs.armed, 300, "ArduCopter's precision landing landed and disarmed")
        err = rig.true_error()
        ekf_err = rig.ekf_error()
        await rig.finish(life, 30)
    finally:
        await rig.close()
    sent = life.vehicle.stats.landing_targets_sent
    pl_total, pl_acq = precland_log_records(rig.proc.workdir)
    print(f"\nSITL (e) landing_target mode: landing error {err:.3f} m (EKF off by {ekf_err:.2f} m), "
          f"{sent} LANDING_TARGET sent, autopilot log: {pl_acq}/{pl_total} PL records with the target acquired; "
          f"states {life.states}; setpoints {life.vehicle.stats.setpoints_sent}; wall {time.monotonic() - t_wall:.0f} s")
    assert life.vehicle.stats.setpoints_sent == 0  # the autopilot flew: the companion never took control
    assert "TARGET" in life.states and sent > 20
    assert pl_acq > 0, "the autopilot's log shows no acquired target"
    assert err <= LANDING_TARGET_LIMIT_M


# ---------------------------------------------------------------------------------------------------- (f)
@pytest.mark.timeout(720)
async def test_sigterm_mid_descent_hands_off_land(sitl: Callable[..., SitlProcess], tmp_path: Path) -> None:
    """A real SIGTERM to the process the companion runs in, mid-descent, with the service's own handler
    (companion run: SIGTERM -> App.request_stop): the vehicle is handed to LAND, ArduCopter shows LAND,
    and the app ends."""
    import os
    import signal

    rig = await calm_rig(sitl, tmp_path)
    loop = asyncio.get_running_loop()
    try:
        life = await descending_in_calm(rig, 5.0)
        loop.add_signal_handler(signal.SIGTERM, life.app.request_stop)
        os.kill(os.getpid(), signal.SIGTERM)
        await rig.until(lambda: life.task.done(), 30, "the app ended after SIGTERM")
        assert rig.gcs.mode == "LAND"
        await rig.until(lambda: not rig.gcs.armed, 120, "LAND landed and disarmed")
    finally:
        loop.remove_signal_handler(signal.SIGTERM)
        await rig.close()
    ho = life.app.result.handoffs[-1]
    assert ho["to"] == "LAND" and "LAND confirmed" in ho["outcome"], life.app.result.handoffs
    assert life.app.result.interrupted
    print(f"\nSITL (f) SIGTERM mid-descent: {ho['outcome']}; states {life.states}")


# ---------------------------------------------------------------------------------------------------- (g)
@pytest.mark.timeout(720)
@pytest.mark.parametrize("range_max_m", [4.0, 7.0])
async def test_short_range_rangefinder_teach_ends_and_lands(sitl: Callable[..., SitlProcess], tmp_path: Path,
                                                            range_max_m: float) -> None:
    """A rangefinder that tops out below the top keyframe (VL53L1X 4 m; ArduCopter's default 7 m): above
    its reach the teach and the landing use the EKF-held height; the teach ends and the landing lands."""
    rig = await calm_rig(sitl, tmp_path, RNGFND1_MAX=range_max_m)
    try:
        life = await start_with_mission(rig)
        await fly_to_landing(rig, life, CALM)
        await rig.finish(life, 300)
        await rig.until(lambda: not rig.gcs.armed, 60, "disarmed after touchdown")
        err = rig.true_error()
    finally:
        await rig.close()
    print(f"\nSITL (g) rangefinder reaching {range_max_m:g} m: landing error {err:.3f} m; states {life.states}")
    assert landing_states(life.states) == NOMINAL, life.app.result.transitions
    assert err <= 0.15
