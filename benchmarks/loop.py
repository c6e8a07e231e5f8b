"""Loop benchmark: the real Supervisor with the bus, the MCAP recorder and the live view, in
real time, and the targets it must meet (printed; exit status 1 when one is missed).

Cases (`--cases`, all by default, `--seconds` each, 60):
  1x1      one user, one robot;
  10x30    10 users x 30 robots, each user engaged with one robot and following, the others
           hovering; state published at 20 Hz and everything recorded (`--no-recording` to
           compare). The simulated wearables and robots run in a worker process of their own
           (benchmarks/_remote_sim.py) and reach the daemon as one UDP datagram per sample or
           pose, so the daemon's CPU is the daemon's: the simulators' is reported apart
           (`--inline-devices` puts them back into the daemon's process, the old way). The
           3D scene is built in the daemon's scene worker process (pointd.record.scene_worker),
           whose CPU counts as the daemon's (`--inline-scene`: on the loop, the old way);
  mixed    3 operators (MetaWear boards over bleak + bumble), 10 Crazyflies (cflib), 2
           ArduPilot copters (pymavlink) and 1 Bebop 2 (ARSDK3), real drivers in the daemon,
           loopback peers in processes of their own (benchmarks/_peer_host.py);
  hostile  1x1 with a hostile client on the command socket (an operator's login: one 10 MB
           command per second, sent without waiting for an answer, ten 900-deep nested ones,
           ten 15 KB ones of 7,501 numbers that are answered). The 10 MB ones must not reach
           the bus callback (Zenoh drops them, `wire.limit_intake`).
Measured: tick period jitter |period - 1/tick_hz| (p50/p99/max), overruns (missed tick
slots), sample-to-setpoint latency (the engaged user's sample arrival to the setpoint's
hand-over to the driver; with the fast path each sample's setpoint goes out on arrival),
daemon CPU (process time over wall time) and CPU per thread (Zenoh's and cflib's threads by
name), engine CPU per tick and per fast-path call, the whole tick's CPU (engine, bus,
recording, live view: p50/p99/max thread CPU, which a busy machine does not stretch as it
does wall time), garbage-collector pauses.
Priorities (benchmarks/_priority.py): the daemon runs at its systemd unit's Nice= when this
process may raise its priority (`--as-is` keeps it), the simulated devices and protocol peers,
which stand for hardware that does not share the laptop's CPU, at nice 10 and SCHED_BATCH.
Targets: 10x30 daemon CPU <= 0.5 core, jitter p99 < 2 ms, 0 overruns, recording and state
publishing on, every user still following at the end; mixed fleet within one core; 1x1 and
hostile jitter p99 < 2 ms and sample-to-setpoint p99 < 5 ms; hostile 0 overruns and every
hostile command refused.

`--profile` attaches py-spy and prints the daemon's CPU by part (engine, devices, bus,
recording, live view, tick and dispatch, event loop; targets are not checked then). `--cost`
runs 10x30 in simulated time (benchmarks/_loop_cost.py): the daemon's CPU per second of
operation whatever the machine's load, for comparing changes on a busy machine.

Usage: python -m benchmarks.loop [--seconds 60] [--quick] [--cases 10x30,mixed] [--profile]
       [--cost] [--no-fast-path] [--as-is] [--stand-ins hardware|user|inherit] [--out results/loop.json]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import dataclasses
import gc
import json
import math
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks._priority import STAND_INS, STAND_INS_ENV, as_a_user, as_the_unit, unit_nice
from benchmarks._profile import PARTS, Profiler, thread_cpu
from benchmarks._remote_sim import RemoteFleet, SimWorker, proc_cpu, proc_rss_mb
from pointd.core.engine import Engine
from pointd.record.live import LiveView
from pointd.record.recorder import Recorder
from pointd.runtime.bus import Bus
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.sdnotify import Notifier
from pointd.runtime.security import client_config, local_endpoint, socket_path
from pointd.runtime.wire import MAX_COMMAND_BYTES, CommandMeta


class Hostile:
    """A client on the command socket flooding it with oversized and deeply nested commands.

    It runs in a process of its own (`--hostile-client`), as an attacker would: building and
    sending 10 MB from inside the daemon's process would charge the daemon for the copying.
    """

    def __init__(self, endpoint: str, seconds: float) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.loop", "--hostile-client", endpoint,
             "--seconds", str(seconds)],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip

    def stop(self) -> dict:
        out, _ = self.proc.communicate(timeout=60)
        return json.loads(out.strip().splitlines()[-1])


def hostile_client(endpoint: str, seconds: float) -> dict:
    """Each second: one 10 MB command, ten 900-deep ones (all must be refused) and ten 15 KB
    status requests (within the limit: answered).

    The 10 MB one is sent without waiting for its answer, as a flood would: a daemon that
    drops it unanswered must not slow the attack down (it counts as refused when no `ok`
    reply came within its 5 s timeout)."""
    import zenoh

    s = zenoh.open(client_config(endpoint))
    huge = b'{"robot": "r0", "pad": "' + b"x" * 10_000_000 + b'"}'
    deep = b'{"robot": "r0", "x": ' + b"[" * 900 + b"]" * 900 + b"}"
    wide = b'{"x": [' + b"0," * 7_500 + b"0]}"
    sent = refused = answered = size = 0
    reply_s: list[float] = []
    huge_ok: list[bool] = []
    huge_open = threading.Semaphore(0)  # released as each 10 MB query ends (reply or timeout)

    def meta() -> bytes:
        return CommandMeta("loop benchmark hostile client", time.time(), 5.0).encode()

    def ask(name: str, payload: bytes) -> bool:
        nonlocal sent, size
        t0 = time.monotonic()
        ok = False
        for reply in s.get(
            f"pointd/bench/cmd/{name}", payload=payload, attachment=meta(), timeout=5.0
        ):
            ok = reply.ok is not None
        reply_s.append(time.monotonic() - t0)
        sent += 1
        size += len(payload)
        return ok

    def flood(payload: bytes) -> None:
        nonlocal sent, size
        i = len(huge_ok)
        huge_ok.append(False)

        def on_reply(reply: zenoh.Reply) -> None:
            huge_ok[i] = huge_ok[i] or reply.ok is not None

        s.get(
            "pointd/bench/cmd/status", payload=payload, attachment=meta(), timeout=5.0,
            handler=zenoh.handlers.Callback(on_reply, huge_open.release),
        )  # fmt: skip
        sent += 1
        size += len(payload)

    huge_at: list[float] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.monotonic()
        huge_at.append(t0)
        flood(huge)
        for _ in range(10):
            refused += not ask("takeoff", deep)
            answered += ask("status", wide)
        time.sleep(max(0.0, 1.0 - (time.monotonic() - t0)))
    for _ in huge_ok:
        huge_open.acquire(timeout=10.0)
    refused += sum(not ok for ok in huge_ok)
    s.close()
    return {
        "commands": sent,
        "hostile": sent - answered,
        "refused": refused,
        "megabytes": round(size / 1e6, 1),
        "reply_ms": {"p50": pct(reply_s, 50), "max": pct(reply_s, 100)},
        "huge_at": huge_at,
    }


class GcPauses:
    """Times the cyclic garbage collector's pauses (they stop the loop, ticks included)."""

    def __init__(self) -> None:
        self.pauses: list[tuple[int, float]] = []
        self._t0 = 0.0
        gc.callbacks.append(self._cb)

    def _cb(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses.append((info["generation"], time.perf_counter() - self._t0))

    def stop(self) -> None:
        gc.callbacks.remove(self._cb)

    def summary(self) -> dict:
        full = [d for g, d in self.pauses if g == 2]
        return {
            "collections": len(self.pauses),
            "full": len(full),
            "over_1ms": sum(1 for _, d in self.pauses if d > 0.001),
            "total_ms": round(1000 * sum(d for _, d in self.pauses), 1),
            "max_ms": round(1000 * max((d for _, d in self.pauses), default=0.0), 3),
        }


class TimedEngine(Engine):
    """The real engine, timing each tick and fast-path call (thread CPU)."""

    def __init__(self, config) -> None:
        super().__init__(config)
        self.cpu: list[float] = []
        self.fast_cpu: list[float] = []
        self.tick_started = 0.0
        self.in_tick = False

    def tick(self, t):
        self.tick_started = time.monotonic()
        self.in_tick = True
        c0 = time.thread_time()
        try:
            return super().tick(t)
        finally:
            self.cpu.append(time.thread_time() - c0)
            self.in_tick = False

    def step_user(self, user, t):
        c0 = time.thread_time()
        out = super().step_user(user, t)
        self.fast_cpu.append(time.thread_time() - c0)
        return out


class Staggered:
    """Wraps a device so its `run()` starts `start_delay` seconds late.

    Independent real devices stream at unrelated phases; simulated ones started in the same
    loop iteration would all step in the same iteration (one burst per period, and every IMU
    in phase with the tick lock). Staggering their starts over one period models the former.
    """

    def __init__(self, dev, start_delay: float = 0.0) -> None:
        self._dev = dev
        self._delay = start_delay
        self.name = dev.name

    def __getattr__(self, name):
        return getattr(self._dev, name)

    async def run(self, sink) -> None:
        await asyncio.sleep(self._delay)
        await self._dev.run(sink)


class _StampingSink:
    """An IMU sink that stamps each sample's arrival before the daemon sees it."""

    def __init__(self, sink, probe: Probe, user: str) -> None:
        self._sink = sink
        self._probe = probe
        self._user = user

    def __getattr__(self, name):
        return getattr(self._sink, name)

    def on_sample(self, sample) -> None:
        self._probe.arrived(self._user, time.monotonic())
        self._sink.on_sample(sample)


class TimedImu(Staggered):
    """A staggered wearable whose sample arrivals the probe sees first."""

    def __init__(self, dev, probe: Probe, start_delay: float = 0.0) -> None:
        super().__init__(dev, start_delay)
        self._probe = probe

    async def run(self, sink) -> None:
        await super().run(_StampingSink(sink, self._probe, self.name))


class TimedRobot(Staggered):
    """A staggered robot that records the hand-over time of every setpoint."""

    def __init__(self, dev, probe: Probe, start_delay: float = 0.0) -> None:
        super().__init__(dev, start_delay)
        self._probe = probe

    def send_setpoint(self, setpoint) -> None:
        self._probe.setpoint(self.name, time.monotonic())
        self._dev.send_setpoint(setpoint)


class Probe:
    """Observer collecting tick times and sample arrivals; pairs them with setpoints."""

    def __init__(self, owner_of: dict[str, str], engine: TimedEngine) -> None:
        self.owner_of = owner_of  # robot -> engaged user
        self.engine = engine
        self.last_sample: dict[str, float] = {}
        self.ticks: list[float] = []
        self.latency: list[float] = []
        self.lead_latency: list[float] = []
        self.processing: list[float] = []
        self.samples: dict[str, int] = {}
        self.setpoints: dict[str, int] = {}
        self.from_tick = 0
        self.measuring = False
        self.releases: list[dict] = []  # while measuring: who lost their robot, when, and why

    def arrived(self, user: str, now: float) -> None:
        self.last_sample[user] = now
        if self.measuring:
            self.samples[user] = self.samples.get(user, 0) + 1

    def on_input(self, t, kind, name, obj) -> None:
        pass

    def on_tick(self, t, snapshot, actions) -> None:
        if self.measuring:
            self.ticks.append(t)

    def on_events(self, events) -> None:
        if self.measuring:
            self.releases += [
                {"t": e.t, "kind": e.kind, **e.data}
                for e in events
                if e.kind in ("released", "hold") and "user" in e.data
            ]

    def close(self) -> None:
        pass

    def setpoint(self, robot: str, now: float) -> None:
        user = self.owner_of.get(robot)
        if not self.measuring or user is None or user not in self.last_sample:
            return
        self.latency.append(now - self.last_sample[user])
        self.setpoints[robot] = self.setpoints.get(robot, 0) + 1
        if user == "u0":  # the user whose IMU the tick phase locks to
            self.lead_latency.append(now - self.last_sample[user])
        if self.engine.in_tick:
            self.from_tick += 1
            self.processing.append(now - self.engine.tick_started)
        else:
            self.processing.append(now - self.last_sample[user])


def _time_ticks(sup: Supervisor, probe: Probe) -> list[float]:
    """Times each whole daemon tick (engine, dispatch, bus, recording, live view) in thread
    CPU seconds while measuring: the longest work on the loop in one piece, whatever the load
    (a busy machine stretches the wall time of a tick, not its CPU)."""
    cpu: list[float] = []
    tick = sup.tick

    def timed(t: float) -> list:
        c0 = time.thread_time()
        try:
            return tick(t)
        finally:
            if probe.measuring:
                cpu.append(time.thread_time() - c0)

    sup.tick = timed
    return cpu


async def engage_all(sup: Supervisor, engine: Engine, pairs: dict[str, str]) -> int:
    """Engage each user with its robot once the robot hovers; re-engage any user that was
    released, until every pair has followed for a second in a row (at most a minute).
    Returns how many follow at the end."""

    def following() -> set[str]:
        users = engine.snapshot(sup.clock()).get("users", {})
        return {u for u, v in users.items() if v.get("engaged_robot") == pairs.get(u)}

    steady_since = None
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        await asyncio.sleep(0.1)
        done = following()
        if len(done) == len(pairs):
            steady_since = steady_since or time.monotonic()
            if time.monotonic() - steady_since >= 1.0:
                break
            continue
        steady_since = None
        for user, robot in pairs.items():
            if user not in done:
                with contextlib.suppress(ValueError):  # not hovering yet: next round
                    sup.command("engage", {"user": user, "robot": robot})
    return len(following())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_config(users: int, robots: int, tick_phase: str = "input") -> dict:
    radius = 3.0
    fleet = []
    for j in range(robots):
        a = 2 * math.pi * j / robots
        fleet.append(
            {
                "name": f"r{j}",
                "kind": "sim",
                "frame": {"x": radius * math.cos(a), "y": radius * math.sin(a), "yaw_deg": 0.0},
                "seed": j,
            }
        )
    people = []
    for i in range(users):
        a = 2 * math.pi * i / robots
        target = [radius * math.cos(a), radius * math.sin(a), 1.0]
        people.append(
            {"name": f"u{i}", "imu": {"kind": "sim", "target": target, "seed": i, "lag_s": 0.1}}
        )
    return {
        "node": "bench",
        "tick_hz": 50,
        "tick_phase": tick_phase,
        "bus": {
            "listen": [f"tcp/127.0.0.1:{_free_port()}"],
            "state_hz": 20,
            "security": {"socket": str(Path(tempfile.mkdtemp(prefix="pointd-bench-")) / "s.sock")},
        },
        "recording": {"enabled": False},
        # Users hold still on their target: without this they would land their robots by
        # pointing half-way through the measurement, and stop the setpoint streams.
        "interaction": {"land_by_pointing": False},
        "users": people,
        "robots": fleet,
    }


def _round(values: list[float], f) -> float:
    return round(f(values), 2) if values else float("nan")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, q)) if values else float("nan")


async def run_case(
    users: int,
    robots: int,
    seconds: float,
    tick_phase: str = "input",
    fast_path: bool = True,
    hostile: bool = False,
    devices: str = "process",
    record: bool = True,
    live: bool = True,
    profile: bool = False,
    inline_scene: bool = False,
) -> dict:
    raw = make_config(users, robots, tick_phase)
    config = parse_config(raw)
    engine = TimedEngine(config.engine)
    owner_of = {f"r{i}": f"u{i}" for i in range(users)}
    probe = Probe(owner_of, engine)
    bus = Bus.from_config(config)  # state published at 20 Hz, as in the daemon
    intake: list[float] = []  # seconds the bus's callback takes for a 10 MB command
    if hostile:
        answer = bus._on_query

        def timed(query) -> None:  # only the oversized ones: the others wait for the loop
            big = query.payload is not None and len(query.payload) > MAX_COMMAND_BYTES
            t0 = time.perf_counter()
            answer(query)
            if big:
                intake.append(time.perf_counter() - t0)

        bus._on_query = timed
    observers: list = [probe, bus]
    tmp = Path(tempfile.mkdtemp(prefix="pointd-loop-"))
    recorder = None
    if record:  # the daemon's own recorder (flush_s 1 s, the scene in a worker process)
        recorder = Recorder(tmp / "loop.mcap", engine_config=config.engine,
                            scene_process=not inline_scene)  # fmt: skip
        observers.append(recorder)
    view = None
    if live:  # served on loopback, sharing the recorder's context, no viewer connected
        view = LiveView(telemetry=recorder, engine_config=config.engine, port=0)
        observers.append(view)
    fleet = worker = None
    remote: dict = {}
    if devices == "process":
        fleet = RemoteFleet([u["name"] for u in raw["users"]], [r["name"] for r in raw["robots"]])
        worker = SimWorker(raw, await fleet.open())
        fleet.peer = worker.address
        remote = {
            "imus": {d.name: d for d in fleet.imus},
            "robots": {d.name: d for d in fleet.robots},
        }
    sup = Supervisor(config, engine=engine, observers=observers, notifier=Notifier({}), **remote)
    sup.fast_path = fast_path
    tick_cpu = _time_ticks(sup, probe)
    period = 1.0 / config.tick_hz
    sup.robots = {
        n: TimedRobot(d, probe, start_delay=j * period / robots)
        for j, (n, d) in enumerate(sup.robots.items())
    }
    sup.imus = {
        n: TimedImu(d, probe, start_delay=i * period / users)
        for i, (n, d) in enumerate(sup.imus.items())
    }
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await asyncio.sleep(0.5)
    for j in range(robots):
        sup.command("takeoff", {"robot": f"r{j}"})
    engaged = 0
    engaged = await engage_all(sup, engine, {f"u{i}": f"r{i}" for i in range(users)})
    attacker = None
    if hostile:
        endpoint = local_endpoint(socket_path(config.bus.security))
    overruns0 = sup.overruns
    if hostile:
        attacker = Hostile(endpoint, seconds)
    probe.measuring = True
    engine.cpu.clear()
    engine.fast_cpu.clear()
    spy = Profiler(seconds) if profile else None
    gc_pauses = GcPauses()
    worker0 = worker.cpu_seconds() if worker is not None else 0.0
    scene_pid = None if recorder is None else recorder.scene_worker_pid
    window = await Window.measure(seconds, scene_pid)
    rss = {"daemon": proc_rss_mb(os.getpid())}
    if scene_pid:
        rss["scene_worker"] = proc_rss_mb(scene_pid)
    gc_pauses.stop()
    worker_cpu = worker.cpu_seconds() - worker0 if worker is not None else None
    probe.measuring = False
    profile_out = None if spy is None else await asyncio.to_thread(spy.result)
    overruns = sup.overruns - overruns0
    final_users = {
        u: (v.get("state"), v.get("engaged_robot"))
        for u, v in engine.snapshot(sup.clock()).get("users", {}).items()
    }
    hostile_stats = None if attacker is None else await asyncio.to_thread(attacker.stop)
    stop.set()
    assert await task == 0
    if worker is not None:
        worker.stop()
        fleet.transport.close()
    periods = np.diff(np.asarray(probe.ticks))
    jitter = list(np.abs(periods - period))
    if hostile_stats is not None:  # were the late ticks the 10 MB commands' doing?
        huge = np.asarray(hostile_stats.pop("huge_at"))
        late = np.asarray(probe.ticks[:-1])[periods > 1.5 * period]
        near = [
            t for t in late if len(huge) and 0.0 <= t - huge[huge <= t].max(initial=-1e9) < 0.25
        ]
        hostile_stats["late_ticks"] = int(len(late))
        hostile_stats["huge_callback_ms"] = {"p50": pct(intake, 50), "max": pct(intake, 100)}
        hostile_stats["huge_reached_callback"] = len(intake)  # 0: Zenoh dropped them all
        hostile_stats["late_ticks_within_250ms_of_a_10MB_command"] = len(near)
    t0 = probe.ticks[0]
    lateness = [((t - t0) % period) for t in probe.ticks]
    lateness = [min(x, period - x) for x in lateness]
    wall = window.wall
    sample_hz = [n / wall for n in probe.samples.values()]
    setpoint_hz = [n / wall for n in probe.setpoints.values()]
    # Setpoints a robot got per sample of its user (<= 1: never two setpoints for one sample).
    per_sample = [n / max(1, probe.samples.get(owner_of[r], 0)) for r, n in probe.setpoints.items()]
    return {
        "users": users,
        "robots": robots,
        "tick_phase": tick_phase,
        "fast_path": fast_path,
        "hostile": hostile_stats,
        "engaged": engaged,
        "users_at_end": final_users,
        "releases": probe.releases,
        "seconds": round(wall, 2),
        "ticks": len(probe.ticks),
        "overruns": sup.overruns,
        "overruns_measured": overruns,
        "jitter_ms": {"p50": pct(jitter, 50), "p99": pct(jitter, 99), "max": pct(jitter, 100)},
        "phase_error_ms": {"p50": pct(lateness, 50), "p99": pct(lateness, 99)},
        "sample_to_setpoint_ms": {
            "p50": pct(probe.latency, 50),
            "p99": pct(probe.latency, 99),
            "n": len(probe.latency),
        },
        "lead_user_sample_to_setpoint_ms": {
            "p50": pct(probe.lead_latency, 50),
            "p99": pct(probe.lead_latency, 99),
        },
        "processing_ms": {"p50": pct(probe.processing, 50), "p99": pct(probe.processing, 99)},
        "setpoints_from_tick": probe.from_tick,
        "sample_hz_per_user": {"min": _round(sample_hz, min), "max": _round(sample_hz, max)},
        "setpoint_hz_per_robot": {"min": _round(setpoint_hz, min), "max": _round(setpoint_hz, max)},
        "setpoints_per_sample_max": _round(per_sample, max),
        "engine_cpu_per_tick_ms": {
            "mean": float(np.mean(engine.cpu) * 1000) if engine.cpu else float("nan"),
            "p99": pct(engine.cpu, 99),
        },
        "engine_cpu_per_fast_call_ms": {
            "mean": float(np.mean(engine.fast_cpu) * 1000) if engine.fast_cpu else float("nan"),
            "calls_per_s": round(len(engine.fast_cpu) / wall, 1),
        },
        "tick_cpu_ms": {"p50": pct(tick_cpu, 50), "p99": pct(tick_cpu, 99),
                        "max": pct(tick_cpu, 100)},
        "gc_pauses": gc_pauses.summary(),
        "devices": devices,
        "recording": recorder is not None and recorder.messages > 0,
        "recorded_messages": 0 if recorder is None else recorder.messages,
        "live_view": view is not None,
        "process_cpu_cores": round(window.loop_cpu / wall, 3),
        **window.cores(),
        "rss_mb": {k: round(v, 1) for k, v in rss.items()},
        "device_worker_cpu_cores": None if worker_cpu is None else round(worker_cpu / wall, 3),
        "profile": profile_out,
        "process_cpu_per_tick_ms": round(window.loop_cpu / max(1, len(probe.ticks)) * 1000, 3),
        "state_published": bus.published,
        "targets_met": {
            "jitter_p99_lt_2ms": pct(jitter, 99) < 2.0,
            "sample_to_setpoint_p99_lt_5ms": pct(probe.latency, 99) < 5.0,
            "cpu_lt_half_core": window.daemon_cores <= 0.5,
            **(
                {}
                if hostile_stats is None
                else {
                    "hostile_zero_overruns": overruns == 0,
                    "hostile_all_refused": hostile_stats["refused"] == hostile_stats["hostile"],
                }
            ),
        },
    }


MIXED = {"metawear": 3, "crazyflie": 10, "mavlink": 2, "bebop": 1}
"""The mixed fleet: 3 operators (MetaWear boards at 100 Hz through bleak + bumble), 10
Crazyflies (cflib), 2 ArduPilot copters (pymavlink), 1 Bebop 2 (ARSDK3), all on loopback peers."""


async def run_mixed(seconds: float, profile: bool = False) -> dict:
    """The daemon with the real drivers of the mixed fleet, recording and publishing."""
    from benchmarks.robots_scale import REPO, CountingSink, _devices  # noqa: F401

    hosts, devices = {}, {}
    for kind, n in MIXED.items():
        hosts[kind] = subprocess.Popen(
            [sys.executable, "-m", "benchmarks._peer_host", kind, str(n)],
            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
    try:
        for kind, host in hosts.items():
            hello = json.loads(host.stdout.readline())
            devices[kind] = _devices(kind, hello)
        robots = [d for k in ("crazyflie", "mavlink", "bebop") for d in devices[k]]
        raw = make_config(len(devices["metawear"]), len(robots))
        for j, d in enumerate(robots):
            raw["robots"][j]["name"] = d.name
        for i, d in enumerate(devices["metawear"]):
            raw["users"][i]["name"] = d.name
        config = parse_config(raw)
        engine = TimedEngine(config.engine)
        probe = Probe({}, engine)
        bus = Bus.from_config(config)
        recorder = Recorder(Path(tempfile.mkdtemp(prefix="pointd-mixed-")) / "m.mcap",
                            engine_config=config.engine, scene_process=True)  # fmt: skip
        view = LiveView(telemetry=recorder, engine_config=config.engine, port=0)
        sup = Supervisor(
            config, engine=engine, observers=[probe, bus, recorder, view], notifier=Notifier({}),
            imus={d.name: d for d in devices["metawear"]}, robots={d.name: d for d in robots},
        )  # fmt: skip
        stop = asyncio.Event()
        task = asyncio.create_task(sup.run(stop))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # every link up and every robot landed
            await asyncio.sleep(0.5)
            snap = engine.snapshot(sup.clock())
            states = [r.get("state") for r in snap.get("robots", {}).values()]
            if states and all(s == "landed" for s in states):
                break
        for d in robots:
            with contextlib.suppress(Exception):
                sup.command("takeoff", {"robot": d.name})
        pairs = {u.name: robots[i].name for i, u in enumerate(devices["metawear"])}
        engaged = await engage_all(sup, engine, pairs)
        overruns0 = sup.overruns
        probe.measuring = True
        spy = Profiler(seconds) if profile else None
        window = await Window.measure(seconds, recorder.scene_worker_pid)
        n_threads = threading.active_count()
        probe.measuring = False
        overruns = sup.overruns - overruns0
        profile_out = None if spy is None else await asyncio.to_thread(spy.result)
        airborne = sup.airborne()
        stop.set()
        await task
    finally:
        for host in hosts.values():
            try:
                host.communicate("", timeout=30)
            except subprocess.TimeoutExpired:
                host.kill()
    periods = np.diff(np.asarray(probe.ticks))
    jitter = list(np.abs(periods - sup.period))
    return {
        "fleet": MIXED,
        "engaged": engaged,
        "airborne": len(airborne),
        "seconds": round(window.wall, 2),
        "ticks": len(probe.ticks),
        "overruns_measured": overruns,
        "jitter_ms": {"p50": pct(jitter, 50), "p99": pct(jitter, 99), "max": pct(jitter, 100)},
        "engine_cpu_per_tick_ms": {"mean": float(np.mean(engine.cpu) * 1000), "p99": pct(engine.cpu, 99)},
        **window.cores(),
        "threads": n_threads,
        "recorded_messages": recorder.messages,
        "profile": profile_out,
    }


@dataclasses.dataclass
class Window:
    """What the daemon's process, its scene worker, its threads and the machine spent while a
    case was measured (`measure`: the daemon runs on while this waits)."""

    wall: float
    loop_cpu: float  # this process (the event loop, its threads), CPU seconds
    scene_cpu: float | None  # the scene worker's CPU seconds, None without one
    threads: dict[str, float]  # CPU seconds per named thread of this process
    machine: dict

    @classmethod
    async def measure(cls, seconds: float, scene_pid: int | None) -> Window:
        threads0 = thread_cpu()
        scene0 = proc_cpu(scene_pid) if scene_pid else 0.0
        cpu0, wall0, stat0 = time.process_time(), time.monotonic(), machine_cpu()
        await asyncio.sleep(seconds)
        cpu1, wall1, stat1 = time.process_time(), time.monotonic(), machine_cpu()
        scene = proc_cpu(scene_pid) - scene0 if scene_pid else None
        threads = {k: v - threads0.get(k, 0.0) for k, v in thread_cpu().items()}
        return cls(wall1 - wall0, cpu1 - cpu0, scene, threads, machine_share(stat0, stat1))

    @property
    def daemon_cores(self) -> float:
        """The daemon's CPU over wall time: this process and its scene worker."""
        return (self.loop_cpu + (self.scene_cpu or 0.0)) / self.wall

    def cores(self) -> dict:
        """The result keys both cases report: the daemon's cores count the scene worker's."""
        w = self.wall
        return {
            "daemon_cpu_cores": round(self.daemon_cores, 3),
            "scene_worker_cpu_cores": None if self.scene_cpu is None else round(self.scene_cpu / w, 3),
            "machine": self.machine,
            "thread_cpu_cores": {
                k: round(v / w, 3) for k, v in sorted(self.threads.items(), key=lambda kv: -kv[1]) if v > 0
            },
        }  # fmt: skip


def machine_cpu() -> list[int]:
    """The machine's CPU time counters (Linux /proc/stat `cpu` line, in clock ticks)."""
    with open("/proc/stat") as fh:
        return [int(x) for x in fh.readline().split()[1:]]


def machine_share(a: list[int], b: list[int]) -> dict:
    """Shares of the machine's CPU time between two `machine_cpu()` readings: busy (user,
    nice, system, irq, softirq) and steal (time the hypervisor ran another guest while this
    one wanted to run), in % of all CPUs' time."""
    d = [y - x for x, y in zip(a, b, strict=False)]
    total = sum(d[:8]) or 1  # user nice system idle iowait irq softirq steal
    return {"busy_pct": round(100 * (d[0] + d[1] + d[2] + d[5] + d[6]) / total, 1),
            "steal_pct": round(100 * d[7] / total, 2)}  # fmt: skip


def _line(name: str, r: dict) -> str:
    """One case's numbers on one line."""
    if name == "mixed":
        return (
            f"mixed fleet {r['fleet']} ({r['engaged']} engaged, {r['airborne']} airborne, "
            f"{r['ticks']} ticks): daemon {r['daemon_cpu_cores']:.3f} cores, jitter p50 "
            f"{r['jitter_ms']['p50']:.3f} / p99 {r['jitter_ms']['p99']:.3f} / max "
            f"{r['jitter_ms']['max']:.2f} ms, overruns {r['overruns_measured']}, "
            f"{r['threads']} threads; {_machine_text(r)}"
        )
    return (
        f"{r['users']:>2} users x {r['robots']:>2} robots{' (hostile)' if r['hostile'] else ''} "
        f"({r['engaged']} engaged, {r['ticks']} ticks, devices {r['devices']}, recording "
        f"{'on' if r['recording'] else 'off'}): daemon {r['daemon_cpu_cores']:.3f} cores "
        f"(scene worker {r['scene_worker_cpu_cores']} of them; device worker "
        f"{r['device_worker_cpu_cores']}), jitter p50 {r['jitter_ms']['p50']:.3f}"
        f" / p99 {r['jitter_ms']['p99']:.3f} / max {r['jitter_ms']['max']:.2f} ms, "
        f"sample->setpoint p50 {r['sample_to_setpoint_ms']['p50']:.2f} / "
        f"p99 {r['sample_to_setpoint_ms']['p99']:.2f} ms, "
        f"setpoints {r['setpoint_hz_per_robot']['max']:.1f} Hz/robot, "
        f"engine {r['engine_cpu_per_tick_ms']['mean']:.3f} ms/tick "
        f"+ {r['engine_cpu_per_fast_call_ms']['mean']:.3f} ms/sample, whole tick CPU p50 "
        f"{r['tick_cpu_ms']['p50']:.2f} / p99 {r['tick_cpu_ms']['p99']:.2f} / max "
        f"{r['tick_cpu_ms']['max']:.2f} ms, "
        f"overruns {r['overruns_measured']} measured ({r['overruns']} in all), GC "
        f"{r['gc_pauses']['collections']} pauses ({r['gc_pauses']['full']} full), max "
        f"{r['gc_pauses']['max_ms']:.2f} ms; RSS "
        + ", ".join(f"{k} {v:.0f} MB" for k, v in r["rss_mb"].items())
        + f"; {_machine_text(r)}"
    )


def _machine_text(r: dict) -> str:
    return f"machine busy {r['machine']['busy_pct']} %, steal {r['machine']['steal_pct']} %"


def _targets(name: str, r: dict) -> list[tuple[str, str, bool]]:
    """(target, measured, met) for one case: what the issue asks of it."""
    j99 = r["jitter_ms"]["p99"]
    if name == "mixed":
        return [("daemon CPU <= 1 core", f"{r['daemon_cpu_cores']:.3f}", r["daemon_cpu_cores"] <= 1.0)]
    out = [("tick jitter p99 < 2 ms", f"{j99:.3f} ms", j99 < 2.0)]
    following = sum(1 for state, robot in r["users_at_end"].values() if robot is not None)
    why = collections.Counter(e.get("reason", "?") for e in r.get("releases", ()))
    released = f"; released: {', '.join(f'{n} x {k}' for k, n in why.items())}" if why else ""
    out.append(("every user still engaged at the end", f"{following} of {r['users']}{released}",
                following == r["users"]))  # fmt: skip
    if name == "10x30":
        out += [
            ("daemon CPU <= 0.5 core", f"{r['daemon_cpu_cores']:.3f}", r["daemon_cpu_cores"] <= 0.5),
            ("0 overruns", str(r["overruns_measured"]), r["overruns_measured"] == 0),
            ("recording and state publishing on", f"{r['recorded_messages']} messages, "
             f"{r['state_published']} states", r["recording"] and r["state_published"] > 0),
        ]  # fmt: skip
    else:
        s99 = r["sample_to_setpoint_ms"]["p99"]
        out.append(("sample->setpoint p99 < 5 ms", f"{s99:.2f} ms", s99 < 5.0))
    if name == "hostile":
        h = r["hostile"]
        out += [
            ("hostile: 0 overruns", str(r["overruns_measured"]), r["overruns_measured"] == 0),
            ("hostile: every hostile command refused", f"{h['refused']} of {h['hostile']}",
             h["refused"] == h["hostile"]),
        ]  # fmt: skip
    return out


def _print_profile(prof: dict | None, cores: float) -> None:
    if not prof or "error" in prof:
        print(f"  profile: {(prof or {}).get('error', 'none')}")
        return
    sim = prof["parts"].get(SIMULATORS, {}).get("share", 0.0)
    print(f"  profile ({prof['tool']}, {prof['samples']} samples; the daemon's parts as shares"
          " of the daemon's samples, cores = share x daemon CPU):")  # fmt: skip
    for part, v in prof["parts"].items():
        if part == SIMULATORS:
            print(f"    {part:28s} ({100 * v['share']:.1f} % of all samples, left out)")
            continue
        share = v["share"] / max(1e-9, 1.0 - sim)
        print(f"    {part:28s} {100 * share:5.1f} %  {share * cores:.3f} cores")
    for h in prof["hottest"][:8]:
        print(f"    {100 * h['share']:5.1f} %  {h['part']:24s} {h['frame']}")


CASES = ("1x1", "10x30", "mixed", "hostile")
SIMULATORS = PARTS[0][0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quick", action="store_true", help="5 s per case")
    ap.add_argument("--cases", default=",".join(CASES), help=f"of {', '.join(CASES)}")
    ap.add_argument("--out", default=str(Path("results") / "loop.json"))
    ap.add_argument("--tick-phase", default="input", choices=("input", "free"))
    ap.add_argument(
        "--no-fast-path", action="store_true", help="setpoints only at the tick (the old way)"
    )
    ap.add_argument("--inline-devices", action="store_true",
                    help="simulated devices inside the daemon's process (the old way)")
    ap.add_argument("--no-recording", action="store_true")
    ap.add_argument("--inline-scene", action="store_true",
                    help="build the 3D scene on the event loop (the old way), not in a worker")
    ap.add_argument("--profile", action="store_true",
                    help="attach py-spy and print where the time goes (targets not checked)")
    ap.add_argument("--cost", action="store_true",
                    help="10x30 in simulated time: the daemon's CPU per second, whatever the load")
    ap.add_argument("--as-is", action="store_true",
                    help="keep this process's priority (default: the systemd unit's Nice=)")
    ap.add_argument("--stand-ins", choices=list(STAND_INS), default="hardware",
                    help="simulated devices' and peers' priority: hardware (nice 10, batch), "
                         "user (nice 0) or inherit (the daemon's); the last two are controls")
    ap.add_argument("--hostile-client", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    seconds = 5.0 if args.quick else args.seconds
    if args.hostile_client:
        as_a_user()  # an attacker is a user's process, not at the daemon's priority
        print(json.dumps(hostile_client(args.hostile_client, seconds)))
        return
    nice = os.nice(0) if args.as_is else as_the_unit()
    os.environ[STAND_INS_ENV] = args.stand_ins  # read by the device worker and the peers
    results: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_1min": os.getloadavg()[0], "nice": nice},
        "cases": {},
    }  # fmt: skip
    if args.cost:
        from benchmarks._loop_cost import cost_case

        r = asyncio.run(cost_case(make_config(10, 30), seconds, record=not args.no_recording,
                                  profile=args.profile))  # fmt: skip
        print(f"10 users x 30 robots in simulated time ({r['engaged']} engaged): daemon "
              f"{r['daemon_cpu_per_s']:.3f} CPU s per s + {r['wakeups_per_s']:.0f} wake-ups/s x "
              f"{r['wakeup_cost_us']:.1f} us = {r['daemon_cores_estimate']:.3f} cores "
              f"(simulators {r['simulators_cpu_per_s']:.3f}, not counted)")  # fmt: skip
        _print_profile(r.pop("profile"), r["daemon_cpu_per_s"])
        results["cases"]["cost"] = r
        _write(args.out, results)
        return
    checked: list[tuple[str, str, str, bool]] = []
    stand_ins = STAND_INS[args.stand_ins]
    results["machine"]["stand_ins"] = stand_ins
    print(f"machine: {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f} (1 min); daemon at nice "
          f"{nice} (the unit's Nice= is {unit_nice()}), simulated devices and peers {stand_ins}")
    for name in args.cases.split(","):
        if name == "mixed":
            r = asyncio.run(run_mixed(seconds, profile=args.profile))
        else:
            users, robots = (10, 30) if name == "10x30" else (1, 1)
            r = asyncio.run(run_case(
                users, robots, seconds, args.tick_phase, not args.no_fast_path, name == "hostile",
                devices="inline" if args.inline_devices else "process",
                record=not args.no_recording, live=not args.no_recording, profile=args.profile,
                inline_scene=args.inline_scene,
            ))  # fmt: skip
        if name == "hostile":
            h = r["hostile"]
            print(
                f"hostile client: {h['commands']} commands ({h['megabytes']} MB), "
                f"{h['refused']} of {h['hostile']} hostile ones refused, "
                f"{h['late_ticks_within_250ms_of_a_10MB_command']} of {h['late_ticks']} late ticks"
                f" within 250 ms of a 10 MB one, {h['huge_reached_callback']} 10 MB ones reached"
                f" the callback (p50"
                f" {h['huge_callback_ms']['p50']:.2f} / max {h['huge_callback_ms']['max']:.2f} ms),"
                f" reply p50 {h['reply_ms']['p50']:.1f} / max "
                f"{h['reply_ms']['max']:.1f} ms"
            )
        print(_line(name, r), flush=True)
        _print_profile(r.get("profile"), r["daemon_cpu_cores"])
        r["targets"] = [{"target": t, "measured": m, "met": ok} for t, m, ok in _targets(name, r)]
        checked += [(name, t, m, ok) for t, m, ok in _targets(name, r)]
        results["cases"][name] = r
    _write(args.out, results)
    if args.profile:
        print("profiled run: targets not checked (py-spy shares the CPU)")
        return
    print("targets:")
    for name, target, measured, ok in checked:
        print(f"  {'ok    ' if ok else 'MISSED'} {name:>8}: {target} (measured {measured})")
    missed = [c for c in checked if not c[3]]
    if missed:
        print(f"{len(missed)} of {len(checked)} targets missed")
        raise SystemExit(1)
    print(f"all {len(checked)} targets met")


def _write(path: str, results: dict) -> None:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=str))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
