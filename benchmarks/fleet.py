"""Fleet benchmark: N daemons x M robots through a Zenoh router on loopback, in one process.

Each daemon serves M simulated robots and has U simulated people; person k of daemon i flies
robot k of daemon i+1 (a robot of another daemon), so every setpoint crosses the router. It
measures
  - cross-daemon sample-to-setpoint latency: from the arrival of the IMU sample at the user's
    daemon (the setpoint's stamp, fast path) to the hand-over of the gated setpoint to the
    robot's driver at the robot's daemon (p50/p99/max, ms);
  - CPU: process CPU time over wall time during the streaming window (cores; everything is in
    this process: router, daemons, simulated IMUs and vehicles);
  - ownership conflicts: `--races` trials in which two daemons ask for the same robot at the
    same instant: exactly one lease each time, and how long a race takes;
  - time to hold after a partition (the router goes down) and after a user daemon is killed:
    from the fault to the robot daemon's hold, per robot (p50/max, ms).
Targets: p99 < 10 ms; 3 daemons x 10 robots within one core; every race one owner; hold < 0.5 s.

Usage: python -m benchmarks.fleet [--daemons 3] [--robots 10] [--users 3] [--seconds 10]
       [--races 1000] [--partitions 5] [--quick] [--out results/fleet.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from pointd.runtime.devices import DeviceError
from pointd.sim.fleet import FleetRig, remote_robot, sim_robot, sim_user

FRAME = (2.0, 0.0, 0.0, 0.0)  # every robot's {R} 2 m in front of its person


def _pct(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1000.0
    return {"n": len(xs), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


async def _until(pred, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise RuntimeError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.01)


class Fleet:
    def __init__(self, rig: FleetRig, n: int, m: int, u: int) -> None:
        self.rig, self.n, self.m, self.u = rig, n, m, u
        self.lat: list[float] = []
        self.queue: list[float] = []  # Zenoh thread hand-over -> handled on the robot daemon's loop
        self.wire: list[float] = []  # sample arrival at the user's daemon -> Zenoh callback at the robot's
        self.members: list = []

    def config(self, i: int) -> dict:
        nxt = f"d{(i + 1) % self.n}"
        users = [sim_user(f"u{i}_{k}", target=(2.0, 0.0, 1.0), tremor_deg=0.3) for k in range(self.u)]
        robots = [sim_robot(f"cf{k}") for k in range(self.m)]
        robots += [remote_robot(f"r{k}", f"{nxt}/cf{k}", FRAME) for k in range(self.u)]
        return self.rig.config(f"d{i}", users=users, robots=robots, fleet={"operators": []})

    def hook(self, member) -> None:
        def on_setpoint(robot: str, msg: dict, t: float) -> None:
            ts = msg.get("t")
            if self.recording and isinstance(ts, float):
                self.lat.append(t - ts)

        member.fleet.on_setpoint = on_setpoint
        post, handler = member.fleet.post, member.fleet.server._on_setpoint

        def timed_post(fn, *args) -> None:  # split the latency: Zenoh delivery vs the loop's queue
            if fn != handler or not self.recording:
                return post(fn, *args)
            t_post = time.monotonic()
            try:
                ts = json.loads(args[1]).get("t")
            except ValueError:
                ts = None

            def run(*a) -> None:
                self.queue.append(time.monotonic() - t_post)
                if isinstance(ts, float):
                    self.wire.append(t_post - ts)
                fn(*a)

            post(run, *args)

        member.fleet.post = timed_post

    recording = False
    engagements = 0

    async def start(self) -> None:
        for i in range(self.n):
            m = await self.rig.start(self.config(i))
            self.hook(m)
            self.members.append(m)

    def server_of(self, i: int):
        return self.rig.members[f"d{(i + 1) % self.n}"]

    async def engage_all(self) -> None:
        for i, m in enumerate(self.members):
            for k in range(self.u):
                r = f"r{k}"
                await _until(lambda m=m, r=r: m.sup.engine.core.robots[r].pose is not None, 15, f"d{i}/{r} telemetry")
                if m.sup.engine.core.robots[r].mode.value == "landed":
                    await m.sup.serve("takeoff", {"robot": r})
        for i, m in enumerate(self.members):
            srv = self.server_of(i)
            for k in range(self.u):
                r, user = f"r{k}", f"u{i}_{k}"
                if m.fleet.remotes[r].lease is not None and m.sup.engine.core.users[user].robot == r:
                    continue
                self.engagements += 1
                tr = m.sup.engine.core.robots[r]
                await _until(lambda tr=tr: tr.mode.value == "autonomous", 20,
                             f"d{i}/{r} airborne (mode {tr.mode}, flight {tr.flight}, link {tr.link}, "
                             f"pose age {m.sup.clock() - tr.pose.t:.2f} s, state {m.fleet.remotes[r].state})")  # fmt: skip
                await _until(lambda m=m, user=user: not m.sup.engine.core.is_stale(m.sup.engine.core.users[user], m.sup.clock()), 5, "IMU")
                await m.sup.serve("engage", {"user": user, "robot": r})
                await _until(lambda srv=srv, k=k: f"cf{k}" in srv.fleet.server.leases, 5, f"lease cf{k}")

    async def wiggle(self, stop: asyncio.Event) -> None:
        """Keep every person pointing around (a still arm would start the landing countdown)."""
        k = 0
        while not stop.is_set():
            k += 1
            for m in self.members:
                for j, imu in enumerate(m.sup.imus.values()):
                    a = 0.35 * math.sin(0.9 * k + j)
                    imu.person.point_at(np.array([2.0 + 0.3 * math.cos(0.7 * k), a, 1.0 + 0.2 * math.sin(0.5 * k)]))
            try:
                await asyncio.wait_for(stop.wait(), 0.25)
            except TimeoutError:
                pass

    def streaming(self) -> int:
        return sum(len(m.fleet.server.leases) for m in self.members)


async def races(rig: FleetRig, members: list, trials: int) -> dict:
    """Two daemons ask for the same free robot (cf{m-1} of d0, never engaged) at once."""
    a, b = members[1].fleet, members[-1].fleet if len(members) > 2 else members[0].fleet
    robot = f"cf{len(members[0].fleet.server.robots) - 1}"
    key = f"pointd/d0/fleet/robots/{robot}/ctl/acquire"
    one_owner, times = 0, []
    for _ in range(trials):
        t0 = time.monotonic()
        replies = await asyncio.gather(
            a.query(key, {"node": a.node, "user": "x"}),
            b.query(key, {"node": b.node, "user": "y"}),
            return_exceptions=True,
        )
        times.append(time.monotonic() - t0)
        granted = [r for r in replies if isinstance(r, dict)]
        refused = [r for r in replies if isinstance(r, DeviceError)]
        if len(granted) == 1 and len(refused) == 1 and members[0].fleet.server.leases[robot].holder == granted[0]["holder"]:
            one_owner += 1
        for g in granted:
            owner = a if g["holder"].startswith(a.node + "/") else b
            await owner.query(key.replace("acquire", "release"), {"lease": g["lease"]})
    return {"trials": trials, "exactly_one_owner": one_owner, "race": _pct(times)}


async def partitions(fleet: Fleet, count: int) -> dict:
    holds: list[float] = []
    before = fleet.engagements
    await fleet.engage_all()  # any lost since (a user's IMU stale on a loaded machine: the engine releases)
    out = {"reengaged_first": fleet.engagements - before}
    for _ in range(count):
        servers = [fleet.server_of(i) for i in range(fleet.n)]
        leased = [(srv, r) for srv in servers for r in list(srv.fleet.server.leases)]
        if len(leased) != fleet.n * fleet.u:
            events = {srv.node: srv.fleet.events[-4:] for srv in servers}
            raise RuntimeError(f"only {len(leased)} leases before the partition: {events}")
        t0 = time.monotonic()
        await fleet.rig.router_down()
        for srv, r in leased:
            await _until(lambda srv=srv, r=r, t0=t0: srv.fleet.server.last_hold.get(r, 0.0) > t0, 3, f"{srv.node}/{r} holds")
            holds.append(srv.fleet.server.last_hold[r] - t0)
        await asyncio.sleep(0.3)
        await fleet.rig.router_up()
        for i, m in enumerate(fleet.members):
            for k in range(fleet.u):
                await _until(lambda m=m, u=f"u{i}_{k}": m.sup.engine.core.users[u].robot is None, 10, "released")
        await fleet.engage_all()
    return {**_pct(holds), **out}


async def kill_hold(fleet: Fleet) -> dict:
    """Kill d0 (its people fly d1's robots): d1 holds them."""
    srv = fleet.server_of(0)
    t0 = time.monotonic()
    await fleet.rig.kill("d0")
    holds = []
    for k in range(fleet.u):
        await _until(lambda k=k: srv.fleet.server.last_hold.get(f"cf{k}", 0.0) > t0, 3, "hold after kill")
        holds.append(srv.fleet.server.last_hold[f"cf{k}"] - t0)
    return _pct(holds)


async def main(args: argparse.Namespace) -> dict:
    logging.basicConfig(level=logging.ERROR)
    out: dict = {"daemons": args.daemons, "robots_per_daemon": args.robots, "users_per_daemon": args.users, "host": platform.node(), "cpus": os.cpu_count()}
    async with FleetRig() as rig:
        fleet = Fleet(rig, args.daemons, args.robots, args.users)
        await fleet.start()
        await fleet.engage_all()
        stop = asyncio.Event()
        wig = asyncio.create_task(fleet.wiggle(stop))
        await asyncio.sleep(1.0)
        fleet.recording = True
        c0, w0 = time.process_time(), time.monotonic()
        await asyncio.sleep(args.seconds)
        cpu = (time.process_time() - c0) / (time.monotonic() - w0)
        fleet.recording = False
        out["sample_to_setpoint"] = _pct(fleet.lat)
        out["sample_to_zenoh_callback"] = _pct(fleet.wire)
        out["loop_queue"] = _pct(fleet.queue)
        out["setpoints_per_s"] = len(fleet.lat) / args.seconds
        out["cpu_cores"] = cpu
        out["streams"] = fleet.streaming()
        out["streams_engaged"] = args.daemons * args.users
        print(f"{args.daemons} daemons x {args.robots} robots, {fleet.streaming()}/{args.daemons * args.users} cross-daemon streams: "
              f"sample-to-setpoint p50 {out['sample_to_setpoint']['p50_ms']:.2f} ms, p99 {out['sample_to_setpoint']['p99_ms']:.2f} ms, "
              f"max {out['sample_to_setpoint']['max_ms']:.2f} ms ({len(fleet.lat)} setpoints); CPU {cpu:.2f} cores")  # fmt: skip
        w, q = out["sample_to_zenoh_callback"], out["loop_queue"]
        print(f"  of which sample -> Zenoh callback p50 {w['p50_ms']:.2f} / p99 {w['p99_ms']:.2f} ms, "
              f"waiting for the robot daemon's loop p50 {q['p50_ms']:.2f} / p99 {q['p99_ms']:.2f} ms")  # fmt: skip
        out["races"] = await races(rig, fleet.members, args.races)
        r = out["races"]
        print(f"engage races: {r['exactly_one_owner']}/{r['trials']} with exactly one owner; race p50 {r['race']['p50_ms']:.2f} ms, max {r['race']['max_ms']:.2f} ms")
        out["hold_after_partition"] = await partitions(fleet, args.partitions)
        h = out["hold_after_partition"]
        print(f"hold after partition: p50 {h['p50_ms']:.0f} ms, max {h['max_ms']:.0f} ms ({h['n']} robot-holds; "
              f"{h['reengaged_first']} engagements lost while streaming, re-engaged first)")  # fmt: skip
        out["hold_after_kill"] = await kill_hold(fleet)
        k = out["hold_after_kill"]
        print(f"hold after killing a user daemon: p50 {k['p50_ms']:.0f} ms, max {k['max_ms']:.0f} ms")
        stop.set()
        await wig
    out["targets"] = {
        "p99_below_10_ms": out["sample_to_setpoint"]["p99_ms"] < 10.0,
        "within_one_core": out["cpu_cores"] < 1.0,
        "one_owner_each_race": out["races"]["exactly_one_owner"] == out["races"]["trials"],
        "hold_below_500_ms": max(h["max_ms"], k["max_ms"]) < 500.0,
    }
    return out


def cli() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--daemons", type=int, default=3)
    p.add_argument("--robots", type=int, default=10)
    p.add_argument("--users", type=int, default=3)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--races", type=int, default=1000)
    p.add_argument("--partitions", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="3 s, 200 races, 2 partitions")
    p.add_argument("--out", default="results/fleet.json")
    args = p.parse_args()
    if args.robots <= args.users:
        p.error("--robots must exceed --users (the races use a robot nobody flies)")
    if args.quick:
        args.seconds, args.races, args.partitions = 3.0, 200, 2
    out = asyncio.run(main(args))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print("targets: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in out["targets"].items()))


if __name__ == "__main__":
    cli()
