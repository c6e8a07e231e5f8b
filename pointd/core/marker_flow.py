"""Instant selection by fiducial marker (thesis 5.2.1), inside the engine's flows.

Separate from pointd.core.markers (the geometry, which the config types import) so the
config types do not import the interaction machine. Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pointd.core.interaction import SELECTABLE, UserPhase
from pointd.core.markers import Arm, MarkerSpec, frame_from_marker


@dataclass
class MarkersFlow:
    """Instant selection by marker (5.2.1): `hold` detections of a hovering robot's cube in a
    row (no gap over `gap_s`) by a user not busy with a robot fix its frame and engage it."""

    specs: tuple[MarkerSpec, ...] = ()
    hold: int = 3
    gap_s: float = 0.5
    camera_back_m: float = 0.1
    pending: list[tuple[str, int, np.ndarray, np.ndarray, float]] = field(default_factory=list)
    streak: dict[tuple[str, str], tuple[int, float]] = field(default_factory=dict)

    def on_detection(self, user: str, marker_id: int, r_cm: object, t_cm: object, t: float) -> None:
        """A camera of `user` saw face `marker_id` at (R_cm, t_cm) at time `t`."""
        if any(s.face(int(marker_id)) is not None for s in self.specs):
            self.pending.append((user, int(marker_id), np.asarray(r_cm, float), np.asarray(t_cm, float), t))

    def step(self, core: Any, fx: Any, t: float) -> None:
        """Carry out the detections since the last tick."""
        pending, self.pending = self.pending, []
        for user, mid, r_cm, t_cm, td in pending:
            spec = next(s for s in self.specs if s.face(mid) is not None)
            u, r = core.users.get(user), core.robots.get(spec.robot)
            if u is None or r is None or u.sample is None or r.pose is None:
                continue
            free = u.phase in (UserPhase.IDLE, UserPhase.READY, UserPhase.SELECTING)
            if not free or r.mode not in SELECTABLE or core.is_stale(u, t):
                continue
            n, last = self.streak.get((user, r.name), (0, -math.inf))
            n = n + 1 if td - last <= self.gap_s else 1
            self.streak[(user, r.name)] = (n, td)
            if n < self.hold:
                continue
            arm = Arm(u.model.body.shoulder, u.model.fingertip(u.sample.q))
            frame = frame_from_marker(
                arm, spec, mid, r_cm, t_cm, r.position_r(), r.pose.yaw, self.camera_back_m
            )
            if frame is None:
                continue
            self.streak.pop((user, r.name), None)
            r.frames[user] = frame
            fx.event(t, "identified", user=user, robot=r.name, frame=list(frame), method="marker",
                     marker=mid, residual_deg=None, others={})  # fmt: skip
            if u.phase == UserPhase.SELECTING:
                core.set_phase(fx, u, UserPhase.READY, t)
            core.engage(fx, u, r, t, how="marker")
