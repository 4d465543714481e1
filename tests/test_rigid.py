"""Rigid 2-D fit: Procrustes exactness, reflection guard, RANSAC under heavy contamination."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.vision.rigid import (
    _draw_samples,
    _hypotheses,
    iterations_needed,
    procrustes_2d,
    ransac_rigid,
    rigid_covariance,
)


def _transform(pts: np.ndarray, yaw: float, t: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return pts @ np.array([[c, -s], [s, c]]).T + t


def test_procrustes_exact_on_noise_free_points() -> None:
    rng = np.random.default_rng(1)
    src = rng.uniform(-5, 5, (40, 2))
    for yaw in (0.0, 0.3, -1.2, 3.0):
        t = np.array([1.7, -0.4])
        yaw_est, t_est = procrustes_2d(src, _transform(src, yaw, t))
        assert yaw_est == pytest.approx(yaw, abs=1e-12)
        np.testing.assert_allclose(t_est, t, atol=1e-12)


def test_procrustes_reflection_guard_returns_a_rotation() -> None:
    # A mirrored copy has no exact rotation; an unguarded SVD returns det = -1 (a reflection).
    rng = np.random.default_rng(2)
    src = rng.uniform(-1, 1, (30, 2))
    dst = src * np.array([1.0, -1.0])
    yaw, t = procrustes_2d(src, dst)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    assert np.linalg.det(rot) == pytest.approx(1.0)
    # The guarded answer is the best proper rotation: no other yaw fits better.
    def cost(a: float) -> float:
        return float(((_transform(src, a, np.zeros(2)) + t - dst) ** 2).sum())
    grid = np.linspace(-math.pi, math.pi, 721)
    assert cost(yaw) <= min(cost(a) for a in grid) + 1e-9


def test_batched_hypotheses_equal_svd_procrustes() -> None:
    rng = np.random.default_rng(3)
    src = rng.uniform(-3, 3, (50, 2))
    dst = _transform(src, 0.7, np.array([0.2, 0.1])) + rng.normal(0, 0.05, (50, 2))
    for size in (2, 3):
        samples = _draw_samples(rng, 50, 20, size)
        assert all(len(set(row)) == size for row in samples.tolist())
        c, s, t = _hypotheses(src, dst, samples)
        for k in range(20):
            yaw, tt = procrustes_2d(src[samples[k]], dst[samples[k]])
            assert math.atan2(s[k], c[k]) == pytest.approx(yaw, abs=1e-9)
            np.testing.assert_allclose(t[k], tt, atol=1e-9)


def test_iteration_count_matches_thesis_examples() -> None:
    # Thesis §3.3: w = 60 %, P = 99 %, n = 3 -> 18 (18.9, rounded down there); w = 30 % -> 169.
    assert iterations_needed(0.99, 0.6, 3) in (18, 19)
    assert iterations_needed(0.99, 0.3, 3) == 169
    assert iterations_needed(0.99, 0.3, 2) < iterations_needed(0.99, 0.3, 3)


def _contaminated(n: int, outlier_fraction: float, noise: float, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    src = rng.uniform(-6, 6, (n, 2))
    yaw, t = 0.6, np.array([1.3, -2.1])
    dst = _transform(src, yaw, t) + rng.normal(0, noise, (n, 2))
    bad = rng.random(n) < outlier_fraction
    dst[bad] = rng.uniform(-8, 8, (int(bad.sum()), 2))
    return src, dst, bad, np.array([yaw, *t])


@pytest.mark.parametrize("size", [2, 3])
def test_ransac_recovers_transform_with_70_percent_outliers(size: int) -> None:
    src, dst, bad, truth = _contaminated(300, 0.7, 0.01, seed=4)
    fit = ransac_rigid(src, dst, 0.04, seed=7, sample_size=size, min_inlier_ratio=0.2, max_iterations=2000)
    assert fit is not None
    assert fit.yaw == pytest.approx(truth[0], abs=2e-3)
    np.testing.assert_allclose(fit.t, truth[1:], atol=5e-3)
    # Inliers are (almost exactly) the uncontaminated correspondences.
    assert np.count_nonzero(fit.inliers & bad) <= 3
    assert np.count_nonzero(fit.inliers & ~bad) >= 0.95 * np.count_nonzero(~bad)
    assert fit.rms_m < 0.03
    # The refit is least squares on its inliers.
    yaw_ls, _ = procrustes_2d(src[fit.inliers], dst[fit.inliers])
    assert fit.yaw == pytest.approx(yaw_ls, abs=1e-12)


def test_ransac_is_deterministic_per_seed_and_adaptive() -> None:
    src, dst, _, _ = _contaminated(200, 0.5, 0.01, seed=5)
    a = ransac_rigid(src, dst, 0.04, seed=11)
    b = ransac_rigid(src, dst, 0.04, seed=11)
    assert a is not None and b is not None
    assert a.yaw == b.yaw and np.array_equal(a.t, b.t) and a.hypotheses == b.hypotheses
    clean = ransac_rigid(src[:20], _transform(src[:20], 0.1, np.zeros(2)), 0.04, seed=1)
    assert clean is not None
    # All inliers: eq. 3.14 stops after the first batch, well before the cap.
    assert clean.hypotheses < a.hypotheses <= 500


def test_ransac_reports_a_distinct_competing_hypothesis() -> None:
    # Two equally supported motions (repetitive ground): the runner-up is found and reported.
    rng = np.random.default_rng(6)
    src = rng.uniform(-5, 5, (200, 2))
    dst = _transform(src, 0.0, np.array([0.0, 0.0]))
    dst[100:] += np.array([1.0, 0.0])
    fit = ransac_rigid(src, dst, 0.03, seed=3, separation_m=0.4)
    assert fit is not None
    assert fit.alt_support >= 0.8 * fit.best_support
    assert np.linalg.norm(fit.alt_t - fit.t) == pytest.approx(1.0, abs=0.05)


def test_ransac_gives_up_on_pure_noise() -> None:
    rng = np.random.default_rng(8)
    src = rng.uniform(-5, 5, (60, 2))
    dst = rng.uniform(-5, 5, (60, 2))
    fit = ransac_rigid(src, dst, 0.05, seed=2)
    assert fit is None or fit.n_inliers / 60 < 0.15


def test_covariance_matches_monte_carlo_spread() -> None:
    rng = np.random.default_rng(9)
    src = rng.uniform(-4, 4, (80, 2))
    truth_t = np.array([0.5, 0.25])
    est = []
    for _ in range(300):
        dst = _transform(src, 0.2, truth_t) + rng.normal(0, 0.02, (80, 2))
        yaw, t = procrustes_2d(src, dst)
        est.append([t[0], t[1], yaw])
    spread = np.cov(np.array(est).T)
    dst = _transform(src, 0.2, truth_t) + rng.normal(0, 0.02, (80, 2))
    yaw, t = procrustes_2d(src, dst)
    res = np.linalg.norm(_transform(src, yaw, t) - dst, axis=1)
    cov = rigid_covariance(src, yaw, res)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.sqrt(np.diag(spread)), rtol=0.35)
    # A perfect fit still reports the floor.
    cov0 = rigid_covariance(src, 0.0, np.zeros(80), sigma_floor_m=0.01)
    assert cov0[0, 0] == pytest.approx(1e-4 / 80, rel=0.05)


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError):
        procrustes_2d(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError):
        ransac_rigid(np.zeros((5, 3)), np.zeros((5, 3)), 0.1)
    assert ransac_rigid(np.zeros((2, 2)), np.zeros((2, 2)), 0.1) is None
