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
import socket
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
