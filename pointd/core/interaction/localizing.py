"""Selecting a robot and localizing it from motion (thesis 4.4, 5.2): patterns flown, rays and
poses fed to the MultiLocalizer, identification by residual, engagement of the identified robot.

A mixin of `Interaction` (pointd.core.interaction.machine), which owns the tracks and helpers
it uses; pure, every method takes the time.
"""

from __future__ import annotations

import math

from pointd.core.actions import (
    SendSetpoint,
)
from pointd.core.geometry import angle_between
from pointd.core.interaction.patterns import session_patterns
from pointd.core.interaction.tracks import (
    SELECTABLE,
    Effects,
    RobotMode,
    RobotTrack,
    UserPhase,
    UserTrack,
    to_h,
    to_r,
)
from pointd.core.localization import MultiLocalizer, PointingNoise
from pointd.core.safety import project_safe
from pointd.core.types import Setpoint


class LocalizationFlow:
    """Selecting a robot and localizing it from motion (thesis 4.4, 5.2): patterns flown, rays and."""

    def start_localization(
        self, fx: Effects, u: UserTrack, robots: list[RobotTrack], t: float
    ) -> None:
        """Every robot in `robots` flies its own pattern; collect rays and poses."""
        ic = self.ic
        u.localizer = MultiLocalizer(
            separation=ic.loc_separation,
            window=ic.loc_window_s,
            residual_threshold=math.radians(ic.loc_residual_deg),
            uncertainty_bound=ic.loc_uncertainty_m,
            min_duration=ic.loc_min_duration_s,
            noise=PointingNoise() if ic.loc_noise_model else None,
            auto_lag=ic.loc_ray_delay_s == "auto",
        )
        u.loc_report = {}
        u.loc_poses = {}
        u.loc_t0 = t
        u.loc_checked = t
        ready = [(r, p) for r in robots if (p := r.position_r()) is not None]
        for (r, p), (shape, phase) in zip(ready, session_patterns(len(ready)), strict=True):
            r.pattern, r.pattern_phase = shape, phase
            r.pattern_start = p.copy()
            r.pattern_t0 = t
            r.owner = u.name
            frame_user = self._frame_user(r)  # the pattern streams through the filter from here
            r.filter.reset(None if frame_user is None else r.position_h(frame_user), t)
            u.localizer.add_robot(r.name)
            self.set_mode(fx, r, RobotMode.LOCALIZING, t)
        if not u.localizer.names:
            u.localizer = None
            self.buzz(fx, u, "refused", t, reason="no robot pose yet")
            return
        self.set_phase(fx, u, UserPhase.LOCALIZING, t)
        self.buzz(fx, u, "localizing", t, robots=sorted(u.localizer.names))

    def end_localization(
        self, fx: Effects, u: UserTrack, t: float, keep: str | None = None
    ) -> None:
        """Send every pattern robot except `keep` back to its start pose and hover; the
        running estimates are dropped (a result or a failure is reported by the caller)."""
        names = [] if u.localizer is None else u.localizer.names
        u.loc_report = {}
        for name in names:
            r = self.robots[name]
            if name == keep:
                continue
            if r.pattern_start is not None and r.mode == RobotMode.LOCALIZING:
                back = r.pattern_start
                frame_user = self._frame_user(r)
                if frame_user is not None:  # inside the fence and out of the keep-out
                    frame = r.frames[frame_user]
                    back = to_r(frame, project_safe(to_h(frame, back), r.limits))
                fx.act(SendSetpoint(name, Setpoint(t, tuple(float(v) for v in back))))
            r.owner = None
            self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
        u.localizer = None

    def _selecting(self, fx: Effects, u: UserTrack, t: float) -> None:
        assert u.ray is not None and u.still is not None
        u.still.update(t, u.ray.direction)
        still = u.still.is_still
        best, best_angle = None, math.inf
        for r in self.available(u.name):
            if r.mode not in SELECTABLE:
                continue
            p_h = r.position_h(u.name)
            if p_h is None:
                continue
            ang = math.degrees(angle_between(u.ray.direction, p_h - u.ray.origin))
            if ang < best_angle:
                best, best_angle = r, ang
        if best is not None and still and best_angle <= self.ic.engage_cone_deg:
            self.engage(fx, u, best, t, how="point")

    def _localizing(self, fx: Effects, u: UserTrack, t: float) -> None:
        assert u.ray is not None
        if u.localizer is None or not u.localizer.names:
            self.set_phase(fx, u, UserPhase.READY, t)
            return
        u.localizer.add_ray(t, u.ray.origin, u.ray.direction)
        # Poses are released `loc_ray_delay_s` late and stamped so, which pairs each
        # ray with the robot position the (lagging) arm actually shows.
        delay = 0.0 if self.ic.loc_ray_delay_s == "auto" else float(self.ic.loc_ray_delay_s)
        for name, buf in u.loc_poses.items():
            while buf and buf[0][0] + delay <= t + 1e-9:
                tp, pos = buf.popleft()
                if name in u.localizer.names:
                    u.localizer.add_pose(name, tp + delay, pos)
        elapsed = t - u.loc_t0
        if elapsed >= self.ic.loc_max_duration_s:
            names = list(u.localizer.names)
            last = {n: rep.get("residual_deg") for n, rep in u.loc_report.items()}
            self.end_localization(fx, u, t)
            reason = (
                f"no robot's residual fell below {self.ic.loc_residual_deg:g} deg with "
                f"uncertainty under {self.ic.loc_uncertainty_m:g} m in {elapsed:.0f} s: "
                "follow the moving robot with the arm"
            )
            u.loc_report = {
                n: {"state": "failed", "reason": reason, "residual_deg": None, "estimate": None,
                    "uncertainty": None, "good_enough": False}
                for n in names
            }  # fmt: skip
            fx.event(
                t, "localization_failed", user=u.name, reason=reason, elapsed_s=elapsed,
                last_residual_deg=last,
            )  # fmt: skip
            self.buzz(fx, u, "refused", t, reason="localization did not converge")
            self.set_phase(fx, u, UserPhase.READY, t)
            return
        if elapsed < self.ic.loc_min_duration_s or t - u.loc_checked < self.ic.loc_check_period_s:
            return
        u.loc_checked = t
        ident = u.localizer.estimate(t)
        u.loc_report = {
            name: {
                "state": "localizing",
                "elapsed_s": elapsed,
                "residual_deg": math.degrees(est.residual),
                "estimate": [float(v) for v in est.params],
                "uncertainty": float(est.uncertainty) if math.isfinite(est.uncertainty) else None,
                "good_enough": u.localizer.localizer(name).is_good_enough(est),
            }
            for name, est in ident.ranking
        }
        fx.event(
            t,
            "localization_progress",
            user=u.name,
            elapsed_s=elapsed,
            robots={
                n: {k: rep[k] for k in ("residual_deg", "uncertainty", "good_enough")}
                for n, rep in u.loc_report.items()
            },
        )
        if ident.chosen is None:
            return
        best = dict(ident.ranking)[ident.chosen]
        r = self.robots[ident.chosen]
        frame = tuple(float(v) for v in best.params)
        r.frames[u.name] = frame
        others = {n: math.degrees(e.residual) for n, e in ident.ranking if n != ident.chosen}
        test = u.localizer.lag_test
        if test is not None:
            lag = test.lag
        elif self.ic.loc_ray_delay_s == "auto":
            lag = 0.0
        else:
            lag = float(self.ic.loc_ray_delay_s)
        result = {**u.loc_report[ident.chosen], "state": "identified"}
        self.end_localization(fx, u, t, keep=ident.chosen)
        u.loc_report = {ident.chosen: result}
        fx.event(
            t,
            "identified",
            user=u.name,
            robot=r.name,
            frame=list(frame),
            residual_deg=math.degrees(best.residual),
            others=others,
            duration_s=elapsed,
            uncertainty=result["uncertainty"],
            noise_refined=math.isfinite(best.score),
            lag_s=lag,
            lag_t_stat=None if test is None else test.t_stat,
        )
        self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
        self.engage(fx, u, r, t, how="localized")
