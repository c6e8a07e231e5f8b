"""The interaction state machine: every user and robot of one engine, inputs, buttons and the
per-tick step; the flows are mixins (robots, localizing, following).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from pointd.core import feedback
from pointd.core.actions import (
    Jump,
    RobotLed,
    UserLed,
    Vibrate,
)
from pointd.core.gestures import StillnessDetector
from pointd.core.interaction.following import FollowingFlow
from pointd.core.interaction.localizing import LocalizationFlow
from pointd.core.interaction.robots import RobotFlows
from pointd.core.interaction.tracks import (
    AIRBORNE,
    SELECTABLE,
    Effects,
    RobotMode,
    RobotTrack,
    UserPhase,
    UserTrack,
)
from pointd.core.pointing import PointingModel
from pointd.core.safety import SafetyLimits
from pointd.core.settings import BatteryLimits, EngineConfig, InteractionConfig
from pointd.core.surfaces import WorkspaceSwitcher
from pointd.core.types import LinkState, Sample

log = logging.getLogger(__name__)

#: A wearable's battery fraction at or below which its user is warned (once per discharge).
USER_BATTERY_WARN = BatteryLimits().warn

class Interaction(RobotFlows, LocalizationFlow, FollowingFlow):
    """All users and robots of one engine, and the flows between them."""

    def __init__(self, config: EngineConfig) -> None:
        self.config = config
        self.ic: InteractionConfig = config.interaction
        s = config.safety
        limits = SafetyLimits(s.geofence_min, s.geofence_max, s.keep_out_radius, s.max_speed)
        self.robots: dict[str, RobotTrack] = {}
        for spec in config.robots:
            track = RobotTrack(spec, limits)
            if spec.frame is not None:
                for u in config.users:
                    track.frames[u.name] = tuple(float(v) for v in spec.frame)
            self.robots[spec.name] = track
        self.users: dict[str, UserTrack] = {}
        for spec in config.users:
            model = PointingModel(spec.body, spec.mount, spec.model)
            self.users[spec.name] = UserTrack(spec, model)

    def on_sample(self, user: str, sample: Sample) -> None:
        """Store the latest orientation and its ray."""
        u = self.users[user]
        prev = u.sample
        if prev is not None and sample.t < prev.t:
            u.rejected["late"] += 1  # out of order: never let the pointing go back in time
            return
        cand, u.jump_candidate = u.jump_candidate, None
        if cand is not None and not self._jump(cand, sample):
            # The sample after a jump agrees with it, not with the old orientation (a fusion
            # reset, a slipped strap): a fault. The robot holds at the next step and this
            # orientation becomes the reference.
            u.jump_fault = True
        elif prev is not None and self._jump(prev, sample):
            u.jump_candidate = sample  # a glitch, unless the next sample agrees with it
            u.rejected["jump"] += 1
            u.new_jumps += 1
            return
        try:
            u.ray = u.model.ray(sample.q)
        except ValueError as exc:
            log.warning("user %s: dropping bad sample: %s", user, exc)
            return
        u.sample = sample

    def _jump(self, prev: Sample, sample: Sample) -> bool:
        """True if `sample` turned implausibly fast from `prev` (after a gap anything goes)."""
        dt = sample.t - prev.t
        if dt > self.config.safety.stale_timeout_s:
            return False  # the stream was stale anyway: this is the new reference
        a = np.asarray(prev.q, dtype=float)
        b = np.asarray(sample.q, dtype=float)
        na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        if not (na > 0 and nb > 0 and math.isfinite(na) and math.isfinite(nb)):
            return False  # the pointing model rejects malformed quaternions itself
        dot = min(1.0, abs(float(a @ b)) / (na * nb))
        angle = 2.0 * math.degrees(math.acos(dot))
        return angle > self.config.safety.max_imu_rate_deg_s * max(dt, 0.01)

    def on_button(self, user: str, pressed: bool, button: int, t: float) -> None:
        """Queue a press or release; handled in order at the next step."""
        u = self.users[user]
        if pressed:
            u.pending_presses.append((t, button))
        else:
            u.pending_releases.append((t, button))

    def available(self, user: str) -> list[RobotTrack]:
        """Robots `user` may take: not owned by someone else, link not down."""
        return [r for r in self.robots.values() if r.owner in (None, user) and r.link_ok()]

    def set_mode(self, fx: Effects, r: RobotTrack, mode: RobotMode, t: float) -> None:
        """Change a robot's mode and show it on its LED."""
        if r.mode != mode:
            log.info("robot %s: %s -> %s", r.name, r.mode, mode)
            fx.event(t, "robot_state", robot=r.name, state=str(mode), previous=str(r.mode))
            r.mode = mode
            r.mode_t0 = t
        if mode == RobotMode.LOST:
            r.led = None  # send nothing to a dead link; the next state's LED goes out again
            return
        led = feedback.robot_led(str(mode))
        if led != r.led:
            r.led = led
            fx.act(RobotLed(r.name, led))

    def set_phase(self, fx: Effects, u: UserTrack, phase: UserPhase, t: float) -> None:
        """Change a user's phase and show it on the wearable's LED."""
        if u.phase != phase:
            log.info("user %s: %s -> %s", u.name, u.phase, phase)
            fx.event(t, "user_state", user=u.name, state=str(phase), previous=str(u.phase))
            u.phase = phase
        led = feedback.user_led(str(phase))
        if led != u.led:
            u.led = led
            fx.act(UserLed(u.name, led))

    def buzz(self, fx: Effects, u: UserTrack, kind: str, t: float, **data: object) -> None:
        """Record event `kind` and play its haptic pattern, if it has one."""
        fx.event(t, kind, user=u.name, **data)
        haptic = feedback.haptic_for(kind)
        if haptic is not None:
            fx.act(Vibrate(u.name, haptic))

    def start_interaction(self, fx: Effects, u: UserTrack, t: float) -> None:
        """Begin selecting (frames known) or localization from motion (frames unknown)."""
        flying = [r for r in self.available(u.name) if r.mode in SELECTABLE]
        if not flying:
            self.buzz(fx, u, "refused", t, reason="no robot is hovering and available")
            return
        if all(u.name in r.frames for r in flying):
            u.still = StillnessDetector(self.ic.engage_hold_s, self.ic.still_threshold_deg)
            self.set_phase(fx, u, UserPhase.SELECTING, t)
            fx.event(t, "selecting", user=u.name, robots=[r.name for r in flying])
            return
        self.start_localization(fx, u, flying, t)

    def engage(self, fx: Effects, u: UserTrack, r: RobotTrack, t: float, how: str) -> bool:
        """Attach `r` to `u`: vibrate, jump, primary workspace anchored at the robot.

        Returns False (after a refusal buzz) if no workspace can pass through the robot.
        """
        p_h = r.position_h(u.name)
        if p_h is None:
            raise ValueError(f"robot {r.name} has no known frame for user {u.name}")
        switcher = WorkspaceSwitcher(
            u.model.body.eyes,
            primary=self.ic.primary_surface,
            secondary=self.ic.secondary_surface,
            unsafe_band_deg=self.ic.unsafe_band_deg,
        )
        try:
            switcher.anchor(p_h)
        except ValueError as exc:  # e.g. a robot straight above the user: no cylinder
            self.buzz(fx, u, "refused", t, robot=r.name, reason=str(exc))
            return False
        u.robot = r.name
        r.owner = u.name
        u.switcher = switcher
        u.target_h = p_h.copy()
        u.engaged_t = t
        u.follow_height = self.ic.ground_follow_height or float(p_h[2])
        u.land_still = StillnessDetector(self.ic.land_hold_s, self.ic.land_still_threshold_deg)
        u.countdown = None
        u.fast_sample = None
        r.filter.reset(p_h, t)
        fx.act(Jump(r.name))
        self.buzz(fx, u, "engaged", t, robot=r.name, how=how, position=p_h.tolist())
        fx.event(t, "jumped", robot=r.name)
        following = not self.ic.clutch or self.ic.clutch_button in u.buttons
        self.set_mode(fx, r, RobotMode.FOLLOWING if following else RobotMode.PAUSED, t)
        self.set_phase(fx, u, UserPhase.FOLLOWING if following else UserPhase.PAUSED, t)
        return True

    def release(self, fx: Effects, u: UserTrack, t: float, reason: str = "released") -> None:
        """Detach the user's robot; it hovers in place on its own again."""
        if u.phase == UserPhase.LOCALIZING:
            self.end_localization(fx, u, t)
        if u.robot is not None:
            r = self.robots[u.robot]
            r.owner = None
            if r.mode in AIRBORNE and r.mode not in (RobotMode.APPROACH,):
                self.hover(fx, r, t)
            self.buzz(fx, u, "released", t, robot=r.name, reason=reason)
        u.detach()
        self.set_phase(fx, u, UserPhase.READY if self._any_airborne(u.name) else UserPhase.IDLE, t)

    def _any_airborne(self, user: str) -> bool:
        return any(
            r.mode in AIRBORNE or r.mode == RobotMode.TAKING_OFF for r in self.available(user)
        )

    def _disown(
        self, fx: Effects, r: RobotTrack, t: float, reason: str, notify: bool = True
    ) -> None:
        """Take `r` from its user: detach if engaged, drop it from a running localization.

        The user feels a "released" buzz unless `notify` is False (they asked for it).
        """
        if r.owner is None:
            return
        u = self.users[r.owner]
        r.owner = None
        r.last_user = u.name
        if u.robot == r.name:
            u.detach()
            if notify:
                self.buzz(fx, u, "released", t, robot=r.name, reason=reason)
            else:
                fx.event(t, "released", user=u.name, robot=r.name, reason=reason)
            self.set_phase(
                fx, u, UserPhase.READY if self._any_airborne(u.name) else UserPhase.IDLE, t
            )
        elif u.phase == UserPhase.LOCALIZING and u.localizer is not None:
            u.localizer.remove_robot(r.name)

    def _handle_buttons(self, fx: Effects, u: UserTrack, t: float) -> None:
        presses, u.pending_presses = u.pending_presses, []
        releases, u.pending_releases = u.pending_releases, []
        for tb, b in sorted(presses + [(tr, -1 - br) for tr, br in releases]):
            if b >= 0:
                u.buttons.add(b)
                self._press(fx, u, b, tb)
            else:
                u.buttons.discard(-1 - b)
                self._release_button(fx, u, -1 - b, tb)

    def _press(self, fx: Effects, u: UserTrack, button: int, t: float) -> None:
        ic = self.ic
        if u.phase in (UserPhase.IDLE, UserPhase.READY) and button == ic.trigger_button:
            landed = [r for r in self.available(u.name) if r.mode == RobotMode.LANDED]
            if not self._any_airborne(u.name) and landed:
                if not [r for r in landed if self.takeoff(fx, r, t)]:
                    self.buzz(fx, u, "refused", t, reason="no robot may take off")
                    return
                self.set_phase(fx, u, UserPhase.READY, t)
                return
            self.start_interaction(fx, u, t)
            return
        if u.phase in (UserPhase.SELECTING, UserPhase.LOCALIZING) and button == ic.trigger_button:
            fx.event(t, "cancelled", user=u.name, phase=str(u.phase))
            if u.phase == UserPhase.LOCALIZING:
                self.end_localization(fx, u, t)
            self.set_phase(fx, u, UserPhase.READY, t)
            return
        if u.robot is None:
            return
        r = self.robots[u.robot]
        if ic.clutch and button == ic.clutch_button and u.phase == UserPhase.PAUSED:
            p_h = r.position_h(u.name)
            if p_h is not None and u.switcher is not None:
                u.switcher.anchor(p_h)
                r.filter.reset(p_h, t)
            u.fast_sample = None
            self.set_mode(fx, r, RobotMode.FOLLOWING, t)
            self.set_phase(fx, u, UserPhase.FOLLOWING, t)
            fx.event(t, "clutch", user=u.name, robot=r.name, engaged=True)
        if button == ic.trigger_button and not (
            ic.clutch and ic.clutch_button == ic.trigger_button
        ):
            self._set_trigger(fx, u, r, True, t)

    def _release_button(self, fx: Effects, u: UserTrack, button: int, t: float) -> None:
        ic = self.ic
        if u.robot is None:
            return
        r = self.robots[u.robot]
        if button == ic.trigger_button and not (
            ic.clutch and ic.clutch_button == ic.trigger_button
        ):
            self._set_trigger(fx, u, r, False, t)
        if (
            ic.clutch
            and button == ic.clutch_button
            and u.phase in (UserPhase.FOLLOWING, UserPhase.COUNTDOWN)
        ):
            u.countdown = None
            self.hover(fx, r, t, RobotMode.PAUSED)
            self.set_phase(fx, u, UserPhase.PAUSED, t)
            fx.event(t, "clutch", user=u.name, robot=r.name, engaged=False)

    def step_user(self, fx: Effects, user: str, t: float) -> None:
        """The fast path: one following user's fresh sample to its robot's setpoint, now.

        Only the pointing -> target -> safety filter -> setpoint path of `user`, so a sample
        need not wait for the next tick; everything else (buttons, detectors, countdown, stale
        and link checks, localization) stays in `step`. Sends nothing unless the user is
        following (or counting down) its own robot with a fresh, not yet used sample, no
        pending button event and no jump fault, and the robot's link is up; `step` then sends
        no second setpoint for that sample.
        """
        u = self.users[user]
        sample = u.sample
        if (
            sample is None
            or sample is u.fast_sample
            or u.robot is None
            or u.phase not in (UserPhase.FOLLOWING, UserPhase.COUNTDOWN)
            or u.stale
            or u.jump_fault
            or u.pending_presses
            or u.pending_releases
            or self.is_stale(u, t)
        ):
            return
        r = self.robots[u.robot]
        if (
            r.owner != u.name
            or r.mode not in (RobotMode.FOLLOWING, RobotMode.COUNTDOWN)
            or self._link_down(r, t) is not None
        ):
            return
        tgt = self._pointed_target(u, r)
        if tgt is not None:
            u.target_h = tgt
        if u.target_h is None:
            return
        self._send(fx, r, u.name, u.target_h, t)
        u.fast_sample = sample

    def step(self, t: float) -> Effects:
        """One tick: robots' flight bookkeeping, then every user's flow."""
        fx = Effects()
        for r in self.robots.values():
            self._robot_bookkeeping(fx, r, t)
        for u in self.users.values():
            self._user_step(fx, u, t)
        for r in self.robots.values():
            self._robot_motion(fx, r, t)
        return fx

    def is_stale(self, u: UserTrack, t: float) -> bool:
        """No sample within the stale timeout, or the wearable's link is down."""
        if u.sample is None or (t - u.sample.t) > self.config.safety.stale_timeout_s:
            return True
        return u.link is not None and u.link.state in (LinkState.DISCONNECTED, LinkState.STALE)

    def _user_battery(self, fx: Effects, u: UserTrack, t: float) -> None:
        """Warn once when the wearable's battery runs low (it cannot land anything itself)."""
        fraction = None if u.battery is None else u.battery.fraction
        if fraction is None or not math.isfinite(fraction):
            return
        if fraction > USER_BATTERY_WARN:
            u.battery_alert = None
        elif u.battery_alert is None:
            u.battery_alert = "low"
            log.warning("user %s: wearable battery low (%.0f%%)", u.name, 100 * fraction)
            fx.event(t, "battery_low", user=u.name, fraction=fraction)

    def _user_step(self, fx: Effects, u: UserTrack, t: float) -> None:
        self._user_battery(fx, u, t)
        stale = self.is_stale(u, t)
        jump_fault, u.jump_fault = u.jump_fault, False
        if u.new_jumps or jump_fault:
            fx.event(
                t,
                "imu_jump",
                user=u.name,
                rejected=u.new_jumps,
                total=u.rejected["jump"],
                confirmed=jump_fault,
            )
            u.new_jumps = 0
        if stale and not u.stale:
            fx.event(t, "imu_stale", user=u.name)
        if not stale and u.stale:
            fx.event(t, "imu_fresh", user=u.name)
            if u.ever_fresh:  # back after an outage: show the LED again, buzz if we held
                u.led = None
                self.set_phase(fx, u, u.phase, t)
                if u.held:
                    self.buzz(fx, u, "reconnected", t)
            u.held = False
            u.ever_fresh = True
        u.stale = stale
        self._handle_buttons(fx, u, t)
        if stale or jump_fault:
            reason = "imu stale" if stale else "quaternion jump"
            if u.phase in (UserPhase.FOLLOWING, UserPhase.PAUSED, UserPhase.COUNTDOWN):
                r = self.robots[u.robot] if u.robot else None
                if r is not None:
                    self.hover(fx, r, t, RobotMode.HOLD)
                    r.owner = None
                self.buzz(fx, u, "hold", t, robot=None if r is None else r.name, reason=reason)
                u.held = stale
                u.detach()
                self.set_phase(fx, u, UserPhase.READY, t)
            elif u.phase in (UserPhase.SELECTING, UserPhase.LOCALIZING):
                if u.phase == UserPhase.LOCALIZING:
                    self.end_localization(fx, u, t)
                fx.event(t, "cancelled", user=u.name, reason=reason)
                self.set_phase(fx, u, UserPhase.READY, t)
            return
        if u.phase == UserPhase.SELECTING:
            self._selecting(fx, u, t)
        elif u.phase == UserPhase.LOCALIZING:
            self._localizing(fx, u, t)
        elif u.phase in (UserPhase.FOLLOWING, UserPhase.COUNTDOWN):
            self._following(fx, u, t)
        elif u.phase == UserPhase.READY and not self._any_airborne(u.name):
            self.set_phase(fx, u, UserPhase.IDLE, t)
        elif u.phase == UserPhase.LANDING:
            r = self.robots.get(u.robot) if u.robot else None
            if r is None or r.mode == RobotMode.LANDED:
                u.robot = None
                self.set_phase(
                    fx, u, UserPhase.IDLE if not self._any_airborne(u.name) else UserPhase.READY, t
                )
