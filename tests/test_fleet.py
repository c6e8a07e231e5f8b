"""The fleet on loopback: a real Zenoh router, three daemons in this process (pointd.sim.fleet).

lab serves cf1, field serves bb1, ops has the person alice and uses both as remote robots.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from pointd.core.types import FlightState
from pointd.runtime.devices import DeviceError
from pointd.sim.fleet import FleetRig, remote_robot, sim_robot, sim_user
from tests.peers import wait_until

pytestmark = pytest.mark.timeout(120)

# cf1's odometry frame {R} sits at (2, 0.5) in alice's {H}; bb1's at (-1, 2) turned 90 deg.
CF1_FRAME = (2.0, 0.5, 0.0, 0.0)
BB1_FRAME = (-1.0, 2.0, 0.0, 90.0)


def pos(member, robot: str) -> np.ndarray:
    return np.asarray(member.fleet.server.robots[robot].pose.position)


def owner(member, robot: str) -> tuple[str, str] | None:
    o = member.fleet.remotes[robot].state["owner"]
    return None if o is None else (o["node"], o["user"])


async def three(rig: FleetRig, *, ops_fleet: dict | None = None, lab_top: dict | None = None):
    lab = await rig.start(rig.config("lab", robots=[sim_robot("cf1")], **(lab_top or {})))
    field = await rig.start(rig.config("field", robots=[sim_robot("bb1")], fleet={"operators": ["boss"]}))
    ops = await rig.start(
        rig.config(
            "ops",
            users=[sim_user("alice", target=(2.0, 0.5, 1.0))],
            robots=[remote_robot("r1", "lab/cf1", CF1_FRAME), remote_robot("r2", "field/bb1", BB1_FRAME)],
            fleet=ops_fleet,
        )
    )
    await wait_until(lambda: ops.sup.engine.core.robots["r1"].pose is not None, 10, "r1 telemetry at ops")
    return lab, field, ops


async def fly(ops, robot: str, server, name: str) -> None:
    """Take a remote robot off from ops and wait until its own daemon sees it hover."""
    await ops.sup.serve("takeoff", {"robot": robot})
    await wait_until(lambda: server.sup.engine.core.robots[name].mode.value == "autonomous", 15, f"{name} airborne")
    await wait_until(lambda: ops.sup.engine.core.robots[robot].mode.value == "autonomous", 5, f"{robot} airborne at ops")


async def engage(ops, robot: str, server, name: str) -> None:
    await wait_until(lambda: not ops.sup.engine.core.is_stale(ops.sup.engine.core.users["alice"], ops.sup.clock()), 5, "fresh IMU")
    await ops.sup.serve("engage", {"user": "alice", "robot": robot})
    await wait_until(lambda: name in server.fleet.server.leases, 5, f"lease of {name}")


async def test_remote_user_flies_a_robot_of_another_daemon():
    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        state = ops.fleet.remotes["r1"].state
        assert state["node"] == "lab" and state["robot"] == "cf1" and state["owner"] is None
        await fly(ops, "r1", lab, "cf1")
        start = pos(lab, "cf1").copy()
        await engage(ops, "r1", lab, "cf1")
        lease = lab.fleet.server.leases["cf1"]
        assert lease.holder == "ops/alice"
        await wait_until(lambda: owner(ops, "r1") == ("ops", "alice"), 5, "owner published")
        # alice points 1 m to the side of where she engaged: cf1 follows on lab's authority
        ops.sup.imus["alice"].person.point_at(np.array([2.0, -0.5, 1.0]))
        await wait_until(lambda: pos(lab, "cf1")[1] < start[1] - 0.3, 15, "cf1 follows alice's pointing")
        assert lab.fleet.server.accepted > 20
        assert lab.fleet.server.rejected == 0
        # release on ops: the lease is given back and cf1 holds where it is
        await ops.sup.serve("release", {"user": "alice"})
        await wait_until(lambda: "cf1" not in lab.fleet.server.leases, 5, "lease released")
        here = pos(lab, "cf1").copy()
        await asyncio.sleep(0.5)
        assert np.linalg.norm(pos(lab, "cf1") - here) < 0.15
        kinds = [e["kind"] for e in lab.fleet.events]
        assert kinds[:2] == ["granted", "released"], kinds


async def test_robot_daemon_geofence_applies_to_remote_setpoints():
    """ops' own fence is wide; lab's is 1.2 m high: cf1 never climbs past lab's fence."""
    async with FleetRig() as rig:
        lab, field, ops = await three(rig, lab_top={"safety": {"geofence_max": [5.0, 5.0, 1.2]}})
        await fly(ops, "r1", lab, "cf1")
        await engage(ops, "r1", lab, "cf1")
        ops.sup.imus["alice"].person.point_at(np.array([2.0, 0.5, 2.4]))
        peak = 0.0
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            peak = max(peak, pos(lab, "cf1")[2])
            await asyncio.sleep(0.02)
        assert lab.fleet.server.gates["cf1"].clipped > 0
        assert peak < 1.2 + 0.1, peak
