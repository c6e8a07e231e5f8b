"""Bebop 2 driver over UDP loopback: PCMD rate delivered at the drone, pose age, driver CPU.

The fake Bebop 2 (tests/peers/bebop_peer.py) runs as a separate process, so this process's CPU
time is the driver's (plus a tiny setpoint generator). The driver connects (handshake, safety
settings), takes off, follows a moving target at 50 Hz for --seconds, and lands.

    python -m benchmarks.robots_bebop [--seconds 60 | --quick] [--out DIR]

Pose age: the Bebop's odometry events carry no timestamp, so a pose is stamped on arrival;
`pose_age_ms` is how old the latest pose is when the 50 Hz loop samples it (the staleness the
controller sees, bounded by the drone's ~5 Hz event rate), `pose_delivery_ms` the time from the
datagram's arrival to the sink. Prints a summary and writes results/robots_bebop.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
from pathlib import Path

from benchmarks._robotbench import RecordingSink, fly_session, gaps, ms_summary, pct
from drivers.bebop import create_robot
from tests.peers.bebop_peer import peer_process

REPO = Path(__file__).resolve().parents[1]


async def bench(seconds: float) -> dict:
    with peer_process(timeout=10) as (port, delivered):
        robot = create_robot({"name": "bench", "kind": "bebop", "uri": f"127.0.0.1:{port}"})
        sink = RecordingSink()
        ages: list[float] = []
        cpu, wall, sent, stats = await fly_session(
            robot,
            sink,
            seconds,
            "pcmd_sent",
            x0=-1.0,
            each=lambda now: ages.append(now - sink.last_pose.t),
        )
    pose_gaps = gaps(sink.pose_rx)
    return {
        "kind": "bebop",
        "seconds": round(wall, 2),
        "setpoint_rate_sent_hz": round(sent / wall, 2),
        "setpoint_rate_delivered_hz": round(delivered["rate_hz"], 2),
        "setpoints_delivered": delivered["pcmds_flag"],
        "pose_rate_hz": round(len(sink.pose_rx) / wall, 2),
        "pose_age_ms": ms_summary(ages),
        "pose_delivery_ms": ms_summary(sink.delivery),
        "pose_gap_ms_p99": round(1000 * pct(pose_gaps, 0.99), 3),
        "ping_rtt_ms_median": round(statistics.median(sink.latencies), 3)
        if sink.latencies
        else None,
        "link_quality_min": min(sink.quality) if sink.quality else None,
        "driver_cpu_pct": round(100 * cpu / wall, 2),
        "malformed": stats["malformed"],
        "retries": stats["retries"],
        "ack_timeouts": stats["ack_timeouts"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 s run")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    seconds = 10.0 if args.quick else args.seconds
    result = asyncio.run(bench(seconds))
    print(json.dumps(result, indent=2))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robots_bebop.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
