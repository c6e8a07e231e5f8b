"""Pointed locations: rays intersected with environment and workspace surfaces (thesis 3.2-3.3).

A ray is a half-line: only hits at a positive distance along it count, and a ray
parallel to a surface has no hit. Every `intersect` returns the nearest forward
hit (eq. 3.15) as a (3,) array in {H}, or None. Nothing here returns NaN.

Workspace surfaces (cylinder, horizontal plane, sphere, vertical plane) are
built by `make_surface` to pass through the robot's current position, and
`WorkspaceSwitcher` implements the dead-man switching of 3.3.2.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from pointd.core.geometry import elevation
from pointd.core.pointing import Ray

log = logging.getLogger(__name__)

#: Hits closer than this along the ray (metres) are treated as behind the origin.
MIN_HIT_DISTANCE = 1e-6
#: Denominators smaller than this mean "parallel": no hit.
PARALLEL_EPS = 1e-12
#: Horizontal distances below this make cylinder / vertical plane undefined.
MIN_HORIZONTAL = 1e-6

WORKSPACE_KINDS = ("cylinder", "hplane", "sphere", "vplane")


@runtime_checkable
class Surface(Protocol):
    """Anything a pointing ray can be intersected with."""

    kind: str

    def intersect(self, ray: Ray) -> np.ndarray | None:
        """Nearest forward hit of `ray` in {H}, or None."""
        ...


def _smallest_forward(roots: list[float]) -> float | None:
    fwd = [s for s in roots if math.isfinite(s) and s > MIN_HIT_DISTANCE]
    return min(fwd) if fwd else None


def _forward_hit(ray: Ray, roots: list[float]) -> np.ndarray | None:
    """The point of the nearest forward root along `ray`, or None."""
    s = _smallest_forward(roots)
    return None if s is None else ray.at(s)


def _quadratic_roots(a: float, b: float, c: float) -> list[float]:
    """Real roots of a s^2 + b s + c (degrading to linear when a ~ 0)."""
    if abs(a) < PARALLEL_EPS:
        if abs(b) < PARALLEL_EPS:
            return []
        return [-c / b]
    disc = b * b - 4 * a * c
    if disc < 0:
        return []
    sq = math.sqrt(disc)
    # Numerically stable form.
    qv = -0.5 * (b + math.copysign(sq, b))
    roots = [qv / a]
    if abs(qv) > 0:
        roots.append(c / qv)
    else:
        roots.append(0.0)
    return roots


@dataclass(frozen=True)
class HorizontalPlane:
    """The plane z = height (the h-plane workspace)."""

    height: float
    kind: str = "hplane"

    def intersect(self, ray: Ray) -> np.ndarray | None:
        """Forward hit with z = height; None if parallel or behind."""
        dz = float(ray.direction[2])
        if abs(dz) < PARALLEL_EPS:
            return None
        p = _forward_hit(ray, [(self.height - float(ray.origin[2])) / dz])
        if p is not None:
            p[2] = self.height  # exact on the plane despite rounding
        return p


@dataclass(frozen=True)
class GroundPlane(HorizontalPlane):
    """The flat world of 3.2.1: the plane z = 0."""

    height: float = 0.0
    kind: str = "ground"


@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class VerticalPlane:
    """A vertical plane through `point` with horizontal unit `normal` (the v-plane)."""

    point: np.ndarray
    normal: np.ndarray
    kind: str = "vplane"

    def intersect(self, ray: Ray) -> np.ndarray | None:
        """Forward hit with the plane; None if parallel or behind."""
        den = float(ray.direction @ self.normal)
        if abs(den) < PARALLEL_EPS:
            return None
        return _forward_hit(ray, [float((self.point - ray.origin) @ self.normal) / den])


@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class Cylinder:
    """Vertical cylinder of `radius` whose axis passes through `axis_point`."""

    axis_point: np.ndarray
    radius: float
    kind: str = "cylinder"

    def intersect(self, ray: Ray) -> np.ndarray | None:
        """Nearest forward hit with the cylinder's side; None for vertical rays."""
        ox, oy = ray.origin[0] - self.axis_point[0], ray.origin[1] - self.axis_point[1]
        dx, dy = float(ray.direction[0]), float(ray.direction[1])
        a = dx * dx + dy * dy
        if a < PARALLEL_EPS:
            return None
        b = 2 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - self.radius**2
        return _forward_hit(ray, _quadratic_roots(a, b, c))


@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class Sphere:
    """Sphere of `radius` around `center` (the eyes, for the workspace)."""

    center: np.ndarray
    radius: float
    kind: str = "sphere"

    def intersect(self, ray: Ray) -> np.ndarray | None:
        """Nearest forward hit with the sphere."""
        oc = ray.origin - self.center
        b = 2 * float(oc @ ray.direction)
        c = float(oc @ oc) - self.radius**2
        return _forward_hit(ray, _quadratic_roots(1.0, b, c))


class HeightMap:
    """An environment surface z = h(x, y) from a regular grid (depth camera / LIDAR map).

    ``heights[i, j]`` is the height at ``(x0 + i * dx, y0 + j * dy)``; between samples
    the surface is bilinear. Outside the grid there is no surface. `intersect`
    returns the hit closest to the ray origin (eq. 3.15), solved exactly per cell.
    """

    kind = "heightmap"

    def __init__(
        self,
        heights: ArrayLike,
        origin: tuple[float, float] = (0.0, 0.0),
        spacing: float | tuple[float, float] = 0.1,
    ) -> None:
        h = np.asarray(heights, dtype=float)
        if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
            raise ValueError(f"heights: need a 2-D grid of at least 2x2, got shape {h.shape}")
        if not np.all(np.isfinite(h)):
            raise ValueError("heights: grid has non-finite values")
        dx, dy = (spacing, spacing) if np.isscalar(spacing) else spacing
        if not (dx > 0 and dy > 0 and math.isfinite(dx) and math.isfinite(dy)):
            raise ValueError(f"spacing: must be positive and finite, got {spacing!r}")
        self.heights = h
        self.x0, self.y0 = float(origin[0]), float(origin[1])
        self.dx, self.dy = float(dx), float(dy)
        self.x1 = self.x0 + (h.shape[0] - 1) * self.dx
        self.y1 = self.y0 + (h.shape[1] - 1) * self.dy
        self._hmin, self._hmax = float(h.min()), float(h.max())

    def height_at(self, x: float, y: float) -> float | None:
        """Bilinear height at (x, y), or None outside the grid."""
        if not (self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1):
            return None
        u, v = (x - self.x0) / self.dx, (y - self.y0) / self.dy
        i = min(int(u), self.heights.shape[0] - 2)
        j = min(int(v), self.heights.shape[1] - 2)
        fu, fv = u - i, v - j
        h = self.heights
        return float(
            h[i, j] * (1 - fu) * (1 - fv)
            + h[i + 1, j] * fu * (1 - fv)
            + h[i, j + 1] * (1 - fu) * fv
            + h[i + 1, j + 1] * fu * fv
        )

    def _axis_range(self, o: float, d: float, lo: float, hi: float) -> tuple[float, float]:
        """Interval of s where o + s d lies in [lo, hi] (empty as (inf, -inf))."""
        if abs(d) < PARALLEL_EPS:
            return (-math.inf, math.inf) if lo <= o <= hi else (math.inf, -math.inf)
        a, b = (lo - o) / d, (hi - o) / d
        return (min(a, b), max(a, b))

    def intersect(self, ray: Ray) -> np.ndarray | None:
        """Hit nearest to the ray origin, or None."""
        o, d = ray.origin, ray.direction
        s_lo, s_hi = 0.0, math.inf
        for lo_hi in (
            self._axis_range(o[0], d[0], self.x0, self.x1),
            self._axis_range(o[1], d[1], self.y0, self.y1),
            self._axis_range(o[2], d[2], self._hmin - 1e-9, self._hmax + 1e-9),
        ):
            s_lo, s_hi = max(s_lo, lo_hi[0]), min(s_hi, lo_hi[1])
        if not (s_lo <= s_hi and math.isfinite(s_hi)):
            return None
        # Cell boundaries crossed inside [s_lo, s_hi].
        cuts = [np.array([s_lo, s_hi])]
        for k, (g0, step) in enumerate(((self.x0, self.dx), (self.y0, self.dy))):
            if abs(d[k]) >= PARALLEL_EPS:
                a, b = sorted(((o[k] + s_lo * d[k] - g0) / step, (o[k] + s_hi * d[k] - g0) / step))
                lines = np.arange(math.ceil(a), math.floor(b) + 1)
                cuts.append((g0 + lines * step - o[k]) / d[k])
        s = np.unique(np.clip(np.concatenate(cuts), s_lo, s_hi))
        if s.size < 2:
            s = np.array([s_lo, s_hi])
        s0, s1 = s[:-1], s[1:]
        mid = 0.5 * (s0 + s1)
        nx, ny = self.heights.shape
        i = np.clip(((o[0] + mid * d[0] - self.x0) // self.dx).astype(int), 0, nx - 2)
        j = np.clip(((o[1] + mid * d[1] - self.y0) // self.dy).astype(int), 0, ny - 2)
        h = self.heights
        ca, cb = h[i, j], h[i + 1, j] - h[i, j]
        cc = h[i, j + 1] - h[i, j]
        cd = h[i + 1, j + 1] - h[i + 1, j] - h[i, j + 1] + h[i, j]
        u0 = (o[0] - (self.x0 + i * self.dx)) / self.dx
        v0 = (o[1] - (self.y0 + j * self.dy)) / self.dy
        us, vs = d[0] / self.dx, d[1] / self.dy
        # f(s) = z(s) - h(s) = A s^2 + B s + C within each cell.
        A = -cd * us * vs
        B = d[2] - cb * us - cc * vs - cd * (u0 * vs + v0 * us)
        C = o[2] - ca - cb * u0 - cc * v0 - cd * u0 * v0
        tol = 1e-9 * (1.0 + s1)
        for k in range(s0.size):
            roots = _quadratic_roots(float(A[k]), float(B[k]), float(C[k]))
            # Only entries from above count (f' <= 0): a ray that starts under the map
            # at its edge and comes up through it has not hit it from the user's side.
            inside = [
                r
                for r in roots
                if s0[k] - tol[k] <= r <= s1[k] + tol[k] and 2 * A[k] * r + B[k] <= 1e-12
            ]
            hit = _smallest_forward(inside)
            if hit is not None:
                p = ray.at(hit)
                hz = self.height_at(float(p[0]), float(p[1]))
                if hz is not None:
                    p[2] = hz
                    return p
        return None


def make_surface(kind: str, eyes: ArrayLike, robot_position: ArrayLike) -> Surface:
    """Build the workspace surface of `kind` that passes through the robot.

    kind is one of "cylinder" (vertical axis through the eyes), "hplane",
    "sphere" (centred at the eyes) or "vplane" (vertical, perpendicular to the
    horizontal eyes-robot line). Raises ValueError for an unknown kind, non-finite
    input, or a robot on the vertical through the eyes (cylinder / vplane undefined).
    """
    e = np.asarray(eyes, dtype=float).reshape(3)
    p = np.asarray(robot_position, dtype=float).reshape(3)
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(p))):
        raise ValueError("eyes and robot_position must be finite")
    horiz = p[:2] - e[:2]
    rho = float(np.hypot(*horiz))
    if kind == "hplane":
        return HorizontalPlane(float(p[2]))
    if kind == "sphere":
        r = float(np.linalg.norm(p - e))
        if r < MIN_HORIZONTAL:
            raise ValueError("sphere: the robot is at the eyes")
        return Sphere(e.copy(), r)
    if kind in ("cylinder", "vplane"):
        if rho < MIN_HORIZONTAL:
            raise ValueError(f"{kind}: the robot is on the vertical axis through the eyes")
        if kind == "cylinder":
            return Cylinder(e.copy(), rho)
        normal = np.array([horiz[0] / rho, horiz[1] / rho, 0.0])
        return VerticalPlane(p.copy(), normal)
    raise ValueError(f"unknown workspace kind {kind!r} (known: {', '.join(WORKSPACE_KINDS)})")


@dataclass(frozen=True)
class SwitchResult:
    """Outcome of a trigger change: whether it took effect, the active kind, and why not."""

    accepted: bool
    kind: str
    reason: str | None = None


class WorkspaceSwitcher:
    """Dead-man switching between a primary and a secondary workspace (thesis 3.3.2).

    The primary surface (cylinder by default) is active unless the trigger is held;
    pressing switches to the secondary (horizontal plane) unless the robot's
    elevation seen from the eyes is within ``unsafe_band_deg`` of horizontal, in
    which case the switch is refused (so the runtime can vibrate). Releasing
    returns to the primary at once. Every switch re-anchors the new surface through
    the robot's current position.
    """

    def __init__(
        self,
        eyes: ArrayLike,
        primary: str = "cylinder",
        secondary: str = "hplane",
        unsafe_band_deg: float = 5.0,
    ) -> None:
        for name, kind in (("primary", primary), ("secondary", secondary)):
            if kind not in WORKSPACE_KINDS:
                raise ValueError(f"{name}: unknown workspace kind {kind!r}")
        if not (math.isfinite(unsafe_band_deg) and 0 <= unsafe_band_deg < 90):
            raise ValueError(f"unsafe_band_deg: must be in [0, 90), got {unsafe_band_deg!r}")
        self.eyes = np.asarray(eyes, dtype=float).reshape(3).copy()
        self.primary = primary
        self.secondary = secondary
        self.unsafe_band = math.radians(unsafe_band_deg)
        self.active: str = primary
        self.surface: Surface | None = None

    def anchor(self, robot_position: ArrayLike) -> Surface:
        """(Re)build the active surface through the robot; ValueError if degenerate."""
        self.surface = make_surface(self.active, self.eyes, robot_position)
        return self.surface

    def set_trigger(self, pressed: bool, robot_position: ArrayLike) -> SwitchResult:
        """Apply a trigger press (True) or release (False) with the robot's position."""
        want = self.secondary if pressed else self.primary
        if pressed and self.secondary == "hplane":
            elev = elevation(self.eyes, robot_position)
            if abs(elev) < self.unsafe_band:
                log.info("workspace switch refused: robot elevation %.1f deg", math.degrees(elev))
                return SwitchResult(
                    False,
                    self.active,
                    f"robot elevation {math.degrees(elev):.1f} deg is within "
                    f"+-{math.degrees(self.unsafe_band):.1f} deg of eye level",
                )
        try:
            surface = make_surface(want, self.eyes, robot_position)
        except ValueError as exc:
            if pressed:
                return SwitchResult(False, self.active, str(exc))
            # Dead man's handle: a release always leaves the secondary surface; with
            # no valid primary there is no target (the runtime holds position).
            log.warning("primary workspace undefined on release: %s", exc)
            self.active, self.surface = want, None
            return SwitchResult(True, want, str(exc))
        self.active, self.surface = want, surface
        return SwitchResult(True, want, None)

    def target(self, ray: Ray) -> np.ndarray | None:
        """The pointed location on the active surface, or None (no hit / not anchored)."""
        if self.surface is None:
            return None
        return self.surface.intersect(ray)
