"""Per user x robot interaction state machines (thesis 3.4, 4.4, 5, 6).

Pure and deterministic: every method takes the time as an argument and
returns its effects (device actions and events) through an `Effects`
collector; nothing here reads a clock or does I/O. The `Engine` facade in
`pointd.core.engine` owns one `Interaction` and feeds it device inputs.

Flows
-----
* Take off / start: the first button press takes off every landed robot the
  user may use; the next press starts the interaction.
* Point to engage (robot frame known, ch. 5.1): pointing at a robot and holding
  still `engage_hold_s` engages it: vibration, jump, primary workspace.
* Localization from motion (frame unknown, ch. 4.4 / 5.2): every available
  robot flies its own pattern around its current pose; the user follows one;
  the robot whose online localizer fits with the smallest residual is
  identified, gets T_hr and is engaged; the others return and hover.
* Following: the robot tracks the pointed location on the active workspace
  surface (cylinder; the trigger held = horizontal plane, refused near eye
  height), or in "ground" mode hovers over the pointed floor spot (ch. 6).
  With `clutch` it follows only while the clutch button is held.
* Landing by pointing (ch. 6.4): hold still `land_hold_s`, a countdown of
  `countdown_ticks` vibrations one second apart, movement cancels; the robot
  moves above the ground spot under the pointed location, then lands.
* Stale IMU data: the robot holds position and the user must re-engage.
Faults (see SafetyConfig)
-------------------------
* IMU: a sample older than the last one (a late burst) is dropped. One
  implying an implausibly fast rotation (a quaternion jump) is rejected as a
  glitch; if the next sample agrees with it, the orientation really changed
  (fusion reset): a fault, the robot holds as for stale data and the new
  orientation is the reference. When it comes back after a hold the user feels a
  `reconnected` buzz and the wearable's LED is sent again.
* Robot link down (driver state, or no pose for `robot_stale_timeout_s`): the
  robot is LOST, detached, and nothing is streamed to it. When it returns and
  still flies, `on_link_loss` decides (hover, land, return home, or leave it to
  its own failsafe).
* A robot that reports FLYING while the engine thinks it is landed (first
  contact after a daemon restart) is adopted in hover, never sent a takeoff.
"""

from __future__ import annotations

import enum
import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pointd.core import feedback
from pointd.core.actions import (
    Action,
    EmergencyStop,
    Hover,
    Jump,
    Land,
    RobotLed,
    SendSetpoint,
    Takeoff,
    UserLed,
    Vibrate,
)
from pointd.core.geometry import angle_between, rot_z
from pointd.core.gestures import Countdown, StillnessDetector
from pointd.core.localization import MultiLocalizer, PointingNoise
from pointd.core.pointing import PointingModel, Ray
from pointd.core.safety import SafetyFilter, SafetyLimits, limit_step, project_safe, with_margin
from pointd.core.settings import EngineConfig, InteractionConfig, RobotSpec, UserSpec
from pointd.core.surfaces import SwitchResult, WorkspaceSwitcher
from pointd.core.types import Battery, FlightState, LinkState, LinkStatus, Pose, Sample, Setpoint

log = logging.getLogger(__name__)

Frame = tuple[float, float, float, float]  # T_hr as (x, y, z, yaw): p_H = Rz(yaw) p_R + t

#: Pattern shapes flown for localization: the k-th robot of a localization session flies
#: PATTERNS[k % 4], with a period of `pattern_period_s` times its rate (different rates make
#: the shapes distinct in time as well as in space, which is what the residual test sees).
PATTERNS = ("circle", "triangle", "eight", "arc")
PATTERN_RATES = {"circle": 1.0, "triangle": 0.7, "eight": 1.3, "arc": 0.85}

#: The vertical signature every pattern carries on top of its shape: a sine of amplitude
#: VERTICAL_AMPLITUDE x radius and period VERTICAL_RATE x pattern_period_s, with the robots of
#: one session spread evenly in phase (two robots: opposite). Why: a horizontal shape seen from
#: about its own height is edge-on, and then any other shape explains the same rays (on the
#: thesis's sessions 2 s identification stops near 80%); vertical motion is seen the same from
#: every bearing, and a yaw turn of the robot frame cannot flip or shift it, so opposite
#: signatures cannot be confused. Measured by benchmarks/localization.py (patterns section).
VERTICAL_AMPLITUDE = 0.25
VERTICAL_RATE = 0.35


class UserPhase(enum.StrEnum):
    """Where a user is in the interaction."""

    IDLE = "idle"
    READY = "ready"
    SELECTING = "selecting"
    LOCALIZING = "localizing"
    FOLLOWING = "following"
    PAUSED = "paused"
    COUNTDOWN = "countdown"
    LANDING = "landing"


class RobotMode(enum.StrEnum):
    """What the engine is doing with a robot (also its LED state)."""

    LANDED = "landed"
    TAKING_OFF = "taking_off"
    AUTONOMOUS = "autonomous"
    RETURNING = "returning"
    LOCALIZING = "localizing"
    FOLLOWING = "following"
    PAUSED = "paused"
    COUNTDOWN = "countdown"
    APPROACH = "approach"
    LANDING = "landing"
    HOLD = "hold"
    EMERGENCY = "emergency"
    LOST = "lost"


AIRBORNE = {
    RobotMode.AUTONOMOUS,
    RobotMode.RETURNING,
    RobotMode.LOCALIZING,
    RobotMode.FOLLOWING,
    RobotMode.PAUSED,
    RobotMode.COUNTDOWN,
    RobotMode.APPROACH,
    RobotMode.HOLD,
}

#: A robot still LANDED this long (s) after its takeoff was asked for did not take off.
TAKEOFF_TIMEOUT_S = 10.0

#: Robots hovering on their own that a user may select, localize or engage.
SELECTABLE = {RobotMode.AUTONOMOUS, RobotMode.HOLD}


# --------------------------------------------------------------------------- frames


def to_h(frame: Frame, p_r: np.ndarray) -> np.ndarray:
    """Robot-frame point -> user frame: p_H = Rz(yaw) p_R + t."""
    x, y, z, yaw = frame
    return rot_z(yaw) @ np.asarray(p_r, dtype=float) + np.array([x, y, z])


def to_r(frame: Frame, p_h: np.ndarray) -> np.ndarray:
    """User-frame point -> robot frame: p_R = Rz(-yaw) (p_H - t)."""
    x, y, z, yaw = frame
    return rot_z(-yaw) @ (np.asarray(p_h, dtype=float) - np.array([x, y, z]))


# --------------------------------------------------------------------------- patterns


def _polygon(vertices: np.ndarray, s: float) -> np.ndarray:
    n = len(vertices)
    u = (s % 1.0) * n
    i = int(u) % n
    f = u - int(u)
    return vertices[i] * (1.0 - f) + vertices[(i + 1) % n] * f


def pattern_offset(
    shape: str, tau: float, radius: float, period: float, phase: float = 0.0
) -> np.ndarray:
    """Offset (m) of a localization pattern `tau` seconds after it started; zero at tau = 0.

    Shapes are distinct so the localizer can tell robots apart by residual (ch. 5.2): a circle,
    a triangle and a figure eight in the horizontal plane, and an arc, a small circle in the
    vertical plane; each loops every `period` x PATTERN_RATES[shape] seconds. On top comes the
    vertical signature (see VERTICAL_AMPLITUDE) at `phase` radians, which repeats every
    VERTICAL_RATE x `period` seconds; its amplitude ramps up over the first half wave, so the
    pattern starts where the robot hovers and never leaves that height by more than the
    amplitude, whatever the phase.
    """
    if shape not in PATTERN_RATES:
        raise ValueError(f"unknown pattern shape {shape!r} (known: {', '.join(PATTERNS)})")
    if not (period > 0.0 and math.isfinite(period)):
        raise ValueError(f"pattern period must be a positive number of seconds, got {period!r}")
    a = 2.0 * math.pi * tau / (period * PATTERN_RATES[shape])
    if shape == "arc":
        p = np.array([0.0, math.sin(a), 1.0 - math.cos(a)]) * 0.6 * radius
    elif shape == "circle":
        p = np.array([math.cos(a) - 1.0, math.sin(a), 0.0]) * radius
    elif shape == "eight":
        p = np.array([math.sin(a), math.sin(a) * math.cos(a), 0.0]) * radius
    else:
        angles = [2.0 * math.pi * k / 3 for k in range(3)]
        verts = np.array([[math.cos(b) - 1.0, math.sin(b), 0.0] for b in angles]) * radius
        p = _polygon(verts, a / (2.0 * math.pi))
    wave = period * VERTICAL_RATE
    ramp = min(1.0, max(tau, 0.0) / (0.5 * wave))  # from 0, and never beyond +-amplitude
    p[2] += VERTICAL_AMPLITUDE * radius * ramp * math.sin(2.0 * math.pi * tau / wave + phase)
    return p


def session_patterns(n: int) -> list[tuple[str, float]]:
    """(shape, vertical phase) for the n robots of one localization session, in order."""
    return [(PATTERNS[k % len(PATTERNS)], 2.0 * math.pi * k / n) for k in range(n)]


# --------------------------------------------------------------------------- records


@dataclass
class Effects:
    """Collects the actions and events a step produces."""

    actions: list[Action] = field(default_factory=list)
    events: list[tuple[float, str, dict]] = field(default_factory=list)

    def act(self, action: Action) -> None:
        """Queue a device action."""
        self.actions.append(action)

    def event(self, t: float, kind: str, **data: object) -> None:
        """Record an event (and nothing else)."""
        self.events.append((t, kind, dict(data)))


@dataclass
class RobotTrack:
    """Everything the engine knows about one robot."""

    spec: RobotSpec
    limits: SafetyLimits
    pose: Pose | None = None
    flight: FlightState = FlightState.UNKNOWN
    link: LinkStatus | None = None
    battery: Battery | None = None
    mode: RobotMode = RobotMode.LANDED
    owner: str | None = None
    frames: dict[str, Frame] = field(default_factory=dict)
    pattern: str | None = None
    pattern_phase: float = 0.0  # rad, of the vertical signature
    pattern_start: np.ndarray | None = None
    pattern_t0: float = 0.0
    landing_spot_h: np.ndarray | None = None
    approach_t0: float = 0.0
    mode_t0: float = 0.0
    last_user: str | None = None
    led: object = None
    home_r: np.ndarray | None = None  # where it took off, in {R} (the "return" policy)
    return_sp: np.ndarray | None = None
    return_deadline: float = 0.0
    link_back_t: float | None = None
    first_flight: FlightState | None = None  # the first flight state the robot reported
    contact_checked: bool = False
    filter: SafetyFilter = field(init=False)

    def __post_init__(self) -> None:
        self.filter = SafetyFilter(self.limits)

    @property
    def name(self) -> str:
        """The robot's configured name."""
        return self.spec.name

    def position_r(self) -> np.ndarray | None:
        """Latest position in its own frame, or None before the first pose."""
        return None if self.pose is None else np.asarray(self.pose.position, dtype=float)

    def position_h(self, user: str) -> np.ndarray | None:
        """Latest position in `user`'s frame, or None if unknown."""
        frame = self.frames.get(user)
        p = self.position_r()
        if frame is None or p is None:
            return None
        return to_h(frame, p)

    def link_ok(self) -> bool:
        """False when the link is known to be down."""
        return self.link is None or self.link.state in (LinkState.CONNECTED, LinkState.CONNECTING)


@dataclass
class UserTrack:
    """Everything the engine knows about one user."""

    spec: UserSpec
    model: PointingModel
    sample: Sample | None = None
    ray: Ray | None = None
    link: LinkStatus | None = None
    battery: Battery | None = None
    phase: UserPhase = UserPhase.IDLE
    robot: str | None = None
    buttons: set[int] = field(default_factory=set)
    switcher: WorkspaceSwitcher | None = None
    target_h: np.ndarray | None = None
    still: StillnessDetector | None = None
    land_still: StillnessDetector | None = None
    countdown: Countdown | None = None
    localizer: MultiLocalizer | None = None
    loc_t0: float = 0.0
    loc_checked: float = 0.0
    loc_report: dict[str, dict] = field(default_factory=dict)
    loc_poses: dict[str, deque] = field(default_factory=dict)
    follow_height: float = 1.0
    engaged_t: float = 0.0
    stale: bool = True
    led: object = None
    pending_presses: list[tuple[float, int]] = field(default_factory=list)
    pending_releases: list[tuple[float, int]] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=lambda: {"jump": 0, "late": 0})
    new_jumps: int = 0
    jump_candidate: Sample | None = None
    jump_fault: bool = False
    ever_fresh: bool = False
    held: bool = False  # a robot was taken from this user by a stale stream
    fast_sample: Sample | None = None  # the sample `step_user` last sent a setpoint from

    @property
    def name(self) -> str:
        """The user's configured name."""
        return self.spec.name

    def detach(self) -> None:
        """Forget the engaged robot and everything tied to it."""
        self.robot = None
        self.switcher = None
        self.countdown = None
        self.target_h = None
        self.fast_sample = None


# --------------------------------------------------------------------------- the machine


class Interaction:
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

    # ------------------------------------------------------------------ inputs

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

    # ------------------------------------------------------------------ helpers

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

    def hover(
        self, fx: Effects, r: RobotTrack, t: float, mode: RobotMode = RobotMode.AUTONOMOUS
    ) -> None:
        """Stop whatever the robot does and hold position."""
        if r.mode in AIRBORNE or r.mode == RobotMode.TAKING_OFF:
            fx.act(Hover(r.name))
        r.filter.reset()
        self.set_mode(fx, r, mode, t)

    # ------------------------------------------------------------------ flows

    def takeoff(self, fx: Effects, r: RobotTrack, t: float) -> None:
        """Ask a landed robot to take off."""
        p = r.position_r()
        r.home_r = None if p is None else p.copy()
        fx.act(Takeoff(r.name, r.spec.takeoff_height))
        self.set_mode(fx, r, RobotMode.TAKING_OFF, t)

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
        """Send every pattern robot except `keep` back to its start pose and hover."""
        names = [] if u.localizer is None else u.localizer.names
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

    # ------------------------------------------------------------------ buttons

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
                for r in landed:
                    self.takeoff(fx, r, t)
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

    # ------------------------------------------------------------------ step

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

    def _robot_bookkeeping(self, fx: Effects, r: RobotTrack, t: float) -> None:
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

    def is_stale(self, u: UserTrack, t: float) -> bool:
        """No sample within the stale timeout, or the wearable's link is down."""
        if u.sample is None or (t - u.sample.t) > self.config.safety.stale_timeout_s:
            return True
        return u.link is not None and u.link.state in (LinkState.DISCONNECTED, LinkState.STALE)

    def _user_step(self, fx: Effects, u: UserTrack, t: float) -> None:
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
        delay = self.ic.loc_ray_delay_s
        for name, buf in u.loc_poses.items():
            while buf and buf[0][0] + delay <= t + 1e-9:
                tp, pos = buf.popleft()
                if name in u.localizer.names:
                    u.localizer.add_pose(name, tp + delay, pos)
        elapsed = t - u.loc_t0
        if elapsed >= self.ic.loc_max_duration_s:
            self.end_localization(fx, u, t)
            self.buzz(fx, u, "refused", t, reason="localization did not converge")
            self.set_phase(fx, u, UserPhase.READY, t)
            return
        if elapsed < self.ic.loc_min_duration_s or t - u.loc_checked < self.ic.loc_check_period_s:
            return
        u.loc_checked = t
        ident = u.localizer.estimate(t)
        u.loc_report = {
            name: {
                "residual_deg": math.degrees(est.residual),
                "estimate": [float(v) for v in est.params],
                "uncertainty": float(est.uncertainty) if math.isfinite(est.uncertainty) else None,
                "good_enough": u.localizer.localizer(name).is_good_enough(est),
            }
            for name, est in ident.ranking
        }
        if ident.chosen is None:
            return
        best = dict(ident.ranking)[ident.chosen]
        r = self.robots[ident.chosen]
        frame = tuple(float(v) for v in best.params)
        r.frames[u.name] = frame
        others = {n: math.degrees(e.residual) for n, e in ident.ranking if n != ident.chosen}
        self.end_localization(fx, u, t, keep=ident.chosen)
        fx.event(
            t,
            "identified",
            user=u.name,
            robot=r.name,
            frame=list(frame),
            residual_deg=math.degrees(best.residual),
            others=others,
            duration_s=elapsed,
            noise_refined=math.isfinite(best.score),
        )
        self.set_mode(fx, r, RobotMode.AUTONOMOUS, t)
        self.engage(fx, u, r, t, how="localized")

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

    # ------------------------------------------------------------------ robot motion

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
