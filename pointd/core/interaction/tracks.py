"""What the engine tracks per user and per robot: phases, modes, frames, and the Effects collector
that a step returns.
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from pointd.core.actions import (
    Action,
)
from pointd.core.geometry import rot_z
from pointd.core.gestures import Countdown, StillnessDetector
from pointd.core.localization import MultiLocalizer
from pointd.core.pointing import PointingModel, Ray
from pointd.core.safety import SafetyFilter, SafetyLimits
from pointd.core.settings import RobotSpec, UserSpec
from pointd.core.surfaces import WorkspaceSwitcher
from pointd.core.types import Battery, FlightState, LinkState, LinkStatus, Pose, Sample

Frame = tuple[float, float, float, float]  # T_hr as (x, y, z, yaw): p_H = Rz(yaw) p_R + t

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
    battery_alert: str | None = None  # "low" or "critical" once announced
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
    battery_alert: str | None = None  # "low" once announced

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
