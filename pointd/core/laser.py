"""Laser-dot feedback (thesis 6.2): a pan-tilt laser turret draws the pointed floor spot.

For robots too slow to serve as the cursor themselves (ground robots, 6.0), a dot on the
floor shows where the system thinks the user points, so the user corrects their arm as
they would with a mouse cursor. A turret stands at `position` in the user frame {H}, its pan
zero along `yaw`; each tick its user's ray is intersected with the floor (z = 0) and the
turret is aimed there. Geofence: a dot is only ever aimed at least `min_depression_deg`
below the horizon and within `max_range_m`; anything else (a ray above the horizon, a spot
too far, a stale wearable) turns the laser off instead, so the beam never reaches eye
height. Pan is counter-clockwise seen from above, tilt positive up (a dot has tilt < 0). Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pointd.core.pointing import Ray
from pointd.core.surfaces import GroundPlane
from pointd.core.types import Vec3

#: A new aim goes out only when it moved this much (deg); the dot need not jitter the servos.
MIN_STEP_DEG = 0.1


class _Effects(Protocol):
    def act(self, action: object) -> None: ...
    def event(self, t: float, kind: str, **data: object) -> None: ...


@dataclass(frozen=True)
class TurretSpec:
    """A pan-tilt laser turret: where it stands in {H}, its pan zero, its geofence."""

    name: str
    position: Vec3 = (0.0, 0.0, 2.0)
    yaw: float = 0.0  # rad, the direction of pan 0 in {H}
    min_depression_deg: float = 5.0
    max_range_m: float = 8.0
    pan_limit_deg: float = 170.0
    user: str | None = None  # whose pointing it shows (None: the first user)

    def __post_init__(self) -> None:
        if not 0 < self.min_depression_deg < 90:
            raise ValueError(f"turrets[{self.name}].min_depression_deg: must be in (0, 90)")
        if not self.max_range_m > 0:
            raise ValueError(f"turrets[{self.name}].max_range_m: must be positive")
        if not 0 < self.pan_limit_deg <= 180:
            raise ValueError(f"turrets[{self.name}].pan_limit_deg: must be in (0, 180]")
        if not self.position[2] > 0:
            raise ValueError(f"turrets[{self.name}].position: must stand above the floor (z > 0)")

    def aim(self, spot_h: np.ndarray) -> tuple[float, float] | None:
        """(pan, tilt) in degrees to put the dot on `spot_h`, or None outside the geofence."""
        d = np.asarray(spot_h, dtype=float) - np.asarray(self.position, dtype=float)
        horiz = math.hypot(d[0], d[1])
        if not math.isfinite(horiz) or math.hypot(horiz, d[2]) > self.max_range_m:
            return None
        tilt = math.degrees(math.atan2(d[2], horiz))
        if tilt > -self.min_depression_deg:
            return None  # at or above the fence's horizon: never
        pan = math.degrees(math.atan2(d[1], d[0]) - self.yaw)
        pan = (pan + 180.0) % 360.0 - 180.0
        if abs(pan) > self.pan_limit_deg:
            return None
        return pan, tilt


@dataclass(frozen=True, slots=True)
class LaserAim:
    """Aim `turret` at (pan, tilt) degrees with the laser `on` (off: angles are the last ones)."""

    turret: str
    pan_deg: float
    tilt_deg: float
    on: bool


@dataclass
class LaserFlow:
    """The dot of every turret (see module docstring)."""

    specs: tuple[TurretSpec, ...]
    last: dict[str, LaserAim] = field(default_factory=dict)

    def step(self, fx: _Effects, rays: dict[str, Ray | None], t: float) -> None:
        """One tick: `rays` holds each fresh user's ray (None or absent: no dot)."""
        first = next(iter(rays), None)
        for spec in self.specs:
            ray = rays.get(spec.user or first) if (spec.user or first) else None
            spot = None if ray is None else GroundPlane().intersect(ray)
            angles = None if spot is None else spec.aim(spot)
            prev = self.last.get(spec.name)
            if angles is None:
                if prev is None or prev.on:
                    off = LaserAim(spec.name, prev.pan_deg if prev else 0.0,
                                   prev.tilt_deg if prev else -90.0, False)  # fmt: skip
                    self.last[spec.name] = off
                    fx.act(off)
                continue
            aim = LaserAim(spec.name, round(angles[0], 2), round(angles[1], 2), True)
            if (
                prev is None
                or not prev.on
                or abs(prev.pan_deg - aim.pan_deg) >= MIN_STEP_DEG
                or abs(prev.tilt_deg - aim.tilt_deg) >= MIN_STEP_DEG
            ):
                self.last[spec.name] = aim
                fx.act(aim)

    def snapshot(self) -> dict:
        """JSON-able: each turret's last aim."""
        return {
            n: {"pan_deg": a.pan_deg, "tilt_deg": a.tilt_deg, "on": a.on} for n, a in self.last.items()
        }
