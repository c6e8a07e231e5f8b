"""Online localizers: buffer rays and robot poses as they arrive, re-estimate T_hr, accept by
residual and uncertainty; MultiLocalizer runs one per candidate robot and identifies the
followed one (pure: timestamps are arguments).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pointd.core.localization.lagged import (
    DEFAULT_LAGS,
    MIN_LAG_WINDOW,
    LagTest,
    held_out_lag,
    localize_lagged,
    pair_by_time,
)
from pointd.core.localization.noise import PointingNoise, refine_correlated
from pointd.core.localization.solver import (
    _DEFAULT_THRESHOLD,
    Estimate,
    _Problem,
    _solve,
    _validate,
)

log = logging.getLogger(__name__)

def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return a

class OnlineLocalizer:
    """Buffers rays and robot poses and re-estimates T_hr as data arrives (pure: timestamps are
    arguments).

    Each ray is paired with the robot position linearly interpolated at the ray's timestamp (minus
    the arm's lag, when `lags` has more than one value: the best lag is then estimated too, from
    windows of at least `min_lag_window` s, see localize_lagged). Rays
    newer than the last pose wait for it; rays older than the first pose, or falling in a pose gap
    longer than `max_pose_gap`, are not used. Only rays of the last `window` seconds are kept (at
    most `max_pairs`). `estimate(t)` warm-starts from the previous estimate.

    `good_enough` holds when the latest estimate has residual < `residual_threshold` (radians,
    10 degrees by default as in the thesis author's implementation) and uncertainty (metres: the
    1-sigma horizontal error of the user's position as the robot would compute it, see Estimate)
    < `uncertainty_bound`, from at least `min_pairs` pairs spanning at least `min_duration` s.
    On the benchmark's simulated sessions (sigma 0.005) with `lags=DEFAULT_LAGS` and the 0.15 m
    default bound, that is reached after ~4 s (median) with a median head error of ~0.3 m.
    """

    def __init__(
        self,
        window: float = 10.0,
        *,
        max_pairs: int = 1000,
        residual_threshold: float = _DEFAULT_THRESHOLD,
        uncertainty_bound: float = 0.15,
        min_pairs: int = 25,
        min_duration: float = 1.0,
        max_pose_gap: float = 0.5,
        lags: Iterable[float] = (0.0,),
        min_lag_window: float = MIN_LAG_WINDOW,
    ) -> None:
        if window <= 0 or max_pairs < 3:
            raise ValueError("window must be > 0 and max_pairs >= 3")
        self.window = float(window)
        self.max_pairs = int(max_pairs)
        self.residual_threshold = float(residual_threshold)
        self.uncertainty_bound = float(uncertainty_bound)
        self.min_pairs = max(int(min_pairs), 3)
        self.min_duration = float(min_duration)
        self.max_pose_gap = float(max_pose_gap)
        self.lags = tuple(sorted(float(x) for x in lags)) or (0.0,)
        self.min_lag_window = float(min_lag_window)
        self._rays: deque[tuple[float, NDArray[np.float64], NDArray[np.float64]]] = deque(
            maxlen=self.max_pairs
        )
        self._poses: deque[tuple[float, NDArray[np.float64]]] = deque()
        self._last: Estimate | None = None
        self._lag = 0.0
        self._duration = 0.0
        self._dirty = False

    # -- input -------------------------------------------------------------------------------
    def add_ray(self, t: float, origin: ArrayLike, direction: ArrayLike) -> None:
        """A pointing ray in {H} at time t (seconds)."""
        o, d = _vec3(origin, "origin"), _vec3(direction, "direction")
        norm = float(np.linalg.norm(d))
        if norm < 1e-12:
            raise ValueError("direction must be non-zero")
        self._rays.append((float(t), o, d / norm))
        self._dirty = True

    def add_pose(self, t: float, position: ArrayLike) -> None:
        """The robot's position in its frame {R} at time t; out-of-order poses are ignored."""
        t = float(t)
        p = _vec3(position, "position")
        if self._poses and t <= self._poses[-1][0]:
            log.debug("ignoring out-of-order pose at %.3f", t)
            return
        self._poses.append((t, p))
        # Keep what a ray of the window (or an older buffered one) could need, lag included.
        oldest = min(self._rays[0][0], t - self.window) if self._rays else t - self.window
        horizon = oldest - self.lags[-1] - self.max_pose_gap
        while len(self._poses) > 2 and self._poses[1][0] < horizon:
            self._poses.popleft()
        self._dirty = True

    def _trim(self, t: float) -> None:
        while self._rays and self._rays[0][0] < t - self.window:
            self._rays.popleft()
            self._dirty = True

    def pairs(
        self, lag: float = 0.0
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The pairable (times, origins, directions, robot positions) at `lag`, as arrays."""
        if not self._rays or not self._poses:
            empty = np.zeros((0, 3))
            return np.zeros(0), empty, empty.copy(), empty.copy()
        tr = np.fromiter((r[0] for r in self._rays), float, len(self._rays))
        tp = np.fromiter((q[0] for q in self._poses), float, len(self._poses))
        pp = np.array([q[1] for q in self._poses])
        valid, pts = pair_by_time(tr, tp, pp, lag, self.max_pose_gap)
        o = np.array([r[1] for r in self._rays])[valid]
        d = np.array([r[2] for r in self._rays])[valid]
        return tr[valid], o, d, pts

    @property
    def n_pairs(self) -> int:
        """Number of rays currently paired with a robot position (at zero lag)."""
        return len(self.pairs()[0])

    # -- output ------------------------------------------------------------------------------
    def estimate(self, t: float) -> Estimate | None:
        """Re-estimate from the rays of the last `window` seconds before t; None if too few."""
        self._trim(t)
        if not self._dirty:
            return self._last
        self._dirty = False
        tr, o, d, p = self.pairs(0.0)
        if len(self.lags) > 1 and len(tr) >= self.min_pairs:
            tp = np.fromiter((q[0] for q in self._poses), float, len(self._poses))
            pp = np.array([q[1] for q in self._poses])
            est, self._lag = localize_lagged(
                tr, o, d, tp, pp, self.lags, self.max_pose_gap, self._last, self.min_lag_window
            )
            n = est.n
        else:
            n = len(tr)
            est = None
            if n >= self.min_pairs:
                est = _solve(_Problem(*_validate(o, d, p)), self._warm())
        self._duration = float(tr[-1] - tr[0]) if len(tr) > 1 else 0.0
        if est is None or n < self.min_pairs:
            self._last = None
            return None
        self._last = est
        return est

    def test_lag(
        self, est: Estimate | None = None, lags: Iterable[float] = DEFAULT_LAGS
    ) -> tuple[Estimate, LagTest]:
        """Re-estimate with the arm's lag where the buffered window constrains it (held_out_lag,
        warm-started from `est`); the lag found becomes `lag`. For a buffer fed at lag 0."""
        if len(self._rays) < 3 or len(self._poses) < 2:
            raise ValueError("test_lag: not enough buffered data")
        tr = np.fromiter((r[0] for r in self._rays), float, len(self._rays))
        o = np.array([r[1] for r in self._rays])
        d = np.array([r[2] for r in self._rays])
        tp = np.fromiter((q[0] for q in self._poses), float, len(self._poses))
        pp = np.array([q[1] for q in self._poses])
        lag, out, test = held_out_lag(tr, o, d, tp, pp, lags, self.max_pose_gap, est)
        self._lag = lag
        return out, test

    def _warm(self) -> NDArray[np.float64] | None:
        return None if self._last is None else self._last.params

    @property
    def last(self) -> Estimate | None:
        """The most recent estimate, if any."""
        return self._last

    @property
    def lag(self) -> float:
        """The arm's lag (s) behind the robot that the latest estimate used."""
        return self._lag

    @property
    def duration(self) -> float:
        """Time span (s) of the pairs the latest estimate used."""
        return self._duration

    def is_good_enough(self, est: Estimate | None) -> bool:
        """Whether `est` (from this buffer) passes the residual, uncertainty and size tests."""
        return (
            est is not None
            and not est.degenerate
            and est.n >= self.min_pairs
            and self._duration >= self.min_duration
            and est.residual < self.residual_threshold
            and est.uncertainty < self.uncertainty_bound
        )

    @property
    def good_enough(self) -> bool:
        """Whether the latest estimate is good enough to act on."""
        return self.is_good_enough(self._last)

    def reset(self) -> None:
        """Drop all buffered data and the last estimate."""
        self._rays.clear()
        self._poses.clear()
        self._last = None
        self._lag = 0.0
        self._duration = 0.0
        self._dirty = False

@dataclass(frozen=True)
class Identification:
    """Ranking of candidate robots by residual, and the decision if one is clear."""

    ranking: list[tuple[str, Estimate]]
    chosen: str | None
    reason: str

class MultiLocalizer:
    """One OnlineLocalizer per candidate robot, all fed the same rays (thesis 5.2, online).

    A robot is chosen when its estimate is good enough (see OnlineLocalizer) and its residual is
    clearly below the runner-up's: runner-up >= `separation` x best AND runner-up - best >=
    `min_margin` (radians). With a single candidate only the good-enough test applies.

    Passing `lags=DEFAULT_LAGS` (an OnlineLocalizer option) makes every candidate estimate the
    arm's lag too, which separates candidates better offline (see identify_lagged); it is not
    the default because in the simulated landing scenario the lagged frames brought the
    diagonal passes ~0.1 m closer to the user.

    With `auto_lag`, the chosen robot's estimate is re-fitted once, when it is chosen, with the
    arm's lag where its window constrains it (OnlineLocalizer.test_lag, a held-out test; the
    result is in `lag_test`); the buffers must then be fed at lag 0.

    With `noise` (a PointingNoise), the chosen robot's estimate is refined once, when it is
    chosen, by refine_correlated on its buffered pairs (one fit, milliseconds, so it can run in
    the 50 Hz loop; ranking every candidate that way at every check would not). Off by default
    in the engine (loc_noise_model): on the simulated identify scenario (10 seeds) the median
    head error is 0.23 m with or without it, as that person's noise is not the benchmark's.
    """

    def __init__(
        self,
        names: Iterable[str] = (),
        *,
        separation: float = 1.5,
        min_margin: float = math.radians(0.5),
        noise: PointingNoise | None = None,
        auto_lag: bool = False,
        **online_kwargs: object,
    ) -> None:
        self.auto_lag = bool(auto_lag)
        self.lag_test: LagTest | None = None
        self.separation = float(separation)
        self.min_margin = float(min_margin)
        self.noise = noise
        self._kwargs = online_kwargs
        self._robots: dict[str, OnlineLocalizer] = {}
        for name in names:
            self.add_robot(name)

    @property
    def names(self) -> list[str]:
        """Candidate robot names."""
        return list(self._robots)

    def add_robot(self, name: str) -> None:
        """Start tracking a candidate (its buffer starts empty)."""
        if name not in self._robots:
            self._robots[name] = OnlineLocalizer(**self._kwargs)

    def remove_robot(self, name: str) -> None:
        """Stop tracking a candidate."""
        self._robots.pop(name, None)

    def localizer(self, name: str) -> OnlineLocalizer:
        """The per-robot online localizer."""
        return self._robots[name]

    def add_ray(self, t: float, origin: ArrayLike, direction: ArrayLike) -> None:
        """One ray, shared by every candidate."""
        for loc in self._robots.values():
            loc.add_ray(t, origin, direction)

    def add_pose(self, name: str, t: float, position: ArrayLike) -> None:
        """A pose of one candidate robot in its own frame."""
        self._robots[name].add_pose(t, position)

    def estimate(self, t: float) -> Identification:
        """Re-estimate every candidate and decide whether one is clearly the followed robot."""
        ranking = []
        for name, loc in self._robots.items():
            est = loc.estimate(t)
            if est is not None:
                ranking.append((name, est))
        ranking.sort(key=lambda item: item[1].residual)
        if not ranking:
            return Identification([], None, "not enough data")
        if len(ranking) < len(self._robots):
            return Identification(ranking, None, "waiting for data from every candidate")
        name, best = ranking[0]
        loc = self._robots[name]
        lagged, test = best, None
        if self.auto_lag and loc.duration >= loc.min_duration:
            try:
                lagged, test = loc.test_lag(best)
            except ValueError as exc:
                log.warning("lag test skipped: %s", exc)
        # A lagging arm leaves correlated residuals at lag 0, which inflate the uncertainty:
        # judge the best candidate at the lag the held-out test found.
        if not loc.is_good_enough(lagged):
            return Identification(ranking, None, "best candidate not good enough yet")
        if len(ranking) > 1:
            runner = ranking[1][1].residual
            if runner < self.separation * best.residual or runner - best.residual < self.min_margin:
                return Identification(ranking, None, "candidates not clearly separated")
        if self.auto_lag:
            best, self.lag_test = lagged, test
            ranking[0] = (name, best)
        if self.noise is not None:
            ranking[0] = (name, self._refine(self._robots[name], best))
        return Identification(ranking, name, "ok")

    def _refine(self, loc: OnlineLocalizer, est: Estimate) -> Estimate:
        """The chosen estimate refined under the pointing-noise model (unchanged if it fails)."""
        assert self.noise is not None
        tr, o, d, p = loc.pairs(loc.lag)
        if len(tr) < 3:
            return est
        try:
            return refine_correlated(tr, o, d, p, est, self.noise)
        except (ValueError, np.linalg.LinAlgError) as exc:
            log.warning("correlated refinement skipped: %s", exc)
            return est

    def reset(self) -> None:
        """Reset every candidate's buffer."""
        for loc in self._robots.values():
            loc.reset()
