"""Fleet benchmark: N daemons x M robots through a Zenoh router on loopback.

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

By default everything runs in one process, so all daemons share one event loop and one GIL: a
daemon's setpoint waits behind the other daemons' ticks, which is most of the tail. With
`--processes` each daemon (with its robots and simulated people) runs in an OS process of its
own and the router in another, as on a field team's laptops; it measures the streaming part
(latency with its split, CPU of all processes together from /proc, per daemon with the worst
next to the median; the target is checked on that CPU less what the simulated people's and
robots' models took, timed around each of their steps, since real devices do not run on the
laptop; each daemon runs at its systemd unit's Nice= when allowed), then the time to hold after a real SIGKILL of a user daemon's process and
then of the router's; races and repeated partitions stay with the in-process mode. Sender and
receiver stamps are both CLOCK_MONOTONIC, which is one clock for every process of a machine.

Usage: python -m benchmarks.fleet [--daemons 3] [--robots 10] [--users 3] [--seconds 10]
       [--races 1000] [--partitions 5] [--quick] [--processes] [--out results/fleet.json]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from benchmarks._priority import as_the_unit
from pointd.core.interaction import SELECTABLE
from pointd.runtime.devices import DeviceError
from pointd.sim.fleet import FleetRig, free_port, remote_robot, router_config, sim_robot, sim_user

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
            await self.start_one(i)

    async def start_one(self, i: int):
        m = await self.rig.start(self.config(i))
        self.hook(m)
        self.members.append(m)
        return m

    def server_of(self, i: int):
        return self.rig.members[f"d{(i + 1) % self.n}"]

    async def engage_all(self) -> None:
        for i, m in enumerate(self.members):
            await self.take_off(i, m)
        for i, m in enumerate(self.members):
            srv = self.server_of(i)
            await self.engage(i, m, lambda k, srv=srv: f"cf{k}" in srv.fleet.server.leases)

    async def take_off(self, i: int, m) -> None:
        """Take daemon i's remote robots off (the robots of daemon i+1 its people fly)."""
        for k in range(self.u):
            r = f"r{k}"
            await _until(lambda m=m, r=r: m.sup.engine.core.robots[r].pose is not None, 15, f"d{i}/{r} telemetry")
            if m.sup.engine.core.robots[r].mode.value == "landed":
                await m.sup.serve("takeoff", {"robot": r})

    async def engage(self, i: int, m, leased) -> None:
        """Engage each person of daemon i on its remote robot; `leased(k)`: the lease of cf{k} is granted."""
        for k in range(self.u):
            r, user = f"r{k}", f"u{i}_{k}"
            if m.fleet.remotes[r].lease is not None and m.sup.engine.core.users[user].robot == r:
                continue
            self.engagements += 1
            tr = m.sup.engine.core.robots[r]
            await _until(lambda tr=tr: tr.mode in SELECTABLE, 20,  # hovering on its own, or held after a lost engagement
                         f"d{i}/{r} airborne (mode {tr.mode}, flight {tr.flight}, link {tr.link}, "
                         f"pose age {m.sup.clock() - tr.pose.t:.2f} s, state {m.fleet.remotes[r].state})")  # fmt: skip
            await _until(lambda m=m, user=user: not m.sup.engine.core.is_stale(m.sup.engine.core.users[user], m.sup.clock()), 5, "IMU")
            await m.sup.serve("engage", {"user": user, "robot": r})
            await _until(lambda k=k: leased(k), 5, f"lease cf{k}")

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


# -- one process per daemon ------------------------------------------------------------------


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) of a process so far, from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _line() -> str:
    return (await asyncio.to_thread(sys.stdin.readline)).strip()


def _say(**msg: object) -> None:
    print(json.dumps(msg), flush=True)


async def router_main(endpoint: str) -> None:
    """`--role router`: the fleet's Zenoh router alone, until stdin closes."""
    router = await asyncio.to_thread(zenoh.open, router_config(endpoint))
    _say(ready="router")
    await asyncio.to_thread(sys.stdin.read)
    await asyncio.to_thread(router.close)


async def daemon_main(args: argparse.Namespace) -> None:
    """`--role daemon --index i`: daemon d<i> with its robots and people; the parent steps it
    through engage / record / stop over stdin and reads one JSON line after each."""
    logging.basicConfig(level=logging.ERROR)
    rig = FleetRig()
    rig.endpoint = args.endpoint  # the router process's
    fleet = Fleet(rig, args.daemons, args.robots, args.users)
    i = args.index
    m = await fleet.start_one(i)
    sims = SimClock.wrap(m.sup)
    _say(ready=m.node)
    stop = asyncio.Event()
    wig = None
    try:
        while (cmd := await _line()) not in ("", "quit"):
            if cmd == "engage":
                await fleet.take_off(i, m)
                await fleet.engage(i, m, lambda k: m.fleet.remotes[f"r{k}"].lease is not None)
                if wig is None:
                    wig = asyncio.create_task(fleet.wiggle(stop))
                _say(engaged=m.node, engagements=fleet.engagements)
            elif cmd == "record":
                fleet.lat, fleet.wire, fleet.queue = [], [], []
                fleet.recording = True
                c0, w0, s0 = time.process_time(), time.monotonic(), sims.seconds
            elif cmd == "stop":
                fleet.recording = False
                wall = time.monotonic() - w0
                cpu = (time.process_time() - c0) / wall
                _say(node=m.node, lat=fleet.lat, wire=fleet.wire, queue=fleet.queue, cpu_cores=cpu,
                     sim_cpu_cores=(sims.seconds - s0) / wall, nice=os.nice(0),
                     streams=len(m.fleet.server.leases), rejected=m.fleet.server.rejected)  # fmt: skip
            elif cmd.startswith("arm "):  # a fault of this node (* any) comes: its streams now
                who = cmd.split()[1]
                armed = [r for r, lease in m.fleet.server.leases.items() if who in ("*", lease.node)]
                _say(armed=armed)
            elif cmd.startswith("holds "):  # the fault happened at this monotonic time
                t0 = float(cmd.split()[1])
                srv = m.fleet.server
                with contextlib.suppress(RuntimeError):
                    await _until(lambda srv=srv, t0=t0, armed=armed: all(srv.last_hold.get(r, 0.0) > t0 for r in armed), 3, "holds")
                _say(holds={r: srv.last_hold[r] - t0 for r in armed if srv.last_hold.get(r, 0.0) > t0},
                     missing=[r for r in armed if srv.last_hold.get(r, 0.0) <= t0])  # fmt: skip
    finally:
        stop.set()
        if wig is not None:
            await wig
        await rig.close()


class SimClock:
    """Thread CPU spent in the simulated people's and robots' models (`person.step`,
    `robot.step`) of one daemon process: the simulators' cost, which real wearables and drones
    do not put on the laptop. Their sinks' work (decoding, the engine) stays the daemon's."""

    def __init__(self) -> None:
        self.seconds = 0.0

    @classmethod
    def wrap(cls, sup) -> SimClock:
        clock = cls()
        for dev in [*sup.imus.values(), *sup.robots.values()]:
            for attr in ("person", "robot"):
                model = getattr(dev, attr, None)
                if model is not None and callable(getattr(model, "step", None)):
                    model.step = clock.timed(model.step)
        return clock

    def timed(self, step):
        def run(*a):
            c0 = time.thread_time()
            try:
                return step(*a)
            finally:
                self.seconds += time.thread_time() - c0

        return run


class _Child:
    """A benchmark process the parent steps through JSON lines."""

    def __init__(self, proc: asyncio.subprocess.Process, what: str) -> None:
        self.proc, self.what = proc, what

    async def read(self, timeout: float) -> dict:
        try:
            line = await asyncio.wait_for(self.proc.stdout.readline(), timeout)
        except TimeoutError:
            raise RuntimeError(f"{self.what}: no answer within {timeout} s") from None
        if not line:
            err = (await self.proc.stderr.read()).decode(errors="replace").strip().splitlines()
            raise RuntimeError(f"{self.what} exited ({err[-1] if err else 'no message'})")
        return json.loads(line)

    def send(self, cmd: str) -> None:
        self.proc.stdin.write(cmd.encode() + b"\n")

    async def end(self) -> None:
        if self.proc.returncode is None:
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                self.proc.stdin.write(b"quit\n")
                self.proc.stdin.close()
            try:
                await asyncio.wait_for(self.proc.wait(), 20)
            except TimeoutError:
                self.proc.kill()
                await self.proc.wait()


async def _spawn(what: str, *argv: str) -> _Child:
    root = Path(__file__).resolve().parents[1]
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "benchmarks.fleet", *argv, cwd=root,
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE, limit=1 << 26,
    )  # fmt: skip
    return _Child(proc, what)


async def _fault(daemons: list[_Child], fault, node: str = "*") -> dict:
    """SIGKILL a process (`fault`); how long until each robot that `node` (* anyone) streamed
    to holds, per robot."""
    for d in daemons:
        d.send(f"arm {node}")
    armed = sum([len((await d.read(30))["armed"]) for d in daemons])
    t0 = time.monotonic()
    fault()
    for d in daemons:
        d.send(f"holds {t0!r}")
    replies = [await d.read(30) for d in daemons]
    holds = [h for r in replies for h in r["holds"].values()]
    return {**_pct(holds), "armed": armed, "missing": [m for r in replies for m in r["missing"]]}


async def processes_main(args: argparse.Namespace) -> dict:
    """The router and each daemon in a process of its own; this process only steps them."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out: dict = {"mode": "processes", "daemons": args.daemons, "robots_per_daemon": args.robots,
                 "users_per_daemon": args.users, "seconds": args.seconds, "host": platform.node(), "cpus": os.cpu_count()}  # fmt: skip
    common = ["--endpoint", endpoint, "--daemons", str(args.daemons), "--robots", str(args.robots), "--users", str(args.users)]
    common += ["--as-is"] if args.as_is else []
    children: list[_Child] = []
    try:
        router = await _spawn("router", "--role", "router", *common)
        children.append(router)
        await router.read(30)
        daemons = [await _spawn(f"daemon d{i}", "--role", "daemon", "--index", str(i), *common) for i in range(args.daemons)]
        children += daemons
        for d in daemons:
            await d.read(60)
        for d in daemons:
            d.send("engage")
        for d in daemons:
            await d.read(120)
        await asyncio.sleep(1.0)
        pids = [c.proc.pid for c in children]
        for d in daemons:
            d.send("record")
        c0, w0 = sum(_cpu_s(p) for p in pids), time.monotonic()
        router_c0 = _cpu_s(router.proc.pid)
        await asyncio.sleep(args.seconds)
        wall = time.monotonic() - w0
        cpu = (sum(_cpu_s(p) for p in pids) - c0) / wall
        router_cpu = (_cpu_s(router.proc.pid) - router_c0) / wall
        for d in daemons:
            d.send("stop")
        per = [await d.read(60) for d in daemons]
        out["hold_after_kill"] = await _fault(daemons[1:], lambda: daemons[0].proc.kill(), "d0")
        out["hold_after_router_kill"] = await _fault(daemons[1:], lambda: router.proc.kill())
    finally:
        for c in reversed(children):
            await c.end()
    lat = [x for r in per for x in r["lat"]]
    out["sample_to_setpoint"] = _pct(lat)
    out["sample_to_zenoh_callback"] = _pct([x for r in per for x in r["wire"]])
    out["loop_queue"] = _pct([x for r in per for x in r["queue"]])
    out["setpoints_per_s"] = len(lat) / args.seconds
    out["cpu_cores"] = cpu
    out["router_cpu_cores"] = router_cpu
    out["daemon_nice"] = sorted({r["nice"] for r in per})
    out["simulators_cpu_cores"] = sims = sum(r["sim_cpu_cores"] for r in per)
    out["cpu_cores_less_simulators"] = cpu - sims
    out["streams"] = sum(r["streams"] for r in per)
    out["streams_engaged"] = args.daemons * args.users
    out["per_daemon"] = {r["node"]: {"sample_to_setpoint": _pct(r["lat"]), "sample_to_zenoh_callback": _pct(r["wire"]),
                                     "loop_queue": _pct(r["queue"]), "cpu_cores": r["cpu_cores"],
                                     "cpu_cores_less_simulators": r["cpu_cores"] - r["sim_cpu_cores"], "streams": r["streams"],
                                     "rejected": r["rejected"]} for r in per}  # fmt: skip
    pd = out["per_daemon"]
    worst = max(pd, key=lambda n: pd[n]["sample_to_setpoint"].get("p99_ms", math.inf))
    p99s = [v["sample_to_setpoint"].get("p99_ms", math.inf) for v in pd.values()]
    cpus = [v["cpu_cores"] for v in pd.values()]
    out["daemon_p99_ms"] = {"median": float(np.median(p99s)), "worst": max(p99s), "worst_daemon": worst}
    out["daemon_cpu_cores"] = {"median": float(np.median(cpus)), "worst": max(cpus)}
    s, w, q = out["sample_to_setpoint"], out["sample_to_zenoh_callback"], out["loop_queue"]
    print(f"{args.daemons} daemons x {args.robots} robots in {args.daemons} processes + a router process, "
          f"{out['streams']}/{out['streams_engaged']} cross-daemon streams: sample-to-setpoint p50 {s['p50_ms']:.2f} ms, "
          f"p99 {s['p99_ms']:.2f} ms, max {s['max_ms']:.2f} ms ({s['n']} setpoints); "
          f"daemons at nice {out['daemon_nice']}; CPU {cpu:.2f} cores all processes (router {router_cpu:.2f}), {cpu - sims:.2f} less the "
          f"simulated people's and robots' models ({sims:.2f})")  # fmt: skip
    print(f"  of which sample -> Zenoh callback p50 {w['p50_ms']:.2f} / p99 {w['p99_ms']:.2f} ms, "
          f"waiting for the robot daemon's loop p50 {q['p50_ms']:.2f} / p99 {q['p99_ms']:.2f} ms")  # fmt: skip
    dp, dc = out["daemon_p99_ms"], out["daemon_cpu_cores"]
    print(f"  per robot daemon: p99 median {dp['median']:.2f} ms, worst {dp['worst']:.2f} ms ({worst}); "
          f"CPU median {dc['median']:.2f}, worst {dc['worst']:.2f} cores")  # fmt: skip
    for what, h in (("SIGKILL of user daemon d0", out["hold_after_kill"]), ("SIGKILL of the router", out["hold_after_router_kill"])):
        print(f"hold after {what}: p50 {h.get('p50_ms', math.nan):.0f} ms, max {h.get('max_ms', math.nan):.0f} ms "
              f"({h['n']}/{h['armed']} robots held within 3 s)")  # fmt: skip
    holds = [out["hold_after_kill"], out["hold_after_router_kill"]]
    out["targets"] = {
        "p99_below_10_ms": s.get("p99_ms", math.inf) < 10.0,
        "within_one_core": cpu - sims < 1.0,
        "every_stream_engaged": out["streams"] == out["streams_engaged"],
        "hold_below_500_ms": all(h["n"] == h["armed"] > 0 and h["max_ms"] < 500.0 for h in holds),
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
    p.add_argument("--processes", action="store_true", help="each daemon and the router in an OS process of its own (streaming only)")
    p.add_argument("--as-is", action="store_true", help="keep the daemons at this process's priority (default: the unit's Nice=)")
    p.add_argument("--out", default=None, help="JSON results (default results/fleet.json, with --processes results/fleet_processes.json)")
    p.add_argument("--role", choices=("router", "daemon"), help=argparse.SUPPRESS)
    p.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.robots <= args.users:
        p.error("--robots must exceed --users (the races use a robot nobody flies)")
    if args.daemons < 2:
        p.error("--daemons must be at least 2 (people fly the next daemon's robots)")
    if args.role == "router":
        return asyncio.run(router_main(args.endpoint))
    if args.role == "daemon":
        if not args.as_is:
            as_the_unit()  # each daemon at its unit's Nice=, as on the team's laptops
        return asyncio.run(daemon_main(args))
    if args.quick:
        args.seconds, args.races, args.partitions = 3.0, 200, 2
    try:
        out = asyncio.run(processes_main(args) if args.processes else main(args))
    except RuntimeError as exc:
        sys.exit(f"fleet benchmark failed: {exc}")
    path = Path(args.out or ("results/fleet_processes.json" if args.processes else "results/fleet.json"))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print("targets: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in out["targets"].items()))


if __name__ == "__main__":
    cli()
