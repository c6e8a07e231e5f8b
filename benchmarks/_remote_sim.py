"""Simulated devices in a process of their own, reached over a loopback UDP socket.

Why: a benchmark that runs the simulated wearables and robots inside the daemon's process
charges the daemon for the simulators (a person model and a robot integrator per device, 50
times a second). Real devices cost the daemon what their drivers cost: a datagram or a BLE
notification to decode and hand to the sink. Here the simulators run in a worker process
(`SimWorker`, `python -m benchmarks._remote_sim`) and the daemon sees `RemoteImu` /
`RemoteRobot`: devices that decode one datagram per sample or pose (fixed `struct` layouts,
like a driver's wire format) and send setpoints and commands back the same way.

Datagrams (little endian; `i` is the device's index in the user or robot list):
  worker -> daemon  b"S" i t qw qx qy qz              sample
                    b"P" i t x y z yaw               pose
                    b"E" i pickle((kind, obj))       link, battery, button, flight state
                    b"R" id pickle(error | None)     reply to a command
  daemon -> worker  b"H" i                           an IMU (b"h": a robot) connects: start it
                    b"T" i t x y z yaw               setpoint (latest wins)
                    b"C" id i pickle((method, args)) command (takeoff, land, hover, ...)
The rare messages are pickled: both ends are this benchmark on one machine.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import math
import pickle
import socket
import struct
import sys
import time
from typing import Any

from benchmarks._priority import as_hardware
from pointd.core.types import Pose, Sample, Setpoint
from pointd.runtime.devices import DeviceError

_SAMPLE = struct.Struct("<cHddddd")
_POSE = struct.Struct("<cHddddd")
_SETPOINT = struct.Struct("<cHddddd")
_HEAD = struct.Struct("<cH")
_CMD = struct.Struct("<cIH")


# ----------------------------------------------------------------------------- daemon side


class RemoteFleet(asyncio.DatagramProtocol):
    """The daemon's end: one UDP socket for every remote device, demultiplexed by index."""

    def __init__(self, users: list[str], robots: list[str]) -> None:
        self.imus = [RemoteImu(self, i, n) for i, n in enumerate(users)]
        self.robots = [RemoteRobot(self, i, n) for i, n in enumerate(robots)]
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: tuple[str, int] | None = None
        self._replies: dict[int, asyncio.Future] = {}
        self._ids = itertools.count(1)
        self.datagrams = 0

    async def open(self) -> tuple[str, int]:
        """Bind on loopback; returns our address for the worker (then set `peer`)."""
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            lambda: self, local_addr=("127.0.0.1", 0)
        )
        return self.transport.get_extra_info("sockname")[:2]

    def datagram_received(self, data: bytes, addr: Any) -> None:  # noqa: ANN401
        self.datagrams += 1
        kind = data[:1]
        if kind == b"S":
            _, i, t, w, x, y, z = _SAMPLE.unpack(data)
            sink = self.imus[i].sink
            if sink is not None:
                sink.on_sample(Sample(t, (w, x, y, z)))
        elif kind == b"P":
            _, i, t, x, y, z, yaw = _POSE.unpack(data)
            sink = self.robots[i].sink
            if sink is not None:
                sink.on_pose(Pose(t, (x, y, z), yaw))
        elif kind == b"E":
            _, i = _HEAD.unpack_from(data)
            who, what, obj = pickle.loads(data[_HEAD.size :])
            dev = (self.imus if who == "imu" else self.robots)[i]
            if dev.sink is not None:
                getattr(dev.sink, what)(obj)
        elif kind == b"R":
            (rid,) = struct.unpack_from("<I", data, 1)
            fut = self._replies.pop(rid, None)
            if fut is not None and not fut.done():
                fut.set_result(pickle.loads(data[5:]))

    def send(self, data: bytes) -> None:
        """One datagram to the worker."""
        if self.transport is not None:
            self.transport.sendto(data, self.peer)

    async def call(self, robot: int, method: str, *args: object) -> None:
        """Run a command on the worker's device; raises DeviceError with its reason."""
        rid = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._replies[rid] = fut
        self.send(_CMD.pack(b"C", rid, robot) + pickle.dumps((method, args)))
        error = await asyncio.wait_for(fut, 5.0)
        if error is not None:
            raise DeviceError(error)


class _Remote:
    def __init__(self, fleet: RemoteFleet, index: int, name: str) -> None:
        self.fleet = fleet
        self.index = index
        self.name = name
        self.sink: Any = None

    async def run(self, sink: Any) -> None:  # noqa: ANN401
        """Start the worker's device, deliver what it sends until cancelled."""
        self.sink = sink
        self.fleet.send(_HEAD.pack(self.hello, self.index))
        try:
            await asyncio.Event().wait()
        finally:
            self.sink = None


class RemoteImu(_Remote):
    """A wearable simulated in the worker (ImuSource)."""

    hello = b"H"

    async def set_led(self, led: object) -> None:
        """Accepted (the simulated bracelet has nothing to light)."""

    async def vibrate(self, haptic: object) -> None:
        """Accepted (the simulated bracelet has nothing to shake)."""


class RemoteRobot(_Remote):
    """A vehicle simulated in the worker (Robot)."""

    hello = b"h"

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """One datagram per setpoint, as a radio driver would send."""
        x, y, z = setpoint.position
        yaw = math.nan if setpoint.yaw is None else setpoint.yaw
        self.fleet.send(_SETPOINT.pack(b"T", self.index, setpoint.t, x, y, z, yaw))

    async def takeoff(self, height: float) -> None:
        """Take off in the worker."""
        await self.fleet.call(self.index, "takeoff", height)

    async def land(self) -> None:
        """Land in the worker."""
        await self.fleet.call(self.index, "land")

    async def hover(self) -> None:
        """Hover in the worker."""
        await self.fleet.call(self.index, "hover")

    async def jump(self) -> None:
        """Jump in the worker."""
        await self.fleet.call(self.index, "jump")

    async def set_led(self, led: object) -> None:
        """LED in the worker."""
        await self.fleet.call(self.index, "set_led", led)

    async def emergency_stop(self) -> None:
        """Motors off in the worker."""
        await self.fleet.call(self.index, "emergency_stop")


# ----------------------------------------------------------------------------- worker side


class _Out:
    """A sink in the worker that turns deliveries into datagrams to the daemon."""

    def __init__(self, sock: socket.socket, addr: tuple[str, int], who: str, index: int) -> None:
        self.sock, self.addr, self.who, self.index = sock, addr, who, index

    def _event(self, what: str, obj: object) -> None:
        head = _HEAD.pack(b"E", self.index)
        self.sock.sendto(head + pickle.dumps((self.who, what, obj)), self.addr)

    def on_sample(self, s: Sample) -> None:
        w, x, y, z = (float(v) for v in s.q)
        self.sock.sendto(_SAMPLE.pack(b"S", self.index, s.t, w, x, y, z), self.addr)

    def on_pose(self, p: Pose) -> None:
        x, y, z = (float(v) for v in p.position)
        self.sock.sendto(_POSE.pack(b"P", self.index, p.t, x, y, z, float(p.yaw)), self.addr)

    def on_button(self, e: object) -> None:
        self._event("on_button", e)

    def on_link(self, s: object) -> None:
        self._event("on_link", s)

    def on_battery(self, b: object) -> None:
        self._event("on_battery", b)

    def on_flight_state(self, s: object) -> None:
        self._event("on_flight_state", s)


class _WorkerProtocol(asyncio.DatagramProtocol):
    def __init__(self, imus: list, robots: list, sock: socket.socket, addr: tuple[str, int]) -> None:
        self.imus, self.robots, self.sock, self.addr = imus, robots, sock, addr
        self.tasks: list[asyncio.Task] = []

    def datagram_received(self, data: bytes, addr: Any) -> None:  # noqa: ANN401
        if data[:1] in (b"H", b"h"):
            _, i = _HEAD.unpack(data)
            who, devs = ("imu", self.imus) if data[:1] == b"H" else ("robot", self.robots)
            out = _Out(self.sock, self.addr, who, i)
            self.tasks.append(asyncio.ensure_future(devs[i].run(out)))
        elif data[:1] == b"T":
            _, i, t, x, y, z, yaw = _SETPOINT.unpack(data)
            self.robots[i].send_setpoint(
                Setpoint(time.monotonic(), (x, y, z), None if math.isnan(yaw) else yaw)
            )
        elif data[:1] == b"C":
            _, rid, i = _CMD.unpack_from(data)
            method, args = pickle.loads(data[_CMD.size :])
            asyncio.ensure_future(self._run(rid, getattr(self.robots[i], method)(*args)))

    async def _run(self, rid: int, aw: Any) -> None:  # noqa: ANN401
        try:
            await aw
            error = None
        except Exception as exc:  # noqa: BLE001 - the reason goes back to the daemon
            error = str(exc)
        self.sock.sendto(struct.pack("<cI", b"R", rid) + pickle.dumps(error), self.addr)


async def _warm_up() -> None:
    """Fly a throwaway robot once so that first-use imports and set-up are paid here, not
    by the first take-off of the run (which stalled every stream for up to half a second,
    long enough for the daemon to call the wearables stale)."""
    from pointd.sim.devices import create_robot

    robot = create_robot({"name": "warm-up"})
    t0 = time.monotonic()
    robot.robot.step(t0)
    await robot.takeoff(1.0)
    for k in range(1, 200):
        robot.robot.step(t0 + 0.02 * k)
    await robot.jump()
    await robot.hover()
    await robot.land()


async def run_worker(config: dict, daemon: tuple[str, int], sock: socket.socket) -> None:
    """Serve the config's sim devices to `daemon` (each starts at its hello) until stdin
    closes."""
    from pointd.sim.devices import create_imu, create_robot

    await _warm_up()
    users = [dict(u["imu"], name=u["name"]) for u in config["users"]]
    imus = [create_imu(u) for u in users]
    robots = [create_robot(r) for r in config["robots"]]
    loop = asyncio.get_running_loop()
    proto = _WorkerProtocol(imus, robots, sock, daemon)
    await loop.create_datagram_endpoint(lambda: proto, sock=sock)
    await loop.run_in_executor(None, sys.stdin.read)
    tasks = proto.tasks
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


class SimWorker:
    """The worker process, started from the benchmark; `stop()` returns its CPU seconds."""

    def __init__(self, config: dict, daemon: tuple[str, int]) -> None:
        import subprocess

        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks._remote_sim", json.dumps(config), daemon[0],
             str(daemon[1])],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        host, port = self.proc.stdout.readline().split()
        self.address = (host, int(port))

    def cpu_seconds(self) -> float:
        """User + system CPU the worker has used so far (from /proc)."""
        return proc_cpu(self.proc.pid)

    def stop(self) -> None:
        """Close its stdin and wait for it."""
        self.proc.communicate("", timeout=30)


def proc_cpu(pid: int) -> float:
    """User + system CPU seconds of process `pid` (Linux /proc)."""
    import os

    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_rss_mb(pid: int) -> float:
    """Resident memory of process `pid` in MB (Linux /proc VmRSS)."""
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("host")
    ap.add_argument("port", type=int)
    args = ap.parse_args()
    as_hardware()  # it stands for wearables and drones, which do not share the daemon's CPU
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    host, port = sock.getsockname()
    print(host, port, flush=True)
    asyncio.run(run_worker(json.loads(args.config), (args.host, args.port), sock))


if __name__ == "__main__":
    main()
