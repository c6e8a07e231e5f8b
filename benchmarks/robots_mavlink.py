"""MAVLink driver over UDP loopback: setpoint rate delivered at the vehicle, pose age, driver CPU.

The emulated vehicle (tests/peers/mavlink_vehicle.py) runs as a separate process,
so this process's CPU time is the driver's (plus a tiny setpoint generator). The
driver takes off, follows a moving target at 50 Hz for --seconds, and lands.

With ``--sik`` the link is a pair of emulated SiK radios, once per AIR_SPEED in
SiK's list from 250 down to 32 kbit/s, the driver planning for SiK's default 64:
per air speed the planned and delivered rates, the radio's queueing delay each
way (median, 95th percentile, worst) and the bytes it dropped, then the worst
air speed next to the median one.

    python -m benchmarks.robots_mavlink [--seconds 60 | --quick] [--autopilot px4] [--sik]
        [--out DIR]

Prints a summary and writes results/robots_mavlink.json (robots_mavlink_sik.json
with --sik) relative to the repo.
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


SIK_AIR_SPEEDS = (250, 192, 128, 96, 64, 32)  # SiK's AIR_SPEED choices down to 32 kbit/s


async def bench(seconds: float, autopilot: str, sik_kbps: int = 0) -> dict:
    radio = ["--sik", str(sik_kbps)] if sik_kbps else []
    peer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.peers.mavlink_vehicle",
            "--autopilot",
            autopilot,
            "--gcs-timeout",
            "5",
            *radio,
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
    extra: dict = {}
    if sik_kbps:
        plan = robot.link_plan
        extra = {
            "sik_air_kbps": sik_kbps,
            "planned_setpoint_hz": plan.setpoint_hz,
            "planned_pose_hz": plan.pose_hz,
            "radio": delivered["radio"],
        }
    return {
        **extra,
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


def sik_sweep(seconds: float, autopilot: str) -> dict:
    """One run per SiK air speed; the worst member (longest 95th-percentile delay either way)
    next to the median one."""
    runs = [asyncio.run(bench(seconds, autopilot, kbps)) for kbps in SIK_AIR_SPEEDS]

    def p95(run: dict) -> float:
        r = run["radio"]
        return max(r[f"{d}_delay_s"]["p95"] for d in ("up", "down") if r[f"{d}_delay_s"])

    ranked = sorted(runs, key=p95)
    for run in runs:
        r = run["radio"]
        print(
            f"AIR_SPEED {run['sik_air_kbps']:3d}: plan {run['planned_setpoint_hz']:.0f}/"
            f"{run['planned_pose_hz']:.0f} Hz, delivered {run['setpoint_rate_delivered_hz']:.1f}/"
            f"{run['pose_rate_hz']:.1f} Hz, delay p50/p95/max up "
            + "/".join(f"{1000 * r['up_delay_s'][k]:.0f}" for k in ("median", "p95", "max"))
            + " ms, down "
            + "/".join(f"{1000 * r['down_delay_s'][k]:.0f}" for k in ("median", "p95", "max"))
            + f" ms, dropped {r['dropped_bytes']}"
        )
    return {
        "runs": runs,
        "worst_air_kbps": ranked[-1]["sik_air_kbps"],
        "worst_delay_p95_s": round(p95(ranked[-1]), 3),
        "median_air_kbps": ranked[len(ranked) // 2]["sik_air_kbps"],
        "median_delay_p95_s": round(p95(ranked[len(ranked) // 2]), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="10 s run")
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--sik", action="store_true", help="over emulated SiK radios, per air speed")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()
    seconds = 10.0 if args.quick else args.seconds
    if args.sik:
        result = sik_sweep(seconds, args.autopilot)
        name = "robots_mavlink_sik.json"
        print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=2))
    else:
        result = asyncio.run(bench(seconds, args.autopilot))
        name = "robots_mavlink.json"
        print(json.dumps(result, indent=2))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / name).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
