"""Protocol peers for tests: emulated devices that speak each real wire protocol.

Drivers never import these; tests and benchmarks do.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from pointd.core.types import Battery, FlightState, LinkState, LinkStatus, Pose

#: The shortest deadline wait_until gives a condition (s).
MIN_WAIT_S = 10.0


async def wait_until(
    predicate: Callable[[], object], timeout: float = 5.0, what: str = "condition"
) -> None:
    """Poll `predicate()` every 10 ms; AssertionError naming `what` on timeout.

    The deadline is at least MIN_WAIT_S whatever `timeout` says: it is how long to wait before
    calling something broken on a busy machine, never a timing assertion (a test that checks a
    latency measures it and asserts on the number).
    """
    timeout = max(timeout, MIN_WAIT_S)
    deadline = asyncio.get_running_loop().time() + timeout
    while not predicate():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        await asyncio.sleep(0.01)


class RobotRecorder:
    """A RobotSink that keeps everything a driver delivers, in order, and each pose's arrival
    time (time.monotonic) for rate and age checks."""

    def __init__(self) -> None:
        self.poses: list[Pose] = []
        self.pose_rx: list[float] = []
        self.states: list[FlightState] = []
        self.links: list[LinkStatus] = []
        self.batteries: list[Battery] = []

    def on_pose(self, pose: Pose) -> None:
        self.poses.append(pose)
        self.pose_rx.append(time.monotonic())

    def on_flight_state(self, state: FlightState) -> None:
        self.states.append(state)

    def on_link(self, status: LinkStatus) -> None:
        self.links.append(status)

    def on_battery(self, battery: Battery) -> None:
        self.batteries.append(battery)

    def link_states(self) -> list[LinkState]:
        """The link states delivered, in order."""
        return [s.state for s in self.links]

    def nonfinite_poses(self) -> int:
        """Poses whose position, yaw or time is NaN or infinite."""
        return sum(not all(math.isfinite(v) for v in (*p.position, p.yaw, p.t)) for p in self.poses)


def pointing_person(sim_toml: str, target: str = "[2.0, 0.5, 0.0]") -> str:
    """config/sim.toml's text with its demo person pointing at `target` (in {H}) instead of
    following robot sim1: the tests of pointing at things, spots and robots need a still aim."""
    assert 'follow = "sim1"' in sim_toml, "config/sim.toml's demo person no longer follows sim1"
    return sim_toml.replace('follow = "sim1"', f"target = {target}")
