"""The thesis's performance metrics for simulated sessions (ch. 3.4-3.5, 6.4.1).

* Time to target and trajectory length relative to the straight line, per
  segment between two targets (3D study: between consecutive cleared targets;
  landing study: from the moment the robot left its start by 20 cm to the land
  command, and the path from the start to the landing spot).
* Landing error |p_a - P_i|, split into a radial part (along the user -> target
  direction, i.e. depth as the user sees it) and a tangential part, in the
  horizontal plane.

Pure functions of recorded arrays; positions are in the user frame {H}.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike

log = logging.getLogger(__name__)

#: Confirmation zone of the 3D study (3.4 step 6): horizontal radius and half height (m).
ZONE_HORIZONTAL = 0.10
ZONE_VERTICAL = 0.20
#: Time in the zone that clears a target (s).
CLEAR_HOLD_S = 2.0
#: The head point of the thesis's localization error metric (4.4.4), in {H}.
HEAD = np.array([0.0, 0.0, 1.83])


def path_length(points: ArrayLike) -> float:
    """Line integral of a polyline (N, 3): sum of |p_{k+1} - p_k|."""
    p = np.asarray(points, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def relative_length(points: ArrayLike, start: ArrayLike, end: ArrayLike) -> float:
    """Path length divided by the straight distance start -> end (1.0 is ideal)."""
    straight = float(np.linalg.norm(np.asarray(end, float) - np.asarray(start, float)))
    if straight < 1e-9:
        return math.nan
    return path_length(points) / straight


def departure_time(
    times: ArrayLike, points: ArrayLike, origin: ArrayLike, distance: float = 0.2
) -> float | None:
    """First time the path is `distance` away from `origin` (ch. 6.4.1's t_0), or None."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(points, dtype=float)
    if len(p) == 0:
        return None
    far = np.linalg.norm(p - np.asarray(origin, float), axis=1) >= distance
    idx = np.flatnonzero(far)
    return None if idx.size == 0 else float(t[idx[0]])


@dataclass(frozen=True)
class LandingError:
    """Horizontal landing error and its decomposition w.r.t. the user."""

    error: float
    radial: float
    tangential: float


def landing_error(
    actual: ArrayLike, target: ArrayLike, user: ArrayLike = (0.0, 0.0)
) -> LandingError:
    """Landing error in the horizontal plane, split along and across the user -> target line.

    `radial` is signed (positive = landed beyond the target as seen from the
    user), `tangential` is signed (positive = to the user's left).
    """
    a = np.asarray(actual, dtype=float)[:2]
    p = np.asarray(target, dtype=float)[:2]
    u = np.asarray(user, dtype=float)[:2]
    e = a - p
    los = p - u
    n = float(np.linalg.norm(los))
    if n < 1e-9:
        return LandingError(float(np.linalg.norm(e)), float(np.linalg.norm(e)), 0.0)
    r_hat = los / n
    t_hat = np.array([-r_hat[1], r_hat[0]])
    return LandingError(float(np.linalg.norm(e)), float(e @ r_hat), float(e @ t_hat))


@dataclass(frozen=True)
class Segment:
    """One target-to-target segment of a session."""

    index: int
    start: str
    end: str
    time_to_target: float
    path_length: float
    straight: float
    relative_length: float
    landing: LandingError | None = None

    def to_dict(self) -> dict:
        """JSON-able form."""
        return asdict(self)


def segment(
    index: int,
    names: tuple[str, str],
    path: ArrayLike,
    p_from: ArrayLike,
    p_to: ArrayLike,
    t0: float,
    t1: float,
) -> Segment:
    """Metrics of one segment: the `path` flown between `t0` and `t1` from `p_from` to `p_to`."""
    straight = float(np.linalg.norm(np.asarray(p_to, float) - np.asarray(p_from, float)))
    length = path_length(path)
    rel = length / straight if straight > 1e-9 else math.nan
    return Segment(index, names[0], names[1], float(t1 - t0), length, straight, rel)


def summarize(values: Sequence[float]) -> dict:
    """Median, mean, min and max of the finite values (None when there are none)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"n": 0, "median": None, "mean": None, "min": None, "max": None}
    return {
        "n": int(v.size),
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "min": float(np.min(v)),
        "max": float(np.max(v)),
    }


def summarize_segments(segments: Sequence[Segment]) -> dict:
    """Per-metric summaries over segments, as the thesis's tables report them."""
    out = {
        "time_to_target_s": summarize([s.time_to_target for s in segments]),
        "relative_length": summarize([s.relative_length for s in segments]),
    }
    landings = [s.landing for s in segments if s.landing is not None]
    if landings:
        out["landing_error_m"] = summarize([x.error for x in landings])
        out["landing_radial_abs_m"] = summarize([abs(x.radial) for x in landings])
        out["landing_tangential_abs_m"] = summarize([abs(x.tangential) for x in landings])
    return out
