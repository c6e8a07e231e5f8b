"""Pointing at things other than robots (thesis 7.2): smart lights and the like.

A thing has a name, a place in the user frame {H} (a point with an aiming cone, or an
axis-aligned box the ray must pass through) and an action ("toggle", "on" or "off"). The
thesis's prototype: pointing at a light shows it at 30% brightness (a preview: "this one");
keeping the arm still on it for a few seconds latches the action (full brightness, or off);
pointing away before that puts the light back as it was. A press of `ThingsConfig.button`
while pointing at a thing latches at once. Only a user not busy with a robot (idle or ready)
points at things. What the light really is comes back through `on_state` (the MQTT state
topic), so a toggle starts from the device's state, not from what we last asked. Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from pointd.core.actions import Vibrate
from pointd.core.geometry import angle_between
from pointd.core.gestures import StillnessDetector
from pointd.core.pointing import Ray
from pointd.core.types import Haptic, Vec3

THING_ACTIONS = ("toggle", "on", "off")


class _Effects(Protocol):
    """The interaction's Effects collector (not imported: settings imports this module)."""

    def act(self, action: object) -> None: ...
    def event(self, t: float, kind: str, **data: object) -> None: ...


@dataclass(frozen=True)
class ThingSpec:
    """A thing to point at: a `position` (with `cone_deg`) or a `box` (min, max corners) in {H}."""

    name: str
    position: Vec3 | None = None
    box: tuple[Vec3, Vec3] | None = None
    action: str = "toggle"
    cone_deg: float = 8.0
    preview_brightness: float = 0.3

    def __post_init__(self) -> None:
        if (self.position is None) == (self.box is None):
            raise ValueError(f"things[{self.name}]: give exactly one of position or box")
        if self.action not in THING_ACTIONS:
            raise ValueError(
                f"things[{self.name}].action: must be one of {', '.join(THING_ACTIONS)}, "
                f"got {self.action!r}"
            )
        if self.box is not None and not all(a < b for a, b in zip(*self.box, strict=True)):
            raise ValueError(f"things[{self.name}].box: min must be below max on every axis")
        if not 0 < self.cone_deg < 45:
            raise ValueError(f"things[{self.name}].cone_deg: must be in (0, 45), got {self.cone_deg!r}")
        if not 0 <= self.preview_brightness <= 1:
            raise ValueError(f"things[{self.name}].preview_brightness: must be in [0, 1]")

    def aim_error_deg(self, ray: Ray) -> float | None:
        """How far (deg) the ray misses the thing; 0 inside a box; None if out of reach."""
        if self.box is not None:
            return 0.0 if _hits_box(ray, self.box) else None
        ang = math.degrees(angle_between(ray.direction, np.asarray(self.position) - ray.origin))
        return ang if ang <= self.cone_deg else None


def _hits_box(ray: Ray, box: tuple[Vec3, Vec3]) -> bool:
    """Slab test: does the half-line enter the box?"""
    lo, hi = np.asarray(box[0], dtype=float), np.asarray(box[1], dtype=float)
    t0, t1 = 0.0, math.inf
    for o, d, a, b in zip(ray.origin, ray.direction, lo, hi, strict=True):
        if abs(d) < 1e-12:
            if not a <= o <= b:
                return False
            continue
        ta, tb = (a - o) / d, (b - o) / d
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
        if t0 > t1:
            return False
    return True


@dataclass(frozen=True)
class ThingsConfig:
    """Pointing at things: hold still `hold_s` within `still_deg` to latch; `button` latches too."""

    hold_s: float = 2.0
    still_deg: float = 4.0
    button: int | None = None

    def __post_init__(self) -> None:
        if not self.hold_s > 0:
            raise ValueError(f"things.hold_s: must be positive, got {self.hold_s!r}")
        if not 0 < self.still_deg < 90:
            raise ValueError(f"things.still_deg: must be in (0, 90), got {self.still_deg!r}")


@dataclass(frozen=True, slots=True)
class ThingSet:
    """Switch a thing: `on` with `brightness` in [0, 1] (ignored when off)."""

    thing: str
    on: bool
    brightness: float = 1.0


@dataclass
class ThingState:
    """What we know of one thing: the device's last report and what we asked."""

    on: bool | None = None  # None until the device says
    brightness: float = 1.0
    reported_t: float | None = None


@dataclass
class _Aim:
    thing: str
    still: StillnessDetector
    before: tuple[bool | None, float]


LATCH_HAPTIC = Haptic(80.0, 150.0)


@dataclass
class ThingsFlow:
    """Per user: the thing pointed at, its preview, and the latch (see module docstring)."""

    specs: tuple[ThingSpec, ...]
    config: ThingsConfig = field(default_factory=ThingsConfig)
    states: dict[str, ThingState] = field(default_factory=dict)
    aims: dict[str, _Aim] = field(default_factory=dict)
    latched: dict[str, str] = field(default_factory=dict)  # user -> thing held since its latch

    def __post_init__(self) -> None:
        names = [s.name for s in self.specs]
        if len(set(names)) != len(names):
            raise ValueError("things: names must be unique")
        self.by_name = {s.name: s for s in self.specs}
        for n in names:
            self.states.setdefault(n, ThingState())

    def pointed(self, ray: Ray | None) -> ThingSpec | None:
        """The thing the ray aims at best, if any."""
        if ray is None:
            return None
        best, err = None, math.inf
        for s in self.specs:
            e = s.aim_error_deg(ray)
            if e is not None and e < err:
                best, err = s, e
        return best

    def on_state(self, thing: str, on: bool, brightness: float | None, t: float) -> None:
        """The device reports its state (unknown names are ignored)."""
        st = self.states.get(thing)
        if st is None:
            return
        st.on = bool(on)
        if brightness is not None and math.isfinite(brightness):
            st.brightness = min(1.0, max(0.0, float(brightness)))
        st.reported_t = t

    @staticmethod
    def _target(spec: ThingSpec, was_on: bool | None) -> bool:
        if spec.action == "on":
            return True
        if spec.action == "off":
            return False
        return not bool(was_on)

    def _was_on(self, user: str, thing: str) -> bool | None:
        """The thing's state before this user's preview lit it (the preview is not a state)."""
        aim = self.aims.get(user)
        return aim.before[0] if aim is not None and aim.thing == thing else self.states[thing].on

    def latch(self, fx: _Effects, user: str, spec: ThingSpec, t: float, how: str) -> None:
        """Carry out the thing's action now (vibration, event)."""
        on = self._target(spec, self._was_on(user, spec.name))
        fx.act(ThingSet(spec.name, on, 1.0))
        fx.act(Vibrate(user, LATCH_HAPTIC))
        fx.event(t, "thing", user=user, thing=spec.name, on=on, how=how)
        self.states[spec.name].on = on  # until the device says otherwise
        self.states[spec.name].brightness = 1.0
        self.latched[user] = spec.name
        self.aims.pop(user, None)

    def _restore(self, fx: _Effects, user: str, t: float) -> None:
        aim = self.aims.pop(user, None)
        if aim is None:
            return
        on, brightness = aim.before
        fx.act(ThingSet(aim.thing, bool(on), brightness))
        fx.event(t, "thing_preview_end", user=user, thing=aim.thing)

    def step_user(self, fx: _Effects, user: str, ray: Ray | None, free: bool, t: float) -> None:
        """One tick for `user` (`free`: not busy with a robot, fresh IMU)."""
        spec = self.pointed(ray) if free else None
        if self.latched.get(user) is not None and (spec is None or spec.name != self.latched[user]):
            del self.latched[user]  # pointed away after a latch: ready for the next one
        if spec is None or self.latched.get(user) == spec.name:
            self._restore(fx, user, t)
            return
        aim = self.aims.get(user)
        if aim is not None and aim.thing != spec.name:
            self._restore(fx, user, t)
            aim = None
        if aim is None:
            st = self.states[spec.name]
            aim = _Aim(
                spec.name,
                StillnessDetector(self.config.hold_s, self.config.still_deg),
                (st.on, st.brightness),
            )
            self.aims[user] = aim
            fx.act(ThingSet(spec.name, True, spec.preview_brightness))
            fx.event(t, "thing_preview", user=user, thing=spec.name)
        if aim.still.update(t, ray.direction):
            self.latch(fx, user, spec, t, how="still")

    def press(self, fx: _Effects, user: str, ray: Ray | None, t: float) -> bool:
        """A press of the things button: latch the thing pointed at; False if none."""
        spec = self.pointed(ray)
        if spec is None:
            return False
        self.latch(fx, user, spec, t, how="button")
        return True

    def snapshot(self) -> dict:
        """JSON-able state per thing."""
        pointed = {a.thing: u for u, a in self.aims.items()}
        return {
            n: {"on": s.on, "brightness": s.brightness, "pointed_by": pointed.get(n)}
            for n, s in self.states.items()
        }
