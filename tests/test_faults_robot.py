"""Robot-link faults the daemon survives: silence, packet loss, a peer restarting.

Contract (issue 6): the daemon reports the loss (`robot_lost` event, the robot LOST, its user
released), streams nothing to a dead link, and when the link returns applies
`safety.on_link_loss` ("hover", "land", "return" or "failsafe": leave it to the vehicle's own
failsafe). A vehicle first seen FLYING is adopted in hover, never sent a takeoff.

First at the engine level (pure; the `World` of test_interaction with telemetry cut off),
then through the Supervisor against the emulated MAVLink vehicle (tests/peers) on loopback,
with faults injected at the peer: silence, a loss rate, a restart on the same port.
"""

from __future__ import annotations

import asyncio
import random
import time

import numpy as np
import pytest

from pointd.core.actions import Hover, Land, RobotLed, SendSetpoint, Takeoff
from pointd.core.engine import SafetyConfig
from pointd.core.types import FlightState, LinkState, LinkStatus
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.sdnotify import Notifier
from tests.peers import wait_until
from tests.peers.mavlink_vehicle import MavlinkVehicle
from tests.test_daemon import FakeImu
from tests.test_interaction import FRAME, World, engaged_world
from tests.test_mavlink import FAST

AIM = (2.5, 0.5, 1.2)


def _cut(w: World) -> None:
    """The robot goes silent: no pose, no flight state reaches the engine."""
    w._saved = (w.engine.on_pose, w.engine.on_flight_state)
    w.engine.on_pose = lambda *a: None
    w.engine.on_flight_state = lambda *a: None


def _restore(w: World) -> None:
    w.engine.on_pose, w.engine.on_flight_state = w._saved


def _kinds_since(w: World, n: int) -> list[str]:
    return [e.kind for e in w.events[n:]]


# ----------------------------------------------------------------------------- engine level


def test_silence_is_a_lost_link_and_nothing_is_streamed_to_it():
    w = engaged_world()
    w.run(0.5, AIM)
    _cut(w)
    mark, ev = len(w.actions), len(w.events)
    w.run(0.98, AIM)
    assert "robot_lost" not in _kinds_since(w, ev)  # 1 s of silence is the default limit
    w.run(0.1, AIM)
    lost = next(e for e in w.events[ev:] if e.kind == "robot_lost")
    assert "no pose" in lost.data["reason"] and lost.data["mode"] == "following"
    snap = w.state()
    assert snap["robots"]["cf1"]["state"] == "lost"
    assert snap["users"]["alice"]["engaged_robot"] is None
    assert "released" in _kinds_since(w, ev)  # the user is told (a buzz)
    at_loss = len(w.actions)
    w.run(2.0, AIM)
    assert not [a for a in w.actions[at_loss:] if getattr(a, "robot", None) == "cf1"]
    assert w.of(SendSetpoint, mark)  # (it was streaming before)


@pytest.mark.parametrize("policy", ["hover", "land", "return", "failsafe"])
def test_link_return_applies_the_configured_policy(policy: str):
    w = engaged_world(safety=SafetyConfig(on_link_loss=policy))
    w.run(2.0, (2.5, 1.2, 1.2))  # moved away from where it took off
    w.engine.on_robot_link("cf1", LinkStatus(LinkState.DISCONNECTED, detail="radio"))
    w.step(AIM)
    assert w.state()["robots"]["cf1"]["state"] == "lost"
    away = w.pos["cf1"].copy()
    w.run(0.5, AIM)
    mark, ev = len(w.actions), len(w.events)
    w.engine.on_robot_link("cf1", LinkStatus(LinkState.CONNECTED))
    w.run(0.1, AIM)
    restored = next(e for e in w.events[ev:] if e.kind == "link_restored")
    assert restored.data["policy"] == policy and restored.data["flight"] == "flying"
    robot_acts = [a for a in w.actions[mark:] if not isinstance(a, RobotLed)]
    robot_acts = [a for a in robot_acts if getattr(a, "robot", None) == "cf1"]
    state = w.state()["robots"]["cf1"]["state"]
    if policy == "hover":
        assert isinstance(robot_acts[0], Hover) and state == "autonomous"
    elif policy == "land":
        assert any(isinstance(a, Land) for a in robot_acts) and state == "landing"
    elif policy == "failsafe":
        assert robot_acts == [] and state == "autonomous"
    else:
        assert state == "returning"
        w.run(8.0, AIM)
        assert w.of(Land, mark) and "returned" in _kinds_since(w, ev)
        home = np.zeros(3)  # World robots take off from their frame origin
        assert np.hypot(*(w.pos["cf1"] - home)[:2]) <= 0.15 < np.hypot(*(away - home)[:2])
    assert not w.of(Takeoff, mark)
    assert w.state()["users"]["alice"]["engaged_robot"] is None  # must re-engage


def test_a_robot_landed_by_its_own_failsafe_is_left_landed():
    w = engaged_world(safety=SafetyConfig(on_link_loss="hover"))
    w.engine.on_robot_link("cf1", LinkStatus(LinkState.STALE))
    w.step(AIM)
    w.flight["cf1"] = FlightState.LANDED  # its failsafe landed it meanwhile
    w.pos["cf1"][2] = 0.0
    w.goal["cf1"] = None
    mark = len(w.actions)
    w.engine.on_robot_link("cf1", LinkStatus(LinkState.CONNECTED))
    w.run(0.2, AIM)
    assert w.state()["robots"]["cf1"]["state"] == "landed"
    assert not [a for a in w.actions[mark:] if isinstance(a, Hover | Land | Takeoff | SendSetpoint)]


def test_first_contact_with_a_flying_robot_adopts_it_in_hover():
    w = World({"cf1": FRAME})
    w.flight["cf1"] = FlightState.FLYING  # a restarted daemon meets a robot in the air
    w.pos["cf1"] = np.array([0.0, 0.0, 1.2])
    w.run(0.1, (2.5, 0.0, 1.2))
    assert w.of(Hover) and not w.of(Takeoff)
    assert next(e for e in w.events if e.kind == "airborne").data["adopted"] is True
    assert w.state()["robots"]["cf1"]["state"] == "autonomous"
    w.click()  # the first press now starts the interaction instead of a takeoff
    w.run(3.5, lambda w: w.robot_h("cf1"))
    assert not w.of(Takeoff)
    assert w.state()["users"]["alice"]["state"] == "following"


def test_a_robot_reporting_flying_later_is_not_adopted():
    """Only the first report counts: a robot first seen landed is not taken over later."""
    w = World({"cf1": FRAME})
    w.run(0.2, (2.5, 0.0, 1.2))
    w.flight["cf1"] = FlightState.FLYING  # a stray report, no takeoff asked for
    w.run(0.2, (2.5, 0.0, 1.2))
    assert not w.of(Hover) and "airborne" not in w.kinds()
    assert w.state()["robots"]["cf1"]["state"] == "landed"


# ----------------------------------------------------------------------------- against a peer


class LossyVehicle(MavlinkVehicle):
    """The emulated vehicle losing each datagram, either way, with probability `loss`."""

    def __init__(self, *args: object, loss: float = 0.0, seed: int = 7, **kw: object) -> None:
        super().__init__(*args, **kw)
        self.loss = loss
        self._rng = random.Random(seed)
        self.dropped = 0

    def _lost(self) -> bool:
        if self._rng.random() < self.loss:
            self.dropped += 1
            return True
        return False

    def _tx(self, data: bytes) -> None:
        if not self._lost():
            super()._tx(data)

    def _receive(self, data: bytes, now: float) -> None:
        if not self._lost():
            super()._receive(data, now)


class Actions:
    """An observer noting every robot action with the loop time, and every event."""

    def __init__(self) -> None:
        self.acts: list[tuple[float, object]] = []
        self.events: list = []
        self.links: list[LinkStatus] = []

    def on_input(self, t, kind, name, obj) -> None:
        if kind == "robot_link":
            self.links.append(obj)

    def on_tick(self, t, snapshot, actions) -> None:
        self.acts.extend((t, a) for a in actions)

    def on_events(self, events) -> None:
        self.events.extend(events)

    def close(self) -> None:
        """Nothing to release."""

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]


class Flight:
    """A Supervisor with a MAVLink driver flying the emulated vehicle, engaged by alice."""

    def __init__(self, vehicle: MavlinkVehicle, policy: str = "hover") -> None:
        self.vehicle = vehicle
        cfg = parse_config(
            {
                "node": "faults",
                "safety": {"on_link_loss": policy},
                "users": [{"name": "alice", "imu": {"kind": "sim"}}],
                "robots": [
                    {
                        "name": "m1",
                        "kind": "mavlink",
                        "uri": vehicle.uri,
                        "frame": {"x": 2.0},
                        **FAST,
                    }
                ],
            }
        )
        self.obs = Actions()
        self.sup = Supervisor(
            cfg, imus={"alice": FakeImu("alice")}, observers=[self.obs], notifier=Notifier({})
        )
        self.stop = asyncio.Event()
        self.task: asyncio.Task | None = None

    def state(self) -> str:
        return self.sup.engine.snapshot(self.sup.clock())["robots"]["m1"]["state"]

    def snapshot(self) -> dict:
        return self.sup.engine.snapshot(self.sup.clock())

    async def __aenter__(self) -> Flight:
        self.task = asyncio.create_task(self.sup.run(self.stop))
        await wait_until(lambda: self.snapshot()["robots"]["m1"]["link"] is not None, 3, "link")
        await wait_until(lambda: self.snapshot()["robots"]["m1"]["pose"] is not None, 3, "pose")
        self.sup.command("takeoff", {"robot": "m1"})
        await wait_until(lambda: self.state() == "autonomous", 6, "airborne")
        self.sup.command("engage", {"user": "alice", "robot": "m1"})
        await wait_until(lambda: self.state() == "following", 2, "following")
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.stop.set()
        assert self.task is not None
        await asyncio.wait_for(self.task, 15)
        self.vehicle.stop()

    def takeoffs(self) -> int:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        return sum(1 for cmd, _ in self.vehicle.commands if cmd == mav2.MAV_CMD_NAV_TAKEOFF)


def _setpoints_after(obs: Actions, t: float) -> list:
    return [a for ta, a in obs.acts if ta > t and isinstance(a, SendSetpoint)]


@pytest.mark.timeout(40)
async def test_peer_silence_is_reported_streaming_stops_and_hover_resumes():
    async with Flight(MavlinkVehicle("ardupilot", gcs_timeout=10.0).start()) as f:
        await asyncio.sleep(0.3)
        takeoffs = f.takeoffs()
        f.vehicle.go_silent(True)
        await wait_until(lambda: f.state() == "lost", 3, "lost")
        lost_at = f.sup.clock()
        assert "robot_lost" in f.obs.kinds() and "released" in f.obs.kinds()
        await asyncio.sleep(0.6)
        assert _setpoints_after(f.obs, lost_at + 0.05) == []  # nothing for a dead link
        f.vehicle.go_silent(False)
        await wait_until(lambda: f.state() == "autonomous", 6, "link back")
        assert any(e.kind == "link_restored" and e.data["policy"] == "hover" for e in f.obs.events)
        await asyncio.sleep(0.8)
        assert not [e for e in f.obs.events if e.kind == "action_failed"]
        assert f.takeoffs() == takeoffs  # taken back at its altitude, no takeoff climb
        assert f.vehicle.armed and -f.vehicle.position[2] > 0.7 and f.vehicle.mode == "GUIDED"
        f.sup.command("engage", {"user": "alice", "robot": "m1"})  # control only on re-engage
        await wait_until(lambda: f.state() == "following", 2, "re-engaged")


@pytest.mark.timeout(40)
async def test_vehicle_failsafe_takes_over_and_the_daemon_leaves_it_landed():
    async with Flight(MavlinkVehicle("ardupilot", gcs_timeout=1.5).start()) as f:
        f.vehicle.go_silent(True)
        await wait_until(lambda: f.state() == "lost", 3, "lost")
        await wait_until(lambda: f.vehicle.failsafe == "gcs loss", 3, "vehicle failsafe")
        await wait_until(lambda: -f.vehicle.position[2] < 0.05, 6, "vehicle landed itself")
        mark = f.sup.clock()
        f.vehicle.go_silent(False)
        await wait_until(lambda: f.state() in ("landed", "landing"), 6, "link back")
        await asyncio.sleep(0.5)
        sent = [a for ta, a in f.obs.acts if ta > mark and isinstance(a, Hover | Takeoff)]
        assert sent == []  # neither hover nor takeoff for a vehicle its failsafe put down


@pytest.mark.timeout(40)
async def test_land_policy_lands_when_the_link_returns():
    async with Flight(MavlinkVehicle("ardupilot", gcs_timeout=10.0).start(), "land") as f:
        f.vehicle.go_silent(True)
        await wait_until(lambda: f.state() == "lost", 3, "lost")
        f.vehicle.go_silent(False)
        await wait_until(lambda: f.state() in ("landing", "landed"), 6, "policy")
        await wait_until(lambda: -f.vehicle.position[2] < 0.05, 8, "landed")
        assert f.vehicle.mode == "LAND"


@pytest.mark.timeout(40)
async def test_packet_loss_is_reported_and_the_robot_keeps_following():
    vehicle = LossyVehicle("ardupilot", gcs_timeout=10.0).start()
    async with Flight(vehicle) as f:
        before, seen = vehicle.setpoints_received, len(f.obs.links)
        vehicle.loss = 0.25
        t0 = time.monotonic()
        await asyncio.sleep(2.5)
        vehicle.loss = 0.0
        rate = (vehicle.setpoints_received - before) / (time.monotonic() - t0)
        assert vehicle.dropped > 20
        reported = f.obs.links[seen:]  # the driver's link reports while losing packets
        assert any(
            s.state != LinkState.CONNECTED or (s.quality is not None and s.quality < 0.95)
            for s in reported
        ), reported
        assert rate > 15.0  # most of the 50 Hz stream still arrives
        await wait_until(lambda: f.state() in ("following", "autonomous"), 8, "recovered")
        assert vehicle.armed and -vehicle.position[2] > 0.7


async def _restarted(old: MavlinkVehicle, downtime: float = 1.0) -> MavlinkVehicle:
    """The vehicle's link process restarted on the same port, the vehicle still in the air."""
    port = old.port
    state = {
        k: getattr(old, k)
        for k in ("position", "yaw", "target", "armed", "mode", "landed_state", "intervals")
    }
    old.stop()
    await asyncio.sleep(downtime)
    new = MavlinkVehicle(old.autopilot, port=port, gcs_timeout=10.0)
    for k, v in state.items():
        setattr(new, k, v)
    new._last_gcs_hb = time.monotonic()
    return new.start()


@pytest.mark.timeout(40)
async def test_peer_restart_is_survived_in_hover():
    async with Flight(MavlinkVehicle("ardupilot", gcs_timeout=10.0).start()) as f:
        await asyncio.sleep(0.3)
        assert f.takeoffs() == 1
        f.vehicle = await _restarted(f.vehicle)
        await wait_until(lambda: "robot_lost" in f.obs.kinds(), 4, "lost")
        await wait_until(lambda: f.state() == "autonomous", 8, "link back")
        await asyncio.sleep(0.5)
        assert f.takeoffs() == 0  # the restarted peer never saw a takeoff
        assert f.vehicle.armed and -f.vehicle.position[2] > 0.7 and f.vehicle.mode == "GUIDED"
        assert f.vehicle.setpoints_received > 0  # the driver streams its hold target again


def test_a_refused_takeoff_times_out_instead_of_waiting_forever():
    w = World({"cf1": FRAME})
    w.click()
    assert w.of(Takeoff)
    w.flight["cf1"] = FlightState.LANDED  # the vehicle refused (battery, arming checks)
    w.goal["cf1"] = None
    w.run(9.0, (2.5, 0.0, 1.2))
    assert w.state()["robots"]["cf1"]["state"] == "taking_off"
    w.run(1.5, (2.5, 0.0, 1.2))
    assert "takeoff_failed" in w.kinds()
    assert w.state()["robots"]["cf1"]["state"] == "landed"
    mark = len(w.actions)
    w.click()  # the person may try again
    assert w.of(Takeoff, mark)
