"""Always-on safety filters for setpoints, in the user frame {H}.

Every target the interaction engine wants to send passes through
`SafetyFilter.apply` before it is converted into the robot frame. The filter
guarantees, for every output after the first:

* it lies inside the geofence box,
* its horizontal distance from the user (the z axis of {H}) is at least the
  keep-out radius,
* it is no farther than `max_speed * dt` from the previous output.

The first output of a stream (no previous setpoint) is the target projected into
the safe set; callers seed the stream with the robot's own position so the
robot never jumps. When a speed-limited step would cut through the keep-out
cylinder the filter slides along its rim, and if even that is not safe it holds
the previous setpoint: holding is always safe. Given the robot's position, the
target is also bent so the robot's straight chase of it clears the cylinder
(robots lag their setpoints and would otherwise cut the corner).

The keep-out cylinder is vertical, around the user's z axis (the user stands
at the origin of {H}); the geofence is an axis-aligned box in {H}.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from pointd.core.types import Vec3

log = logging.getLogger(__name__)

_EPS = 1e-9
#: Robots are steered around a ring this fraction outside the keep-out radius.
KEEP_OUT_MARGIN = 0.2


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The numbers the filter enforces (a subset of the engine's SafetyConfig)."""

    geofence_min: Vec3
    geofence_max: Vec3
    keep_out_radius: float
    max_speed: float


def _as_vec(p: Vec3 | np.ndarray) -> np.ndarray:
    return np.asarray(p, dtype=float).reshape(3)


def in_geofence(p: Vec3 | np.ndarray, limits: SafetyLimits, tol: float = 1e-9) -> bool:
    """True if `p` lies inside the geofence box (with a small tolerance)."""
    v = _as_vec(p)
    lo = np.asarray(limits.geofence_min) - tol
    hi = np.asarray(limits.geofence_max) + tol
    return bool(np.all(v >= lo) and np.all(v <= hi))


def outside_keep_out(p: Vec3 | np.ndarray, limits: SafetyLimits, tol: float = 1e-9) -> bool:
    """True if `p` is at least the keep-out radius (horizontally) from the user."""
    v = _as_vec(p)
    return math.hypot(v[0], v[1]) >= limits.keep_out_radius - tol


def is_safe(p: Vec3 | np.ndarray, limits: SafetyLimits) -> bool:
    """Inside the geofence and outside the keep-out cylinder."""
    return in_geofence(p, limits) and outside_keep_out(p, limits)


def with_margin(limits: SafetyLimits) -> SafetyLimits:
    """The limits with the keep-out radius grown by `KEEP_OUT_MARGIN` (for landing spots)."""
    return replace(limits, keep_out_radius=limits.keep_out_radius * (1.0 + KEEP_OUT_MARGIN))


def project_safe(p: Vec3 | np.ndarray, limits: SafetyLimits) -> np.ndarray:
    """The nearest-ish safe point: clamp into the box, push out of the keep-out.

    A point pushed radially out of the keep-out cylinder can leave the box
    again; in that case the rim point inside the box closest in angle is used.
    """
    lo = np.asarray(limits.geofence_min, dtype=float)
    hi = np.asarray(limits.geofence_max, dtype=float)
    v = np.clip(_as_vec(p), lo, hi)
    r = limits.keep_out_radius
    if r <= 0.0 or outside_keep_out(v, limits):
        return v
    rho = math.hypot(v[0], v[1])
    ang = math.atan2(v[1], v[0]) if rho > _EPS else 0.0
    # Try the radial push first, then rim points at increasing angular offsets.
    for k in range(0, 181):
        for sign in (1.0, -1.0):
            a = ang + sign * math.radians(k * 2.0)
            cand = np.array([r * math.cos(a), r * math.sin(a), v[2]])
            cand[:2] *= 1.0 + 1e-9
            if in_geofence(cand, limits):
                return cand
    # The keep-out swallows the whole box: pick the box corner farthest away.
    corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    far = corners[np.argmax(np.hypot(corners[:, 0], corners[:, 1]))]
    log.warning("keep-out radius %.2f m covers the geofence; using a corner", r)
    return np.array([far[0], far[1], v[2]])


def limit_step(prev: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move from `prev` toward `target` by at most `max_step` metres."""
    d = target - prev
    n = float(np.linalg.norm(d))
    if n <= max_step or n < _EPS:
        return target.copy()
    return prev + d * (max_step / n)


def _rim_step(
    prev: np.ndarray, target: np.ndarray, max_step: float, limits: SafetyLimits
) -> np.ndarray:
    """Slide around the keep-out cylinder from `prev` toward the target's bearing."""
    rho = max(math.hypot(prev[0], prev[1]), limits.keep_out_radius) * (1.0 + 1e-9)
    a0 = math.atan2(prev[1], prev[0])
    a1 = math.atan2(target[1], target[0])
    da = (a1 - a0 + math.pi) % (2.0 * math.pi) - math.pi
    # The chord is shorter than the arc; use 90 % of the step to leave room for z.
    max_da = 0.9 * max_step / rho
    da = max(-max_da, min(max_da, da))
    a = a0 + da
    dz = max(-0.4 * max_step, min(0.4 * max_step, target[2] - prev[2]))
    return np.array([rho * math.cos(a), rho * math.sin(a), prev[2] + dz])


def path_clear(a: np.ndarray, b: np.ndarray, radius: float) -> bool:
    """True if the horizontal segment a -> b stays at least `radius` from the z axis."""
    pa, pb = np.asarray(a, dtype=float)[:2], np.asarray(b, dtype=float)[:2]
    d = pb - pa
    n2 = float(d @ d)
    s = 0.0 if n2 < _EPS else max(0.0, min(1.0, -float(pa @ d) / n2))
    closest = pa + s * d
    return math.hypot(closest[0], closest[1]) >= radius - 1e-9


def guard_path(robot: np.ndarray, target: np.ndarray, limits: SafetyLimits) -> np.ndarray:
    """A target whose straight path from the robot clears the keep-out cylinder.

    Robots fly roughly straight at their setpoint and lag behind it, so a setpoint
    sliding around the keep-out rim would make the robot cut the corner through
    it. If the path robot -> target cuts the cylinder, the target becomes a point
    on a ring `KEEP_OUT_MARGIN` outside the rim, as far toward the target's
    bearing as a clear straight path allows; a robot already inside the
    cylinder is sent radially outward first.
    """
    r = limits.keep_out_radius
    rho = math.hypot(robot[0], robot[1])
    # Aim for half the margin of clearance (robots overshoot a little), but never
    # demand more than the robot has now, so one near the rim is not trapped.
    clear = max(r, min(r * (1.0 + 0.5 * KEEP_OUT_MARGIN), rho))
    if r <= 0.0 or path_clear(robot, target, clear):
        return np.asarray(target, dtype=float).copy()
    ring = r * (1.0 + KEEP_OUT_MARGIN)
    a0 = math.atan2(robot[1], robot[0]) if rho > _EPS else math.atan2(target[1], target[0])
    z = float(target[2])
    if rho < r:
        return np.array([ring * math.cos(a0), ring * math.sin(a0), z])
    a1 = math.atan2(target[1], target[0])
    da = (a1 - a0 + math.pi) % (2.0 * math.pi) - math.pi
    reach = 0.9 * (math.acos(min(1.0, clear / rho)) + math.acos(min(1.0, clear / ring)))
    a = a0 + max(-reach, min(reach, da))
    return np.array([ring * math.cos(a), ring * math.sin(a), z])


class SafetyFilter:
    """Stateful filter for one robot's setpoint stream (see module docstring)."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self._prev: np.ndarray | None = None
        self._prev_t: float | None = None
        self.last_clipped = False

    @property
    def previous(self) -> np.ndarray | None:
        """The last filtered setpoint, or None before the first."""
        return None if self._prev is None else self._prev.copy()

    def reset(self, seed: Vec3 | np.ndarray | None = None, t: float | None = None) -> None:
        """Start a new stream, optionally from `seed` (e.g. the robot position)."""
        if seed is None:
            self._prev, self._prev_t = None, None
        else:
            self._prev, self._prev_t = project_safe(seed, self.limits), t

    def apply(
        self, t: float, target: Vec3 | np.ndarray, robot: Vec3 | np.ndarray | None = None
    ) -> np.ndarray:
        """Filter one target at time `t` and remember it as the previous setpoint.

        With the robot's current position (`robot`, in {H}) the target is also
        chosen so that flying straight at it does not cut the keep-out cylinder
        (`guard_path`); the three guarantees of the module docstring hold either way.
        """
        want = _as_vec(target)
        safe_target = project_safe(want, self.limits)
        here = None if robot is None else _as_vec(robot)
        if here is not None:
            safe_target = project_safe(guard_path(here, safe_target, self.limits), self.limits)
        if self._prev is None or self._prev_t is None:
            out = safe_target
        else:
            dt = max(0.0, t - self._prev_t)
            step = self.limits.max_speed * dt
            candidates = [limit_step(self._prev, safe_target, step)]
            candidates.append(_rim_step(self._prev, safe_target, step, self.limits))
            out = self._prev.copy()
            for cand in candidates:
                ok = is_safe(cand, self.limits) and np.linalg.norm(cand - self._prev) <= step + 1e-9
                if ok:
                    out = cand
                    break
        self.last_clipped = bool(np.linalg.norm(out - want) > 1e-6)
        self._prev, self._prev_t = out, t
        return out.copy()
