"""The engine's configuration types, below both the engine and the interaction flows.

Frozen dataclasses validated at construction (ValueError names the field); the runtime builds
them from TOML (pointd.runtime.config), the simulator and the tests build them directly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pointd.core.frames import LOCALIZATION_METHODS
from pointd.core.laser import TurretSpec
from pointd.core.markers import MarkerSpec
from pointd.core.surfaces import WORKSPACE_KINDS
from pointd.core.things import ThingsConfig, ThingSpec
from pointd.core.types import Vec3

if TYPE_CHECKING:
    from pointd.core.pointing import BodyModel


@dataclass(frozen=True)
class UserSpec:
    """A person: name, body model (for the eye-finger ray) and IMU mount."""

    name: str
    body: BodyModel
    mount: object = None
    model: str = "eye-finger"
    world_pose: tuple[float, float, float, float] | None = None  # T_wh (4.1), if fixed


@dataclass(frozen=True)
class BatteryLimits:
    """Battery fractions (0..1) at which a robot warns, may no longer take off, and lands.

    Ours, not the thesis's: a LiPo's charge fraction falls fast under load, so the take-off
    floor leaves a flight's worth above the landing level. `warn` also applies to wearables.
    """

    warn: float = 0.3
    min_takeoff: float = 0.25
    land: float = 0.1

    def __post_init__(self) -> None:
        for name in ("warn", "min_takeoff", "land"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: must be a fraction in 0..1, got {getattr(self, name)!r}")
        if not self.land <= self.min_takeoff <= self.warn:
            raise ValueError(
                f"min_takeoff: must lie between land ({self.land}) and warn ({self.warn}), "
                f"got {self.min_takeoff!r}"
            )


@dataclass(frozen=True)
class RobotSpec:
    """A robot; `frame` is a known T_hr (x, y, z, yaw_rad) or None (localize first).

    `localization` says how an unknown frame is found: "motion" (4.4, following its
    pattern), "heading" (4.3, one pointing gesture at a robot that faces away from the
    user) or "global" (4.1, its poses are in the world frame the user's pose is known in).
    """

    name: str
    kind: str = "sim"
    takeoff_height: float = 1.0
    frame: tuple[float, float, float, float] | None = None
    battery: BatteryLimits = field(default_factory=BatteryLimits)
    localization: str = "motion"

    def __post_init__(self) -> None:
        if self.localization not in LOCALIZATION_METHODS:
            raise ValueError(
                f"localization: must be one of {', '.join(LOCALIZATION_METHODS)}, "
                f"got {self.localization!r}"
            )


@dataclass(frozen=True)
class SafetyConfig:
    """Always-on filters, in the user frame {H}, and the fault policies.

    The geofence floor (0.3 m by default) keeps a following robot off the ground: a relaxed
    arm pointing at the floor never flies it into the floor; landing is its own command.

    `stale_timeout_s`: no IMU sample for this long (or the wearable's link down) and the
    engaged robot holds position; the user must re-engage. `max_imu_rate_deg_s`: a sample
    implying a faster rotation than this since the last good one is a quaternion jump: it is
    rejected as a glitch (dropped, counted, an `imu_jump` event); if the next sample agrees
    with it, the jump is real (a fusion reset): the robot holds as for a stale stream and the
    new orientation becomes the reference. The default is about twice a human arm's peak
    rate (~2000 deg/s), so only changes no arm can make count. `robot_stale_timeout_s`: an airborne robot with no pose
    for this long is treated as a lost link (None: only the driver's link state counts).
    `on_link_loss`: what a robot whose link came back does if it is still flying: "hover"
    (hold, selectable again), "land" (land where it is), "return" (fly back over where it
    took off, then land) or "failsafe" (send nothing; the vehicle's own failsafe rules).
    """

    geofence_min: Vec3 = (-5.0, -5.0, 0.3)
    geofence_max: Vec3 = (5.0, 5.0, 2.5)
    keep_out_radius: float = 1.0
    max_speed: float = 1.5
    stale_timeout_s: float = 0.1
    max_imu_rate_deg_s: float = 4000.0
    robot_stale_timeout_s: float | None = 1.0
    on_link_loss: str = "hover"

    def __post_init__(self) -> None:
        if self.on_link_loss not in LINK_LOSS_POLICIES:
            raise ValueError(
                f"on_link_loss: must be one of {', '.join(LINK_LOSS_POLICIES)}, "
                f"got {self.on_link_loss!r}"
            )
        if not self.max_imu_rate_deg_s > 0:
            raise ValueError(f"max_imu_rate_deg_s: must be positive, got {self.max_imu_rate_deg_s!r}")
        if self.robot_stale_timeout_s is not None and not self.robot_stale_timeout_s > 0:
            raise ValueError(
                f"robot_stale_timeout_s: must be positive, got {self.robot_stale_timeout_s!r}"
            )


#: What a robot does when its lost link returns while it flies (SafetyConfig.on_link_loss).
LINK_LOSS_POLICIES = ("hover", "land", "return", "failsafe")


@dataclass(frozen=True)
class InteractionConfig:
    """Timing and thresholds of the interaction flows (defaults from the thesis).

    From the thesis: engage_hold_s (3.4 step 3), land_hold_s and the countdown
    (6.4.1: ~0.5 s, then 3 ticks one second apart), unsafe_band_deg (3.3.2),
    loc_residual_deg (the author's 10 degrees), pattern shapes (4.4, 5.2).
    Ours: engage_cone_deg (how far the ray may miss a robot to select it; the
    thesis model's own bias is ~15 deg, eq. 3.13), the stillness thresholds.

    `follow_mode` is "workspace" (cylinder / h-plane, ch. 3) or "ground" (hover
    over the pointed floor spot, ch. 4.4.5 / 6.4). `land_max_height` (m, None =
    anywhere) lets the landing gesture start only while the pointed location is
    that low, so holding a robot still over a raised target never lands it; the
    countdown also waits until the robot is within `land_settle_m` of the
    pointed spot (horizontally), so the user lands where they see the robot, and
    never starts in the first `land_after_engage_s`. A following arm trails the
    robot: `loc_ray_delay_s` pairs each ray with the robot pose that long before
    it (a human pursuit lag; 0 disables). With `clutch` the robot follows only
    while `clutch_button` is held (release = hover in place); `trigger_button`
    takes off, starts the interaction and, while held, switches to the
    secondary workspace (dead man's handle); if both are the same button, the
    workspace changes only by command.
    """

    engage_hold_s: float = 3.0
    engage_cone_deg: float = 20.0
    still_threshold_deg: float = 4.0
    land_by_pointing: bool = True
    land_hold_s: float = 0.5
    land_after_engage_s: float = 2.0
    land_max_height: float | None = None
    land_settle_m: float = 0.3
    land_still_threshold_deg: float = 2.0
    countdown_ticks: int = 3
    countdown_period_s: float = 1.0
    countdown_cancel_deg: float = 4.0
    land_approach_tol: float = 0.1
    land_approach_timeout_s: float = 8.0
    clutch: bool = False
    clutch_button: int = 1
    trigger_button: int = 0
    unsafe_band_deg: float = 5.0
    primary_surface: str = "cylinder"
    secondary_surface: str = "hplane"
    follow_mode: str = "workspace"
    ground_follow_height: float | None = None
    loc_residual_deg: float = 10.0
    loc_ray_delay_s: float = 0.25
    loc_uncertainty_m: float = 0.3
    loc_separation: float = 1.5
    loc_window_s: float = 10.0
    # Not before 4 s: the session patterns tell robots apart from 2 s (benchmarks/localization),
    # but on the simulated identify scenario a frame taken at 3.5 s had head errors up to
    # 0.46 m (8 runs), one taken at 4.5 s up to 0.36 m.
    loc_min_duration_s: float = 4.0
    loc_max_duration_s: float = 25.0
    loc_check_period_s: float = 0.5
    loc_noise_model: bool = False
    pattern_radius: float = 0.6
    pattern_period_s: float = 7.0

    def __post_init__(self) -> None:
        if self.follow_mode not in ("workspace", "ground"):
            raise ValueError(
                f"follow_mode: must be 'workspace' or 'ground', got {self.follow_mode!r}"
            )
        for name in ("engage_hold_s", "land_hold_s", "countdown_period_s", "pattern_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)!r}")
        if self.countdown_ticks < 1:
            raise ValueError(f"countdown_ticks: must be >= 1, got {self.countdown_ticks!r}")
        for name in ("primary_surface", "secondary_surface"):
            if getattr(self, name) not in WORKSPACE_KINDS:
                raise ValueError(
                    f"{name}: must be one of {', '.join(WORKSPACE_KINDS)}, got {getattr(self, name)!r}"
                )
        for name in (
            "engage_cone_deg",
            "still_threshold_deg",
            "land_still_threshold_deg",
            "countdown_cancel_deg",
            "loc_residual_deg",
        ):
            if not 0 < getattr(self, name) < 90:
                raise ValueError(f"{name}: must be in (0, 90) degrees, got {getattr(self, name)!r}")
        for name in ("loc_ray_delay_s", "land_after_engage_s", "land_settle_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class EngineConfig:
    """Everything the engine needs: who, which robots, and the policies."""

    users: tuple[UserSpec, ...]
    robots: tuple[RobotSpec, ...]
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    tick_hz: float = 50.0
    on_stop: str = "hover"
    things: tuple[ThingSpec, ...] = ()  # pointing at things (pointd.core.things)
    things_config: ThingsConfig = field(default_factory=ThingsConfig)
    turrets: tuple[TurretSpec, ...] = ()  # laser-dot feedback (pointd.core.laser)
    markers: tuple[MarkerSpec, ...] = ()  # fiducial markers on robots (pointd.core.markers)
