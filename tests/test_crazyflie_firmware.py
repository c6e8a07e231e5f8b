"""The Crazyflie driver against the firmware's supervisor rules (issue: real firmware).

The peer's supervisor follows crazyflie-firmware supervisor.c / supervisor_state_machine.c:
the is-flying bit stays set 2 s after the motors stop, boards built with
CONFIG_MOTORS_REQUIRE_ARMING must be armed (and a landing disarms them), and can-fly is
clear while the pre-flight checks fail. Also: the cflib floor, the emergency stop's order,
and an unreachable Crazyflie.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import pytest

from drivers.crazyflie import create_robot
from pointd.devices import DeviceError
from pointd.types import FlightState, LinkState, Setpoint
from tests.peers import RobotRecorder, wait_until
from tests.peers.crazyflie_peer import (
    BIT_CAN_BE_ARMED,
    BIT_CAN_FLY,
    BIT_IS_ARMED,
    BIT_IS_FLYING,
    IS_FLYING_HYSTERESIS_S,
    LANDING_TIMEOUT_S,
    S_FLYING,
    S_LANDED,
    FakeCrazyflie,
)

REPO = Path(__file__).resolve().parents[1]
FAST = {
    "stale_after_s": 0.3,
    "lost_after_s": 1.0,
    "connect_timeout_s": 1.5,
    "command_timeout_s": 0.5,
    "backoff_initial_s": 0.2,
    "backoff_max_s": 0.5,
}


@contextlib.asynccontextmanager
async def connected(uri: str, **opts):
    robot = create_robot({"name": "cf1", "kind": "crazyflie", "uri": uri, **FAST, **opts})
    sink = RobotRecorder()
    task = asyncio.create_task(robot.run(sink))
    try:
        await wait_until(lambda: robot.link_state is LinkState.CONNECTED, 5.0, "connect")
        await wait_until(lambda: robot.flight_state is FlightState.LANDED, 2.0, "first pose")
        yield robot, sink
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


@pytest.fixture
def peer():
    p = FakeCrazyflie().start()
    yield p
    p.stop()


@pytest.fixture
def brushless():
    """A Crazyflie 2.1 Brushless / Bolt: CONFIG_MOTORS_REQUIRE_ARMING, no auto-arm."""
    p = FakeCrazyflie(require_arming=True).start()
    yield p
    p.stop()


def bit(info: int, n: int) -> bool:
    return bool(info >> n & 1)


# ---------------------------------------------------------------------- the peer itself
def test_peer_supervisor_follows_the_firmware(brushless):
    """Plain cflib against the peer: arming, is-flying hysteresis, a landing disarms."""
    import cflib.crtp
    from cflib.crazyflie import Crazyflie

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()
    cf = Crazyflie()
    ready = threading.Event()
    cf.fully_connected.add_callback(lambda uri: ready.set())
    cf.open_link(brushless.uri)

    def until(cond, timeout, what):
        deadline = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < deadline, what
            time.sleep(0.005)

    try:
        assert ready.wait(5.0)
        info = brushless.info_bits()
        assert bit(info, BIT_CAN_BE_ARMED) and not bit(info, BIT_CAN_FLY)
        cf.high_level_commander.takeoff(0.4, 0.8)
        time.sleep(0.5)
        assert brushless.snapshot()["pos"][2] == 0.0  # not armed: the motors do not run
        cf.supervisor.send_arming_request(True)
        until(lambda: bit(brushless.info_bits(), BIT_CAN_FLY), 2.0, "can fly after arming")
        cf.high_level_commander.takeoff(0.4, 0.8)
        until(lambda: brushless.sup_state == S_FLYING, 2.0, "flying")
        until(lambda: brushless.snapshot()["pos"][2] > 0.35, 3.0, "at height")
        cf.high_level_commander.land(0.0, 0.8)
        until(lambda: not brushless.snapshot()["motors_on"], 3.0, "motors off after land")
        t_off = time.monotonic()
        assert bit(brushless.info_bits(), BIT_IS_FLYING)  # still "flying": the hysteresis
        until(lambda: brushless.sup_state == S_LANDED, 4.0, "landed")
        assert time.monotonic() - t_off > IS_FLYING_HYSTERESIS_S - 0.5  # t_off may be late
        assert bit(brushless.info_bits(), BIT_IS_ARMED)
        until(lambda: not brushless.armed, LANDING_TIMEOUT_S + 2.0, "disarmed after landing")
        assert time.monotonic() - t_off > IS_FLYING_HYSTERESIS_S + LANDING_TIMEOUT_S - 0.5
        until(lambda: bit(brushless.info_bits(), BIT_CAN_BE_ARMED), 1.0, "can be armed again")
    finally:
        cf.close_link()


# ---------------------------------------------------------------------- land
async def test_land_waits_out_the_is_flying_hysteresis(peer):
    async with connected(peer.uri) as (robot, sink):
        await robot.takeoff(0.4)
        n_states = len(sink.states)
        land = asyncio.create_task(robot.land())
        await wait_until(
            lambda: not peer.motors_on and peer.sup_state == S_FLYING or land.done(),
            6.0,
            "motors off while the supervisor still says flying",
        )
        # inside the 2 s hysteresis: not FLYING, so no setpoint reaches the landed vehicle
        assert robot.flight_state is not FlightState.FLYING
        before = peer.counts["position_setpoints"]
        robot.send_setpoint(Setpoint(t=time.monotonic(), position=(0.0, 0.0, 0.5)))
        await asyncio.sleep(0.1)
        assert peer.counts["position_setpoints"] == before
        await land  # the old driver gave up after 1 s: "motors still running after land"
        assert peer.sup_state == S_LANDED and not bit(peer.info_bits(), BIT_IS_FLYING)
        assert robot.flight_state is FlightState.LANDED
        after_land = sink.states[n_states:]
        assert FlightState.FLYING not in after_land[after_land.index(FlightState.LANDING) :]
        await robot.takeoff(0.3)  # straight away: not refused as "already flying"
        assert robot.flight_state is FlightState.FLYING
        await robot.land()


# ---------------------------------------------------------------------- arming
async def test_arming_required_board_arms_for_takeoff_and_disarms_after_landing(brushless):
    async with connected(brushless.uri) as (robot, _sink):
        assert not bit(brushless.info_bits(), BIT_CAN_FLY)
        await robot.takeoff(0.4)  # the old driver never armed: "did not reach 0.40 m"
        assert brushless.arm_requests == [True]
        assert brushless.snapshot()["pos"][2] > 0.35
        await robot.land()
        snap = brushless.snapshot()
        assert not snap["armed"] and not snap["motors_on"]  # no idle spin after land
        assert brushless.arm_requests == [True, False]
        await robot.takeoff(0.3)  # re-armed: the landing disarmed it
        assert brushless.arm_requests == [True, False, True]
        await robot.land()


async def test_auto_arm_board_is_not_sent_arming_requests(peer):
    async with connected(peer.uri) as (robot, _sink):
        await robot.takeoff(0.3)
        await robot.land()
        assert peer.arm_requests == []


async def test_takeoff_says_why_it_cannot_fly(peer):
    async with connected(peer.uri) as (robot, _sink):
        peer.deck_fault = True
        await wait_until(lambda: not bit(peer.info_bits(), BIT_CAN_FLY), 1.0, "can fly cleared")
        hl = peer.counts["hl_commands"]
        with pytest.raises(DeviceError, match="deck"):
            await robot.takeoff(0.4)
        assert peer.counts["hl_commands"] == hl  # nothing was sent to fly
        peer.deck_fault = False
        peer.tumbled = True
        with pytest.raises(DeviceError, match="tumbled.*level"):
            await robot.takeoff(0.4)
        peer.tumbled = False
        await wait_until(lambda: bit(peer.info_bits(), BIT_CAN_FLY), 1.0, "can fly again")
        await robot.takeoff(0.3)
        await robot.land()


async def test_arming_refused_is_reported(brushless):
    async with connected(brushless.uri) as (robot, _sink):
        # a board that cannot be armed now (pre-flight checks not passed)
        brushless.tumbled = True
        await wait_until(lambda: not bit(brushless.info_bits(), BIT_CAN_BE_ARMED), 1.0, "fail")
        with pytest.raises(DeviceError, match="tumbled"):
            await robot.takeoff(0.4)
        assert brushless.arm_requests == []


# ---------------------------------------------------------------------- emergency stop
def _drop_supervisor(robot) -> None:
    """cflib 0.1.28-0.1.31: a Crazyflie has no `supervisor` attribute."""
    del robot._cf.supervisor


@pytest.mark.parametrize("why", ["cflib without supervisor", "warnings are errors"])
async def test_emergency_stop_stops_the_motors_first_whatever_raises(why):
    peer = FakeCrazyflie(protocol_version=12 if why.startswith("cflib") else 11).start()
    try:
        async with connected(peer.uri) as (robot, _sink):
            await robot.takeoff(0.4)
            assert peer.motors_on
            with warnings.catch_warnings():
                if why.startswith("cflib"):
                    _drop_supervisor(robot)
                else:
                    # protocol 11: cflib's Supervisor warns (legacy firmware) before it sends
                    warnings.simplefilter("error")
                with pytest.raises(DeviceError, match="not locked"):
                    await robot.emergency_stop()
            await wait_until(lambda: peer.counts["stop_setpoints"] >= 1, 2.0, "stop setpoint")
            assert not peer.motors_on
            assert robot.flight_state is FlightState.EMERGENCY
            assert not robot.following
    finally:
        peer.stop()


async def test_emergency_stop_sends_both_and_locks(peer):
    async with connected(peer.uri) as (robot, _sink):
        await robot.takeoff(0.3)
        await robot.emergency_stop()
        await wait_until(lambda: peer.counts["emergency_stops"] == 1, 2.0, "supervisor stop")
        await wait_until(lambda: peer.counts["stop_setpoints"] >= 1, 2.0, "stop setpoint")
        assert peer.locked and not peer.motors_on


# ---------------------------------------------------------------------- cflib floor
@pytest.mark.parametrize(
    ("version", "problem"),
    [
        ("0.1.25", True),
        ("0.1.28", True),
        ("0.1.31", True),
        ("0.1.32rc1", True),
        ("0.1.32", False),
        ("0.1.34", False),
        ("0.1.34.post1", False),
        ("0.2.0", False),
        ("1.0", False),
        ("garbage", True),
        (None, True),
    ],
)
def test_cflib_version_problem(version, problem):
    from drivers.crazyflie import CFLIB_MIN, cflib_version_problem

    msg = cflib_version_problem(version)
    assert (msg is not None) is problem
    if msg:
        assert "\n" not in msg and "cflib>=" + ".".join(map(str, CFLIB_MIN)) in msg


def test_too_old_cflib_refused_at_import_with_one_line(tmp_path):
    """A cflib 0.1.31 on the path (its metadata first): the import fails with one line."""
    dist = tmp_path / "cflib-0.1.31.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: cflib\nVersion: 0.1.31\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    code = (
        "import sys\n"
        "try:\n"
        "    import drivers.crazyflie\n"
        "except ImportError as exc:\n"
        "    print(exc); sys.exit(3)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 3, res.stdout + res.stderr
    line = res.stdout.strip()
    assert "\n" not in line and "cflib 0.1.31" in line and "cflib>=0.1.32" in line


# ---------------------------------------------------------------------- unreachable
def _closed_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.parametrize("how", ["refused", "silent"])
async def test_unreachable_crazyflie_logs_one_line_per_state_change(how, caplog):
    caplog.set_level(logging.DEBUG)
    silent = None
    if how == "silent":
        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
    else:
        port = _closed_udp_port()
    robot = create_robot(
        {
            "name": "cf1",
            "kind": "crazyflie",
            "uri": f"udp://127.0.0.1:{port}",
            **FAST,
            "connect_timeout_s": 0.5,
        }
    )
    sink = RobotRecorder()
    task = asyncio.create_task(robot.run(sink))
    try:
        await wait_until(lambda: robot.stats.get("connect_attempts", 0) >= 4, 15.0, "four attempts")
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        if silent is not None:
            silent.close()
    loud = [
        r
        for r in caplog.records
        if r.levelno >= logging.INFO and r.name.startswith(("drivers.crazyflie", "cflib"))
    ]
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "Traceback" not in text
    assert len(loud) == 1, [r.getMessage() for r in loud]  # the one change: link down
    assert "\n" not in loud[0].getMessage() and "link down" in loud[0].getMessage()
    assert sink.link_states() == [LinkState.CONNECTING, LinkState.DISCONNECTED]
    detail = sink.links[-1].detail
    assert detail.startswith("link down") and "\n" not in detail and "Traceback" not in detail
    assert robot.link_state is LinkState.DISCONNECTED
