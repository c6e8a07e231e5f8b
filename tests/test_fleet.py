"""The fleet on loopback: a real Zenoh router, three daemons in this process (pointd.sim.fleet).

lab serves cf1, field serves bb1, ops has the person alice and uses both as remote robots.
"""

from __future__ import annotations

import asyncio
import json
import math
import time

import numpy as np
import pytest
import zenoh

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

    def connected() -> bool:  # a take-off is refused, truthfully, while the link is connecting
        link = ops.sup.engine.core.robots[robot].link
        return link is not None and link.state.value == "connected"

    await wait_until(connected, 15, f"{robot}'s link at ops")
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


async def test_1000_simultaneous_engage_races_end_with_exactly_one_owner():
    """ops and field ask lab for cf1 at the same instant, 1000 times: one lease each time."""
    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        a, b = ops.fleet, field.fleet
        key = ops.fleet.remotes["r1"].key("ctl", "acquire")
        wins = {"ops": 0, "field": 0}
        for i in range(1000):
            replies = await asyncio.gather(
                a.query(key, {"node": "ops", "user": "alice"}),
                b.query(key, {"node": "field", "user": "bob"}),
                return_exceptions=True,
            )
            granted = [r for r in replies if isinstance(r, dict)]
            refused = [r for r in replies if isinstance(r, DeviceError)]
            assert len(granted) == 1 and len(refused) == 1, (i, replies)
            assert "is held by" in str(refused[0])
            holder = granted[0]["holder"].split("/")[0]
            wins[holder] += 1
            assert lab.fleet.server.leases["cf1"].holder == granted[0]["holder"]
            await (a if holder == "ops" else b).query(
                key.replace("acquire", "release"), {"lease": granted[0]["lease"]}
            )
            assert "cf1" not in lab.fleet.server.leases
        assert sum(wins.values()) == 1000


async def test_handover_and_operator_takeover():
    async with FleetRig() as rig:
        lab, field, ops = await three(rig, ops_fleet={})
        boss = await rig.start(rig.config("boss", users=[sim_user("carol")], robots=[remote_robot("b2", "field/bb1", BB1_FRAME)]))
        await fly(ops, "r2", field, "bb1")
        await engage(ops, "r2", field, "bb1")
        # without the operator role an acquire is refused while alice holds it
        rr = boss.fleet.remotes["b2"]
        with pytest.raises(DeviceError, match="held by ops/alice"):
            await rr.acquire("carol")
        # boss has the operator role on field: `engage` with takeover, logged, alice feels it
        await wait_until(lambda: boss.sup.engine.core.robots["b2"].mode.value == "autonomous", 5, "b2 seen hovering")
        await wait_until(lambda: not boss.sup.engine.core.is_stale(boss.sup.engine.core.users["carol"], boss.sup.clock()), 5, "carol's IMU")
        await boss.sup.serve("engage", {"user": "carol", "robot": "b2", "takeover": True})
        await wait_until(lambda: "bb1" in field.fleet.server.leases and field.fleet.server.leases["bb1"].holder == "boss/carol", 5, "takeover")
        assert field.fleet.server.leases["bb1"].holder == "boss/carol"
        await wait_until(lambda: ops.sup.engine.core.users["alice"].robot is None, 5, "alice released")
        assert any(e["kind"] == "lease_lost" and "taken_over" in e["reason"] for e in ops.fleet.events)
        assert ops.fleet.remotes["r2"].lease is None
        # handover back: carol releases (pointctl release on boss), alice engages again
        await boss.sup.serve("release", {"user": "carol"})
        await wait_until(lambda: "bb1" not in field.fleet.server.leases, 5, "carol's lease released")
        await engage(ops, "r2", field, "bb1")
        assert field.fleet.server.leases["bb1"].holder == "ops/alice"
        kinds = [e["kind"] for e in field.fleet.events]
        assert kinds == ["granted", "taken_over", "granted", "released", "granted"], kinds


@pytest.mark.parametrize("fault", ["kill", "router"])
async def test_setpoints_stop_robot_holds_within_half_a_second(fault):
    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        await fly(ops, "r1", lab, "cf1")
        await engage(ops, "r1", lab, "cf1")
        ops.sup.imus["alice"].person.point_at(np.array([2.0, -0.5, 1.0]))
        await wait_until(lambda: lab.fleet.server.accepted > 10, 5, "streaming")
        t0 = time.monotonic()
        if fault == "kill":
            await rig.kill("ops")
        else:
            await rig.router_down()
        await wait_until(lambda: "cf1" in lab.fleet.server.last_hold, 3, "hold")
        held_after = lab.fleet.server.last_hold["cf1"] - t0
        assert held_after < 0.5, held_after
        assert "cf1" not in lab.fleet.server.leases
        await wait_until(lambda: lab.sup.robots["cf1"].inner.robot.flight_state == FlightState.FLYING, 2, "hovering")
        here = pos(lab, "cf1").copy()
        await asyncio.sleep(0.6)
        assert np.linalg.norm(pos(lab, "cf1") - here) < 0.1  # holds, does not follow old data
        if fault == "router":
            await rig.router_up()
            await wait_until(lambda: ops.sup.engine.core.users["alice"].robot is None, 5, "alice must re-engage")
            await wait_until(lambda: ops.fleet.remotes["r1"].state_rx > time.monotonic() - 0.2, 10, "state again")
            assert ops.fleet.remotes["r1"].lease is None
            await wait_until(lambda: ops.sup.engine.core.robots["r1"].mode.value == "autonomous", 10, "r1 back")
            await engage(ops, "r1", lab, "cf1")  # re-engage works after the partition


async def test_restarted_daemons_rejoin_without_a_jump():
    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        await fly(ops, "r1", lab, "cf1")
        sim = lab.sup.robots["cf1"].inner  # the vehicle outlives its daemon
        here = np.asarray(sim.robot.true_position).copy()
        # the user's daemon restarts: the robot is adopted hovering, nothing moves it
        await rig.stop("ops")
        ops = await rig.start(ops.data)
        await wait_until(lambda: ops.sup.engine.core.robots["r1"].mode.value == "autonomous", 10, "adopted")
        await asyncio.sleep(0.5)
        assert np.linalg.norm(sim.robot.true_position - here) < 0.1
        # the robot's daemon restarts (SIGKILL): same vehicle, new epoch, it stays where it is
        await rig.kill("lab")
        lab = await rig.start(lab.data, robots={"cf1": sim})
        await wait_until(lambda: lab.sup.engine.core.robots["cf1"].mode.value == "autonomous", 10, "lab adopts cf1")
        await wait_until(lambda: ops.fleet.remotes["r1"].epoch == lab.fleet.epoch, 10, "new epoch seen")
        await asyncio.sleep(0.5)
        assert np.linalg.norm(sim.robot.true_position - here) < 0.1
        await engage(ops, "r1", lab, "cf1")
        assert lab.fleet.server.leases["cf1"].holder == "ops/alice"


async def test_pointd_sim_fleet_scenario():
    from pointd.sim.fleet import fleet_scenario

    lines: list[str] = []
    out = await fleet_scenario(lines.append)
    assert all(h < 0.5 for h in out["hold_after_partition_s"].values()), out
    assert min(out["moved_m"].values()) > 0.2
    assert out["events"]["field"][:3] == ["granted", "released", "granted"], out["events"]
    assert "revoked" in out["events"]["lab"] and "hold" in out["events"]["lab"]
    assert lines[-1] == "router back: bob re-engaged cf1"


async def test_pointctl_status_fleet_lists_daemons_robots_and_owners():
    from click.testing import CliRunner

    from pointd.cli.pointctl import cli

    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        await fly(ops, "r1", lab, "cf1")
        await engage(ops, "r1", lab, "cf1")
        await asyncio.sleep(1.1)  # one summary period
        res = await asyncio.to_thread(CliRunner().invoke, cli, ["--connect", rig.endpoint, "status", "--fleet"])
        assert res.exit_code == 0, res.output
        lines = res.output.splitlines()
        assert any(ln.startswith("daemon ops: users alice (following -> r1)") for ln in lines), lines
        assert any(ln.startswith("robot lab/cf1: autonomous (flying)") and ln.endswith("owner ops/alice") for ln in lines), lines
        assert any(ln.startswith("robot field/bb1: landed") and ln.endswith("owner free") for ln in lines), lines
    res = await asyncio.to_thread(CliRunner().invoke, cli, ["--connect", rig.endpoint, "--timeout", "1", "status", "--fleet"])
    assert res.exit_code == 3 and "Traceback" not in res.output


def test_fleet_config_errors_name_the_key_and_the_default_has_no_fleet():
    from pointd.runtime.config import ConfigError, build_robots, load_config, parse_config
    from pointd.runtime.fleet import FleetNode

    assert FleetNode.from_config(load_config("config/sim.toml")) is None  # the default is unchanged
    base = {"node": "n", "robots": [{"name": "x", "kind": "remote", "uri": "lab/cf1"}]}
    for fleet, msg in [
        ({}, "fleet.connect: the fleet router's endpoint is needed"),
        ({"connect": ["tcp/127.0.0.1:1"], "hold_after_s": 0.9}, "fleet.hold_after_s: must be a number in [0.05, 0.45]"),
        ({"connect": ["tcp/127.0.0.1:1"], "tls_cert": "a.pem"}, "fleet.tls_cert: a certificate needs its key"),
        ({"connect": ["tcp/127.0.0.1:1"], "colour": 1}, "fleet.colour: unknown key"),
        ({"connect": ["tcp/127.0.0.1:1"], "discover": "yes"}, "fleet.discover: must be true or false, got 'yes'"),
    ]:
        with pytest.raises(ConfigError) as err:
            parse_config({**base, "fleet": fleet})
        assert str(err.value).startswith(msg), str(err.value)
    cfg = parse_config({**base, "robots": [{"name": "x", "kind": "remote", "uri": "lab"}]})
    with pytest.raises(ConfigError, match=r"robots\[0\]\.uri: must be '<node>/<robot>'"):
        build_robots(cfg)


async def test_sigkill_of_the_user_daemon_process_holds_the_robot_within_half_a_second():
    import os
    import signal
    import sys
    from pathlib import Path

    async with FleetRig() as rig:
        lab = await rig.start(rig.config("lab", robots=[sim_robot("cf1")]))
        root = Path(__file__).resolve().parents[1]
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.peers.fleet_user", rig.endpoint, cwd=root,
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
        )  # fmt: skip
        try:
            line = await asyncio.wait_for(proc.stdout.readline(), 60)
            assert line.strip() == b"streaming"
            await wait_until(lambda: lab.fleet.server.accepted > 20, 10, "remote setpoints")
            assert lab.fleet.server.leases["cf1"].holder == "ops/alice"
            t0 = time.monotonic()
            os.kill(proc.pid, signal.SIGKILL)
            await wait_until(lambda: lab.fleet.server.last_hold.get("cf1", 0.0) > t0, 3, "hold")
            held_after = lab.fleet.server.last_hold["cf1"] - t0
            print(f"held {1000 * held_after:.0f} ms after SIGKILL")
            assert held_after < 0.5, held_after
            assert "cf1" not in lab.fleet.server.leases
        finally:
            if proc.returncode is None:
                proc.kill()
            await proc.wait()


async def test_keep_out_around_a_person_of_a_third_daemon():
    """bob (at field) stands where alice (at ops) points cf1: lab keeps cf1 out of bob's cylinder."""
    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        alice_r = np.array([-2.0, -0.5])  # alice in cf1's {R} (CF1_FRAME)
        radius = math.hypot(2.0, 0.5)  # her cylinder through cf1 at the origin of {R}
        ang = math.atan2(0.5, 2.0) - 0.5
        bob_r = alice_r + radius * np.array([math.cos(ang), math.sin(ang)])
        bob = await rig.start(rig.config("crew", users=[sim_user("bob")],
                                         robots=[remote_robot("c1", "lab/cf1", (-bob_r[0], -bob_r[1], 0.0, 0.0))]))  # fmt: skip
        await wait_until(lambda: any("crew" in k for k in lab.fleet.server.people["cf1"]), 5, "bob's position at lab")
        await fly(ops, "r1", lab, "cf1")
        await engage(ops, "r1", lab, "cf1")
        ops.sup.imus["alice"].person.point_at(np.array([bob_r[0] + 2.0, bob_r[1] + 0.5, 1.0]))
        keep_out = lab.sup.config.engine.safety.keep_out_radius
        closest = math.inf
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:
            closest = min(closest, float(np.hypot(*(pos(lab, "cf1")[:2] - bob_r))))
            await asyncio.sleep(0.02)
        assert lab.fleet.server.gates["cf1"].clipped > 0
        assert closest > keep_out - 0.1, (closest, keep_out)
        assert bob.fleet.remotes["c1"].people  # crew reports bob for cf1


async def test_pointctl_watch_fleet_redraws_as_leases_change():
    """A real pointctl process watches the fleet: cf1 free, then owned by ops/alice after the
    engage, then free again after the release; a daemon that stops vanishes with its robots."""
    import os
    import signal
    import sys
    from pathlib import Path

    async with FleetRig() as rig:
        lab, field, ops = await three(rig)
        root = Path(__file__).resolve().parents[1]
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", "from pointd.cli.pointctl import main; main()", "--connect", rig.endpoint, "watch", "--fleet", "--rate", "20",
            cwd=root, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        frames: list[list[str]] = []

        async def frame_where(pred, what: str) -> list[str]:
            deadline = time.monotonic() + 20
            lines: list[str] = []
            while time.monotonic() < deadline:
                line = (await asyncio.wait_for(proc.stdout.readline(), 20)).decode()
                assert line, (await proc.stderr.read()).decode()
                if line.strip():
                    lines.append(line.rstrip("\n"))
                    continue
                frames.append(lines)  # a blank line ends a frame when stdout is not a terminal
                if pred(lines):
                    return lines
                lines = []
            raise AssertionError(f"no frame with {what}: {frames[-3:]}")

        def robot(lines: list[str], name: str) -> str:
            return next((ln for ln in lines if ln.startswith(f"robot {name}: ")), "")

        try:
            first = await frame_where(lambda ls: robot(ls, "lab/cf1").endswith("owner free"), "cf1 free")
            assert first[0] == "fleet: 3 daemons, 2 robots", first
            assert any(ln.startswith("daemon ops: users alice") and "remote r1=lab/cf1, r2=field/bb1" in ln for ln in first), first
            await fly(ops, "r1", lab, "cf1")
            await engage(ops, "r1", lab, "cf1")
            owned = await frame_where(lambda ls: robot(ls, "lab/cf1").endswith("owner ops/alice"), "cf1 owned by ops/alice")
            assert robot(owned, "lab/cf1").startswith("robot lab/cf1: autonomous (flying)"), owned
            assert any(ln.startswith("event lab/cf1: granted") and "holder ops/alice" in ln for ln in owned), owned
            await ops.sup.serve("release", {"user": "alice"})
            freed = await frame_where(lambda ls: robot(ls, "lab/cf1").endswith("owner free"), "cf1 free again")
            assert any(ln.startswith("event lab/cf1: released") for ln in freed), freed
            await rig.stop("field")
            gone = await frame_where(lambda ls: ls[0] == "fleet: 2 daemons, 1 robots", "field gone")
            assert not robot(gone, "field/bb1") and not any(ln.startswith("daemon field") for ln in gone), gone
        finally:
            if proc.returncode is None:
                os.kill(proc.pid, signal.SIGINT)
            rc = await asyncio.wait_for(proc.wait(), 20)
        assert rc == 0, rc
        assert b"Traceback" not in await proc.stderr.read()


async def test_pointctl_watch_fleet_without_daemons_says_so_in_one_line():
    from click.testing import CliRunner

    from pointd.cli.pointctl import cli

    async with FleetRig() as rig:  # a router, no daemon
        res = await asyncio.to_thread(CliRunner().invoke, cli, ["--connect", rig.endpoint, "--timeout", "1", "watch", "--fleet"])
    assert res.exit_code == 3, res.output
    assert res.output.strip().splitlines() == [f"no fleet daemon's liveliness token seen within 2.0 s at {rig.endpoint}"]
    res = await asyncio.to_thread(CliRunner().invoke, cli, ["--connect", rig.endpoint, "watch", "--fleet", "--rate", "0"])
    assert res.exit_code == 2 and "--rate must be positive" in res.output


async def test_discovery_adds_every_robot_of_the_fleet_and_forgets_one_that_leaves():
    """ops configures no robot, only `discover = true`: lab's cf1 and field's bb1 appear as
    lab.cf1 and field.bb1 and fly through ops like configured remote robots; when field stops,
    field.bb1 is forgotten; when it comes back, found again. lab (discover off) adds nothing."""
    async with FleetRig() as rig:
        lab = await rig.start(rig.config("lab", robots=[sim_robot("cf1")]))
        await rig.start(rig.config("field", robots=[sim_robot("bb1")]))
        ops = await rig.start(rig.config("ops", users=[sim_user("alice")], fleet={"discover": True}))
        robots = ops.sup.engine.core.robots
        await wait_until(lambda: {"lab.cf1", "field.bb1"} <= set(robots), 10, "both robots discovered at ops")
        assert set(lab.sup.engine.core.robots) == {"cf1"}
        assert ops.fleet.remotes["lab.cf1"].node == "lab" and ops.fleet.remotes["lab.cf1"].robot == "cf1"
        await fly(ops, "lab.cf1", lab, "cf1")
        await wait_until(lambda: "lab.cf1" in ops.fleet.server.summary()["remotes"], 5, "listed in ops's summary")
        await rig.stop("field")
        await wait_until(lambda: "field.bb1" not in robots, 10, "field.bb1 forgotten")
        assert "field.bb1" not in ops.sup.robots and "field.bb1" not in ops.fleet.remotes
        assert [e["robot"] for e in ops.fleet.events if e["kind"] == "forgotten"] == ["field.bb1"]
        await rig.start(rig.config("field", robots=[sim_robot("bb1")]))
        await wait_until(lambda: "field.bb1" in robots and robots["field.bb1"].pose is not None, 15, "field.bb1 found again")
        assert robots["lab.cf1"].mode.value == "autonomous"  # the other one flew on meanwhile


async def test_a_discovered_robot_whose_daemon_dies_while_engaged_holds_then_is_forgotten():
    """alice at ops flies the discovered lab.cf1; lab is killed: ops releases alice (the fleet
    link goes stale) and only then forgets lab.cf1, with no error in its tick."""
    async with FleetRig() as rig:
        lab = await rig.start(rig.config("lab", robots=[sim_robot("cf1")]))
        ops = await rig.start(rig.config("ops", users=[sim_user("alice", target=(2.0, 0.5, 1.0))], fleet={"discover": True}))
        robots = ops.sup.engine.core.robots
        await wait_until(lambda: "lab.cf1" in robots and robots["lab.cf1"].pose is not None, 10, "lab.cf1 discovered")
        await fly(ops, "lab.cf1", lab, "cf1")
        robots["lab.cf1"].frames["alice"] = CF1_FRAME  # what localizing would find (yaw 0)
        await wait_until(lambda: not ops.sup.engine.core.is_stale(ops.sup.engine.core.users["alice"], ops.sup.clock()), 5, "fresh IMU")
        await ops.sup.serve("engage", {"user": "alice", "robot": "lab.cf1"})
        await wait_until(lambda: "cf1" in lab.fleet.server.leases, 5, "lease of cf1")
        alice = ops.sup.engine.core.users["alice"]
        seen_engaged_when_gone = []

        def watch(*_: object) -> None:
            if "lab.cf1" in ops.fleet._gone:
                seen_engaged_when_gone.append(alice.robot)

        ops.sup.on_tick = watch
        await rig.kill("lab")
        await wait_until(lambda: "lab.cf1" not in robots, 10, "lab.cf1 forgotten")
        assert alice.robot is None and "lab.cf1" not in ops.sup.robots
        assert "lab.cf1" in seen_engaged_when_gone  # it was still engaged when its token went: kept until released
        assert ops.sup.tick_errors == 0


async def test_a_10_mb_setpoint_is_dropped_inside_zenoh_and_the_lease_flies_on():
    # A fleet member's session reassembles at most MAX_FLEET_MESSAGE_BYTES: a 10 MB put on a
    # setpoint key never reaches the subscriber (before, it was copied into Python and counted
    # rejected); the holder's setpoints, over the same router, go on being applied.
    async with FleetRig() as rig:
        lab, _field, ops = await three(rig)
        await fly(ops, "r1", lab, "cf1")
        await engage(ops, "r1", lab, "cf1")
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([rig.endpoint]))
        intruder = await asyncio.to_thread(zenoh.open, cfg)
        try:
            server = lab.fleet.server
            setpoint = "pointd/lab/fleet/robots/cf1/setpoint"
            await asyncio.to_thread(intruder.put, setpoint, b'{"pad": "' + b"x" * 10_000_000 + b'"}')
            # small: reaches it, refused. Sent blocking, since the intruder's own queue may still
            # hold the 10 MB one's fragments and a put that may drop (the default) is then lost
            # before the wire: that is the sender's congestion, not the receiver's cap under test
            await asyncio.to_thread(intruder.put, setpoint, b"{}",
                                    congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
            await wait_until(lambda: server.rejected >= 1, 10, "the small bogus setpoint rejected")
            accepted = server.accepted
            await wait_until(lambda: server.accepted > accepted + 10, 10, "alice's setpoints applied")
            assert server.rejected == 1
            assert server.leases["cf1"].holder == "ops/alice"
        finally:
            await asyncio.to_thread(intruder.close)
