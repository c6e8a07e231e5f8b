"""The robot daemon's own safety gate for setpoints that other daemons send (the fleet).

A remote engine filters its user's target in its own frame, but the robot's daemon is the
safety authority: every remote setpoint passes this gate before it reaches the vehicle. The
gate works in the daemon's reference frame {D} (the robot's configured `frame`, else its
odometry frame {R}) and guarantees for every output:

* it lies inside the daemon's geofence box,
* it is at least the keep-out radius (horizontally) from every person the daemon knows of,
  local or remote (several cylinders, unlike the engine's one around its own user),
* it is no farther than `max_speed * dt` from the previous output.

An unsafe step is replaced by the previous output (holding is always safe), and the stream is
seeded with the robot's own position so a new holder never makes it jump. Pure: times are
arguments.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from pointd.core.safety import limit_step
from pointd.core.types import Vec3

Frame = tuple[float, float, float, float]
IDENTITY: Frame = (0.0, 0.0, 0.0, 0.0)


def _to_d(frame: Frame, p_r: np.ndarray) -> np.ndarray:
    x, y, z, yaw = frame
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * p_r[0] - s * p_r[1] + x, s * p_r[0] + c * p_r[1] + y, p_r[2] + z])


def _to_r(frame: Frame, p_d: np.ndarray) -> np.ndarray:
    x, y, z, yaw = frame
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = p_d[0] - x, p_d[1] - y
    return np.array([c * dx + s * dy, -s * dx + c * dy, p_d[2] - z])


def person_in_r(frame_hr: Frame) -> np.ndarray:
    """Where a person stands in {R}, given that person's T_hr (the origin of their {H})."""
    return _to_r(frame_hr, np.zeros(3))


@dataclass(frozen=True, slots=True)
class GateLimits:
    """The numbers the gate enforces, from the robot daemon's SafetyConfig."""

    geofence_min: Vec3
    geofence_max: Vec3
    keep_out_radius: float
    max_speed: float


class FleetGate:
    """Filters one robot's remote setpoint stream (in {R}) against the daemon's limits."""

    def __init__(self, limits: GateLimits, frame: Frame = IDENTITY) -> None:
        self.limits = limits
        self.frame = frame
        self._prev: np.ndarray | None = None  # last output, in {D}
        self._t: float | None = None
        self.clipped = 0
        self.held = 0

    def reset(self, position_r: Iterable[float] | None, t: float | None = None) -> None:
        """Start a new stream at the robot's position (None: at the first target, projected)."""
        self._prev = None if position_r is None else self._project(_to_d(self.frame, np.asarray(list(position_r), float)), [])
        self._t = t

    def _safe(self, p: np.ndarray, people: list[np.ndarray]) -> bool:
        lo, hi, r = np.asarray(self.limits.geofence_min), np.asarray(self.limits.geofence_max), self.limits.keep_out_radius
        if not (np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9)):
            return False
        return all(math.hypot(p[0] - q[0], p[1] - q[1]) >= r - 1e-9 for q in people)

    def _project(self, p: np.ndarray, people: list[np.ndarray]) -> np.ndarray:
        lo, hi, r = np.asarray(self.limits.geofence_min), np.asarray(self.limits.geofence_max), self.limits.keep_out_radius
        out = np.clip(p, lo, hi)
        for q in people:  # push radially out of each cylinder it is in
            d = out[:2] - q[:2]
            n = float(np.hypot(*d))
            if n < r:
                d = d / n if n > 1e-9 else np.array([1.0, 0.0])
                out[:2] = q[:2] + d * r * (1.0 + 1e-6)
        return np.clip(out, lo, hi)

    def apply(self, target_r: Iterable[float], t: float, people_r: Iterable[Iterable[float]] = ()) -> Vec3:
        """The safe setpoint (in {R}) for `target_r` at time `t`, with people at `people_r` ({R})."""
        people = [_to_d(self.frame, np.asarray(list(q), float)) for q in people_r]
        want = _to_d(self.frame, np.asarray(list(target_r), float))
        if not np.all(np.isfinite(want)):
            want = self._prev if self._prev is not None else np.zeros(3)
        cand = self._project(want, people)
        if not np.allclose(cand, want):
            self.clipped += 1
        if self._prev is not None:
            dt = 0.0 if self._t is None else max(0.0, t - self._t)
            cand = limit_step(self._prev, cand, self.limits.max_speed * max(dt, 1e-3))
            if not self._safe(cand, people):
                self.held += 1
                cand = self._prev if self._safe(self._prev, people) else self._project(self._prev, people)
        self._prev, self._t = cand, t
        out = _to_r(self.frame, cand)
        return (float(out[0]), float(out[1]), float(out[2]))
