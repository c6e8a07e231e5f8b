"""What the engine asks devices to do.

The interaction engine is pure: instead of calling drivers it returns these
frozen values from `Engine.tick()`, and the runtime (or the simulator) carries
them out. Robot actions name the robot; user actions name the user whose
wearable gets the feedback. Setpoints are already in the robot's frame {R}.
"""

from __future__ import annotations

from dataclasses import dataclass

from pointd.core.types import Haptic, Led, Setpoint


@dataclass(frozen=True, slots=True)
class Takeoff:
    """Take off and hover at `height` metres above the take-off spot."""

    robot: str
    height: float


@dataclass(frozen=True, slots=True)
class Land:
    """Land where the robot is now."""

    robot: str


@dataclass(frozen=True, slots=True)
class Hover:
    """Stop following and hold the current position."""

    robot: str


@dataclass(frozen=True, slots=True)
class SendSetpoint:
    """Stream a position target (in {R}) to a robot; latest wins."""

    robot: str
    setpoint: Setpoint


@dataclass(frozen=True, slots=True)
class Jump:
    """The feedback hop of ch. 6.4 (up ~0.15 s, down ~0.5 s)."""

    robot: str


@dataclass(frozen=True, slots=True)
class RobotLed:
    """Set the robot's status LED."""

    robot: str
    led: Led


@dataclass(frozen=True, slots=True)
class Vibrate:
    """Vibrate the user's wearable."""

    user: str
    haptic: Haptic


@dataclass(frozen=True, slots=True)
class UserLed:
    """Set the LED on the user's wearable."""

    user: str
    led: Led


@dataclass(frozen=True, slots=True)
class EmergencyStop:
    """Motors off where the vehicle supports it, else land now."""

    robot: str


@dataclass(frozen=True, slots=True)
class ResetEmergency:
    """Clear an emergency stop of a robot on the ground (the vehicle's own recovery, if any)."""

    robot: str


Action = (
    Takeoff | Land | Hover | SendSetpoint | Jump | RobotLed | Vibrate | UserLed | EmergencyStop
    | ResetEmergency
)  # fmt: skip

ROBOT_ACTIONS = (Takeoff, Land, Hover, SendSetpoint, Jump, RobotLed, EmergencyStop, ResetEmergency)
USER_ACTIONS = (Vibrate, UserLed)

__all__ = [
    "ROBOT_ACTIONS",
    "USER_ACTIONS",
    "Action",
    "EmergencyStop",
    "Hover",
    "Jump",
    "Land",
    "ResetEmergency",
    "RobotLed",
    "SendSetpoint",
    "Takeoff",
    "UserLed",
    "Vibrate",
]
