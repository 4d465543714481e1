"""GroundHeight: the rangefinder over the takeoff plane, the EKF height across steps in the ground."""

from __future__ import annotations

import math

import pytest

from companion.landing.height import GroundHeight


def climb(gh: GroundHeight, ground: list[tuple[float, float]], baro_bias: float = 0.1, rate: float = 0.5,
          dt: float = 0.1, until: float = 20.0) -> list[tuple[float, float, float, bool]]:
    """Climb at `rate` from 0.2 m; `ground` lists (t_from, ground height) below the vehicle. Returns
    (t, true height above the takeoff plane, estimate, on_plane) per step."""
    out = []
    t = 0.0
    while t < until:
        h_true = 0.2 + rate * t
        g = 0.0
        for t0, gz in ground:
            if t >= t0:
                g = gz
        r = gh.update(t, h_true - g, -(h_true - 0.2) + baro_bias)
        assert r is not None
        out.append((t, h_true, r.height_m, r.on_plane))
        t += dt
    return out


def test_on_flat_ground_the_rangefinder_is_used_as_is() -> None:
    gh = GroundHeight()
    for _, h_true, est, on in climb(gh, []):
        assert on and est == pytest.approx(h_true, abs=1e-9)
    assert gh.steps == 0


def test_a_raised_deck_below_does_not_change_the_height() -> None:
    gh = GroundHeight()
    # a 0.6 m deck comes below at t = 3 s and stays there for 10 s, then the ground is the plane again
    res = climb(gh, [(3.0, 0.6), (13.0, 0.0)])
    over = [(h, e, on) for t, h, e, on in res if 3.05 < t < 12.95]
    assert over and all(abs(e - h) < 0.02 and not on for h, e, on in over)
    assert all(on and abs(e - h) < 1e-9 for t, h, e, on in res if t > 13.05)
    assert gh.steps == 1


def test_a_sunken_step_is_held_too() -> None:
    gh = GroundHeight()
    res = climb(gh, [(2.0, -0.5)], until=6.0)
    assert all(abs(e - h) < 0.02 for _, h, e, _ in res)
    assert not res[-1][3] and gh.last is not None and gh.last.step_m == pytest.approx(0.5, abs=0.02)


def test_slow_baro_drift_is_followed_not_taken_for_a_step() -> None:
    gh = GroundHeight(drift_tau_s=5.0)
    t, errs = 0.0, []
    while t < 60.0:  # hover at 3 m while the EKF height drifts by 1 cm/s
        r = gh.update(t, 3.0, -2.8 + 0.01 * t)
        assert r is not None and r.on_plane
        errs.append(abs(r.height_m - 3.0))
        t += 0.1
    # the rangefinder stays trusted; when it drops out, the held height has followed the drift
    held = gh.update(t, None, -2.8 + 0.01 * t)
    assert held is not None and not held.on_plane
    assert held.height_m == pytest.approx(3.0, abs=0.1)
    assert max(errs) == 0.0


def test_a_step_that_lasts_too_long_re_anchors() -> None:
    gh = GroundHeight(hold_s=5.0)
    gh.update(0.0, 2.0, -1.8)
    r = gh.update(0.1, 1.0, -1.8)  # the rangefinder jumps by 1 m (an edge) while the EKF stays: a step
    assert r is not None and not r.on_plane and r.height_m == pytest.approx(2.0)
    for k in range(2, 80):  # ... that never ends: after hold_s the rangefinder is the takeoff plane again
        r = gh.update(0.1 * k, 1.0, -1.8)
    assert r is not None and r.on_plane and r.height_m == 1.0


def test_an_ekf_height_reset_is_not_taken_for_a_step() -> None:
    gh = GroundHeight()
    gh.update(0.0, 2.0, -1.8)
    r = None
    for k in range(1, 20):  # the EKF resets its height by 0.6 m while the rangefinder goes on smoothly
        r = gh.update(0.1 * k, 2.0 - 0.05 * k, -1.8 + 0.05 * k - (0.6 if k >= 5 else 0.0))
        assert r is not None and r.on_plane and r.height_m == pytest.approx(2.0 - 0.05 * k)
    assert gh.steps == 0
    held = gh.update(2.0, None, -1.8 + 0.05 * 20 - 0.6)  # the reference followed the reset
    assert held is not None and held.height_m == pytest.approx(1.0, abs=0.02)


def test_an_ekf_height_wandering_faster_than_the_drift_time_is_followed() -> None:
    gh = GroundHeight(drift_tau_s=10.0)
    t = 0.0
    while t < 12.0:  # descending at 0.5 m/s from 8 m; the EKF height wanders 0.8 m every 3 s
        h = 8.0 - 0.5 * t
        r = gh.update(t, h, -(h + 0.4 * math.sin(2.0 * math.pi * t / 3.0)))
        assert r is not None and r.on_plane and r.height_m == pytest.approx(h)
        t += 0.066
    assert gh.steps == 0


def test_the_step_threshold_grows_with_height() -> None:
    gh = GroundHeight(step_m=0.3, step_fraction=0.05)
    gh.update(0.0, 10.0, -10.0)
    r = gh.update(0.1, 10.45, -10.0)  # 0.45 m at 10 m: rangefinder noise over rough ground, not a step
    assert r is not None and r.on_plane
    r = gh.update(0.2, 8.0, -10.0)  # 2 m: a step
    assert r is not None and not r.on_plane and r.height_m == pytest.approx(10.0, abs=0.05)


def test_before_any_reading_there_is_no_height_and_bad_values_are_refused() -> None:
    gh = GroundHeight()
    assert gh.update(0.0, None, -1.0) is None
    assert gh.update(0.1, 1.0, math.nan) is None
    with pytest.raises(ValueError, match="step_m"):
        GroundHeight(step_m=0.0)
    with pytest.raises(ValueError, match="finite"):
        gh.anchor(math.inf, 0.0)
