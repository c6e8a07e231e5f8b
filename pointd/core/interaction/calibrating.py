"""Body calibration flow: the robot flies itself to a few positions, the user points at it, and
the user's pointing model is fitted to what they did (pointd.core.calibration).

Started by the `calibrate` command with `body` (pointctl calibrate USER) or, when
InteractionConfig.calibrate_button is set, by pressing it while ready. Needs a hovering robot
whose frame is known for the user (localized or configured). The robot visits `points` (3-5)
positions around where it hovered, at other bearings and heights seen from the user (within the
fence); at each, once it has arrived, the flow waits `CAL_SETTLE_S` for the arm to catch up and
averages the arm's direction over `CAL_COLLECT_S`. Then it fits, reports the mean angle before
and after (event `body_calibrated`), keeps the fit only if it predicts held-out positions
better (else `refused`), and sends the robot back to where it started.

A mixin of `Interaction` (pointd.core.interaction.machine); pure, every method takes the time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pointd.core.actions import SendSetpoint
from pointd.core.calibration import MIN_POINTS, arm_world, fit_body
from pointd.core.interaction.tracks import (
    SELECTABLE,
    Effects,
    RobotMode,
    RobotTrack,
    UserPhase,
    UserTrack,
    to_r,
)
from pointd.core.safety import project_safe
from pointd.core.types import Setpoint

#: Bearing (deg, seen from the user) and height (m) offsets of the calibration positions from
#: where the robot hovered: left-low, right-high, right-low, left-high, then the start.
CAL_OFFSETS = ((-20.0, -0.3), (20.0, 0.3), (20.0, -0.3), (-20.0, 0.3), (0.0, 0.0))
CAL_ARRIVED_M = 0.08  # the robot is at a position within this distance
CAL_SETTLE_S = 1.2  # then the arm gets this long to come to rest on it
CAL_COLLECT_S = 1.5  # and its direction is averaged over this long
CAL_POINT_TIMEOUT_S = 10.0  # a position not reached and measured by then is skipped
CAL_MAX_POINTS = len(CAL_OFFSETS)


@dataclass
class CalibrationRun:
    """One user's calibration in progress."""

    robot: str
    start_h: np.ndarray
    waypoints: list[np.ndarray]
    index: int = 0
    point_t0: float = 0.0
    arrived_t: float | None = None
    quats: list[tuple[float, float, float, float]] = field(default_factory=list)
    seen: list[np.ndarray] = field(default_factory=list)
    arms: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)


def calibration_waypoints(start_h: np.ndarray, points: int) -> list[np.ndarray]:
    """`points` positions in {H} around `start_h`, same distance from the user (CAL_OFFSETS)."""
    rho = math.hypot(start_h[0], start_h[1])
    az = math.atan2(start_h[1], start_h[0])
    out = []
    for daz, dz in CAL_OFFSETS[:points]:
        a = az + math.radians(daz)
        out.append(np.array([rho * math.cos(a), rho * math.sin(a), start_h[2] + dz]))
    return out


class CalibrationFlow:
    """Body calibration (see the module docstring)."""

    def calibration_run(self, user: str) -> CalibrationRun | None:
        """The user's calibration in progress, if any."""
        return self.calibrations.get(user)

    def start_calibration(
        self, fx: Effects, u: UserTrack, r: RobotTrack, t: float, points: int = 4
    ) -> None:
        """Fly `r` through `points` positions for `u` to point at; ValueError if impossible."""
        if not MIN_POINTS <= points <= CAL_MAX_POINTS:
            raise ValueError(f"points: must be {MIN_POINTS}-{CAL_MAX_POINTS}, got {points!r}")
        if r.mode not in SELECTABLE or r.owner not in (None, u.name):
            raise ValueError(f"robot {r.name} is {r.mode}; it must be hovering and free")
        start = r.position_h(u.name)
        if start is None:
            raise ValueError(f"robot {r.name} has no known frame for {u.name}: localize first")
        if math.hypot(start[0], start[1]) < 1.0:
            raise ValueError(f"robot {r.name} is too close to {u.name} (under 1 m)")
        waypoints = [project_safe(p, r.limits) for p in calibration_waypoints(start, points)]
        run = CalibrationRun(r.name, start.copy(), waypoints, point_t0=t)
        self.calibrations[u.name] = run
        r.owner = u.name
        r.pattern = None
        r.filter.reset(start, t)
        self.set_mode(fx, r, RobotMode.LOCALIZING, t)
        self.set_phase(fx, u, UserPhase.CALIBRATING, t)
        self.buzz(fx, u, "calibrating", t, robot=r.name, points=points)

    def end_calibration(self, fx: Effects, u: UserTrack, t: float) -> None:
        """Send the robot back to where it started, hovering; the user is ready again."""
        run = self.calibrations.pop(u.name, None)
        if run is not None:
            r = self.robots[run.robot]
            if r.mode == RobotMode.LOCALIZING and u.name in r.frames:
                back = to_r(r.frames[u.name], project_safe(run.start_h, r.limits))
                fx.act(SendSetpoint(r.name, Setpoint(t, tuple(float(v) for v in back))))
                self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
            r.owner = None
        if u.phase == UserPhase.CALIBRATING:
            self.set_phase(fx, u, UserPhase.READY, t)

    def _calibrating(self, fx: Effects, u: UserTrack, t: float) -> None:
        run = self.calibration_run(u.name)
        r = None if run is None else self.robots.get(run.robot)
        if run is None or r is None or r.mode != RobotMode.LOCALIZING or u.name not in r.frames:
            self.end_calibration(fx, u, t)
            self.buzz(fx, u, "refused", t, reason="calibration robot is no longer available")
            return
        if run.index >= len(run.waypoints):
            self._finish_calibration(fx, u, run, t)
            return
        goal = run.waypoints[run.index]
        self._send(fx, r, u.name, goal, t)
        p = r.position_h(u.name)
        if run.arrived_t is None:
            if p is not None and float(np.linalg.norm(p - goal)) <= CAL_ARRIVED_M:
                run.arrived_t = t
        elif t - run.arrived_t >= CAL_SETTLE_S and u.sample is not None and p is not None:
            run.quats.append(tuple(u.sample.q))
            run.seen.append(p)
            if t - run.arrived_t >= CAL_SETTLE_S + CAL_COLLECT_S:
                run.arms.append(arm_world(u.model, run.quats))
                run.targets.append(np.mean(run.seen, axis=0))
                self._next_point(run, t)
                return
        if t - run.point_t0 > CAL_POINT_TIMEOUT_S:
            fx.event(t, "calibration_point_skipped", user=u.name, index=run.index)
            self._next_point(run, t)

    @staticmethod
    def _next_point(run: CalibrationRun, t: float) -> None:
        run.index += 1
        run.point_t0 = t
        run.arrived_t = None
        run.quats, run.seen = [], []

    def _finish_calibration(self, fx: Effects, u: UserTrack, run: CalibrationRun, t: float) -> None:
        robot = run.robot
        if len(run.arms) < MIN_POINTS:
            self.end_calibration(fx, u, t)
            self.buzz(
                fx, u, "refused", t, reason=f"calibration measured only {len(run.arms)} positions"
            )
            return
        cal = fit_body(u.model, run.arms, run.targets)
        data = cal.to_dict()
        self.end_calibration(fx, u, t)
        if not cal.improved:
            self.buzz(
                fx,
                u,
                "refused",
                t,
                reason=(
                    f"calibration would not improve pointing ({cal.before_deg:.1f} deg before, "
                    f"{cal.held_out_deg:.1f} deg on held-out positions); kept the old model"
                ),
                calibration=data,
            )
            return
        u.model = cal.apply(u.model)
        if u.sample is not None:
            u.ray = u.model.ray(u.sample.q)
        self.calibrated[u.name] = data
        self.buzz(fx, u, "body_calibrated", t, robot=robot, calibration=data)

    def _calibrate_by_button(self, fx: Effects, u: UserTrack, t: float) -> None:
        """The calibrate button: the nearest hovering robot with a known frame, 4 positions."""
        best, best_d = None, math.inf
        for r in self.available(u.name):
            p = r.position_h(u.name)
            if r.mode in SELECTABLE and p is not None and math.hypot(p[0], p[1]) < best_d:
                best, best_d = r, math.hypot(p[0], p[1])
        if best is None:
            self.buzz(fx, u, "refused", t, reason="no hovering robot with a known frame")
            return
        try:
            self.start_calibration(fx, u, best, t)
        except ValueError as exc:
            self.buzz(fx, u, "refused", t, reason=str(exc))
