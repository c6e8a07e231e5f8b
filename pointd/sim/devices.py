"""Async adapters that make the pure sim models behave as devices (kind = "sim").

`SimImu` satisfies `pointd.runtime.devices.ImuSource` and `SimRobotDevice` satisfies
`pointd.runtime.devices.Robot`. Both run in real time on asyncio.sleep, reading time from
a `clock` callable (default `time.monotonic`), so the runtime cannot tell them
from hardware. A refused robot command raises `DeviceError` with the reason.

Config tables (the `[[users]].imu` / `[[robots]]` TOML tables, kind = "sim"):

IMU (`create_imu`): ``name``; ``rate_hz`` (50); ``seed`` (0); ``lag_s`` (0.3);
``tremor_deg`` (0.5); ``drift_deg_per_min`` (0); ``shoulder_offset`` (0.18, the
simulated person's true lateral shoulder offset); ``arm`` ("right"); ``mount``
(as in `pointd.core.pointing.mount_rotation`); ``target`` ([x, y, z] in {H}: point
there from the start, else the arm rests); ``battery`` (1.0).

Robot (`create_robot`): ``name``; ``rate_hz`` (50); ``seed`` (0); ``position``
([x, y, z] start in {R}, default origin); ``max_speed`` (1.0); ``max_accel`` (2.0);
``odometry_sigma`` (0.0); ``frame`` ({x, y, z, yaw_deg}: where {R} sits in {H},
used only by the simulated person to see the robot).

Unknown keys raise ValueError (so a typo is refused at config time).

Keyword arguments of the factories: ``person=`` / ``robot=`` to pass a prepared
model, ``clock=``, and for the IMU ``robot_position=`` (a callable returning the
robot's true position in {H} or None, for the person's visual feedback).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from pointd.core.pointing import BodyModel
from pointd.core.types import (
    Battery,
    FlightState,
    Haptic,
    Led,
    LinkState,
    LinkStatus,
    Pose,
    Setpoint,
)
from pointd.runtime.devices import DeviceError, ImuSink, RobotSink
from pointd.sim.person import SimPerson
from pointd.sim.robot import SimRobot

log = logging.getLogger(__name__)

Clock = Callable[[], float]
BATTERY_PERIOD_S = 1.0


def _rate(value: object) -> float:
    rate = float(value)  # type: ignore[arg-type]
    if not (math.isfinite(rate) and 0 < rate <= 1000):
        raise ValueError(f"rate_hz: must be in (0, 1000], got {value!r}")
    return rate


async def _ticker(rate_hz: float, clock: Clock, step: Callable[[float], None]) -> None:
    """Call `step(now)` at `rate_hz` on a drift-free schedule until cancelled."""
    period = 1.0 / rate_hz
    next_t = clock()
    while True:
        step(clock())
        next_t += period
        delay = next_t - clock()
        if delay < -period:  # fell behind (e.g. a paused loop): skip, don't burst
            next_t = clock()
            delay = 0.0
        await asyncio.sleep(max(delay, 0.0))


class SimImu:
    """A simulated wearable: samples and buttons from a `SimPerson`; records LED and haptics."""

    def __init__(
        self,
        name: str,
        person: SimPerson,
        rate_hz: float = 50.0,
        *,
        clock: Clock = time.monotonic,
        robot_position: Callable[[], Any] | None = None,
        battery: float = 1.0,
    ) -> None:
        self.name = name
        self.person = person
        self.rate_hz = _rate(rate_hz)
        self.clock = clock
        self.robot_position = robot_position
        self.battery = Battery(float(battery))
        self.led: Led | None = None
        self.haptics: list[tuple[float, Haptic]] = []
        self.samples_sent = 0

    async def run(self, sink: ImuSink) -> None:
        """Stream samples and button events into `sink` until cancelled."""
        sink.on_link(LinkStatus(LinkState.CONNECTED, quality=1.0, detail="simulated"))
        sink.on_battery(self.battery)
        last_battery = self.clock()

        def step(now: float) -> None:
            nonlocal last_battery
            seen = self.robot_position() if self.robot_position is not None else None
            sink.on_sample(self.person.step(now, seen))
            self.samples_sent += 1
            for event in self.person.button_events(now):
                sink.on_button(event)
            if now - last_battery >= BATTERY_PERIOD_S:
                sink.on_battery(self.battery)
                last_battery = now

        try:
            await _ticker(self.rate_hz, self.clock, step)
        finally:
            sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail="stopped"))

    async def set_led(self, led: Led) -> None:
        """Remember the LED request (a real bracelet would light up)."""
        self.led = led

    async def vibrate(self, haptic: Haptic) -> None:
        """Record the vibration request with its time."""
        self.haptics.append((self.clock(), haptic))


class SimRobotDevice:
    """A simulated vehicle: a `SimRobot` stepped in real time, telemetry into the sink."""

    def __init__(
        self,
        name: str,
        robot: SimRobot,
        rate_hz: float = 50.0,
        *,
        clock: Clock = time.monotonic,
    ) -> None:
        self.name = name
        self.robot = robot
        self.rate_hz = _rate(rate_hz)
        self.clock = clock
        self.external_poses = 0  # poses handed over by an external source (motion capture)

    def send_external_pose(self, pose: Pose) -> None:
        """Accept a motion-capture pose, as an autopilot's estimator would (extpos).

        The simulated vehicle flies on its true state, which is what an estimator fused with
        good motion capture converges to; the pose is counted, not used."""
        self.external_poses += 1

    def _now(self) -> float:
        """Bring the model up to the present before a command acts on it."""
        now = self.clock()
        last = self.robot.time
        if last is None or now >= last:
            self.robot.step(now)
        return now

    async def run(self, sink: RobotSink) -> None:
        """Step the model, streaming pose, flight state and battery until cancelled."""
        sink.on_link(LinkStatus(LinkState.CONNECTED, quality=1.0, latency_ms=0.0, detail="sim"))
        state: FlightState | None = None
        last_battery = -math.inf

        def step(now: float) -> None:
            nonlocal state, last_battery
            last = self.robot.time
            if last is not None and now < last:
                now = last
            sink.on_pose(self.robot.step(now))
            if self.robot.flight_state != state:
                state = self.robot.flight_state
                sink.on_flight_state(state)
            if now - last_battery >= BATTERY_PERIOD_S:
                sink.on_battery(self.robot.battery)
                last_battery = now

        try:
            await _ticker(self.rate_hz, self.clock, step)
        finally:
            sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail="stopped"))

    def _require(self, ok: bool, what: str) -> None:
        if not ok:
            raise DeviceError(f"{self.name}: {what} refused in state {self.robot.flight_state}")

    async def takeoff(self, height: float) -> None:
        """Take off to `height` metres; DeviceError unless landed."""
        self._require(self.robot.takeoff(self._now(), height), "takeoff")

    async def land(self) -> None:
        """Land below the current position; DeviceError unless airborne."""
        self._require(self.robot.land(self._now()), "land")

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Hand over the latest target (never blocks; ignored unless flying)."""
        if not self.robot.setpoint(self._now(), setpoint):
            log.debug("%s: setpoint ignored in state %s", self.name, self.robot.flight_state)

    async def hover(self) -> None:
        """Hold the current position; DeviceError unless flying."""
        self._require(self.robot.hover(self._now()), "hover")

    async def jump(self) -> None:
        """The feedback hop; DeviceError unless flying."""
        self._require(self.robot.jump(self._now()), "jump")

    async def set_led(self, led: Led) -> None:
        """Show an LED state on the robot."""
        self.robot.set_led(led)

    async def emergency_stop(self) -> None:
        """Motors off."""
        self.robot.emergency_stop(self._now())

    async def reset_emergency(self) -> None:
        """Clear an emergency stop; refused (DeviceError) unless it lies on the ground."""
        if not self.robot.reset_emergency(self._now()):
            raise DeviceError(f"{self.name}: not reset: not in an emergency stop on the ground")


def _vec3(value: object, key: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{key}: must be [x, y, z] finite numbers, got {value!r}")
    return arr


def _frame(value: object) -> tuple[float, float, float, float]:
    if not isinstance(value, dict):
        raise ValueError(f"frame: must be a table {{x, y, z, yaw_deg}}, got {value!r}")
    unknown = set(value) - {"x", "y", "z", "yaw_deg"}
    if unknown:
        raise ValueError(f"frame: unknown keys {sorted(unknown)}")
    x, y, z = (float(value.get(k, 0.0)) for k in ("x", "y", "z"))
    return (x, y, z, math.radians(float(value.get("yaw_deg", 0.0))))


#: Keys a sim IMU table may hold: ours plus those the runtime reads for every IMU.
IMU_KEYS = {
    "name", "kind", "arm", "mount", "transport", "address", "device_name",
    "rate_hz", "seed", "lag_s", "tremor_deg", "drift_deg_per_min", "shoulder_offset",
    "target", "battery",
}  # fmt: skip
#: Keys a sim robot table may hold: ours plus those the runtime reads for every robot.
ROBOT_KEYS = {
    "name", "kind", "uri", "takeoff_height", "frame",
    "rate_hz", "seed", "position", "max_speed", "max_accel", "odometry_sigma",
}  # fmt: skip


def _check_keys(cfg: dict, allowed: set[str]) -> None:
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise ValueError(f"unknown key(s) for a sim device: {', '.join(unknown)}")


def create_imu(cfg: dict, **kw: Any) -> SimImu:
    """Build a `SimImu` from its config table (keys in the module docstring)."""
    _check_keys(cfg, IMU_KEYS)
    name = str(cfg.get("name", "sim-imu"))
    person = kw.pop("person", None)
    if person is None:
        body = BodyModel(
            shoulder_offset=float(cfg.get("shoulder_offset", 0.18)),
            handedness=str(cfg.get("arm", "right")),
        )
        person = SimPerson(
            body,
            mount=cfg.get("mount"),
            lag_s=float(cfg.get("lag_s", 0.3)),
            tremor_deg=float(cfg.get("tremor_deg", 0.5)),
            drift_deg_per_min=float(cfg.get("drift_deg_per_min", 0.0)),
            seed=int(cfg.get("seed", 0)),
        )
        if "target" in cfg:
            person.point_at(_vec3(cfg["target"], "target"))
    return SimImu(
        name,
        person,
        rate_hz=cfg.get("rate_hz", 50.0),
        battery=float(cfg.get("battery", 1.0)),
        **kw,
    )


def create_robot(cfg: dict, **kw: Any) -> SimRobotDevice:
    """Build a `SimRobotDevice` from its config table (keys in the module docstring)."""
    _check_keys(cfg, ROBOT_KEYS)
    name = str(cfg.get("name", "sim-robot"))
    robot = kw.pop("robot", None)
    if robot is None:
        robot = SimRobot(
            _vec3(cfg.get("position", (0.0, 0.0, 0.0)), "position"),
            max_speed=float(cfg.get("max_speed", 1.0)),
            max_accel=float(cfg.get("max_accel", 2.0)),
            odometry_sigma=float(cfg.get("odometry_sigma", 0.0)),
            frame=_frame(cfg["frame"]) if "frame" in cfg else (0.0, 0.0, 0.0, 0.0),
            seed=int(cfg.get("seed", 0)),
        )
    return SimRobotDevice(name, robot, rate_hz=cfg.get("rate_hz", 50.0), **kw)
