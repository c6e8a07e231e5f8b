"""Helpers shared by the per-kind robot benchmarks: a recording RobotSink and summaries."""

from __future__ import annotations

import asyncio
import math
import statistics
import time
from collections.abc import Callable

from pointd.core.types import Battery, FlightState, LinkState, LinkStatus, Pose, Setpoint


class RecordingSink:
    """A RobotSink that keeps the latest pose and link state, and while `record` is set the
    pose delivery delay (arrival minus the pose's own time), arrival times, link latencies and
    link quality readings."""

    def __init__(self) -> None:
        self.last_pose: Pose | None = None
        self.link: LinkState | None = None
        self.delivery: list[float] = []
        self.pose_rx: list[float] = []
        self.latencies: list[float] = []
        self.quality: list[float] = []
        self.record = False

    def on_pose(self, pose: Pose) -> None:
        now = time.monotonic()
        self.last_pose = pose
        if self.record:
            self.delivery.append(now - pose.t)
            self.pose_rx.append(now)

    def on_flight_state(self, state: FlightState) -> None:
        pass

    def on_link(self, status: LinkStatus) -> None:
        self.link = status.state
        if self.record and status.latency_ms is not None:
            self.latencies.append(status.latency_ms)
        if self.record and status.quality is not None:
            self.quality.append(status.quality)

    def on_battery(self, battery: Battery) -> None:
        pass


def pct(values: list[float], q: float) -> float:
    """The q-quantile (nearest rank) of `values`; NaN when empty."""
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def ms_summary(values: list[float]) -> dict:
    """Median, p99 and max of durations in seconds, as milliseconds."""
    return {
        "median": round(1000 * statistics.median(values), 3),
        "p99": round(1000 * pct(values, 0.99), 3),
        "max": round(1000 * max(values), 3),
    }


def gaps(times: list[float]) -> list[float]:
    """Intervals between successive times."""
    return [b - a for a, b in zip(times, times[1:], strict=False)]


async def follow_circle(
    robot: object, seconds: float, *, x0: float = 0.0, each: Callable[[float], None] | None = None
) -> tuple[float, float]:
    """Stream a slow circle (radius 1 m around (x0, 0), z 1.0 +- 0.2 m) as 50 Hz setpoints for
    `seconds`, calling `each(now)` every tick; returns (CPU seconds, wall seconds)."""
    cpu0, t0 = time.process_time(), time.monotonic()
    next_t = t0
    while (t := time.monotonic() - t0) < seconds:
        now = time.monotonic()
        target = (x0 + math.cos(0.3 * t), math.sin(0.3 * t), 1.0 + 0.2 * math.sin(0.5 * t))
        robot.send_setpoint(Setpoint(now, target))
        if each is not None:
            each(now)
        next_t += 0.02
        await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    return time.process_time() - cpu0, time.monotonic() - t0


async def fly_session(
    robot: object, sink: RecordingSink, seconds: float, sent_key: str, **follow: object
) -> tuple[float, float, int, dict]:
    """Connect, take off, follow the circle while `sink` records, land and disconnect.

    Returns (CPU seconds, wall seconds, setpoints the driver sent meanwhile (its `stats`
    counter `sent_key`), the driver's final stats).
    """
    task = asyncio.create_task(robot.run(sink))
    try:
        while sink.link != LinkState.CONNECTED or sink.last_pose is None:
            await asyncio.sleep(0.05)
        await robot.takeoff(1.0)
        sink.record = True
        sent0 = robot.stats[sent_key]
        cpu, wall = await follow_circle(robot, seconds, **follow)
        sink.record = False
        sent = robot.stats[sent_key] - sent0
        await robot.land()
        return cpu, wall, sent, robot.stats
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
