"""External (mocap) poses through each driver to its peer: rate achieved and latency.

A 120 Hz mocap source (a common OptiTrack/Vicon rate) hands poses to the Crazyflie driver
(cap 100 Hz, CRTP EXT_POSE over cflib's UDP link) and to the MAVLink driver (cap 30 Hz,
VISION_POSITION_ESTIMATE over UDP) for --seconds each. Per driver: poses in / sent / dropped
by reason, the rate at the peer, and the latency from `send_external_pose` to the peer's
decode (median, 99th percentile, worst), and the longest gap between two arrivals. Peers run
in this process, so the clocks are one.

    python -m benchmarks.extpose [--seconds 10 | --quick] [--out DIR]

Prints a summary and writes results/extpose.json relative to the repo.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import struct
import time
from pathlib import Path

from benchmarks._robotbench import gaps, ms_summary
from drivers.crazyflie import create_robot as create_crazyflie
from drivers.mavlink import create_robot as create_mavlink
from pointd.core.types import FlightState, LinkState
from pointd.runtime.poses import ExternalPose
from tests.peers import RobotRecorder, wait_until
from tests.peers.crazyflie_peer import FakeCrazyflie
from tests.peers.mavlink_vehicle import MavlinkVehicle

REPO = Path(__file__).resolve().parents[1]
SOURCE_HZ = 120.0


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


async def _drive(robot: object, seconds: float) -> dict[float, float]:
    """Send SOURCE_HZ poses for `seconds`; the send time by (float32) x position."""
    sent: dict[float, float] = {}
    t0 = time.monotonic()
    k = 0
    while (now := time.monotonic()) - t0 < seconds:
        x = 0.001 * k
        robot.send_external_pose(ExternalPose(now, (x, 0.5, 1.0), 0.0, (1.0, 0.0, 0.0, 0.0)))
        sent[_f32(x)] = now
        k += 1
        await asyncio.sleep(max(0.0, t0 + k / SOURCE_HZ - time.monotonic()))
    return sent


def _summary(
    name: str, stats: dict, sent: dict[float, float], arrivals: list[tuple[float, float]]
) -> dict:
    lat = [t - sent[x] for t, x in arrivals if x in sent]
    times = [t for t, _ in arrivals]
    span = times[-1] - times[0] if len(times) > 1 else float("nan")
    return {
        "driver": name,
        "source_hz": SOURCE_HZ,
        "rate_at_peer_hz": round((len(times) - 1) / span, 2) if len(times) > 1 else 0.0,
        "latency_ms": ms_summary(lat) if lat else None,
        "max_gap_ms": round(1000 * max(gaps(times)), 3) if len(times) > 1 else None,
        "counts": {k: v for k, v in stats.items() if k.startswith("external_poses_")},
    }


async def _bench(name: str, peer: object, robot: object, ready, arrivals, seconds: float) -> dict:
    """Run `robot` against the started `peer` until `ready()`, drive it, then summarize."""
    task = asyncio.create_task(robot.run(RobotRecorder()))
    try:
        await wait_until(ready, 10.0, "connect")
        sent = await _drive(robot, seconds)
        await asyncio.sleep(0.5)
        return _summary(name, robot.stats, sent, arrivals())
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        peer.stop()


async def bench_crazyflie(seconds: float) -> dict:
    peer = FakeCrazyflie().start()
    robot = create_crazyflie({"name": "cf1", "kind": "crazyflie", "uri": peer.uri})
    return await _bench(
        "crazyflie",
        peer,
        robot,
        lambda: robot.flight_state is FlightState.LANDED,
        lambda: [(rx.t, rx.position[0]) for rx in peer.ext_poses],
        seconds,
    )


async def bench_mavlink(seconds: float) -> dict:
    vehicle = MavlinkVehicle("ardupilot").start()
    robot = create_mavlink({"name": "m1", "kind": "mavlink", "uri": vehicle.uri})
    return await _bench(
        "mavlink",
        vehicle,
        robot,
        lambda: robot.link_state is LinkState.CONNECTED,
        lambda: [(rx.t, _f32(rx.position_ned[1])) for rx in vehicle.vision],  # E = x
        seconds,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true", help="3 s per driver")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    seconds = 3.0 if args.quick else args.seconds

    async def both() -> list[dict]:
        return [await bench_crazyflie(seconds), await bench_mavlink(seconds)]

    rows = asyncio.run(both())
    for r in rows:
        lat = r["latency_ms"] or {}
        c = r["counts"]
        print(
            f"{r['driver']:9s} {r['rate_at_peer_hz']:6.1f} Hz at the peer from {SOURCE_HZ:.0f} Hz;"
            f" latency median {lat.get('median')} ms, p99 {lat.get('p99')} ms,"
            f" worst {lat.get('max')} ms; longest gap {r['max_gap_ms']} ms;"
            f" in {c['external_poses_in']} sent {c['external_poses_sent']}"
            f" rate-limited {c['external_poses_rate_limited']} stale {c['external_poses_stale']}"
            f" superseded {c['external_poses_superseded']}"
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "extpose.json").write_text(json.dumps({"seconds": seconds, "drivers": rows}, indent=2))


if __name__ == "__main__":
    main()
