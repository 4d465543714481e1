"""The field world profile: each effect acts, with the statistics and timing its model says."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from companion.geometry import r_world_body
from companion.sim.field import (
    COMPONENTS,
    EFFECTS,
    Compute,
    Estimator,
    FieldProfile,
    GaussMarkov,
    Gear,
    GroundEffect,
    LandDetector,
    Lens,
    Mount,
    RangefinderErrors,
    StreamClock,
    Timing,
    Vibration,
    YawBehaviour,
    euler_zyx,
)
from companion.sim.harness import SimHarness
from companion.sim.scenario import Scenario
from companion.sim.true_lens import LensCamera
from companion.sim.vehicle import EkfErrors, MissionItem, SimVehicle, VehicleParams, ground_effect_gain
from companion.sim.wind import FieldWind, GpsDrift, Wind, dryden_low_altitude
from companion.sim.worldspec import Box
from companion.types import FlightMode
from companion.vision.camera import load_camera

CALM = Wind(0.0, 0.0, 0.0, 0)


def vehicle(profile: FieldProfile, wind: Wind | FieldWind = CALM, seed: int = 3) -> SimVehicle:
    v = SimVehicle(wind=wind, drift=GpsDrift(0.0, 30.0, 0, jitter_m=0.0), seed=seed, field_profile=profile,
                   params=VehicleParams(imu_noise_rad=0.0, yaw_bias_rad=0.0, baro_offset_m=0.0))
    return v


def guided(v: SimVehicle, height: float) -> SimVehicle:
    v.arm()
    v.set_mode(FlightMode.GUIDED)
    while v.height_above_ground() < height:
        v.command_velocity(0.0, 0.0, -1.0, 0.0)
        v.advance(0.05)
    for _ in range(20):
        v.command_velocity(0.0, 0.0, 0.0, 0.0)
        v.advance(0.05)
    return v


def autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float((x[:-lag] * x[lag:]).mean() / x.var())


# ------------------------------------------------------------------------------------------- the profile
def test_profile_draws_every_effect_inside_its_ranges_and_each_switches_off_alone() -> None:
    a = FieldProfile.draw(7)
    assert a.active() == list(EFFECTS)
    assert FieldProfile.draw(7) == a  # from the seed alone
    assert FieldProfile.draw(8) != a
    for name, comp in COMPONENTS.items():
        c = getattr(a, name)
        for k, (lo, hi) in comp.RANGES.items():
            assert lo <= getattr(c, k) <= hi, (name, k)
        b = FieldProfile.draw(7, off=[name])
        assert getattr(b, name) is None
        assert all(getattr(b, n) == getattr(a, n) for n in EFFECTS if n != name)  # the others unchanged
    with pytest.raises(ValueError, match="unknown field effect"):
        FieldProfile.draw(7, off=["sunshine"])
    with pytest.raises(ValueError, match="world profile"):
        Scenario(profile="mars")


def test_ideal_profile_is_the_default_and_adds_nothing() -> None:
    h = SimHarness(Scenario(seed=2))
    assert h.field.active() == []
    assert h.true_camera is h.camera and isinstance(h.vehicle.wind, Wind) and h.vehicle.ekf is None
    f = SimHarness(Scenario(seed=2, profile="field", field_off=["lens"]))
    assert f.field.active() == [n for n in EFFECTS if n != "lens"] and isinstance(f.vehicle.wind, FieldWind)
    assert f.fly_bearing == h.fly_bearing and f.fly_out == h.fly_out  # the same flight plan on the same seed


# ------------------------------------------------------------------------------------------------ timing
def test_stream_clock_gives_the_newest_arrived_message() -> None:
    clk = StreamClock(10.0, 0.1, 0.01, np.random.default_rng(1))
    for t in np.linspace(0.3, 20.0, 500):
        i = clk.newest(float(t))
        assert i is not None and clk.arrival(i) <= t
        later = [j for j in range(i + 1, i + 5) if clk.arrival(j) <= t]
        assert not later
        assert 0.1 <= t - clk.sample_time(i) <= 0.1 + 0.03 + 0.1 + 1e-9  # latency + jitter + one period
    assert clk.newest(0.05) is None


def test_each_stream_has_its_own_stamp_and_staleness() -> None:
    tm = replace(Timing(), position_hz=5.0, position_latency_s=0.15, position_jitter_s=0.0,
                 attitude_latency_s=0.02, attitude_jitter_s=0.0)
    v = guided(vehicle(FieldProfile(timing=tm)), 3.0)
    v.p.guided_shaping = False
    ages_p, ages_a, lags = [], [], []
    for _ in range(100):
        v.command_velocity(2.0, 0.0, 0.0, 0.0)
        v.advance(1 / 15)
        s = v.state()
        assert s is not None
        ages_p.append(v.t - s.position.t)
        ages_a.append(v.t - s.attitude.t)
        assert s.position.t == s.velocity.t and s.t == max(s.position.t, s.attitude.t)
        lags.append(v.pos[0] - s.position.north)
    assert max(ages_p) <= 0.2 + 1e-9 and max(ages_a) <= 0.02 + 1e-9  # a period, not more
    assert max(ages_p) > 0.1
    # at 2 m/s the position message shows where the vehicle was latency + age ago
    assert float(np.mean(lags[-40:])) == pytest.approx(2.0 * (0.15 + 0.1), abs=0.12)


class _PoseRenderer:
    """Stands in for the renderer: records the pose it is asked to render."""

    def __init__(self) -> None:
        self.calls: list[dict[str, Any]] = []

    def render(self, pos: Any, roll: float, pitch: float, yaw: float, body_rates: Any = (0.0, 0.0, 0.0),
               exposure: float = 1.0, t: float = 0.0) -> np.ndarray:
        self.calls.append({"pos": np.array(pos, float), "rpy": (roll, pitch, yaw), "rates": np.array(body_rates),
                           "t": t})
        return np.zeros((4, 4), np.uint8)


def _harness(**field: Any) -> SimHarness:
    """A calm field harness with only the given effects, rendering into a _PoseRenderer."""
    h = SimHarness(Scenario(seed=4, profile="field", wind_m_s=0.0, gust_m_s=0.0), field_profile=FieldProfile(**field))
    h.renderer = _PoseRenderer()  # type: ignore[assignment]
    h.pilot = lambda: None  # type: ignore[method-assign]  # the test flies the vehicle itself
    return h


def test_camera_latency_shifts_the_image_by_speed_times_latency() -> None:
    h = _harness(timing=replace(Timing(), camera_latency_s=0.1, camera_jitter_s=0.0))
    v = h.vehicle
    guided(v, 5.0)
    v.p.guided_shaping = False
    for _ in range(300):  # steady at 3 m/s
        v.command_velocity(3.0, 0.0, 0.0, 0.0)
        v.advance(1 / 15)
    h._frame_n = round(v.t * h.fps)
    frame = asyncio.run(h.next_frame(1.0))
    assert frame is not None and frame.t == pytest.approx(v.t)  # stamped on arrival
    shown = h.renderer.calls[-1]  # type: ignore[attr-defined]
    speed = float(v.vel[0])
    assert speed == pytest.approx(3.0, abs=0.02)
    # an app that takes the image as of Frame.t is off by speed x latency
    assert v.pos[0] - shown["pos"][0] == pytest.approx(speed * 0.1, abs=0.01)
    assert shown["t"] == pytest.approx(frame.t - 0.1)


def test_compute_time_is_charged_drops_frames_and_delays_setpoints() -> None:
    h = _harness(compute=Compute(fixed_s=0.17))
    v = h.vehicle
    v.arm()
    v.set_mode(FlightMode.GUIDED)
    f1 = asyncio.run(h.next_frame(1.0))
    t1 = v.t
    v.command_velocity(0.0, 0.0, -1.0, 0.0)  # sent after 0.17 s of (charged) processing
    assert v._in_flight[-1][0] == pytest.approx(t1 + 0.17 + v.p.setpoint_latency_s)
    f2 = asyncio.run(h.next_frame(1.0))
    assert f1 is not None and f2 is not None and f1.t == pytest.approx(1 / 15)
    assert v.t == pytest.approx(t1 + 0.17)  # the app takes its next frame when it is ready ...
    assert f2.t == pytest.approx(3 / 15)  # ... the newest that arrived meanwhile (frame 2 is dropped)
    assert f2.seq == f1.seq + 1 and h.busy_s[-1] == pytest.approx(0.17)


def test_measured_compute_is_scaled_by_the_target_factor() -> None:
    h = _harness(compute=Compute(factor=4.0))
    asyncio.run(h.next_frame(1.0))
    t0 = h._handed_cpu
    assert t0 is not None
    while h.charged_s() < 0.05:  # busy for 12.5 ms of CPU here
        sum(range(1000))
    assert h.charged_s() == pytest.approx(4.0 * (__import__("time").process_time() - t0), rel=0.05)


# --------------------------------------------------------------------------------------------- estimator
def test_gauss_markov_has_the_configured_rms_and_correlation_time() -> None:
    gm = GaussMarkov(2.0, 20.0, 1, np.random.default_rng(5))
    x = np.array([gm.step(0.5)[0] for _ in range(200_000)])
    assert x.std() == pytest.approx(2.0, rel=0.08)
    assert autocorr(x, 40) == pytest.approx(math.exp(-1.0), abs=0.06)  # lag 20 s = tau
    assert autocorr(x, 120) == pytest.approx(math.exp(-3.0), abs=0.06)


def test_ekf_errors_position_steps_velocity_noise_and_bias_attitude_bias() -> None:
    p = replace(Estimator(), jump_rate_per_s=0.05, vel_noise_tau_s=0.2, vel_bias_tau_s=1000.0)
    e = EkfErrors(p, np.random.default_rng(2), 0.1)
    vel, att = [], []
    for _ in range(20000):
        e.step(0.05)
        vel.append(e.vel_err())
        att.append(e.att_err())
    vel_a, att_a = np.array(vel), np.array(att)
    assert 25 <= len(e.jumps) <= 75  # 0.05 per s over 1000 s
    assert all(0.3 <= float(np.hypot(*j)) <= 1.0 for _, j in e.jumps)
    q = replace(p, jump_rate_per_s=0.0, pos_sigma_m=2.0, pos_tau_s=100.0, pos_smooth_s=5.0)
    e = EkfErrors(q, np.random.default_rng(3), 0.1)
    pos = []
    for _ in range(100_000):
        e.step(0.1)
        pos.append(e.pos_err()[:2])
    pa = np.array(pos)
    assert float(np.sqrt((pa ** 2).sum(1).mean())) == pytest.approx(2.0, rel=0.15)  # the configured RMS
    step = np.abs(np.diff(pa[:, 0]))  # smooth from one message to the next, unlike the raw process
    assert float(np.sqrt((step ** 2).mean())) < 0.2 * 2.0 / math.sqrt(2) * math.sqrt(2 * 0.1 / 100.0)
    # fast noise on top of a slow bias: the rms of the differences at 1 s is the noise's
    d = vel_a[20:, 0] - vel_a[:-20, 0]
    assert d.std() / math.sqrt(2) == pytest.approx(p.vel_noise_m_s, rel=0.25)
    assert np.degrees(att_a[:, 2]).mean() == pytest.approx(math.copysign(p.yaw_error_deg, e.yaw_const), abs=0.5)
    assert 0.02 < np.degrees(np.abs(att_a[:, 0])).mean() < 3 * p.att_bias_deg


def test_the_autopilot_flies_on_its_velocity_estimate() -> None:
    p = replace(Estimator(), vel_noise_m_s=0.0, vel_bias_m_s=0.1, vel_bias_tau_s=1e6, pos_sigma_m=0.0,
                att_bias_deg=0.0, yaw_error_deg=0.0, yaw_drift_deg=0.0, jump_rate_per_s=0.0)
    v = vehicle(FieldProfile(estimator=p), seed=9)
    v.p.guided_shaping = False  # the plain velocity loop: no position hold to undo the bias
    guided(v, 3.0)
    bias = v.ekf.vel_bias.x.copy()  # type: ignore[union-attr]
    for _ in range(100):
        v.command_velocity(0.0, 0.0, 0.0, 0.0)
        v.advance(0.05)
    assert np.hypot(*bias[:2]) > 0.02
    assert v.vel[:2] == pytest.approx(-bias[:2], abs=0.02)  # "standing still" on a biased estimate drifts
    s = v.state()
    assert s is not None and s.velocity.north == pytest.approx(v.vel[0] + v.ekf.vel_err()[0], abs=1e-9)  # type: ignore[union-attr]


# --------------------------------------------------------------------------------------------------- yaw
def test_yaw_at_landing_differs_from_takeoff_in_auto_and_rtl() -> None:
    for prof, turned in ((FieldProfile(yaw=YawBehaviour()), True), (FieldProfile(), False)):
        v = SimVehicle(wind=CALM, drift=GpsDrift(0.0, 30.0, 0, jitter_m=0.0), seed=1, start_yaw_deg=0.0,
                       params=VehicleParams(rtl_alt_m=10.0), field_profile=prof)
        v.arm()
        v.start_mission([MissionItem(0, 0, 10, 1.0), MissionItem(0, 30, 10, 5.0), MissionItem(rtl=True)])
        yaw_rtl = None
        while v.t < 200 and v.armed:
            v.advance(1 / 15)
            if v.mode is FlightMode.RTL and yaw_rtl is None:
                yaw_rtl = v.yaw
        assert not v.armed and yaw_rtl is not None
        if turned:
            assert math.degrees(yaw_rtl) == pytest.approx(90.0, abs=3.0)  # faced the leg east
            assert v.yaw == pytest.approx(yaw_rtl, abs=1e-9)  # RTL and LAND keep it
        else:
            assert v.yaw == pytest.approx(0.0, abs=1e-9)


# -------------------------------------------------------------------------------------------------- wind
def test_wind_mean_follows_the_log_profile() -> None:
    w = FieldWind(6.0, 0.0, 1, roughness_m=0.03)
    assert w.mean_at(10.0) == pytest.approx(6.0)
    assert w.mean_at(1.0) == pytest.approx(6.0 * math.log(1 / 0.03) / math.log(10 / 0.03))
    assert w.mean_at(0.2) < w.mean_at(1.0) < w.mean_at(5.0)


def test_dryden_turbulence_has_the_model_intensity_and_correlation_time() -> None:
    w = FieldWind(5.0, 90.0, 2)  # from the east: blows west
    h = 5.0
    sigma, length = w.sigma_scale(h)
    s_ref, l_ref = dryden_low_altitude(h, w.mean_at(6.096))
    assert (sigma, length) == (s_ref, l_ref)
    hf = h / 0.3048
    assert sigma == pytest.approx(0.1 * w.mean_at(6.096) / (0.177 + 0.000823 * hf) ** 0.4)
    dt, n = 0.1, 200_000
    xs = np.array([w.step(dt, h) for _ in range(n)])
    along = -xs[:, 1]  # west
    across = xs[:, 0]
    assert along.mean() == pytest.approx(w.mean_at(h), abs=0.1)
    assert along.std() == pytest.approx(sigma, rel=0.08)
    assert across.std() == pytest.approx(sigma, rel=0.1)
    tau = length / w.mean_at(h)
    assert autocorr(along, round(tau / dt)) == pytest.approx(math.exp(-1.0), abs=0.07)
    # the lateral Dryden form: autocorrelation exp(-x) (1 - x / 2), x = lag / tau (zero at two scale lengths)
    for x in (0.3, 1.0, 2.0):
        assert autocorr(across, round(x * tau / dt)) == pytest.approx(math.exp(-x) * (1 - x / 2), abs=0.07)


# ------------------------------------------------------------------------------------ near the ground
def test_ground_effect_gain_and_the_descent_it_slows() -> None:
    assert ground_effect_gain(1.0, 0.127) == pytest.approx(1.0, abs=2e-3)
    assert ground_effect_gain(0.127, 0.127) == pytest.approx(1.0 / (1.0 - 1.0 / 16.0))

    def descent_near_ground(prof: FieldProfile) -> float:
        v = guided(vehicle(prof), 1.0)
        speeds = []
        while v.in_air and v.t < 60:
            v.command_velocity(0.0, 0.0, 0.5, 0.0)
            v.advance(0.02)
            if v.height_above_ground() < 0.3:
                speeds.append(v.vel[2])
        return float(np.mean(speeds))

    ge = GroundEffect(rotor_radius_m=0.19, rotor_above_camera_m=0.05, recirc_accel_m_s2=0.0)  # z/R 1.3 standing
    assert descent_near_ground(FieldProfile(ground_effect=ge)) < descent_near_ground(FieldProfile()) - 0.02


def test_recirculation_pushes_sideways_only_near_the_ground() -> None:
    ge = GroundEffect(rotor_radius_m=0.19, rotor_above_camera_m=0.05, recirc_radii=3.0, recirc_accel_m_s2=0.6)
    still = replace(ge, recirc_accel_m_s2=0.0)

    def wander(height: float, g: GroundEffect = ge) -> float:
        v = guided(vehicle(FieldProfile(ground_effect=g), seed=5), height)
        v.p.guided_shaping = False
        v.vel_int[:] = 0.0
        v.vel[:2] = 0.0  # whatever the climb out of the ground's reach left
        v.roll = v.pitch = 0.0
        ss = []
        for _ in range(300):
            v.command_velocity(0.0, 0.0, 1.5 * (v.height_above_ground() - height), 0.0)  # hold the height
            v.advance(0.02)
            ss.append(float(np.hypot(*v.vel[:2])))
        return float(np.mean(ss))

    assert wander(3.0) == wander(3.0, still)  # out of reach up there
    assert wander(0.3) > wander(0.3, still) + 0.003


def test_gear_lets_a_moving_touchdown_slide_then_friction_holds_it() -> None:
    def touchdown_slide(prof: FieldProfile, wind: Wind | FieldWind = CALM) -> float:
        v = guided(vehicle(prof, wind), 1.0)
        v.p.guided_shaping = False
        while v.in_air and v.t < 60:
            v.command_velocity(0.4, 0.0, 0.5, 0.0)
            v.advance(0.02)
        assert v.touchdown is not None
        x0 = float(v.pos[0])
        for _ in range(200):
            v.command_velocity(0.0, 0.0, 0.5, 0.0)
            v.advance(0.02)
        return float(v.pos[0]) - x0

    assert touchdown_slide(FieldProfile()) == 0.0  # the ideal world stops dead
    slide = touchdown_slide(FieldProfile(gear=Gear(friction=0.3, spool_tau_s=1.0, idle_thrust=0.1)))
    assert 0.005 < slide < 0.5
    # a strong wind drags a light-footed vehicle along while the thrust is still up
    windy = Wind(8.0, 8.0, 180.0, 1)  # from the south: blows north
    assert touchdown_slide(FieldProfile(gear=Gear(friction=0.3, spool_tau_s=1.0)), windy) > slide


def test_land_detector_reports_the_touchdown_late_and_land_disarms_then() -> None:
    v = guided(vehicle(FieldProfile(land_detector=LandDetector(delay_s=1.5))), 1.0)
    v.set_mode(FlightMode.LAND)
    first: float | None = None
    while v.armed and v.t < 60:
        v.advance(0.02)
        if not v.in_air and first is None:
            first = v.t
            assert v.reported_in_air()
    assert first is not None and v.disarm_truth is not None
    assert v.disarm_truth.t - first == pytest.approx(1.5, abs=0.05)
    with pytest.raises(Exception, match="in the air"):
        w = guided(vehicle(FieldProfile(land_detector=LandDetector(delay_s=1.5))), 1.0)
        w.set_mode(FlightMode.LAND)
        while w.in_air:
            w.advance(0.02)
        asyncio.run(w.disarm())


# ------------------------------------------------------------------------------------------ rangefinder
def _range_harness(rf: RangefinderErrors, grass: bool = True) -> SimHarness:
    h = SimHarness(Scenario(seed=6, profile="field"), field_profile=FieldProfile(rangefinder=rf))
    assert h.vegetated  # the default world is a lawn
    h.vegetated = grass
    return h


def _hover_ranges(h: SimHarness, height: float, n: int = 400) -> list[Any]:
    v = h.vehicle
    v.pos[2] = -height
    v.in_air = True
    out = []
    for _ in range(n):
        v._record()
        out.append(h._measure_range())
        v.t += 0.01
    return out


def test_rangefinder_reads_grass_tops_short_and_nothing_below_its_minimum() -> None:
    rf = RangefinderErrors(grass_bias_m=0.05, grass_sigma_m=0.0, dropout=0.0, oblique_dropout=0.0)
    grass = _hover_ranges(_range_harness(rf), 2.0)  # the default world: a lawn
    assert np.mean([r.metres for r in grass]) == pytest.approx(1.95, abs=0.01)
    paving = _hover_ranges(_range_harness(rf, grass=False), 2.0)
    assert np.mean([r.metres for r in paving]) == pytest.approx(2.0, abs=0.01)
    low = _hover_ranges(_range_harness(rf), 0.22)
    assert not any(r.valid for r in low)  # 0.17 m over grass: below the SF30's 0.2 m


def test_rangefinder_dropouts_grow_with_oblique_incidence() -> None:
    rf = RangefinderErrors(dropout=0.02, oblique_dropout=0.5)
    h = _range_harness(rf, grass=False)
    level = _hover_ranges(h, 3.0, 2000)
    assert 1 - np.mean([r.valid for r in level]) == pytest.approx(0.02, abs=0.012)
    h.vehicle.roll = math.radians(20.0)
    tilted = _hover_ranges(h, 3.0, 2000)
    expect = 0.02 + 0.5 * math.sin(math.radians(20.0)) ** 2 / 0.25
    assert 1 - np.mean([r.valid for r in tilted]) == pytest.approx(expect, abs=0.04)


def test_rangefinder_mixes_returns_at_an_edge() -> None:
    rf = RangefinderErrors(divergence_deg=2.0, dropout=0.0, oblique_dropout=0.0, grass_bias_m=0.02)
    h = _range_harness(rf, grass=False)
    h.world.boxes.clear()
    h.world.boxes["step"] = Box("step", 0.0, 0.0, 0.0, 2.0, 2.0, 0.5, texture="")  # edge at north = 1 m
    h.vehicle.pos[:2] = [1.0, 0.0]
    rs = [r.metres for r in _hover_ranges(h, 4.0)]
    assert min(rs) > 3.5 - 0.05 and max(rs) < 4.0 + 0.05
    assert np.std(rs) > 0.05  # neither the box top (3.5 m) nor the ground (4 m), but mixes between them


# ------------------------------------------------------------------------------------------------ camera
def test_true_lens_differs_from_the_calibration_within_its_residual() -> None:
    cam = load_camera("fisheye")
    lens = Lens(focal_pct=0.5, centre_dx_px=2.0, centre_dy_px=-1.0, residual_px=0.4)
    true = LensCamera(cam, lens, np.random.default_rng(3))
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1, 1, (2000, 2)), np.ones(2000)])
    uv_n, ok_n = cam.project(pts)
    uv_t, ok_t = true.project(pts)
    keep = ok_n & ok_t
    d = uv_t[keep] - uv_n[keep]
    c = np.array([(cam.width - 1) / 2, (cam.height - 1) / 2])
    expect = 0.005 * (uv_n[keep] - c) + np.array([2.0, -1.0])
    res = d - expect
    assert float(np.sqrt((res ** 2).sum(1).mean())) == pytest.approx(0.4, rel=0.3)
    rays, _ = true.unproject(uv_t[keep])
    assert np.allclose(rays, pts[keep] / np.linalg.norm(pts[keep], axis=1, keepdims=True), atol=1e-6)


def test_mount_tilt_and_vibration_reach_the_renderer() -> None:
    h = _harness(mount=Mount(tilt_deg=1.5, azimuth_deg=30.0))
    v = h.vehicle
    asyncio.run(h.next_frame(1.0))
    roll, pitch, yaw = h.renderer.calls[-1]["rpy"]  # type: ignore[attr-defined]
    axis = r_world_body(roll, pitch, yaw)[:, 2]
    body = r_world_body(v.roll, v.pitch, v.yaw)[:, 2]
    assert math.degrees(math.acos(float(axis @ body))) == pytest.approx(1.5, abs=1e-6)
    assert euler_zyx(r_world_body(0.1, -0.2, 2.0)) == pytest.approx((0.1, -0.2, 2.0))
    h = _harness(vibration=Vibration(rate_rms_deg_s=20.0))
    for _ in range(300):
        asyncio.run(h.next_frame(1.0))
    rates = np.array([c["rates"] for c in h.renderer.calls])  # type: ignore[attr-defined]
    assert np.degrees(rates.std(axis=0)) == pytest.approx([20.0] * 3, rel=0.15)


def test_field_harness_renders_with_the_true_lens_and_the_app_keeps_the_calibration(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import companion.sim.harness as harness

    made: list[Any] = []
    monkeypatch.setattr(harness, "Renderer", lambda camera, *a, **k: made.append(camera) or _PoseRenderer())
    h = SimHarness(Scenario(seed=3, profile="field"), field_profile=FieldProfile(lens=Lens()))
    assert isinstance(h.true_camera, LensCamera) and made == [h.true_camera]
    assert h.camera is h.true_camera.nominal  # what the app's localizer gets (companion.sim.trial)


# --------------------------------------------------------------------------------------------- the CLI
def test_cli_defaults_to_the_field_and_names_unknown_effects() -> None:
    import argparse

    from companion.cli.sim import _scenario, add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    sc = _scenario(p.parse_args(["--field-off", "lens,mount", "--field-off", "gear"]), 1)
    assert sc.profile == "field" and sc.field_off == ["lens", "mount", "gear"]
    assert _scenario(p.parse_args(["--profile", "ideal"]), 1).profile == "ideal"
    with pytest.raises(ValueError, match="unknown effect"):
        _scenario(p.parse_args(["--field-off", "lense"]), 1)


@pytest.mark.slow
def test_a_field_flight_flies_and_reports(tmp_path: Path) -> None:
    from companion.sim.trial import run_trial

    res = run_trial(Scenario(seed=5, profile="field", wind_m_s=2.0, gust_m_s=3.0), out_dir=tmp_path,
                    report=False, baseline=False)
    assert res["profile"] == "field" and set(res["field"]) == set(EFFECTS)
    assert res["states"][-1] in ("IDLE", "LANDED", "FALLBACK") and not res["in_air"]
    assert res["landing_error_m"] is not None
    assert res["landing_error_m"] == res["landing_error_at_disarm_m"]  # measured where it was disarmed


def test_scene_effects_hook_reaches_the_world_and_the_renderer(monkeypatch: pytest.MonkeyPatch) -> None:
    import companion.sim.harness as harness
    from companion.sim.scenario import SceneOptions

    seen: dict[str, Any] = {}
    real_default = harness.World.default

    def default(**kw: Any) -> Any:
        seen["world"] = kw
        return real_default()

    monkeypatch.setattr(harness.World, "default", staticmethod(default))
    monkeypatch.setattr(harness, "scene_effects", lambda sc: SceneOptions(world={"people": sc.seed},
                                                                           renderer={"lod_bias": 1.0}))
    h = SimHarness(Scenario(seed=3, profile="field", field_off=["lens"]))
    assert seen["world"] == {"people": 3} and h.renderer.lod_bias == 1.0


def test_a_scenario_can_set_field_parameters_and_the_homecoming_heading() -> None:
    """Sweeps set a field parameter instead of drawing it, and the takeoff and fly-out headings; the other
    draws (the EKF error, the wind) stay as the seed gives them; a wrong name is an error that names it."""
    from companion.sim.harness import Scenario, SimHarness

    base = SimHarness(Scenario(seed=3, profile="field"))
    h = SimHarness(Scenario(seed=3, profile="field", field_set={"mount.tilt_deg": 1.5}, start_yaw_deg=10.0,
                            fly_bearing_deg=190.0))
    assert h.field.mount is not None and h.field.mount.tilt_deg == 1.5
    assert base.field.mount is not None and h.field.mount.azimuth_deg == base.field.mount.azimuth_deg
    assert h.field.estimator == base.field.estimator
    assert math.degrees(h.fly_bearing) == pytest.approx(190.0)
    assert math.degrees(h.vehicle.yaw) == pytest.approx(10.0)
    with pytest.raises(ValueError, match="no parameter 'tilt'"):
        SimHarness(Scenario(seed=3, profile="field", field_set={"mount.tilt": 1.0}))
    with pytest.raises(ValueError, match="'mount' is off"):
        SimHarness(Scenario(seed=3, profile="field", field_off=["mount"], field_set={"mount.tilt_deg": 1.0}))
