"""A user who walks (thesis 4.5): the frame {H} moves with them, the robots' frames follow.

The engine keeps working in the user's own frame {H} (the user at its origin: eye-finger
rays, workspace surfaces, the keep-out zone and the geofence are all about the user as
they stand now). A tracker (a phone's visual-inertial odometry, a body tracker, any pose
stream: `Engine.on_user_pose`) gives T_wh, the user's pose in its world frame {W}. When the
user moves from pose A to pose B, every robot frame T_hr the engine holds becomes
T_hB,hA T_hr, so the robots stay where they are in the world while {H} moves; a setpoint's
safety filter history moves with it. Localization from motion while walking: the rays of
the running session are re-expressed in the frame the user had when it started (the solver
then sees one fixed frame with moving ray origins, which it handles), and its estimates are
handed back in the frame the user has now. Global-frame robots are left to their own flow
(T_hr = T_wh^-1 directly). Pure.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointd.core.frames import Frame, compose, invert
from pointd.core.geometry import rot_z
from pointd.core.interaction import Interaction, to_h


def _move(delta: Frame, p: np.ndarray) -> np.ndarray:
    return to_h(delta, p)


class WalkingLocalizer:
    """A MultiLocalizer seen through the user's motion since the session started."""

    def __init__(self, inner: Any, pose0: Frame) -> None:
        self.inner = inner
        self.pose0 = pose0
        self.pose = pose0  # the newest T_wh, set by UserMotion

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def add_ray(self, t: float, origin: np.ndarray, direction: np.ndarray) -> None:
        """A ray in the user's current frame, stored in the session's starting frame."""
        d = compose(invert(self.pose0), self.pose)  # T_h0,h
        o = to_h(d, np.asarray(origin, dtype=float))
        v = rot_z(d[3]) @ np.asarray(direction, dtype=float)
        self.inner.add_ray(t, o, v)

    def estimate(self, t: float) -> Any:
        """The identification, its frames in the user's current frame."""
        ident = self.inner.estimate(t)
        back = compose(invert(self.pose), self.pose0)  # T_h,h0

        def now(est: Any) -> Any:
            f = compose(back, (*est.translation, est.yaw))
            return dataclasses.replace(est, translation=np.array(f[:3]), yaw=f[3])

        return dataclasses.replace(ident, ranking=[(n, now(e)) for n, e in ident.ranking])


@dataclass
class UserMotion:
    """Per user: the pose the engine's frames are expressed for, moved on each new pose."""

    applied: dict[str, Frame] = field(default_factory=dict)
    first: dict[str, Frame] = field(default_factory=dict)
    walked_m: dict[str, float] = field(default_factory=dict)  # from the first pose, horizontally

    def step(self, core: Interaction, poses: dict[str, Frame]) -> None:
        """Re-express frames, filters and running localizations for each user's newest pose."""
        for user, pose in poses.items():
            u = core.users.get(user)
            if u is None:
                continue
            prev = self.applied.get(user)
            self.applied[user] = pose
            if u.localizer is not None:
                if not isinstance(u.localizer, WalkingLocalizer):
                    u.localizer = WalkingLocalizer(u.localizer, prev or pose)
                u.localizer.pose = pose
            if prev is None or prev == pose:
                continue
            a = self.first.setdefault(user, prev)
            self.walked_m[user] = float(np.hypot(pose[0] - a[0], pose[1] - a[1]))
            delta = compose(invert(pose), prev)  # T_hB,hA
            for r in core.robots.values():
                if user not in r.frames or r.spec.localization == "global":
                    continue
                r.frames[user] = compose(delta, r.frames[user])
                if r.owner == user and r.filter.previous is not None:
                    r.filter.reset(_move(delta, r.filter.previous), r.filter._prev_t)
            if u.target_h is not None:
                u.target_h = _move(delta, u.target_h)
