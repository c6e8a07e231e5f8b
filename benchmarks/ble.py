"""100 Hz MetaWear quaternions through the real bleak code path: rate, losses, latency, CPU.

    python -m benchmarks.ble              # 60 s, emulated board in-process (LocalLink)
    python -m benchmarks.ble --quick      # 10 s
    python -m benchmarks.ble --mode tcp   # board in another process behind bumble's TCP
                                          # virtual controllers, as the daemon config does it

The emulated board embeds a sequence number in each quaternion (as yaw), so
losses are counted exactly from the delivered samples. CPU is this process's
(the driver + bleak + bumble central; in `local` mode also the emulated board).
Prints a summary and writes JSON (default results/ble.json).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import time
from pathlib import Path

from bumble.link import LocalLink

from drivers.ble.bumble_backend import client_backend, close_central
from drivers.ble.metawear import create_imu
from tests.peers.ble_link import (
    SEQ_MODULUS,
    RecordingSink,
    decode_seq,
    peer_over_tcp,
    running,
    wait_until,
)
from tests.peers.metawear_peer import MetaWearPeer


def _unwrap(seqs: list[int]) -> list[int]:
    out: list[int] = []
    base = 0
    for s in seqs:
        if out and s + base < out[-1]:
            base += SEQ_MODULUS * ((out[-1] - s - base) // SEQ_MODULUS + 1)
        out.append(s + base)
    return out


def _percentile(values: list[float], p: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return v[min(len(v) - 1, int(round(p / 100 * (len(v) - 1))))]


async def _measure(imu, seconds: float, peer: MetaWearPeer | None) -> dict:
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: sink.samples, timeout=30, what="first sample")
        start_n = len(sink.samples)
        cpu0, wall0 = time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        cpu1, wall1 = time.process_time(), time.monotonic()
        window = sink.samples[start_n:]
        stats = imu.stats
    seqs = _unwrap([decode_seq(s.q) for s in window])
    expected = (seqs[-1] - seqs[0] + 1) if seqs else 0
    lost = expected - len(set(seqs))
    gaps = [b.t - a.t for a, b in zip(window, window[1:], strict=False)]
    result = {
        "seconds": round(wall1 - wall0, 3),
        "delivered": len(window),
        "delivered_rate_hz": round(len(window) / (wall1 - wall0), 2),
        "expected_from_sequence": expected,
        "lost": lost,
        "loss_pct": round(100 * lost / expected, 4) if expected else None,
        "duplicates": len(seqs) - len(set(seqs)),
        "interarrival_ms_p50": round(1000 * (_percentile(gaps, 50) or 0), 3),
        "interarrival_ms_p99": round(1000 * (_percentile(gaps, 99) or 0), 3),
        "interarrival_ms_max": round(1000 * max(gaps, default=0), 3),
        "cpu_pct_of_one_core": round(100 * (cpu1 - cpu0) / (wall1 - wall0), 2),
        "dropped_malformed": stats["dropped_malformed"],
        "reconnects": stats["reconnects"],
        "connection_interval_ms": stats["connection_interval_ms"],
    }
    if peer is not None and peer.sent_at:
        first = window[0] if window else None
        base = decode_seq(first.q) if first else 0
        # peer sequence numbers start at 0 and are never wrapped in sent_at
        offset = next(
            (i for i in range(base, len(peer.sent_at), SEQ_MODULUS)
             if abs(peer.sent_at[i] - first.t) < 1.0),
            base,
        ) - base  # fmt: skip
        lat = [
            1000 * (s.t - peer.sent_at[q + offset])
            for s, q in zip(window, seqs, strict=True)
            if q + offset < len(peer.sent_at)
        ]
        result["latency_ms_p50"] = round(_percentile(lat, 50) or 0, 3)
        result["latency_ms_p99"] = round(_percentile(lat, 99) or 0, 3)
    return result


async def run_local(seconds: float) -> dict:
    """Board and central on one in-process LocalLink."""
    link = LocalLink()
    peer = await MetaWearPeer(link, model="MetaMotionS").start()
    imu = create_imu(
        {"kind": "metawear", "name": "bench", "address": peer.address},
        backend=client_backend(link),
    )
    result = await _measure(imu, seconds, peer)
    result["peer_errors"] = peer.errors
    await peer.stop()
    return result


async def run_tcp(seconds: float) -> dict:
    """Board in another process, via `python -m bumble.apps.controllers` on loopback TCP."""
    address = "F1:BE:00:00:00:01"
    async with peer_over_tcp("metawear", address, "MetaMotionS") as spec:
        table = {
            "kind": "metawear",
            "name": "bench",
            "address": address,
            "transport": f"bumble:{spec}",
        }
        try:
            return await _measure(create_imu(table), seconds, None)
        finally:
            await close_central(spec)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--quick", action="store_true", help="10 s instead of 60 s")
    parser.add_argument("--mode", choices=("local", "tcp", "both"), default="local")
    parser.add_argument("--out", type=Path, default=Path("results") / "ble.json")
    args = parser.parse_args(argv)
    seconds = 10.0 if args.quick else args.seconds
    report: dict = {
        "benchmark": "ble",
        "board": "emulated MetaMotionS, sensor fusion NDOF, quaternion at 100 Hz",
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }
    modes = ("local", "tcp") if args.mode == "both" else (args.mode,)
    for mode in modes:
        runner = run_local if mode == "local" else run_tcp
        result = asyncio.run(runner(seconds))
        report[mode] = result
        print(f"[{mode}] " + ", ".join(f"{k}={v}" for k, v in result.items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
