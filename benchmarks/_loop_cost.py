"""The daemon's CPU per second of operation, in simulated time: independent of machine load.

On a shared machine a real-time run measures the queue for the CPU: a starved daemon skips
ticks and its devices send fewer samples, so its CPU per wall second says little. Here the
real Supervisor with the Zenoh bus, the MCAP recorder and the live view runs the same work as
the real-time case, in simulated time and as fast as it can: per 20 ms period each wearable's
sample and each robot's pose arrives as a datagram (decoded by `RemoteFleet`, as in the
real-time case), then the tick runs. The simulators' own CPU (person and robot models,
packing the datagrams) is measured and taken out, so what is left is the daemon's CPU for one
simulated second: the cores it needs in real time, less the event loop's wake-ups (one per
datagram and tick), which `wakeup_cost()` measures on its own and adds.
"""

from __future__ import annotations

import asyncio
import socket
import struct
import tempfile
import time
from pathlib import Path

from benchmarks._profile import Profiler
from benchmarks._remote_sim import _POSE, _SAMPLE, RemoteFleet
from pointd.core.engine import Engine
from pointd.core.types import Battery, FlightState, LinkState, LinkStatus
from pointd.record.live import LiveView
from pointd.record.recorder import Recorder
from pointd.runtime.bus import Bus
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.sdnotify import Notifier
from pointd.sim.devices import create_imu, create_robot


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


async def cost_case(
    raw: dict, sim_seconds: float, *, record: bool = True, live: bool = True,
    profile: bool = False,
) -> dict:
    """CPU seconds of the daemon per simulated second for the config `raw` (loop.make_config)."""
    config = parse_config(raw)
    clock = _Clock()
    imus = {u["name"]: create_imu(dict(u["imu"], name=u["name"]), clock=clock) for u in raw["users"]}
    robots = {r["name"]: create_robot(r, clock=clock) for r in raw["robots"]}
    engine = Engine(config.engine)
    observers: list = [Bus.from_config(config)]
    recorder = None
    if record:
        recorder = Recorder(Path(tempfile.mkdtemp(prefix="pointd-cost-")) / "cost.mcap",
                            engine_config=config.engine, wall=clock)
        observers.append(recorder)
    if live:
        observers.append(LiveView(telemetry=recorder, engine_config=config.engine, port=0))
    sup = Supervisor(config, imus=imus, robots=robots, clock=clock, observers=observers,
                     notifier=Notifier({}), engine=engine)
    for obs in observers:
        start = getattr(obs, "start", None)
        if start is not None:
            result = start(sup)
            if asyncio.iscoroutine(result):
                await result
    fleet = RemoteFleet(list(imus), list(robots))
    from pointd.runtime.daemon import _ImuSink, _RobotSink

    for i, name in enumerate(imus):
        fleet.imus[i].sink = _ImuSink(sup, name)
        fleet.imus[i].sink.on_link(LinkStatus(LinkState.CONNECTED, quality=1.0))
        fleet.imus[i].sink.on_battery(Battery(1.0))
    for j, name in enumerate(robots):
        sink = fleet.robots[j].sink = _RobotSink(sup, name)
        sink.on_link(LinkStatus(LinkState.CONNECTED, quality=1.0, latency_ms=0.0))
        sink.on_flight_state(FlightState.LANDED)
        sink.on_battery(Battery(1.0))
    period = sup.period
    users, names = list(imus.values()), list(robots.values())
    sim_cpu = 0.0
    flight = [FlightState.LANDED] * len(names)

    async def run(seconds: float) -> None:
        nonlocal sim_cpu
        for _ in range(round(seconds / period)):
            base = clock.t
            for i, dev in enumerate(users):  # staggered over the period, as in real time
                clock.t = base + i * period / len(users)
                c0 = time.thread_time()
                s = dev.person.step(clock.t, None)
                w, x, y, z = (float(v) for v in s.q)
                data = _SAMPLE.pack(b"S", i, s.t, w, x, y, z)
                sim_cpu += time.thread_time() - c0
                fleet.datagram_received(data, None)
            for j, dev in enumerate(names):
                clock.t = base + j * period / len(names)
                c0 = time.thread_time()
                p = dev.robot.step(max(clock.t, dev.robot.time or 0.0))
                x, y, z = (float(v) for v in p.position)
                data = _POSE.pack(b"P", j, p.t, x, y, z, float(p.yaw))
                sim_cpu += time.thread_time() - c0
                fleet.datagram_received(data, None)
                if dev.robot.flight_state != flight[j]:  # rare: on change, as the driver does
                    flight[j] = dev.robot.flight_state
                    fleet.robots[j].sink.on_flight_state(flight[j])
            clock.t = base + period
            sup.tick(clock.t)
            await asyncio.sleep(0)  # let dispatched take-offs run

    sup.running = True
    await run(0.5)
    for name in robots:
        sup.command("takeoff", {"robot": name})
    await run(3.0)
    engaged = 0
    refusals: list[str] = []
    for i, name in enumerate(imus):
        try:
            sup.command("engage", {"user": name, "robot": list(robots)[i]})
            engaged += 1
        except Exception as exc:  # noqa: BLE001 - counted: the result says how many engaged
            refusals.append(str(exc))
    await run(1.0)
    sim_cpu = 0.0
    cpu0, wall0 = time.process_time(), time.monotonic()
    await run(sim_seconds)
    cpu1, wall1 = time.process_time(), time.monotonic()
    daemon_cpu = (cpu1 - cpu0) - sim_cpu
    prof = None
    if profile:  # a pass of its own, as long as py-spy samples
        spy = Profiler(10)
        while spy.proc.poll() is None:
            await run(0.5)
        prof = spy.result()
        prof["raw_path"] = str(spy.out)
    sup.running = False
    for obs in observers:
        obs.close()
    wake = await asyncio.to_thread(wakeup_cost)
    wakeups = (len(users) + len(names) + 1) / period
    return {
        "users": len(users),
        "robots": len(names),
        "engaged": engaged,
        "refusals": sorted(set(refusals)),
        "sim_seconds": sim_seconds,
        "wall_seconds": round(wall1 - wall0, 2),
        "daemon_cpu_per_s": round(daemon_cpu / sim_seconds, 4),
        "simulators_cpu_per_s": round(sim_cpu / sim_seconds, 4),
        "wakeups_per_s": wakeups,
        "wakeup_cost_us": round(wake * 1e6, 2),
        "daemon_cores_estimate": round(daemon_cpu / sim_seconds + wake * wakeups, 4),
        "recorded_messages": 0 if recorder is None else recorder.messages,
        "profile": prof,
    }


def wakeup_cost(n: int = 20000) -> float:
    """CPU seconds the event loop spends to wake up for one datagram and call its protocol."""

    async def main() -> float:
        loop = asyncio.get_running_loop()
        got = asyncio.Event()
        count = 0

        class P(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: object) -> None:
                nonlocal count
                count += 1
                if count == n:
                    got.set()

        tr, _ = await loop.create_datagram_endpoint(P, local_addr=("127.0.0.1", 0))
        addr = tr.get_extra_info("sockname")
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        payload = struct.pack("<d", 0.0) * 5
        c0 = time.process_time()
        for _ in range(n):  # one at a time: each datagram wakes the loop on its own
            tx.sendto(payload, addr)
            await asyncio.sleep(0)
            await asyncio.sleep(0)
        await asyncio.wait_for(got.wait(), 30)
        c1 = time.process_time()
        tr.close()
        tx.close()
        # the sender's cost (a sendto per datagram) is the device's, measured apart
        c2 = time.process_time()
        for _ in range(n):
            tx2.sendto(payload, ("127.0.0.1", 9))
        c3 = time.process_time()
        return max(0.0, (c1 - c0) - (c3 - c2)) / n

    tx2 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        return asyncio.run(main())
    finally:
        tx2.close()
