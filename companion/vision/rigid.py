"""2-D rigid transform between two ground point sets: Procrustes (thesis eqs. 3.5–3.13) inside RANSAC.

The model maps points of the current image onto the keyframe's: ``dst = R(yaw) @ src + t``. Scale is
known (both point sets are metric ground coordinates), so two correspondences fix a hypothesis. RANSAC
hypotheses are drawn, checked and scored as numpy batches; the only Python loop is over batches, whose
count the adaptive iteration bound of eq. 3.14 keeps small.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

#: Hypotheses drawn per batch after the first. Large enough that numpy overhead is amortised.
BATCH = 64
#: The first batch is small, so an easy problem (high inlier ratio) stops almost at once.
FIRST_BATCH = 16


@dataclass(frozen=True)
class RigidFit:
    """A refined 2-D rigid fit ``dst ≈ R(yaw) src + t`` and its support.

    inliers: boolean mask over the input correspondences. residuals: distance (m) of every
    correspondence under the refined model. cov: 3x3 covariance of (tx, ty, yaw).
    alt_support: inlier count of the best sampled hypothesis whose translation is more than the
    separation away from the fit (0 if none), and alt_t that hypothesis' translation; best_support
    is the inlier count of the best sampled hypothesis, comparable with alt_support.
    """

    yaw: float
    t: F64
    inliers: NDArray[np.bool_]
    residuals: F64
    rms_m: float
    cov: F64
    hypotheses: int
    best_support: int
    alt_support: int
    alt_t: F64
    #: roll and pitch correction (rad) of the live frame found by vision.tilt.refine_tilt (0: rigid only)
    droll: float = 0.0
    dpitch: float = 0.0

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def procrustes_2d(src: NDArray[np.floating], dst: NDArray[np.floating]) -> tuple[float, F64]:
    """Least-squares rotation and translation with ``dst ≈ R src + t`` (thesis eqs. 3.5–3.13).

    Centroids, cross-covariance M = P_t,o P_c,o^T, SVD, R = V U^T written for row-vector data;
    the reflection guard flips the last singular direction when det(R) < 0, so a mirrored point
    set yields the best proper rotation instead of a reflection. Returns (yaw, t).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or src.shape[0] < 2:
        raise ValueError(f"procrustes_2d needs two (N>=2, 2) arrays, got {src.shape} and {dst.shape}")
    cs = src.mean(axis=0)
    cd = dst.mean(axis=0)
    a = src - cs
    b = dst - cd
    # H = sum a_i b_i^T; with H = U S V^T the rotation maximising sum b_i . R a_i is V U^T.
    h = a.T @ b
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    t = cd - rot @ cs
    return yaw, t


def _rotate(yaw: float, pts: F64) -> F64:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack((c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]))


def rigid_covariance(src: F64, yaw: float, residuals: F64, sigma_floor_m: float = 0.0) -> F64:
    """Covariance of (tx, ty, yaw) from the Gauss-Newton normal matrix of the inlier set.

    J_i = [I2 | d(R src_i)/dyaw]; cov = sigma² (J^T J)^-1 with sigma² the residual variance
    (2n − 3 degrees of freedom), never below sigma_floor_m² (measurement quantisation), so a fit
    that happens to be perfect still reports an honest spread.
    """
    n = src.shape[0]
    rs = _rotate(yaw, src)
    jtj = np.array([
        [n, 0.0, -rs[:, 1].sum()],
        [0.0, n, rs[:, 0].sum()],
        [-rs[:, 1].sum(), rs[:, 0].sum(), float((rs ** 2).sum())],
    ])
    dof = max(2 * n - 3, 1)
    sigma2 = max(float((residuals ** 2).sum()) / dof, sigma_floor_m ** 2)
    try:
        return sigma2 * np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return np.full((3, 3), np.inf)


def iterations_needed(confidence: float, inlier_ratio: float, sample_size: int) -> int:
    """RANSAC hypotheses for success probability `confidence` at `inlier_ratio` (thesis eq. 3.14)."""
    w = min(max(inlier_ratio, 1e-9), 1.0)
    p_good = w ** sample_size
    if p_good >= 1.0:
        return 1
    return max(1, math.ceil(math.log(1.0 - confidence) / math.log(1.0 - p_good)))


def _draw_samples(rng: np.random.Generator, n: int, k: int, size: int) -> NDArray[np.intp]:
    """k samples of `size` distinct indices in [0, n), as a (k, size) array."""
    if size == 2:
        i = rng.integers(0, n, k)
        j = rng.integers(0, n - 1, k)
        j = j + (j >= i)
        return np.stack((i, j), axis=1)
    # Sorting random keys picks `size` distinct indices per row without a Python loop.
    keys = rng.random((k, n))
    return np.argpartition(keys, size - 1, axis=1)[:, :size]


def _hypotheses(src: F64, dst: F64, samples: NDArray[np.intp]) -> tuple[F64, F64, F64]:
    """Batch Procrustes on each sample: returns (cos, sin, t (k,2)).

    For 2-D point sets the SVD solution has the closed form yaw = atan2(sum a×b, sum a·b) of the
    centred points, which is what each row computes (same answer as procrustes_2d, vectorised).
    """
    a = src[samples]  # (k, m, 2)
    b = dst[samples]
    ca = a.mean(axis=1)
    cb = b.mean(axis=1)
    a = a - ca[:, None, :]
    b = b - cb[:, None, :]
    dot = (a * b).sum(axis=(1, 2))
    cross = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).sum(axis=1)
    norm = np.hypot(dot, cross)
    norm[norm == 0.0] = 1.0
    c = dot / norm
    s = cross / norm
    t = cb - np.stack((c * ca[:, 0] - s * ca[:, 1], s * ca[:, 0] + c * ca[:, 1]), axis=1)
    return c, s, t


def _scale_precheck(src: F64, dst: F64, samples: NDArray[np.intp], tol: float, min_base: float) -> NDArray[np.bool_]:
    """Cheap rejection with the known scale: every pairwise distance inside a sample must agree in
    both point sets within `tol`, and the sample must not be degenerate (points closer than min_base)."""
    m = samples.shape[1]
    ok = np.ones(samples.shape[0], dtype=bool)
    for p in range(m):
        for q in range(p + 1, m):
            ds = np.linalg.norm(src[samples[:, p]] - src[samples[:, q]], axis=1)
            dd = np.linalg.norm(dst[samples[:, p]] - dst[samples[:, q]], axis=1)
            ok &= (np.abs(ds - dd) <= tol) & (ds >= min_base)
    return ok


def ransac_rigid(
    src: NDArray[np.floating],
    dst: NDArray[np.floating],
    threshold_m: float,
    *,
    seed: int = 0,
    confidence: float = 0.999,
    min_inlier_ratio: float = 0.15,
    max_iterations: int = 500,
    sample_size: int = 2,
    separation_m: float = math.inf,
    precheck: bool = True,
    sigma_floor_m: float = 0.0,
    refine_steps: int = 2,
) -> RigidFit | None:
    """Robust rigid fit of ``dst ≈ R src + t`` with RANSAC and a Procrustes refit on all inliers.

    threshold_m: inlier distance on the ground. seed: the RNG seed (deterministic per call).
    The iteration count adapts to the best inlier ratio seen (eq. 3.14), assuming no worse than
    `min_inlier_ratio`, capped by `max_iterations`. `separation_m` defines which sampled hypotheses
    count as distinct from the winner for the ambiguity figures. Returns None when no hypothesis
    has at least `sample_size` + 1 inliers (or there are too few points).
    """
    src64: F64 = np.ascontiguousarray(src, dtype=np.float64)
    dst64: F64 = np.ascontiguousarray(dst, dtype=np.float64)
    return _ransac(src64, dst64, threshold_m, seed, confidence, min_inlier_ratio, max_iterations, sample_size,
                   separation_m, precheck, sigma_floor_m, refine_steps)


def _ransac(src: F64, dst: F64, threshold_m: float, seed: int, confidence: float, min_inlier_ratio: float,
            max_iterations: int, sample_size: int, separation_m: float, precheck: bool, sigma_floor_m: float,
            refine_steps: int) -> RigidFit | None:
    n = src.shape[0]
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
        raise ValueError(f"ransac_rigid needs two (N, 2) arrays, got {src.shape} and {dst.shape}")
    if sample_size < 2:
        raise ValueError("sample_size must be at least 2")
    if n < sample_size + 1:
        return None
    found = _search(src, dst, threshold_m, np.random.default_rng(seed), confidence, min_inlier_ratio,
                    max_iterations, sample_size, precheck)
    if found.best_count < sample_size + 1:
        return None
    refined = _refine(src, dst, found.best_params, threshold_m, sample_size, refine_steps)
    if refined is None:
        return None
    yaw, tvec = refined
    residuals = np.linalg.norm(_rotate(yaw, src) + tvec - dst, axis=1)
    inliers = residuals < threshold_m
    if np.count_nonzero(inliers) < sample_size + 1:
        return None
    r_in = residuals[inliers]
    rms = float(np.sqrt(np.mean(r_in ** 2)))
    cov = rigid_covariance(src[inliers], yaw, r_in, sigma_floor_m)
    alt_support, alt_t = _alternative(found, tvec, separation_m)
    return RigidFit(yaw=yaw, t=tvec, inliers=inliers, residuals=residuals, rms_m=rms, cov=cov,
                    hypotheses=found.drawn, best_support=found.best_count, alt_support=alt_support,
                    alt_t=alt_t)


@dataclass
class _Search:
    """What the hypothesis search found: the best (cos, sin, tx, ty), its inlier count, how many
    hypotheses were drawn, and every hypothesis' translation and count (for the alternative)."""

    best_params: tuple[float, float, float, float]
    best_count: int
    drawn: int
    translations: list[F64]
    counts: list[NDArray[np.intp]]


def _search(src: F64, dst: F64, threshold_m: float, rng: np.random.Generator, confidence: float,
            min_inlier_ratio: float, max_iterations: int, sample_size: int, precheck: bool) -> _Search:
    """Batched RANSAC over minimal samples, with the adaptive stop (the count of draws shrinks as the
    best inlier ratio grows); MSAC cost breaks ties between equal counts in favour of the tighter fit."""
    n = src.shape[0]
    thr2 = threshold_m * threshold_m
    sx, sy = src[:, 0].astype(np.float32), src[:, 1].astype(np.float32)
    dx, dy = dst[:, 0].astype(np.float32), dst[:, 1].astype(np.float32)
    k_cap = min(max_iterations, iterations_needed(confidence, min_inlier_ratio, sample_size))
    k_needed = k_cap
    best_cost = math.inf
    out = _Search((1.0, 0.0, 0.0, 0.0), -1, 0, [], [])
    while out.drawn < k_needed:
        k = min(BATCH if out.drawn else FIRST_BATCH, k_needed - out.drawn)
        samples = _draw_samples(rng, n, k, sample_size)
        out.drawn += k
        if precheck:
            keep = _scale_precheck(src, dst, samples, 2.0 * threshold_m, 2.0 * threshold_m)
            samples = samples[keep]
            if samples.shape[0] == 0:
                continue
        c, s, t = _hypotheses(src, dst, samples)
        # Residuals of every correspondence under every hypothesis: (k, n), float32 for speed.
        c32 = c.astype(np.float32)[:, None]
        s32 = s.astype(np.float32)[:, None]
        t32 = t.astype(np.float32)
        ex = c32 * sx - s32 * sy + (t32[:, 0, None] - dx)
        ey = s32 * sx + c32 * sy + (t32[:, 1, None] - dy)
        d2 = ex * ex + ey * ey
        count = (d2 < thr2).sum(axis=1)
        cost = np.minimum(d2, thr2).sum(axis=1)
        out.translations.append(t)
        out.counts.append(count)
        i = int(np.lexsort((cost, -count))[0])
        if count[i] > out.best_count or (count[i] == out.best_count and cost[i] < best_cost):
            out.best_count = int(count[i])
            best_cost = float(cost[i])
            out.best_params = (float(c[i]), float(s[i]), float(t[i, 0]), float(t[i, 1]))
            w = out.best_count / n
            k_needed = min(k_cap, iterations_needed(confidence, max(w, min_inlier_ratio), sample_size))
    return out


def _refine(src: F64, dst: F64, params: tuple[float, float, float, float], threshold_m: float,
            sample_size: int, refine_steps: int) -> tuple[float, F64] | None:
    """Least-squares refits on the inliers until the inlier set stops changing; None if none is left."""
    c0, s0, tx0, ty0 = params
    yaw = math.atan2(s0, c0)
    tvec = np.array([tx0, ty0])
    inliers = np.zeros(src.shape[0], dtype=bool)
    for _ in range(max(refine_steps, 1)):
        res = np.linalg.norm(_rotate(yaw, src) + tvec - dst, axis=1)
        new_inliers = res < threshold_m
        if np.count_nonzero(new_inliers) < sample_size + 1:
            break
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
        yaw, tvec = procrustes_2d(src[inliers], dst[inliers])
    if not inliers.any():
        return None
    return yaw, tvec


def _alternative(found: _Search, tvec: F64, separation_m: float) -> tuple[int, F64]:
    """The best-supported hypothesis whose translation lies farther than separation_m from the fit's:
    its support and translation (0 and NaN when there is none). A strong one means an ambiguous match."""
    ts = np.concatenate(found.translations)
    counts = np.concatenate(found.counts)
    far = np.linalg.norm(ts - tvec, axis=1) > separation_m
    if not far.any():
        return 0, np.full(2, np.nan)
    j = int(np.argmax(np.where(far, counts, -1)))
    return int(counts[j]), ts[j].copy()
