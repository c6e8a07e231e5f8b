"""Crazyflie driver over loopback: setpoint rate delivered at the peer, pose age, driver CPU.

The fake Crazyflie (tests/peers/crazyflie_peer.py) runs as a separate process, so the CPU
measured here (process time of this process / wall time) is the driver's: cflib's threads,
the worker thread and the event loop. The driver takes off, then follows a circle sent at
50 Hz for --seconds (60; --quick: 10) and lands.

Then take-off/land cycles (--cycles, 5; --quick: 3) on two boards: one that arms itself
(Crazyflie 2.x) and one built with CONFIG_MOTORS_REQUIRE_ARMING (2.1 Brushless, Bolt), whose
take-off includes the arming request. Per board: take-off time, land time and, inside it, the
wait from touchdown until the supervisor's is-flying bit clears (its 2 s hysteresis), as
median and worst.

Pose age: the peer stamps each log packet with its 24-bit millisecond clock; the driver maps
it onto time.monotonic() (shared by both processes on Linux); the age is the time the pose
reached the sink minus the time the peer sent it.

    python benchmarks/robots_crazyflie.py [--seconds 60 | --quick] [--out results/robots_crazyflie.json]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drivers.crazyflie import create_robot  # noqa: E402
from pointd.core.types import FlightState, LinkState, Setpoint  # noqa: E402


class _Sink:
    def __init__(self) -> None:
        self.recording = False
        self.poses: list[tuple[float, float]] = []  # (received, pose.t)
        self.links: list = []
        self.touchdown: float | None = None
        self.watch_touchdown = False

    def on_pose(self, pose) -> None:
        if self.recording:
            self.poses.append((time.monotonic(), pose.t))
        if self.watch_touchdown and self.touchdown is None and pose.position[2] < 0.05:
            self.touchdown = time.monotonic()

    def on_link(self, status) -> None:
        self.links.append(status)

    def on_flight_state(self, state) -> None:
        pass

    def on_battery(self, battery) -> None:
        pass


def _start_peer(*args: str) -> tuple[subprocess.Popen, dict]:
    peer = subprocess.Popen(
        [sys.executable, "-m", "tests.peers.crazyflie_peer", "--until-stdin", *args],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    return peer, json.loads(peer.stdout.readline())


async def _stop(task: asyncio.Task, peer: subprocess.Popen) -> dict:
    """Cancel the driver, end the peer and return the statistics it printed."""
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    out, _ = peer.communicate("\n", timeout=10)
    return json.loads(out.strip().splitlines()[-1])


def _spread(values: list[float]) -> dict:
    return {
        "median": round(statistics.median(values), 3),
        "worst": round(max(values), 3),
        "n": len(values),
    }


async def cycles(require_arming: bool, n: int) -> dict:
    """n take-off / land cycles on one board; times in seconds."""
    peer, hello = _start_peer(*(["--require-arming"] if require_arming else []))
    robot = create_robot(
        {"name": "cf-cycles", "kind": "crazyflie", "uri": f"udp://127.0.0.1:{hello['port']}"}
    )
    sink = _Sink()
    task = asyncio.create_task(robot.run(sink))
    takeoff_s, land_s, confirm_s = [], [], []
    try:
        while robot.flight_state is not FlightState.LANDED:
            await asyncio.sleep(0.05)
        for _ in range(n):
            t0 = time.monotonic()
            await robot.takeoff(0.4)
            takeoff_s.append(time.monotonic() - t0)
            await asyncio.sleep(0.5)
            sink.touchdown, sink.watch_touchdown = None, True
            t0 = time.monotonic()
            await robot.land()
            t1 = time.monotonic()
            sink.watch_touchdown = False
            land_s.append(t1 - t0)
            confirm_s.append(t1 - (sink.touchdown or t1))
    finally:
        peer_stats = await _stop(task, peer)
    return {
        "board": "requires arming (2.1 Brushless, Bolt)" if require_arming else "auto-arm (2.x)",
        "takeoff_s": _spread(takeoff_s),
        "land_s": _spread(land_s),
        "touchdown_to_landed_s": _spread(confirm_s),
        "arm_requests_at_peer": peer_stats["arm_requests"].count(True),
        "disarm_requests_at_peer": peer_stats["arm_requests"].count(False),
    }


async def bench(seconds: float) -> dict:
    peer, hello = _start_peer()
    robot = create_robot(
        {"name": "cf-bench", "kind": "crazyflie", "uri": f"udp://127.0.0.1:{hello['port']}"}
    )
    sink = _Sink()
    task = asyncio.create_task(robot.run(sink))
    try:
        while robot.link_state is not LinkState.CONNECTED:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)
        await robot.takeoff(0.6)
        sink.recording = True
        cpu0, wall0 = time.process_time(), time.monotonic()
        sent = 0
        while (t := time.monotonic() - wall0) < seconds:
            w = 2 * math.pi * 0.1
            robot.send_setpoint(
                Setpoint(t=time.monotonic(), position=(math.cos(w * t) - 1, math.sin(w * t), 0.6))
            )
            sent += 1
            await asyncio.sleep(0.02)
        cpu = time.process_time() - cpu0
        wall = time.monotonic() - wall0
        sink.recording = False
        stats = robot.stats
        await robot.land()
    finally:
        peer_stats = await _stop(task, peer)
    offset, boot = stats["clock_offset_s"], hello["boot"]
    ages_ms = [(recv - (t - offset + boot)) * 1000.0 for recv, t in sink.poses]
    first, last = peer_stats["setpoint_times"]
    intervals = peer_stats["setpoint_intervals_ms"]
    return {
        "kind": "crazyflie",
        "transport": "cflib udp:// loopback, fake Crazyflie in a separate process",
        "seconds": round(wall, 2),
        "setpoints_requested_by_runtime": sent,
        "setpoints_streamed_by_driver": stats["setpoints_sent"],
        "setpoints_delivered_at_peer": peer_stats["setpoint_count"],
        "setpoint_rate_at_peer_hz": round((peer_stats["setpoint_count"] - 1) / (last - first), 2),
        "setpoint_gap_max_ms": round(max(intervals), 2) if intervals else math.nan,
        "driver_max_setpoint_gap_ms": round(stats["max_setpoint_gap_ms"], 2),
        "poses_received": len(sink.poses),
        "pose_rate_hz": round(len(sink.poses) / wall, 2),
        "pose_age_ms": {
            "median": round(statistics.median(ages_ms), 3),
            "p95": round(float(np.percentile(ages_ms, 95)), 3),
            "p99": round(float(np.percentile(ages_ms, 99)), 3),
            "max": round(max(ages_ms), 3),
        },
        "latency_ms_cflib_ping_p95": round(stats["latency_ms"], 3),
        "driver_cpu_pct_of_one_core": round(100.0 * cpu / wall, 2),
        "peer_cpu_s": round(peer_stats["cpu_s"], 2),
        "watchdog_events_at_peer": peer_stats["counts"]["watchdog_level"],
        "malformed_frames": stats["malformed_frames"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 s instead of 60, 3 cycles")
    ap.add_argument("--cycles", type=int, default=5, help="take-off/land cycles per board")
    ap.add_argument("--out", type=Path, default=Path("results") / "robots_crazyflie.json")
    args = ap.parse_args()
    result = asyncio.run(bench(10.0 if args.quick else args.seconds))
    n = 3 if args.quick else args.cycles
    result["takeoff_land_cycles"] = [asyncio.run(cycles(arming, n)) for arming in (False, True)]
    print(json.dumps(result, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
