"""Plain value types shared by the core, the drivers and the runtime.

Everything here is immutable and free of I/O. Times are `time.monotonic()`
seconds (drivers map device clocks onto it once, at the edge). Quaternions are
(w, x, y, z); positions are metres; angles are radians.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class Sample:
    """One orientation reading of a wearable IMU.

    `q` rotates sensor axes into the IMU's world frame (z up, arbitrary yaw).
    `accel` (g) and `gyro` (rad/s) are optional extras some devices give.
    """

    t: float
    q: Quat
    accel: Vec3 | None = None
    gyro: Vec3 | None = None


@dataclass(frozen=True, slots=True)
class ButtonEvent:
    """A press (pressed=True) or release of a button on a wearable."""

    t: float
    pressed: bool
    button: int = 0


@dataclass(frozen=True, slots=True)
class Pose:
    """A robot pose in its own odometry frame {R}, z up, yaw about z."""

    t: float
    position: Vec3
    yaw: float = 0.0


class LinkState(enum.StrEnum):
    """Health of a device link; a failure is a state, never a crash."""

    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    STALE = "stale"


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """Link state with optional quality in [0, 1], latency and a human detail."""

    state: LinkState
    quality: float | None = None
    latency_ms: float | None = None
    detail: str = ""


class FlightState(enum.StrEnum):
    """What a robot reports about itself."""

    UNKNOWN = "unknown"
    LANDED = "landed"
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    LANDING = "landing"
    EMERGENCY = "emergency"


@dataclass(frozen=True, slots=True)
class Battery:
    """Battery level as a fraction in [0, 1] and, where known, volts."""

    fraction: float | None
    volts: float | None = None


class LedMode(enum.StrEnum):
    """LED behaviour for wearables and robots (ch. 6.1)."""

    OFF = "off"
    SOLID = "solid"
    BLINK = "blink"
    PULSE = "pulse"


@dataclass(frozen=True, slots=True)
class Led:
    """An LED request: RGB colour 0..255 and a mode."""

    rgb: tuple[int, int, int]
    mode: LedMode = LedMode.SOLID


@dataclass(frozen=True, slots=True)
class Haptic:
    """A vibration request: strength in percent and duration in milliseconds."""

    strength_pct: float = 100.0
    duration_ms: float = 200.0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A position target for a robot, in the robot's frame {R}."""

    t: float
    position: Vec3
    yaw: float | None = None
    velocity: Vec3 | None = None
    extra: dict = field(default_factory=dict, compare=False)
