"""Several daemons in one process, in one fleet through a Zenoh router on loopback.

`FleetRig` starts an in-process Zenoh router (`zenoh.open` in router mode) and daemons
(Supervisors with a `FleetNode` observer) built from ordinary config tables, so tests, the
`pointd sim fleet` scenario and benchmarks/fleet.py exercise exactly what `pointd run` runs.
`kill()` ends a daemon the way SIGKILL would as far as the fleet can tell (its session vanishes
without a goodbye); `router_down()` / `router_up()` partition everyone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.fleet import FleetNode
from pointd.runtime.sdnotify import Notifier


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def router_config(endpoint: str, tls: dict | None = None, acl: dict | None = None) -> zenoh.Config:
    """A Zenoh router listening on `endpoint` only, scouting off (optionally mTLS and ACL)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        cfg.insert_json5("transport/link/tls", json.dumps(tls))
    if acl is not None:
        cfg.insert_json5("access_control", json.dumps(acl))
    return cfg


def sim_robot(name: str, position: tuple[float, float, float] = (0.0, 0.0, 0.0), **kw: Any) -> dict:
    """A `[[robots]]` table for a simulated robot."""
    return {"name": name, "kind": "sim", "position": list(position), **kw}


def sim_user(name: str, target: tuple[float, float, float] = (2.0, 0.0, 0.0), **imu: Any) -> dict:
    """A `[[users]]` table for a simulated person with a sim IMU pointing at `target`."""
    return {"name": name, "imu": {"kind": "sim", "target": list(target), "lag_s": 0.1, "tremor_deg": 0.2, **imu}}


def remote_robot(name: str, uri: str, frame: tuple[float, float, float, float] | None = None) -> dict:
    """A `[[robots]]` table for a robot of another daemon; `frame` (x, y, z, yaw_deg) is T_hr."""
    t: dict[str, Any] = {"name": name, "kind": "remote", "uri": uri}
    if frame is not None:
        t["frame"] = dict(zip(("x", "y", "z", "yaw_deg"), frame, strict=True))
    return t


@dataclass
class Member:
    """One running daemon of the rig."""

    node: str
    sup: Supervisor
    fleet: FleetNode
    stop: asyncio.Event
    task: asyncio.Task
    data: dict = field(default_factory=dict)


class FleetRig:
    """A router and daemons on 127.0.0.1, all in this event loop."""

    def __init__(self, router_tls: dict | None = None, acl: dict | None = None) -> None:
        self.port = free_port()
        scheme = "tls" if router_tls is not None else "tcp"
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        self._router_tls, self._acl = router_tls, acl
        self.router: zenoh.Session | None = None
        self.members: dict[str, Member] = {}

    async def router_up(self) -> None:
        cfg = router_config(self.endpoint, self._router_tls, self._acl)
        self.router = await asyncio.to_thread(zenoh.open, cfg)

    async def router_down(self) -> None:
        r, self.router = self.router, None
        if r is not None:
            await asyncio.to_thread(r.close)

    def config(self, node: str, *, users: list[dict] = (), robots: list[dict] = (), fleet: dict | None = None, **top: Any) -> dict:  # type: ignore[assignment]
        """A daemon config table in this fleet (no local bus, no recording)."""
        return {
            "node": node,
            "bus": {"enabled": False},
            "recording": {"enabled": False},
            "fleet": {"connect": [self.endpoint], **(fleet or {})},
            "users": list(users),
            "robots": list(robots),
            **top,
        }

    async def start(self, data: dict, *, robots: dict | None = None, on_tick: Callable | None = None) -> Member:
        """Start one daemon from a config table; returns once its tick and fleet session run."""
        cfg = parse_config(data)
        node = FleetNode.from_config(cfg)
        assert node is not None
        sup = Supervisor(cfg, robots=robots, observers=[node], notifier=Notifier({}), on_tick=on_tick)
        stop = asyncio.Event()
        task = asyncio.create_task(sup.run(stop), name=f"daemon:{cfg.node}")
        deadline = time.monotonic() + 20.0
        while not sup.running:
            if task.done():
                task.result()
            if time.monotonic() > deadline:
                raise TimeoutError(f"daemon {cfg.node} did not start")
            await asyncio.sleep(0.01)
        m = Member(cfg.node, sup, node, stop, task, data)
        self.members[cfg.node] = m
        return m

    async def stop(self, node: str) -> None:
        """A clean stop (the daemon's own shutdown)."""
        m = self.members.pop(node)
        m.stop.set()
        await asyncio.wait_for(m.task, 15)

    async def kill(self, node: str) -> None:
        """End a daemon as SIGKILL would, as the fleet sees it: its session is gone, no goodbye."""
        m = self.members.pop(node)
        s, m.fleet.session = m.fleet.session, None
        m.fleet._entities = []
        if s is not None:
            await asyncio.to_thread(s.close)
        m.task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(m.task, 15)

    async def close(self) -> None:
        for node in reversed(list(self.members)):
            with contextlib.suppress(Exception):
                await self.stop(node)
        await self.router_down()

    async def __aenter__(self) -> FleetRig:
        await self.router_up()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


# -- the `pointd sim fleet` scenario ------------------------------------------------------

#: Where each robot's odometry frame {R} sits in each person's {H} (x, y, z, yaw_deg).
_FRAMES = {("alice", "bb1"): (2.0, 0.0, 0.0, 0.0), ("bob", "cf1"): (2.0, 1.0, 0.0, 90.0), ("carol", "bb1"): (-2.0, 0.5, 0.0, 180.0)}


async def _until(pred: Callable[[], object], timeout: float, what: str) -> float:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise ScenarioError(f"{what}: not within {timeout} s")
        await asyncio.sleep(0.01)
    return time.monotonic() - t0


class ScenarioError(RuntimeError):
    """A step of the fleet scenario did not happen."""


async def fleet_scenario(say: Callable[[str], None] = lambda s: None) -> dict:
    """Three daemons through a router: lab (cf1, alice), field (bb1, bob), ops (carol, operator).

    alice flies field's bb1 and bob lab's cf1; alice hands bb1 over to carol; the router goes
    down (a partition): both robots hold within 0.5 s; it returns and bob re-engages cf1."""
    out: dict[str, Any] = {}
    async with FleetRig() as rig:
        def user(name: str, robot: str, remote: str, uri: str) -> tuple[dict, dict]:
            f = _FRAMES[(name, robot)]
            target = (f[0], f[1], 1.0)
            return sim_user(name, target=target), remote_robot(remote, uri, f)

        a_user, a_bb = user("alice", "bb1", "bb1", "field/bb1")
        b_user, b_cf = user("bob", "cf1", "cf1", "lab/cf1")
        c_user, c_bb = user("carol", "bb1", "bb1", "field/bb1")
        lab = await rig.start(rig.config("lab", users=[a_user], robots=[sim_robot("cf1"), {**a_bb, "name": "field.bb1"}]))
        field = await rig.start(rig.config("field", users=[b_user], robots=[sim_robot("bb1"), {**b_cf, "name": "lab.cf1"}], fleet={"operators": ["ops"]}))
        ops = await rig.start(rig.config("ops", users=[c_user], robots=[{**c_bb, "name": "field.bb1"}], fleet={"role": "operator"}))
        say(f"router {rig.endpoint}; daemons lab (cf1, alice), field (bb1, bob), ops (carol)")
        pairs = [(lab, "alice", "field.bb1", field, "bb1"), (field, "bob", "lab.cf1", lab, "cf1")]
        for m, _, remote, _srv, _robot in pairs:
            await _until(lambda m=m, remote=remote: m.sup.engine.core.robots[remote].pose is not None, 15, f"{remote} telemetry")
            await m.sup.serve("takeoff", {"robot": remote})
        for m, u, remote, srv, robot in pairs:
            await _until(lambda m=m, remote=remote: m.sup.engine.core.robots[remote].mode.value == "autonomous", 15, f"{remote} airborne")
            await m.sup.serve("engage", {"user": u, "robot": remote})
            await _until(lambda srv=srv, robot=robot: robot in srv.fleet.server.leases, 5, f"{u} leases {robot}")
            say(f"{u}@{m.node} engaged {robot} of {srv.node}")
        lab.sup.imus["alice"].person.point_at((2.5, -0.6, 1.2))
        field.sup.imus["bob"].person.point_at((1.4, 1.8, 1.3))
        start = {r: srv.fleet.server.robots[r].pose.position for _, _, _, srv, r in pairs}
        await asyncio.sleep(2.0)
        moved = {r: float(sum((a - b) ** 2 for a, b in zip(srv.fleet.server.robots[r].pose.position, start[r], strict=True)) ** 0.5) for _, _, _, srv, r in pairs}
        out["moved_m"] = moved
        say("both follow their operator: " + ", ".join(f"{r} moved {d:.2f} m" for r, d in moved.items()))
        # handover: alice releases, carol engages bb1
        await lab.sup.serve("release", {"user": "alice"})
        await _until(lambda: "bb1" not in field.fleet.server.leases, 5, "alice's lease released")
        await _until(lambda: not ops.sup.engine.core.is_stale(ops.sup.engine.core.users["carol"], ops.sup.clock()), 5, "carol's IMU")
        await _until(lambda: ops.sup.engine.core.robots["field.bb1"].mode.value == "autonomous", 5, "bb1 seen hovering at ops")
        await ops.sup.serve("engage", {"user": "carol", "robot": "field.bb1"})
        await _until(lambda: field.fleet.server.leases.get("bb1") is not None and field.fleet.server.leases["bb1"].holder == "ops/carol", 5, "carol leases bb1")
        out["handover"] = "alice@lab -> carol@ops"
        say("handover: alice released bb1, carol engaged it")
        await asyncio.sleep(0.5)
        # partition: the router goes down
        t0 = time.monotonic()
        await rig.router_down()
        holds = {}
        for srv, r in ((lab, "cf1"), (field, "bb1")):
            await _until(lambda srv=srv, r=r: r in srv.fleet.server.last_hold and srv.fleet.server.last_hold[r] > t0, 3, f"{r} holds")
            holds[r] = srv.fleet.server.last_hold[r] - t0
        out["hold_after_partition_s"] = holds
        say("partition: " + ", ".join(f"{r} held after {1000 * h:.0f} ms" for r, h in holds.items()))
        await asyncio.sleep(0.5)
        await rig.router_up()
        await _until(lambda: field.sup.engine.core.users["bob"].robot is None, 10, "bob must re-engage")
        await _until(lambda: field.sup.engine.core.robots["lab.cf1"].mode.value == "autonomous", 15, "cf1 back at field")
        await _until(lambda: not field.sup.engine.core.is_stale(field.sup.engine.core.users["bob"], field.sup.clock()), 5, "bob's IMU")
        await field.sup.serve("engage", {"user": "bob", "robot": "lab.cf1"})
        await _until(lambda: "cf1" in lab.fleet.server.leases, 5, "bob re-engaged cf1")
        say("router back: bob re-engaged cf1")
        out["events"] = {m.node: [e["kind"] for e in m.fleet.events] for m in (lab, field, ops)}
    return out


def run_fleet_cli(json_out: bool) -> int:
    """`pointd sim fleet`: run the scenario, print its steps (or JSON); 0 when every step held."""
    logging.getLogger("pointd.runtime").setLevel(logging.ERROR)
    say = (lambda s: None) if json_out else print
    try:
        out = asyncio.run(fleet_scenario(say))
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback
        print(f"fleet scenario failed: {exc}", file=sys.stderr)
        return 1
    ok = all(h < 0.5 for h in out["hold_after_partition_s"].values())
    if json_out:
        print(json.dumps({**out, "ok": ok}, indent=2))
    else:
        print("ok" if ok else "FAILED: a robot held later than 0.5 s")
    return 0 if ok else 1
