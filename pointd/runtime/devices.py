"""The two device seams: an IMU source worn by a person, and a robot.

Real drivers (in `drivers/`), the simulator (`pointd.sim`) and the replayer all
implement these Protocols, so the runtime cannot tell them apart. A device owns
its connection: `run()` connects, streams into the sink, reconnects with
backoff, and returns only when cancelled. Output methods never block the event
loop for long; a refused command raises `DeviceError` with a reason.
"""

from __future__ import annotations

import asyncio
from typing import Protocol, runtime_checkable

from pointd.core.types import (
    Battery,
    ButtonEvent,
    FlightState,
    Haptic,
    Led,
    LinkStatus,
    Pose,
    Sample,
    Setpoint,
)


class DeviceError(Exception):
    """A device refused or failed a command; the message says why."""


def honour_cancellation() -> None:
    """Raise CancelledError if the running task has been asked to stop.

    Python 3.11's asyncio.wait_for can swallow a cancellation that arrives just as its
    awaitable completes (fixed in 3.12); the task still counts the request. Reconnect loops
    call this once per round so that `run()` really returns when cancelled instead of
    reconnecting forever."""
    task = asyncio.current_task()
    if task is not None and task.cancelling():
        raise asyncio.CancelledError


class DeviceTimeout(DeviceError):
    """A device did not answer in time."""


class ImuSink(Protocol):
    """Where an IMU source delivers what it reads (called on the event loop)."""

    def on_sample(self, sample: Sample) -> None: ...
    def on_button(self, event: ButtonEvent) -> None: ...
    def on_link(self, status: LinkStatus) -> None: ...
    def on_battery(self, battery: Battery) -> None: ...


class RobotSink(Protocol):
    """Where a robot delivers telemetry (called on the event loop)."""

    def on_pose(self, pose: Pose) -> None: ...
    def on_flight_state(self, state: FlightState) -> None: ...
    def on_link(self, status: LinkStatus) -> None: ...
    def on_battery(self, battery: Battery) -> None: ...


@runtime_checkable
class ImuSource(Protocol):
    """A wearable IMU: orientation samples, buttons, LED and haptic outputs."""

    name: str

    async def run(self, sink: ImuSink) -> None:
        """Connect, stream and reconnect until cancelled."""
        ...

    async def set_led(self, led: Led) -> None: ...

    async def vibrate(self, haptic: Haptic) -> None: ...


@runtime_checkable
class Robot(Protocol):
    """A vehicle commanded in its own frame {R}."""

    name: str

    async def run(self, sink: RobotSink) -> None:
        """Connect, stream telemetry and reconnect until cancelled."""
        ...

    async def takeoff(self, height: float) -> None: ...

    async def land(self) -> None: ...

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Hand over the latest position target; never blocks (latest wins)."""
        ...

    async def hover(self) -> None:
        """Stop following and hold the current position."""
        ...

    async def jump(self) -> None:
        """The feedback "jump" of ch. 6.4: a short hop up and back."""
        ...

    async def set_led(self, led: Led) -> None: ...

    async def emergency_stop(self) -> None:
        """Motors off where the vehicle supports it, else land now."""
        ...

    # Optional: `async def reset_emergency(self) -> None`, the vehicle's own recovery from an
    # emergency stop, called on the ground only; a driver without it has nothing to clear.

@runtime_checkable
class ExternalPoseSink(Protocol):
    """A robot whose autopilot fuses an external pose (motion capture) into its own estimate,
    so that its setpoints are in that pose's frame (pointd.runtime.poses)."""

    def send_external_pose(self, pose: Pose) -> None:
        """Hand over one external pose; never blocks (latest wins)."""
        ...
