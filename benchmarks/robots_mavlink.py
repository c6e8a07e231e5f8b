"""MAVLink driver over UDP loopback: setpoint rate delivered at the vehicle, pose age, driver CPU.

The emulated vehicle (tests/peers/mavlink_vehicle.py) runs as a separate process,
so this process's CPU time is the driver's (plus a tiny setpoint generator). The
driver takes off, follows a moving target at 50 Hz for --seconds, and lands.

    python -m benchmarks.robots_mavlink [--seconds 60 | --quick] [--autopilot px4] [--out DIR]

Prints a summary and writes results/robots_mavlink.json (relative to the repo).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
from pathlib import Path

from benchmarks._robotbench import RecordingSink, fly_session, gaps, ms_summary, pct
from drivers.mavlink import create_robot

REPO = Path(__file__).resolve().parents[1]


async def bench(seconds: float, autopilot: str) -> dict:
    peer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.peers.mavlink_vehicle",
            "--autopilot",
            autopilot,
            "--gcs-timeout",
            "5",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        port = json.loads(peer.stdout.readline())["port"]
        robot = create_robot(
            {"name": "bench", "kind": "mavlink", "uri": f"udpout:127.0.0.1:{port}"}
        )
        sink = RecordingSink()
        cpu, wall, sent, stats = await fly_session(robot, sink, seconds, "setpoints_sent")
    finally:
        peer.terminate()
        out, _ = peer.communicate(timeout=10)
    delivered = json.loads(out.strip().splitlines()[-1])
    pose_gaps = gaps(sink.pose_rx)
    return {
        "kind": "mavlink",
        "autopilot": autopilot,
        "seconds": round(wall, 2),
        "setpoint_rate_sent_hz": round(sent / wall, 2),
        "setpoint_rate_delivered_hz": round(delivered["rate_hz"], 2),
        "setpoints_delivered": delivered["setpoints"],
        "pose_rate_hz": round(len(sink.delivery) / wall, 2),
        "pose_age_ms": ms_summary(sink.delivery),
        "pose_gap_ms_p99": round(1000 * pct(pose_gaps, 0.99), 3),
        "timesync_one_way_ms_median": round(statistics.median(sink.latencies), 3)
        if sink.latencies
        else None,
        "driver_cpu_pct": round(100 * cpu / wall, 2),
        "malformed_frames": stats["malformed_frames"],
        "seq_lost": stats["seq_lost"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 s run")
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    seconds = 10.0 if args.quick else args.seconds
    result = asyncio.run(bench(seconds, args.autopilot))
    print(json.dumps(result, indent=2))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robots_mavlink.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
