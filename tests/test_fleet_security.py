"""Fleet security on loopback: mTLS with a fleet CA and the router's access control.

A router with its own certificate requires client certificates from the fleet CA; its ACL
(pointd.runtime.fleet.fleet_access_control) lets each daemon speak only for itself and
dashboards only read. Certificates are made with `cryptography` (tests.test_security).
"""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric import ec

from pointd.runtime.devices import DeviceError
from pointd.runtime.fleet import FleetJoinError, fleet_access_control, fleet_key
from pointd.runtime.security import tls_section
from pointd.sim.fleet import FleetRig, remote_robot, sim_robot, sim_user
from tests.peers import wait_until
from tests.test_security import _cert, _name, _write

pytestmark = pytest.mark.timeout(120)
DAEMONS = ("lab", "field", "ops")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fleet-pki")
    cas = {}
    for stem in ("ca", "otherca"):
        k = ec.generate_private_key(ec.SECP256R1())
        _write(folder, stem, _cert(stem, (k, _name(stem)), k.public_key(), ca=True))
        cas[stem] = (k, _name(stem))
    for stem, cn, ca in [("router", "fleet-router", "ca"), *((d, d, "ca") for d in DAEMONS),
                         ("dash", "dash-1", "ca"), ("impostor", "ops", "otherca")]:  # fmt: skip
        k = ec.generate_private_key(ec.SECP256R1())
        _write(folder, stem, _cert(cn, cas[ca], k.public_key(), ca=False), k)
    return folder


def tls(pki, stem: str) -> dict:
    return {"tls_ca": str(pki / "ca.pem"), "tls_cert": str(pki / f"{stem}.pem"), "tls_key": str(pki / f"{stem}.key")}


def dashboard(rig: FleetRig, pki, stem: str = "dash") -> zenoh.Session:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([rig.endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    t = tls(pki, stem)
    cfg.insert_json5("transport/link/tls", json.dumps(tls_section(t["tls_ca"], t["tls_cert"], t["tls_key"])))
    return zenoh.open(cfg)


@pytest.fixture
async def secure(pki):
    router_tls = tls_section(str(pki / "ca.pem"), str(pki / "router.pem"), str(pki / "router.key"), mtls=True, listen=True)
    async with FleetRig(router_tls=router_tls, acl=fleet_access_control(DAEMONS, ["dash-1"], operators=["ops"])) as rig:
        lab = await rig.start(rig.config("lab", robots=[sim_robot("cf1")], fleet={**tls(pki, "lab"), "operators": ["ops", "field"]}))
        field = await rig.start(rig.config("field", robots=[sim_robot("bb1")], fleet=tls(pki, "field")))
        ops = await rig.start(rig.config("ops", users=[sim_user("alice", target=(2.0, 0.5, 1.0))],
                                         robots=[remote_robot("r1", "lab/cf1", (2.0, 0.5, 0.0, 0.0))],
                                         fleet=tls(pki, "ops")))  # fmt: skip
        await wait_until(lambda: ops.sup.engine.core.robots["r1"].pose is not None, 15, "r1 state through mTLS")
        yield rig, lab, field, ops


async def test_lease_holder_flies_and_others_are_refused(secure, pki):
    rig, lab, field, ops = secure
    await ops.sup.serve("takeoff", {"robot": "r1"})
    await wait_until(lambda: lab.sup.engine.core.robots["cf1"].mode.value == "autonomous", 15, "cf1 airborne")
    await wait_until(lambda: ops.sup.engine.core.robots["r1"].mode.value == "autonomous", 5, "r1 airborne")
    await ops.sup.serve("engage", {"user": "alice", "robot": "r1"})
    await wait_until(lambda: lab.fleet.server.accepted > 10, 5, "holder's setpoints accepted")
    # field has no lease: its setpoints (any token) are dropped by lab, and it never sees ops' token
    seen: list[bytes] = []
    sub = field.fleet.session.declare_subscriber(fleet_key("lab", "robots", "cf1", "setpoint"), lambda s: seen.append(s.payload.to_bytes()))
    before = lab.fleet.server.rejected
    for i in range(20):
        field.fleet.put(fleet_key("lab", "robots", "cf1", "setpoint"), json.dumps({"lease": "guess", "seq": i + 1, "p": [0, 0, 2]}))
        await asyncio.sleep(0.01)
    await wait_until(lambda: lab.fleet.server.rejected >= before + 20, 5, "field's setpoints rejected")
    assert [m for m in seen if b'"guess"' not in m] == []  # its own puts only (local), not ops'
    sub.undeclare()
    with pytest.raises(DeviceError, match="held by ops/alice"):
        await field.fleet.query(fleet_key("lab", "robots", "cf1", "ctl", "acquire"), {"node": "field", "user": "bob"})
    # field cannot speak for lab: a forged state of cf1 never reaches ops
    t_forged = time.monotonic()
    field.fleet.put(fleet_key("lab", "robots", "cf1", "state"), json.dumps({"node": "lab", "robot": "cf1", "owner": None, "epoch": "forged"}))
    await asyncio.sleep(0.3)
    assert ops.fleet.remotes["r1"].epoch == lab.fleet.epoch and ops.fleet.remotes["r1"].state_rx > t_forged


async def test_dashboard_reads_only(secure, pki):
    rig, lab, field, ops = secure
    dash = await asyncio.to_thread(dashboard, rig, pki)
    try:
        got: list[dict] = []
        sub = dash.declare_subscriber(fleet_key("lab", "robots", "cf1", "state"), lambda s: got.append(json.loads(s.payload.to_bytes())))
        await wait_until(lambda: len(got) >= 3, 5, "dashboard sees state")
        assert got[-1]["robot"] == "cf1"
        before = lab.fleet.server.rejected + lab.fleet.server.accepted
        dash.put(fleet_key("lab", "robots", "cf1", "setpoint"), json.dumps({"lease": "x", "seq": 1, "p": [0, 0, 1]}))
        replies = await asyncio.to_thread(lambda: list(dash.get(fleet_key("lab", "robots", "cf1", "ctl", "acquire"), payload=json.dumps({"node": "dash", "user": "d"}), timeout=1.0)))
        assert [r for r in replies if r.ok is not None] == []
        await asyncio.sleep(0.3)
        assert lab.fleet.server.rejected + lab.fleet.server.accepted == before  # never reached lab
        assert "cf1" not in lab.fleet.server.leases
        sub.undeclare()
    finally:
        await asyncio.to_thread(dash.close)


@pytest.mark.parametrize("stem", [None, "impostor"])
async def test_daemon_without_a_fleet_certificate_is_refused(secure, pki, stem):
    rig, lab, field, ops = secure
    fleet = {"tls_ca": str(pki / "ca.pem")} if stem is None else tls(pki, stem)
    data = rig.config("ops2" if stem is None else "ops", robots=[remote_robot("x", "lab/cf1")], fleet=fleet)
    if stem == "impostor":
        data["node"] = "ops-impostor"
    with pytest.raises(FleetJoinError, match="cannot join"):
        await rig.start(data)


async def test_only_an_operator_certificate_may_take_over(secure, pki):
    """lab lists field as an operator, but field's certificate has no takeover right at the
    router, so claiming to be someone in the payload does not help it."""
    rig, lab, field, ops = secure
    key = fleet_key("lab", "robots", "cf1", "ctl")
    granted = await ops.fleet.query(f"{key}/acquire", {"node": "ops", "user": "alice"})
    with pytest.raises(DeviceError, match="no answer"):
        await field.fleet.query(f"{key}/takeover", {"node": "ops", "user": "mallory"})
    assert lab.fleet.server.leases["cf1"].token == granted["lease"]
    again = await ops.fleet.query(f"{key}/takeover", {"node": "ops", "user": "carol"})
    assert lab.fleet.server.leases["cf1"].holder == "ops/carol" and again["lease"] != granted["lease"]


async def test_discovery_through_the_acl_finds_only_robots_their_own_daemon_announces(secure, pki):
    """ops restarted with `discover = true` finds lab's cf1 and field's bb1 through mTLS and the
    ACL; a token field declares in lab's name is dropped by the router, so nobody adds it; the
    dashboard's fleet view (pointctl status --fleet) sees every daemon and robot."""
    from pointd.runtime.fleet import collect_fleet

    rig, lab, field, ops = secure
    spoof = field.fleet.session.liveliness().declare_token(fleet_key("lab", "robots", "ghost", "alive"))
    try:
        await rig.stop("ops")
        ops = await rig.start(rig.config("ops", users=[sim_user("alice")], fleet={**tls(pki, "ops"), "discover": True}))
        robots = ops.sup.engine.core.robots
        await wait_until(lambda: {"lab.cf1", "field.bb1"} <= set(robots), 15, "discovered through the ACL")
        await asyncio.sleep(0.5)
        assert "lab.ghost" not in robots
        dash = await asyncio.to_thread(dashboard, rig, pki)
        try:
            seen = await asyncio.to_thread(collect_fleet, dash, 5.0)
        finally:
            await asyncio.to_thread(dash.close)
        assert seen["alive"] == ["field", "lab", "ops"] and set(seen["robots"]) == {"lab/cf1", "field/bb1"}
        assert set(seen["nodes"]["ops"]["remotes"]) == {"lab.cf1", "field.bb1"}
    finally:
        spoof.undeclare()
