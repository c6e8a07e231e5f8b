"""Robot-side flows: take-off, landing, emergency stop, hover, link loss and return, per-tick
bookkeeping and the robot's own motion (jump, return, patterns).

A mixin of `Interaction` (pointd.core.interaction.machine), which owns the tracks and helpers
it uses; pure, every method takes the time.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from pointd.core.actions import (
    EmergencyStop,
    Hover,
    Land,
    ResetEmergency,
    SendSetpoint,
    Takeoff,
)
from pointd.core.interaction.patterns import pattern_offset
from pointd.core.interaction.tracks import (
    AIRBORNE,
    TAKEOFF_TIMEOUT_S,
    Effects,
    RobotMode,
    RobotTrack,
    to_h,
)
from pointd.core.safety import limit_step
from pointd.core.types import FlightState, Setpoint

log = logging.getLogger(__name__)


class RobotFlows:
    """Robot-side flows: take-off, landing, emergency stop, hover, link loss and return, per-tick."""

    def hover(
        self, fx: Effects, r: RobotTrack, t: float, mode: RobotMode = RobotMode.AUTONOMOUS
    ) -> None:
        """Stop whatever the robot does and hold position."""
        if r.mode in AIRBORNE or r.mode == RobotMode.TAKING_OFF:
            fx.act(Hover(r.name))
        r.filter.reset()
        self.set_mode(fx, r, mode, t)

    def takeoff_refusal(self, r: RobotTrack) -> str | None:
        """Why `r` may not take off now, or None: its hover height must lie in the geofence.

        The hover height in {H} is the frame's z plus `takeoff_height` (a robot without a
        known frame is taken to start on the user's floor). A robot outside the fence
        horizontally may take off: the safety filter brings its first setpoint inside.
        """
        if r.flight == FlightState.EMERGENCY:
            return (
                "the vehicle still reports an emergency stop (a Crazyflie locked by one must "
                "be restarted: power-cycle it)"
            )
        fraction = None if r.battery is None else r.battery.fraction
        if fraction is not None and fraction < r.spec.battery.min_takeoff:
            return (
                f"battery at {fraction:.0%}, below the take-off minimum "
                f"{r.spec.battery.min_takeoff:.0%}: charge or swap it"
            )
        s = self.config.safety
        lo, hi = s.geofence_min, s.geofence_max
        frame = next(iter(r.frames.values()), None)
        z = (frame[2] if frame is not None else 0.0) + r.spec.takeoff_height
        if not lo[2] <= z <= hi[2]:
            return (
                f"take-off height {r.spec.takeoff_height:g} m would hover at {z:g} m, outside "
                f"the geofence ({lo[2]:g}..{hi[2]:g} m)"
            )
        return None

    def takeoff(self, fx: Effects, r: RobotTrack, t: float) -> bool:
        """Ask a landed robot to take off; False (a `takeoff_refused` event) if it may not."""
        why = self.takeoff_refusal(r)
        if why is not None:
            fx.event(t, "takeoff_refused", robot=r.name, reason=why)
            return False
        p = r.position_r()
        r.home_r = None if p is None else p.copy()
        fx.act(Takeoff(r.name, r.spec.takeoff_height))
        self.set_mode(fx, r, RobotMode.TAKING_OFF, t)
        return True

    def land_robot(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """Land a robot where it is now, detaching its user."""
        by_pointing = r.mode == RobotMode.APPROACH
        self._disown(fx, r, t, "landing", notify=not by_pointing)
        fx.act(Land(r.name))
        self.set_mode(fx, r, RobotMode.LANDING, t)

    def estop(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """Emergency stop: motors off where supported; detach the user."""
        self._disown(fx, r, t, "emergency stop")
        fx.act(EmergencyStop(r.name))
        fx.event(t, "emergency_stop", robot=r.name)
        self.set_mode(fx, r, RobotMode.EMERGENCY, t)

    def reset_emergency(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """Clear `r`'s emergency stop: the vehicle's own recovery, then landed again."""
        fx.act(ResetEmergency(r.name))
        fx.event(t, "emergency_reset", robot=r.name)
        r.battery_alert = None
        self.set_mode(fx, r, RobotMode.LANDED, t)

    def _link_down(self, r: RobotTrack, t: float) -> str | None:
        """Why `r` counts as unreachable now, or None: link state, or an airborne robot silent."""
        if not r.link_ok():
            return f"robot link {r.link.state}" + (f": {r.link.detail}" if r.link.detail else "")
        timeout = self.config.safety.robot_stale_timeout_s
        if (
            timeout is not None
            and r.mode in AIRBORNE
            and r.pose is not None
            and t - r.pose.t > timeout
        ):
            return f"no pose for {t - r.pose.t:.2f} s"
        return None

    def _link_back(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """A LOST robot is reachable again: apply `on_link_loss` once its flight state is known."""
        if r.link_back_t is None:
            r.link_back_t = t
        z = None if r.pose is None else r.pose.position[2]
        if r.flight == FlightState.UNKNOWN and t - r.link_back_t < 1.0:
            return  # wait (up to 1 s) for the vehicle to say whether it still flies
        flying = r.flight == FlightState.FLYING or (
            r.flight == FlightState.UNKNOWN and z is not None and z > 0.2
        )
        policy = self.config.safety.on_link_loss
        fx.event(t, "link_restored", robot=r.name, flight=str(r.flight), policy=policy)
        r.link_back_t = None
        if r.flight == FlightState.LANDING:
            self.set_mode(fx, r, RobotMode.LANDING, t)  # its own failsafe is landing it
        elif r.flight == FlightState.EMERGENCY:
            self.set_mode(fx, r, RobotMode.EMERGENCY, t)
        elif not flying:
            self.set_mode(fx, r, RobotMode.LANDED, t)
        elif policy == "land":
            self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
            self.land_robot(fx, r, t)
        elif policy == "return" and r.home_r is not None and r.pose is not None:
            self.start_return(fx, r, t)
        elif policy == "failsafe":
            self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
        else:  # "hover", or "return" with no known home
            self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
            self.hover(fx, r, t)

    def start_return(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """Fly back over the take-off spot at the current height, then land (`_returning`)."""
        p = r.position_r()
        assert p is not None and r.home_r is not None
        r.return_sp = p.copy()
        dist = math.hypot(p[0] - r.home_r[0], p[1] - r.home_r[1])
        r.return_deadline = (
            t + self.ic.land_approach_timeout_s + dist / self.config.safety.max_speed
        )
        frame_user = next(iter(r.frames), None)
        r.filter.reset(None if frame_user is None else r.position_h(frame_user), t)
        self.set_mode(fx, r, RobotMode.RETURNING, t)

    def _returning(self, fx: Effects, r: RobotTrack, t: float) -> None:
        p = r.position_r()
        if p is None or r.home_r is None or r.return_sp is None:
            self.land_robot(fx, r, t)
            return
        goal = np.array([r.home_r[0], r.home_r[1], p[2]])
        if math.hypot(p[0] - goal[0], p[1] - goal[1]) <= self.ic.land_approach_tol or (
            t > r.return_deadline
        ):
            fx.event(t, "returned", robot=r.name, error=float(math.hypot(*(p - goal)[:2])))
            self.land_robot(fx, r, t)
            return
        frame_user = next(iter(r.frames), None)
        if frame_user is not None:  # through the safety filter (geofence, keep-out, speed)
            self._send(fx, r, frame_user, to_h(r.frames[frame_user], goal), t)
            return
        step = self.config.safety.max_speed / self.config.tick_hz
        r.return_sp = limit_step(r.return_sp, goal, step)
        sp = tuple(float(v) for v in r.return_sp)
        fx.act(SendSetpoint(r.name, Setpoint(t, sp)))

    def _battery_check(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """Warn once when the battery runs low; land an airborne robot at the critical level."""
        fraction = None if r.battery is None else r.battery.fraction
        if fraction is None or not math.isfinite(fraction):
            return
        limits = r.spec.battery
        if fraction > limits.warn:
            r.battery_alert = None  # charged or swapped: a new warning next time
            return
        if fraction <= limits.land and r.mode in AIRBORNE:
            if r.battery_alert != "critical":
                r.battery_alert = "critical"
                log.warning("robot %s: battery %.0f%%: landing", r.name, 100 * fraction)
                fx.event(t, "battery_critical", robot=r.name, fraction=fraction, action="land")
                self.land_robot(fx, r, t)
            return
        if r.battery_alert is None:
            r.battery_alert = "low"
            log.warning("robot %s: battery low (%.0f%%)", r.name, 100 * fraction)
            fx.event(t, "battery_low", robot=r.name, fraction=fraction)

    def _robot_bookkeeping(self, fx: Effects, r: RobotTrack, t: float) -> None:
        self._battery_check(fx, r, t)
        down = None if r.mode == RobotMode.LOST else self._link_down(r, t)
        if down is not None and r.mode not in (RobotMode.LANDED, RobotMode.EMERGENCY):
            self._disown(fx, r, t, "robot link lost")
            fx.event(t, "robot_lost", robot=r.name, reason=down, mode=str(r.mode))
            r.flight = FlightState.UNKNOWN  # until the vehicle tells us again
            r.link_back_t = None
            self.set_mode(fx, r, RobotMode.LOST, t)
            return
        if r.mode == RobotMode.LOST:
            timeout = self.config.safety.robot_stale_timeout_s
            fresh = timeout is None or (r.pose is not None and t - r.pose.t <= timeout)
            if r.link_ok() and fresh:
                self._link_back(fx, r, t)
            else:
                r.link_back_t = None
            return
        if not r.contact_checked and r.first_flight is not None and r.pose is not None:
            r.contact_checked = True
            up = (FlightState.FLYING, FlightState.TAKING_OFF)
            if r.mode == RobotMode.LANDED and r.first_flight in up:
                # First contact with a vehicle already in the air (a daemon restart): take
                # it over in hover; never assume it is on the ground, never send a takeoff.
                self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
                fx.act(Hover(r.name))
                fx.event(t, "airborne", robot=r.name, adopted=True)
                return
            if r.mode == RobotMode.LANDED and r.first_flight == FlightState.LANDING:
                self.set_mode(fx, r, RobotMode.LANDING, t)  # let it finish
        if r.mode == RobotMode.TAKING_OFF:
            z = None if r.pose is None else r.pose.position[2]
            high = z is not None and z >= 0.9 * r.spec.takeoff_height
            if r.flight == FlightState.FLYING or (r.flight == FlightState.UNKNOWN and high):
                self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
                fx.event(t, "airborne", robot=r.name)
            elif r.flight == FlightState.LANDED and t - r.mode_t0 > TAKEOFF_TIMEOUT_S:
                # the takeoff was refused or never happened (battery, arming checks): say so
                # rather than wait forever; a new press or command may try again
                fx.event(t, "takeoff_failed", robot=r.name)
                self.set_mode(fx, r, RobotMode.LANDED, t)
        elif r.mode == RobotMode.LANDING and r.flight in (FlightState.LANDED, FlightState.UNKNOWN):
            z = None if r.pose is None else r.pose.position[2]
            if r.flight == FlightState.LANDED or (z is not None and z < 0.05):
                position = None if z is None else [float(v) for v in r.pose.position]
                user = self.users.get(r.last_user) if r.last_user else None
                if user is not None:  # the one who landed it feels it
                    self.buzz(fx, user, "landed", t, robot=r.name, position=position)
                else:
                    fx.event(t, "landed", robot=r.name, position=position)
                r.last_user = None
                self.set_mode(fx, r, RobotMode.LANDED, t)
        elif r.mode in AIRBORNE and r.flight == FlightState.LANDED and t - r.mode_t0 > 1.0:
            fx.event(t, "landed", robot=r.name, unexpected=True)
            if r.owner is not None and self.users[r.owner].robot == r.name:
                self.release(fx, self.users[r.owner], t, reason="robot landed")
            self.set_mode(fx, r, RobotMode.LANDED, t)

    def _robot_motion(self, fx: Effects, r: RobotTrack, t: float) -> None:
        if r.mode == RobotMode.LOCALIZING and r.pattern_start is not None and r.pattern:
            ic = self.ic
            p = r.pattern_start + pattern_offset(
                r.pattern, t - r.pattern_t0, ic.pattern_radius, ic.pattern_period_s, r.pattern_phase
            )
            frame_user = self._frame_user(r)
            if frame_user is not None:  # a known frame: filtered like any other setpoint
                self._send(fx, r, frame_user, to_h(r.frames[frame_user], p), t)
            else:  # {R} only: the fence (in {H}) cannot be evaluated yet
                fx.act(SendSetpoint(r.name, Setpoint(t, (float(p[0]), float(p[1]), float(p[2])))))
        elif r.mode == RobotMode.RETURNING:
            self._returning(fx, r, t)
        elif r.mode in (RobotMode.FOLLOWING, RobotMode.COUNTDOWN) and r.owner is not None:
            u = self.users[r.owner]
            # Not twice for one sample: `step_user` may already have sent this one's setpoint.
            if u.target_h is not None and (u.fast_sample is None or u.fast_sample is not u.sample):
                self._send(fx, r, u.name, u.target_h, t)
        elif r.mode == RobotMode.APPROACH and r.landing_spot_h is not None:
            user = r.owner
            p_h = r.position_h(user) if user else None
            if user is None or p_h is None:
                self.land_robot(fx, r, t)
                return
            above = np.array([r.landing_spot_h[0], r.landing_spot_h[1], p_h[2]])
            self._send(fx, r, user, above, t)
            prev = r.filter.previous
            horiz = math.hypot(p_h[0] - above[0], p_h[1] - above[1])
            settled = prev is not None and math.hypot(prev[0] - above[0], prev[1] - above[1]) < 1e-3
            if (
                settled and horiz <= self.ic.land_approach_tol
            ) or t - r.approach_t0 > self.ic.land_approach_timeout_s:
                fx.event(t, "land_above", robot=r.name, error=float(horiz))
                self.land_robot(fx, r, t)
