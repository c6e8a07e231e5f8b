"""Helpers shared by the per-kind robot benchmarks: a recording RobotSink and summaries."""

from __future__ import annotations

import math
import statistics
import time

from pointd.types import Battery, FlightState, LinkState, LinkStatus, Pose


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
