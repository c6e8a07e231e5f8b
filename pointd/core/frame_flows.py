"""Finding T_hr the thesis's other ways (4.1, 4.3), inside the engine's usual flows.

* "global" robots: whenever the user's pose in the world frame is known (fixed in the config
  or streamed, `Engine.on_user_pose`), every such robot's frame for that user is T_wh^-1; the
  trigger then starts point-to-engage as for a co-localized robot (5.1).
* "heading" robots: a trigger press while the only hovering robot of unknown frame is a
  heading robot starts a selection instead of the patterns: the user points at it and holds
  still (`engage_hold_s`); the ray fixes the frame (pointd.core.frames.frame_from_heading)
  and the robot is engaged at once (a jump and a buzz, as always). Pointing into the sky
  is refused. Pure.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pointd.core.frames import Frame, frame_from_heading, frame_from_world
from pointd.core.gestures import StillnessDetector
from pointd.core.interaction import SELECTABLE, Effects, Interaction, RobotTrack, UserPhase


@dataclass
class FrameFlows:
    """Global-frame and predefined-heading robots of one engine (see module docstring)."""

    user_poses: dict[str, tuple[float, Frame]] = field(default_factory=dict)  # user -> (t, T_wh)
    heading: dict[str, str] = field(default_factory=dict)  # user -> robot being fixed
    found_t: dict[str, float] = field(default_factory=dict)  # robot -> when its frame was found

    def on_user_pose(self, user: str, pose: Frame, t: float) -> None:
        """The user's pose T_wh in the world frame at time `t`."""
        self.user_poses[user] = (t, pose)

    def world_pose(self, core: Interaction, user: str) -> Frame | None:
        """The newest T_wh of `user`: streamed, else the configured one."""
        got = self.user_poses.get(user)
        return got[1] if got is not None else core.users[user].spec.world_pose

    def heading_candidate(self, core: Interaction, user: str) -> RobotTrack | None:
        """The heading robot a trigger press would fix, if the situation is unambiguous."""
        unknown = [
            r for r in core.available(user) if r.mode in SELECTABLE and user not in r.frames
        ]
        if len(unknown) == 1 and unknown[0].spec.localization == "heading":
            return unknown[0]
        return None

    def on_trigger(self, core: Interaction, fx: Effects, user: str, t: float) -> bool:
        """A trigger press: start fixing a heading robot's frame; False leaves it to the flows."""
        u = core.users[user]
        if u.phase not in (UserPhase.IDLE, UserPhase.READY) or core.is_stale(u, t):
            return False
        r = self.heading_candidate(core, user)
        if r is None:
            return False
        self.heading[user] = r.name
        u.still = StillnessDetector(core.ic.engage_hold_s, core.ic.still_threshold_deg)
        core.set_phase(fx, u, UserPhase.SELECTING, t)
        fx.event(t, "selecting", user=user, robots=[r.name], method="heading")
        return True

    def step(self, core: Interaction, fx: Effects, t: float) -> None:
        """Global frames follow the user's pose; a still arm fixes a heading robot's frame."""
        for r in core.robots.values():
            if r.spec.localization != "global":
                continue
            for user in core.users:
                pose = self.world_pose(core, user)
                if pose is not None:
                    if user not in r.frames:
                        self.found_t.setdefault(r.name, t)
                    r.frames[user] = frame_from_world(pose)
        for user, name in list(self.heading.items()):
            u, r = core.users[user], core.robots[name]
            if u.phase != UserPhase.SELECTING or r.mode not in SELECTABLE or r.pose is None:
                del self.heading[user]  # cancelled (trigger, stale wearable) or robot gone
                continue
            if u.still is None or not u.still.is_still or u.ray is None:
                continue
            del self.heading[user]
            frame = frame_from_heading(u.ray, r.position_r(), r.pose.yaw)
            if frame is None:
                core.buzz(fx, u, "refused", t, robot=name, reason="point at the robot (below the horizon)")
                core.set_phase(fx, u, UserPhase.READY, t)
                continue
            r.frames[user] = frame
            self.found_t[name] = t
            fx.event(t, "identified", user=user, robot=name, frame=list(frame), method="heading",
                     residual_deg=None, others={})  # fmt: skip
            core.engage(fx, u, r, t, how="heading")

    def snapshot(self) -> dict:
        """JSON-able: streamed user poses and pending heading fixes."""
        return {
            "user_poses": {u: {"t": tp, "pose": list(p)} for u, (tp, p) in self.user_poses.items()},
            "heading": dict(self.heading),
        }
