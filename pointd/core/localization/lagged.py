"""Identification by residual (thesis 5.2) and the arm's lag behind the robot: ray/pose pairing
by time, lagged solves, ranking of candidate robots.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pointd.core.localization.noise import PointingNoise, refine_correlated
from pointd.core.localization.solver import Estimate, _rz, localize

DEFAULT_LAGS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)  # s, the arm trailing the robot
MIN_LAG_WINDOW = 2.5  # s: shorter windows do not constrain the lag (benchmark: it overfits)
#: The held-out lag test (held_out_lag): blocks of this many seconds, at least this many of them,
#: and the paired t statistic (per-block held-out differences) a lag must reach against lag 0.
#: 0 means: the lag with the lower held-out error wins. Chosen on the simulated population
#: (20 people x 2 sessions, 5 s windows): median head error 0.19 m with 0, 0.24 m with 1, and
#: 2 almost never let a lag through (0.31 m, as lag 0); the held-out split is what keeps the
#: lag from fitting noise.
LAG_BLOCK_S = 1.0
LAG_MIN_BLOCKS = 4
LAG_T_STAT = 0.0


@dataclass(frozen=True)
class LagTest:
    """What held_out_lag decided: the lag used, the best lag tried, and the evidence."""

    lag: float
    best: float
    t_stat: float
    blocks: int
    held_out_deg: dict[float, float]

def identify(
    origins: ArrayLike,
    directions: ArrayLike,
    candidates: Mapping[str, ArrayLike],
) -> list[tuple[str, Estimate]]:
    """Localize one set of rays against each candidate robot's positions (thesis 5.2).

    Returns (name, estimate) pairs sorted by residual, smallest first: the first is the robot the
    user most likely followed. The raw mean angle was kept as the score after measuring
    alternatives on the benchmark (2 and 5 s windows, 150-300 replicas per sigma): RMS, median,
    range-weighted angles, a whitened (GLS) residual with the simulator's own noise covariance,
    an uncertainty (evidence) term, an acceleration-profile correlation and plausibility gates
    (fitted path under the ground, nearer than 0.5 m or farther than 15 m) each moved the rate by
    at most 1-2 points or lowered it. Short-window misses come from the slow pointing wobble
    (without it, 2 s identification is 93% instead of 81-84%). With timestamps,
    identify_lagged(..., noise=PointingNoise()) models that wobble and does better (see there).
    Where pointd chooses the paths it does not need to: the daemon's session patterns
    (pointd.core.interaction.session_patterns) carry opposite vertical waves, and on them this ranking
    picks the followed robot from 2 s windows in every benchmark replica (see
    benchmarks/localization.py).
    """
    if not candidates:
        raise ValueError("no candidate robots")
    ranked = [(name, localize(origins, directions, pts)) for name, pts in candidates.items()]
    ranked.sort(key=lambda item: item[1].residual)
    return ranked

def identify_lagged(
    ray_times: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    candidates: Mapping[str, tuple[ArrayLike, ArrayLike]],
    lags: Iterable[float] = DEFAULT_LAGS,
    max_gap: float = 0.5,
    min_duration: float | None = None,
    noise: PointingNoise | None = None,
) -> list[tuple[str, Estimate, float]]:
    """identify() from timestamped rays and raw odometry, estimating each candidate's arm lag.

    `candidates` maps a name to (pose_times, positions) in that robot's frame. Returns
    (name, estimate, lag) sorted best first. Why lags: the arm trails the followed robot, and at
    triangle corners that lag costs the right candidate more residual than shape mismatch costs
    the wrong one.

    With `noise` (a PointingNoise), every (candidate, lag) fit is refined by refine_correlated and
    candidates are ranked by its `score`, the whitened residual; the lag is searched at any window
    length unless `min_duration` says otherwise. On the benchmark (sigma 0.005, 400 replicas)
    this raises identification at 2 s from 77% (mean angle) to 85%, at 5 s from 98% to 99%.
    Without `noise`, candidates are ranked by mean angle (localize_lagged) and windows shorter
    than `min_duration` (default MIN_LAG_WINDOW: the mean angle overfits the lag there) use the
    smallest lag only, so this then equals identify.
    """
    if not candidates:
        raise ValueError("no candidate robots")
    lags = tuple(lags)
    if min_duration is None:
        min_duration = MIN_LAG_WINDOW if noise is None else 0.0
    ranked = [
        (
            name,
            *localize_lagged(
                ray_times, origins, directions, *poses, lags, max_gap, None, min_duration, noise
            ),
        )
        for name, poses in candidates.items()
    ]
    ranked.sort(key=lambda item: _rank_key(item[1], noise))
    return ranked

def pair_by_time(
    ray_times: ArrayLike,
    pose_times: ArrayLike,
    positions: ArrayLike,
    lag: float = 0.0,
    max_gap: float = 0.5,
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Robot positions at each ray's time minus `lag`, linearly interpolated between poses.

    Returns (valid mask over rays, positions (M,3) of the valid rays). A ray is valid when poses
    bracket its (lagged) time at most `max_gap` seconds apart, or a pose has exactly its time.
    `pose_times` must be increasing."""
    tr = np.asarray(ray_times, dtype=float) - lag
    tp = np.asarray(pose_times, dtype=float)
    pp = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(tp) == 0:
        return np.zeros(len(tr), dtype=bool), np.zeros((0, 3))
    hi = np.searchsorted(tp, tr, side="left")  # first pose at or after the ray
    exact = (hi < len(tp)) & (tp[np.minimum(hi, len(tp) - 1)] == tr)
    inside = (hi > 0) & (hi < len(tp))
    hi_c = np.clip(hi, 1, len(tp) - 1)
    gap_ok = (tp[hi_c] - tp[hi_c - 1]) <= max_gap
    valid = exact | (inside & gap_ok)
    if len(tp) == 1:
        return valid, np.repeat(pp, int(valid.sum()), axis=0)
    h = hi_c[valid]
    a = ((tr[valid] - tp[h - 1]) / (tp[h] - tp[h - 1]))[:, None]
    out = pp[h - 1] + a * (pp[h] - pp[h - 1])
    ex = exact[valid]
    out[ex] = pp[np.minimum(hi[valid][ex], len(tp) - 1)]
    return valid, out

def _lagged_pairs(
    ray_times: NDArray[np.float64],
    pose_times: ArrayLike,
    positions: ArrayLike,
    lags: tuple[float, ...] | list[float],
    max_gap: float,
) -> tuple[NDArray[np.bool_], list[NDArray[np.float64]]]:
    """The rays pairable at every lag (mask) and, per lag, the robot positions for those rays:
    residuals at different lags then compare like with like."""
    masks, points = [], []
    for lag in lags:
        valid, pts = pair_by_time(ray_times, pose_times, positions, lag, max_gap)
        masks.append(valid)
        points.append(pts)
    common = np.logical_and.reduce(masks)
    return common, [pts[common[valid]] for valid, pts in zip(masks, points, strict=True)]

def localize_lagged(
    ray_times: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    pose_times: ArrayLike,
    positions: ArrayLike,
    lags: Iterable[float] = DEFAULT_LAGS,
    max_gap: float = 0.5,
    initial: Estimate | None = None,
    min_duration: float = MIN_LAG_WINDOW,
    noise: PointingNoise | None = None,
) -> tuple[Estimate, float]:
    """Localize while also estimating how far (s) the arm lags the robot.

    People follow a moving robot a little late; pairing each ray with the robot position `lag`
    seconds earlier removes that systematic error. Every lag in `lags` is tried on the rays that
    are pairable at all of them (so residuals compare like with like), warm-starting each solve
    from the previous one; returns the estimate with the smallest residual and its lag. Windows
    shorter than `min_duration` seconds cannot tell a lag from a shift of the path, so only the
    smallest lag is used there. With `noise`, each lag's solve is refined by refine_correlated
    and the smallest `score` wins instead."""
    lags = sorted(float(x) for x in lags)
    if not lags:
        raise ValueError("no lags to try")
    tr = np.asarray(ray_times, dtype=float)
    if len(tr) and tr.max() - tr.min() < min_duration:
        lags = lags[:1]
    o, d = np.asarray(origins, dtype=float), np.asarray(directions, dtype=float)
    common, points = _lagged_pairs(tr, pose_times, positions, lags, max_gap)
    chol = None if noise is None else noise.cholesky(tr[common])
    best: tuple[Estimate, float] | None = None
    guess = initial
    for lag, pts in zip(lags, points, strict=True):
        est = guess = localize(o[common], d[common], pts, initial=guess)
        if noise is not None:
            est = refine_correlated(tr[common], o[common], d[common], pts, guess, noise, chol=chol)
        if best is None or _rank_key(est, noise) < _rank_key(best[0], noise):
            best = (est, lag)
    assert best is not None
    return best

def _rank_key(est: Estimate, noise: PointingNoise | None) -> float:
    """What lags and candidates are compared by: the mean angle, or the score under `noise`."""
    return est.residual if noise is None else est.score

# ------------------------------------------------------------------------------------------------
# Correlated pointing noise
# ------------------------------------------------------------------------------------------------


def _angles(o: NDArray, d: NDArray, p_h: NDArray) -> NDArray[np.float64]:
    v = p_h - o
    return np.arctan2(np.linalg.norm(np.cross(d, v), axis=1), np.einsum("ij,ij->i", d, v))


def held_out_lag(
    ray_times: ArrayLike,
    origins: ArrayLike,
    directions: ArrayLike,
    pose_times: ArrayLike,
    positions: ArrayLike,
    lags: Iterable[float] = DEFAULT_LAGS,
    max_gap: float = 0.5,
    initial: Estimate | None = None,
    *,
    block_s: float = LAG_BLOCK_S,
    min_blocks: int = LAG_MIN_BLOCKS,
    t_stat: float = LAG_T_STAT,
) -> tuple[float, Estimate, LagTest]:
    """The arm's lag, but only where the window constrains it; else 0 (the smallest lag).

    Why a test: the mean angle always drops a little when a free lag is added, so fitting the
    lag to a short or noisy window makes frames worse (localize_lagged on recorded sessions:
    3 s windows 0.52 -> 0.89 m median). Here the window is cut into `block_s` blocks, even and
    odd blocks form two folds, and for every lag the transform fitted on one fold predicts the
    other (held out: the slow wobble, correlated over ~0.5 s, cannot be fitted into the block
    it is judged on). The lag with the smallest held-out mean angle is used only if it beats
    the smallest lag on held-out data (mean over blocks lower, and a paired t statistic of
    the per-block differences of at least `t_stat`), over at least `min_blocks` blocks. Returns (lag, estimate on every pair at
    that lag, the test's numbers).
    """
    lags = sorted(float(x) for x in lags)
    if not lags:
        raise ValueError("no lags to try")
    tr = np.asarray(ray_times, dtype=float)
    o, d = np.asarray(origins, dtype=float), np.asarray(directions, dtype=float)
    common, points = _lagged_pairs(tr, pose_times, positions, lags, max_gap)
    t, o, d = tr[common], o[common], d[common]
    base = localize(o, d, points[0], initial=initial)
    blocks = np.floor((t - t[0]) / block_s).astype(int) if len(t) else np.zeros(0, int)
    n_blocks = int(blocks.max()) + 1 if len(t) else 0
    fold = blocks % 2 == 0
    if n_blocks < min_blocks or min(int(fold.sum()), int((~fold).sum())) < 10 or len(lags) == 1:
        return lags[0], base, LagTest(lags[0], lags[0], 0.0, n_blocks, {})
    per_block: dict[float, NDArray[np.float64]] = {}
    guess = base
    for lag, pts in zip(lags, points, strict=True):
        err = np.empty(len(t))
        for train in (fold, ~fold):
            est = localize(o[train], d[train], pts[train], initial=guess)
            test = ~train
            err[test] = _angles(o[test], d[test], pts[test] @ _rz(est.yaw).T + est.translation)
        guess = localize(o, d, pts, initial=guess)
        per_block[lag] = np.array([err[blocks == k].mean() for k in range(n_blocks)])
    totals = {lag: float(v.mean()) for lag, v in per_block.items()}
    best = min(totals, key=totals.__getitem__)
    diff = per_block[lags[0]] - per_block[best]
    sd = float(diff.std(ddof=1)) if n_blocks > 1 else 0.0
    stat = float(diff.mean()) / (sd / math.sqrt(n_blocks)) if sd > 0 else 0.0
    lag = best if best != lags[0] and diff.mean() > 0 and stat >= t_stat else lags[0]
    report = LagTest(lag, best, stat, n_blocks, {k: math.degrees(v) for k, v in totals.items()})
    if lag == lags[0]:
        return lag, base, report
    return lag, localize(o, d, points[lags.index(lag)], initial=base), report
