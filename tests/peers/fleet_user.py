"""A user's daemon in a process of its own, for tests that SIGKILL it (python -m tests.peers.fleet_user ENDPOINT).

It joins the fleet through the router at ENDPOINT as node "ops" with the person alice, takes lab's
cf1 off, engages it and keeps pointing around until killed; it prints "streaming" once engaged.
"""

from __future__ import annotations

import asyncio
import sys

import numpy as np

from pointd.sim.fleet import FleetRig, remote_robot, sim_user
from tests.peers import wait_until


async def main(endpoint: str) -> None:
    rig = FleetRig()
    rig.endpoint = endpoint  # the parent's router
    ops = await rig.start(rig.config("ops", users=[sim_user("alice", target=(2.0, 0.5, 1.0))],
                                     robots=[remote_robot("r1", "lab/cf1", (2.0, 0.5, 0.0, 0.0))]))  # fmt: skip
    eng = ops.sup.engine.core
    await wait_until(lambda: eng.robots["r1"].pose is not None, 20, "r1 telemetry")
    if eng.robots["r1"].mode.value == "landed":
        await ops.sup.serve("takeoff", {"robot": "r1"})
    await wait_until(lambda: eng.robots["r1"].mode.value == "autonomous", 20, "r1 airborne")
    await wait_until(lambda: not eng.is_stale(eng.users["alice"], ops.sup.clock()), 5, "IMU")
    await ops.sup.serve("engage", {"user": "alice", "robot": "r1"})
    await wait_until(lambda: ops.fleet.remotes["r1"].lease is not None, 5, "lease")
    print("streaming", flush=True)
    k = 0
    while True:
        k += 1
        ops.sup.imus["alice"].person.point_at(np.array([2.0, 0.5 + 0.4 * np.sin(0.8 * k), 1.0]))
        await asyncio.sleep(0.25)


if __name__ == "__main__":
    asyncio.run(main(sys.argv[1]))
