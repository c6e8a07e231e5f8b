"""Following (thesis 3.2-3.3, 6): the pointed location on the active workspace surface (or the
ground spot) as the engaged robot's setpoint, the dead-man trigger and the workspace switch.

A mixin of `Interaction` (pointd.core.interaction.machine), which owns the tracks and helpers
it uses; pure, every method takes the time.
"""

from __future__ import annotations

import math

import numpy as np

from pointd.core.actions import (
    SendSetpoint,
)
from pointd.core.gestures import Countdown
from pointd.core.interaction.tracks import (
    Effects,
    RobotMode,
    RobotTrack,
    UserPhase,
    UserTrack,
    to_r,
)
from pointd.core.safety import project_safe, with_margin
from pointd.core.surfaces import SwitchResult
from pointd.core.types import Setpoint


class FollowingFlow:
    """Following (thesis 3.2-3.3, 6): the pointed location on the active workspace surface (or the."""

    def _following(self, fx: Effects, u: UserTrack, t: float) -> None:
        assert u.ray is not None and u.robot is not None
        r = self.robots[u.robot]
        tgt = self._pointed_target(u, r)
        if tgt is not None:
            u.target_h = tgt
        ic = self.ic
        if u.phase == UserPhase.FOLLOWING:
            assert u.land_still is not None
            if t - u.engaged_t < ic.land_after_engage_s:
                u.land_still.reset()
                return
            low = ic.land_max_height is None or (
                u.target_h is not None and u.target_h[2] <= ic.land_max_height
            )
            p_h = r.position_h(u.name)
            goal = None if u.target_h is None else project_safe(u.target_h, with_margin(r.limits))
            settled = (
                p_h is not None
                and goal is not None
                and math.hypot(p_h[0] - goal[0], p_h[1] - goal[1]) <= ic.land_settle_m
            )
            if not (low and settled):
                u.land_still.reset()
                return
            if ic.land_by_pointing and u.land_still.update(t, u.ray.direction):
                u.countdown = Countdown(
                    ic.countdown_ticks, ic.countdown_period_s, ic.countdown_cancel_deg
                )
                u.countdown.start(t, u.ray.direction)
                self.set_phase(fx, u, UserPhase.COUNTDOWN, t)
                self.set_mode(fx, r, RobotMode.COUNTDOWN, t)
                fx.event(t, "landing_countdown", user=u.name, robot=r.name)
            return
        assert u.countdown is not None
        for ev in u.countdown.update(t, u.ray.direction):
            kind = ev.kind
            if kind == "tick":
                self.buzz(fx, u, "landing_tick", t, robot=r.name, tick=int(ev.n))
            elif kind == "cancelled":
                self.buzz(fx, u, "landing_cancelled", t, robot=r.name)
                u.countdown = None
                u.land_still.reset()
                self.set_phase(fx, u, UserPhase.FOLLOWING, t)
                self.set_mode(fx, r, RobotMode.FOLLOWING, t)
                return
            elif kind == "done":
                # Never a spot the robot may not fly above (keep-out, geofence).
                above = project_safe(u.target_h, with_margin(r.limits))
                spot = np.array([above[0], above[1], 0.0])
                r.landing_spot_h = spot
                r.approach_t0 = t
                fx.event(t, "landing", user=u.name, robot=r.name, spot=spot.tolist())
                u.countdown = None
                self.set_phase(fx, u, UserPhase.LANDING, t)
                self.set_mode(fx, r, RobotMode.APPROACH, t)
                return

    def _pointed_target(self, u: UserTrack, r: RobotTrack) -> np.ndarray | None:
        """The pointed location in {H}: on the workspace surface, or above the floor spot."""
        assert u.ray is not None
        if self.ic.follow_mode == "ground":
            d = u.ray.direction
            if d[2] >= -1e-3:
                return None
            s = -u.ray.origin[2] / d[2]
            spot = u.ray.origin + s * d
            return np.array([spot[0], spot[1], u.follow_height])
        assert u.switcher is not None
        tgt = u.switcher.target(u.ray)
        return None if tgt is None else np.asarray(tgt, dtype=float)

    def _send(self, fx: Effects, r: RobotTrack, user: str, target_h: np.ndarray, t: float) -> None:
        frame = r.frames[user]
        safe_h = r.filter.apply(t, target_h, r.position_h(user))
        p_r = to_r(frame, safe_h)
        yaw = None
        fx.act(
            SendSetpoint(
                r.name,
                Setpoint(
                    t, (float(p_r[0]), float(p_r[1]), float(p_r[2])), yaw, extra={"user": user}
                ),
            )
        )

    @staticmethod
    def _frame_user(r: RobotTrack) -> str | None:
        """A user whose frame places `r` in the fence: its owner's if known, else any."""
        if r.owner is not None and r.owner in r.frames:
            return r.owner
        return next(iter(r.frames), None)

    def _set_trigger(
        self, fx: Effects, u: UserTrack, r: RobotTrack, pressed: bool, t: float
    ) -> SwitchResult | None:
        """The dead-man trigger: held = secondary surface, released = primary."""
        p_h = r.position_h(u.name)
        if u.switcher is None or p_h is None:
            return None
        res = u.switcher.set_trigger(pressed, p_h)
        if res.accepted:
            fx.event(t, "workspace", user=u.name, robot=r.name, surface=str(res.kind))
        else:
            self.buzz(fx, u, "refused", t, robot=r.name, reason=res.reason, surface=str(res.kind))
        return res

    def set_workspace(self, fx: Effects, u: UserTrack, surface: str, t: float) -> dict:
        """Operator request to use `surface` (primary or secondary name)."""
        if u.robot is None or u.switcher is None:
            raise ValueError(f"user {u.name} is not engaged with a robot")
        if surface not in (self.ic.primary_surface, self.ic.secondary_surface):
            raise ValueError(
                f"surface must be {self.ic.primary_surface!r} or {self.ic.secondary_surface!r}"
            )
        r = self.robots[u.robot]
        res = self._set_trigger(fx, u, r, surface == self.ic.secondary_surface, t)
        if res is None:
            raise ValueError(f"robot {r.name} has no pose yet")
        return {"accepted": bool(res.accepted), "surface": str(res.kind), "reason": res.reason}
