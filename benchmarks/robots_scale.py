"""Real driver stacks at scale: CPU per device per driver kind for N = 1, 5, 10, 30.

For each kind and N, N peers speaking the real wire protocol run in one process of their own
(benchmarks/_peer_host.py: fake Crazyflies over cflib's UDP transport, ArduPilot vehicles over
MAVLink 2/UDP, Bebop 2s over ARSDK3/UDP, MetaWear boards behind bumble's TCP virtual
controllers), and N drivers run in a fresh process, as in the daemon: each connects, the robots
take off and get a 50 Hz setpoint stream (one loop for all, like the tick), the wearables
stream 100 Hz quaternions. Measured over --seconds: the driver process's CPU (cores and per
device), its threads and their CPU by name (cflib's are its own), and what arrived per device
(poses or samples per second, so a driver that keeps up is told from one that falls behind).

    python -m benchmarks.robots_scale [--seconds 20] [--kinds crazyflie,mavlink,bebop,metawear]
        [--n 1,5,10,30] [--out results/robots_scale.json]

`python -m benchmarks.robots --scale` runs it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KINDS = ("crazyflie", "mavlink", "bebop", "metawear")
NS = (1, 5, 10, 30)
CONNECT_S = 120.0
#: Threads the driver process runs of its own: the event loop and the Crazyflie worker.
OURS = {"MainThread", "cf-worker-cf", "python"}


class CountingSink:
    """Counts poses/samples (while `record`) and keeps the link state."""

    def __init__(self) -> None:
        self.record = False
        self.n = 0
        self.link = None
        self.pose = None

    def on_pose(self, pose: object) -> None:
        self.pose = pose
        self.n += self.record

    def on_sample(self, sample: object) -> None:
        self.pose = sample
        self.n += self.record

    def on_link(self, status: object) -> None:
        self.link = status.state

    def on_flight_state(self, state: object) -> None:
        pass

    def on_battery(self, battery: object) -> None:
        pass

    def on_button(self, event: object) -> None:
        pass


def _devices(kind: str, hello: dict) -> list:
    if kind == "crazyflie":
        from drivers.crazyflie import create_robot

        return [create_robot({"name": f"cf{i}", "kind": kind, "uri": u})
                for i, u in enumerate(hello["uris"])]  # fmt: skip
    if kind == "mavlink":
        from drivers.mavlink import create_robot

        return [create_robot({"name": f"mav{i}", "kind": kind, "uri": u})
                for i, u in enumerate(hello["uris"])]  # fmt: skip
    if kind == "bebop":
        from drivers.bebop import create_robot

        return [create_robot({"name": f"bebop{i}", "kind": kind, "uri": u})
                for i, u in enumerate(hello["uris"])]  # fmt: skip
    from drivers.ble.metawear import create_imu

    spec = f"bumble:{hello['transport']}"
    return [create_imu({"kind": "metawear", "name": f"mw{i}", "address": a, "transport": spec})
            for i, a in enumerate(hello["addresses"])]  # fmt: skip


async def _wait(cond: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        await asyncio.sleep(0.1)


async def one(kind: str, n: int, seconds: float) -> dict:
    """N drivers of `kind` against N peers; the driver process's cost."""
    from benchmarks._profile import thread_cpu
    from benchmarks._remote_sim import proc_cpu
    from pointd.core.types import LinkState, Setpoint

    host = subprocess.Popen(
        [sys.executable, "-m", "benchmarks._peer_host", kind, str(n)],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        hello = json.loads(host.stdout.readline())
        devices = _devices(kind, hello)
        sinks = [CountingSink() for _ in devices]
        tasks = [asyncio.create_task(d.run(s)) for d, s in zip(devices, sinks, strict=True)]
        t_connect = time.monotonic()
        await _wait(lambda: all(s.link == LinkState.CONNECTED and s.pose is not None
                                for s in sinks), CONNECT_S, f"{kind} x{n}: connect")  # fmt: skip
        connect_s = time.monotonic() - t_connect
        robots = kind != "metawear"
        if robots:
            await asyncio.gather(*(d.takeoff(1.0) for d in devices))
        await asyncio.sleep(1.0)
        for s in sinks:
            s.record = True
        threads0 = thread_cpu()
        peer0 = proc_cpu(host.pid)
        cpu0, wall0 = time.process_time(), time.monotonic()
        next_t = wall0
        while (now := time.monotonic()) - wall0 < seconds:
            if robots:  # one 50 Hz loop for the fleet, as the daemon's tick
                t = now - wall0
                for i, d in enumerate(devices):
                    x0 = 2.0 * (i % 6)
                    d.send_setpoint(Setpoint(now, (x0 + math.cos(0.3 * t), math.sin(0.3 * t), 1.0)))
            next_t += 0.02
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        cpu1, wall1 = time.process_time(), time.monotonic()
        n_threads = threading.active_count()
        peer_cpu = proc_cpu(host.pid) - peer0
        threads = {k: v - threads0.get(k, 0.0) for k, v in thread_cpu().items()}
        for s in sinks:
            s.record = False
        wall = wall1 - wall0
        rates = [s.n / wall for s in sinks]
        if robots:
            await asyncio.gather(*(d.land() for d in devices), return_exceptions=True)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        if kind == "metawear":
            from drivers.ble.bumble_backend import close_central

            await close_central(hello["transport"])
    finally:
        try:
            host.communicate("", timeout=30)
        except subprocess.TimeoutExpired:
            host.kill()
    cores = (cpu1 - cpu0) / wall
    return {
        "kind": kind,
        "n": n,
        "seconds": round(wall, 2),
        "connect_s": round(connect_s, 2),
        "driver_cores": round(cores, 4),
        "cores_per_device": round(cores / n, 4),
        "threads": n_threads,
        "thread_cpu_cores": {k: round(v / wall, 4) for k, v in
                             sorted(threads.items(), key=lambda kv: -kv[1]) if v > 0},  # fmt: skip
        "rx_hz_per_device": {"median": round(statistics.median(rates), 1),
                             "worst": round(min(rates), 1)},  # fmt: skip
        "peer_process_cores": round(peer_cpu / wall, 3),
        # the library's own threads (cflib's packet handler, UDP receiver, pinger): not ours
        "library_thread_cores": round(sum(v for k, v in threads.items() if k not in OURS) / wall, 4),
    }


def run_one(kind: str, n: int, seconds: float) -> dict:
    """`one` in a fresh process (no threads or sessions left over from the previous case)."""
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.robots_scale", "--one", kind, str(n), str(seconds)],
        cwd=REPO, capture_output=True, text=True, timeout=seconds + 600,
    )  # fmt: skip
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return {"kind": kind, "n": n, "error": tail}
    return json.loads(lines[-1])


def table(results: list[dict]) -> str:
    """The per-kind table: CPU per device (% of a core) and rates, by N."""
    rows = [f"{'kind':<10} {'N':>3} {'cores':>6} {'%core/dev':>9} {'library threads':>15} "
            f"{'threads':>7} {'rx Hz/dev med/worst':>20} {'connect s':>9}"]  # fmt: skip
    for r in results:
        if "error" in r:
            rows.append(f"{r['kind']:<10} {r['n']:>3} error: {r['error']}")
            continue
        rx = r["rx_hz_per_device"]
        rows.append(
            f"{r['kind']:<10} {r['n']:>3} {r['driver_cores']:>6.3f} "
            f"{100 * r['cores_per_device']:>9.2f} {r['library_thread_cores']:>15.3f} "
            f"{r['threads']:>7} "
            f"{rx['median']:>9.1f} / {rx['worst']:<8.1f} {r['connect_s']:>9.1f}"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--n", default=",".join(map(str, NS)))
    ap.add_argument("--out", type=Path, default=REPO / "results" / "robots_scale.json")
    ap.add_argument("--one", nargs=3, metavar=("KIND", "N", "SECONDS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        kind, n, seconds = args.one
        print(json.dumps(asyncio.run(one(kind, int(n), float(seconds)))))
        return
    results = []
    for kind in args.kinds.split(","):
        for n in map(int, args.n.split(",")):
            print(f"[{kind} x{n}] {args.seconds:.0f} s ...", flush=True)
            results.append(run_one(kind, n, args.seconds))
            print(table(results[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(results))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"seconds": args.seconds, "cases": results}, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
