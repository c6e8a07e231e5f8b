"""The Crazyflie driver against a fake Crazyflie speaking CRTP over cflib's UDP transport."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import socket
import subprocess
import sys
import threading
import time
import tomllib
import warnings
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.crazyflie import (
    CFLIB_MIN,
    CrazyflieRobot,
    _ClockMap,
    cflib_version_problem,
    clamp_box,
    classify_packet,
    create_robot,
    derive_flight_state,
    describe_info,
    jump_offset,
    one_line,
    step_toward,
    why_cannot_fly,
)
from pointd.core.types import FlightState, Led, LedMode, LinkState, Setpoint
from pointd.runtime.devices import DeviceError, DeviceTimeout, Robot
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
async def flying_setup(peer: FakeCrazyflie, **opts):
    cfg = {"name": "cf1", "kind": "crazyflie", "uri": peer.uri, **FAST, **opts}
    robot = create_robot(cfg)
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
        assert robot.link_state is LinkState.DISCONNECTED


@pytest.fixture
def peer():
    p = FakeCrazyflie().start()
    yield p
    p.stop()


async def follow(
    robot: CrazyflieRobot, peer: FakeCrazyflie, seconds: float, errors: list | None = None
):
    """Send a circle target at 50 Hz; optionally record the peer's tracking error."""
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        w = 2 * math.pi * 0.2
        target = (0.5 * math.cos(w * t) - 0.5, 0.5 * math.sin(w * t), 0.6)
        robot.send_setpoint(Setpoint(t=time.monotonic(), position=target, yaw=0.3))
        await asyncio.sleep(0.02)
        if errors is not None and t > 1.0:
            pos = peer.snapshot()["pos"]
            errors.append(math.dist(pos, target))


# ---------------------------------------------------------------------- end to end
async def test_connect_pose_rate_battery_link(peer):
    async with flying_setup(peer) as (robot, sink):
        assert isinstance(robot, Robot)
        n0 = len(sink.poses)
        await asyncio.sleep(1.0)
        rate = len(sink.poses) - n0
        assert 40 <= rate <= 55, rate  # 50 Hz log block
        ages = [rx - p.t for p, rx in zip(sink.poses[-40:], sink.pose_rx[-40:], strict=True)]
        assert max(ages) < 0.1
        assert sink.batteries and 0.7 < sink.batteries[-1].fraction < 0.85
        assert sink.batteries[-1].volts == pytest.approx(3.95, abs=0.01)
        await wait_until(
            lambda: None not in (sink.links[-1].latency_ms, sink.links[-1].quality),
            2.5,
            "latency and quality report",
        )
        status = sink.links[-1]
        assert status.state is LinkState.CONNECTED
        assert 0 < status.latency_ms < 50
        assert status.quality is not None and status.quality > 0.8
        assert sink.link_states()[:2] == [LinkState.CONNECTING, LinkState.CONNECTED]
        assert robot.stats["malformed_frames"] == 0


async def test_toc_cache_skips_toc_download(peer, tmp_path):
    async with flying_setup(peer, toc_cache=str(tmp_path)):
        pass
    first = peer.counts["toc_items"]
    assert first == 16  # 8 log + 8 param entries
    assert len(list(tmp_path.glob("*.json"))) == 2
    async with flying_setup(peer, toc_cache=str(tmp_path)):
        pass
    assert peer.counts["toc_items"] == first  # both TOCs came from the cache (CRC match)


async def test_flight_follow_jump_led_land(peer):
    async with flying_setup(peer) as (robot, sink):
        await robot.takeoff(0.6)
        assert robot.flight_state is FlightState.FLYING
        assert peer.snapshot()["pos"][2] == pytest.approx(0.6, abs=0.06)
        assert FlightState.TAKING_OFF in sink.states

        errors: list[float] = []
        peer.setpoint_times.clear()
        await follow(robot, peer, 3.0, errors)
        assert robot.following
        times = list(peer.setpoint_times)
        rate = (len(times) - 1) / (times[-1] - times[0])
        assert 42 <= rate <= 55, rate
        gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
        assert max(gaps) < 0.2  # far from the firmware's 500 ms watchdog
        assert peer.counts["watchdog_level"] == 0
        assert sum(errors) / len(errors) < 0.12, max(errors)
        assert peer.yaw_deg == pytest.approx(math.degrees(0.3), abs=0.01)

        # jump while following: a few cm up, then back
        base = peer.snapshot()["pos"][2]
        zs: list[float] = []

        async def sample():
            while True:
                zs.append(peer.snapshot()["pos"][2])
                await asyncio.sleep(0.01)

        sampler = asyncio.create_task(sample())
        t0 = time.monotonic()
        jump = asyncio.create_task(robot.jump())
        while not jump.done():
            robot.send_setpoint(Setpoint(t=time.monotonic(), position=(-0.5, 0.0, 0.6)))
            await asyncio.sleep(0.02)
        await jump
        assert 0.6 <= time.monotonic() - t0 < 2.0  # 0.65 s of profile; generous on a busy machine
        await asyncio.sleep(0.3)
        sampler.cancel()
        assert 0.03 < max(zs) - base < 0.08
        assert zs[-1] == pytest.approx(0.6, abs=0.02)

        await robot.set_led(Led((255, 0, 128)))
        params = peer.snapshot()["params"]
        assert (params["ring.effect"], params["ring.solidRed"], params["ring.solidGreen"]) == (
            7,
            255,
            0,
        )
        assert params["ring.solidBlue"] == 128
        await robot.set_led(Led((9, 9, 9), LedMode.OFF))
        assert peer.snapshot()["params"]["ring.solidRed"] == 0

        # hand-over to the high-level commander: notify-setpoint-stop first
        await robot.hover()
        assert not robot.following
        await wait_until(lambda: peer.counts["notify_stops"] == 1, 1.0, "notify-setpoint-stop")
        await asyncio.sleep(0.7)
        assert peer.mode == "hl"  # the go_to after the notify was accepted
        assert peer.counts["watchdog_level"] == 0  # the HL commander holds it, no gap alarm
        # engagement as the engine does it: start following and jump in the same tick
        base = peer.snapshot()["pos"][2]
        zs.clear()
        sampler = asyncio.create_task(sample())
        robot.send_setpoint(Setpoint(t=time.monotonic(), position=(-0.5, 0.0, base)))
        jump = asyncio.create_task(robot.jump())
        while not jump.done():
            robot.send_setpoint(Setpoint(t=time.monotonic(), position=(-0.5, 0.0, base)))
            await asyncio.sleep(0.02)
        sampler.cancel()
        assert robot.following and 0.03 < max(zs) - base < 0.08
        await robot.land()
        snap = peer.snapshot()
        assert snap["pos"][2] < 0.05 and not snap["motors_on"]
        assert peer.counts["hl_ignored"] == 0
        assert robot.flight_state is FlightState.LANDED
        assert robot.stats["max_setpoint_gap_ms"] < 200


async def test_speed_limit_and_bounds_on_the_wire(peer):
    async with flying_setup(peer, max_speed=0.5, bounds=[[-1, -1, 0], [1, 1, 2]]) as (robot, _):
        await robot.takeoff(0.4)
        t0 = time.monotonic()
        xs = []
        while time.monotonic() - t0 < 2.6:
            robot.send_setpoint(Setpoint(t=time.monotonic(), position=(5.0, 0.0, 0.4)))
            xs.append((time.monotonic() - t0, peer.snapshot()["pos"][0]))
            await asyncio.sleep(0.02)
        for t, x in xs:
            assert x <= 0.5 * t + 0.05  # never faster than max_speed
        assert xs[-1][1] == pytest.approx(1.0, abs=0.03)  # clamped at the box edge
        await robot.land()


async def test_link_loss_midflight_then_reconnect_and_locked_refusal(peer):
    async with flying_setup(peer) as (robot, sink):
        await robot.takeoff(0.5)
        await follow(robot, peer, 0.5)
        peer.silent = True
        t_silent = time.monotonic()
        await follow(robot, peer, 0.6)
        assert robot.link_state is LinkState.STALE
        await wait_until(lambda: robot.link_state is LinkState.DISCONNECTED, 2.0, "disconnect")
        assert time.monotonic() - t_silent < 1.6
        with pytest.raises(DeviceError):
            await robot.land()
        before = peer.counts["setpoints_while_silent"]
        await follow(robot, peer, 0.5)  # the runtime keeps calling; nothing goes on the wire
        assert peer.counts["setpoints_while_silent"] == before
        assert robot.stats["setpoints_ignored"] > 10
        await asyncio.sleep(1.2)
        snap = peer.snapshot()
        assert snap["locked"] and snap["pos"][2] == 0.0  # firmware cut the motors after 2 s
        assert peer.counts["watchdog_level"] == 1 and peer.counts["watchdog_cutoff"] == 1
        peer.silent = False
        await wait_until(lambda: robot.link_state is LinkState.CONNECTED, 4.0, "reconnect")
        assert robot.stats["connects"] == 2 and robot.stats["link_losses"] == 1
        states = sink.link_states()
        assert states.index(LinkState.STALE) < states.index(LinkState.DISCONNECTED)
        await wait_until(lambda: robot.flight_state is FlightState.EMERGENCY, 2.0, "locked state")
        with pytest.raises(DeviceError, match="locked"):
            await robot.takeoff(0.5)
        peer.reset()
        await wait_until(lambda: robot.flight_state is FlightState.LANDED, 2.0, "reboot seen")
        await robot.takeoff(0.3)
        assert robot.stats["malformed_frames"] == 0  # old log blocks at reconnect are not faults


async def test_refused_commands(peer):
    async with flying_setup(peer) as (robot, _sink):
        robot.send_setpoint(Setpoint(t=0.0, position=(0, 0, 1)))
        await asyncio.sleep(0.1)
        assert peer.counts["position_setpoints"] == 0  # would spin the motors on the ground
        assert robot.stats["setpoints_ignored"] == 1
        with pytest.raises(DeviceError, match="flying"):
            await robot.jump()
        with pytest.raises(DeviceError, match="height"):
            await robot.takeoff(9.0)
        peer.set_battery(3.1, 3)
        await asyncio.sleep(0.6)
        with pytest.raises(DeviceError, match="battery"):
            await robot.takeoff(0.5)
        peer.set_battery(3.9, 0)
        await asyncio.sleep(0.6)
        await robot.takeoff(0.3)
        with pytest.raises(DeviceError, match="already"):
            await robot.takeoff(0.5)
        ignored = robot.stats["setpoints_ignored"]
        robot.send_setpoint(Setpoint(t=0.0, position=(math.nan, 0.0, 1.0)))
        assert robot.stats["setpoints_ignored"] == ignored + 1 and not robot.following
        await robot.emergency_stop()
        await wait_until(lambda: peer.counts["emergency_stops"] == 1, 1.0, "emergency stop at peer")
        assert not peer.snapshot()["motors_on"]
        assert robot.flight_state is FlightState.EMERGENCY
        with pytest.raises(DeviceError, match="locked"):
            await robot.takeoff(0.5)
        # an unanswered command is a timeout, not a hang
        peer.silent = True
        with pytest.raises(DeviceTimeout):
            await robot.supervisor_state()


async def test_malformed_frames_dropped_and_counted(peer):
    async with flying_setup(peer) as (robot, sink):
        n_pose = len(sink.poses)
        expected = peer.send_malformed()
        await wait_until(
            lambda: robot.stats["malformed_frames"] >= expected, 2.0, "malformed count"
        )
        await asyncio.sleep(0.3)
        assert robot.stats["malformed_frames"] == expected
        assert len(robot.malformed_reasons) == expected  # each fault recognised for what it is
        assert "non-finite pose" in robot.malformed_reasons
        assert all(math.isfinite(p.position[0]) for p in sink.poses)
        assert len(sink.poses) > n_pose + 10  # the stream goes on
        assert robot.link_state is LinkState.CONNECTED


async def test_led_without_ring_deck_is_noop():
    peer = FakeCrazyflie(led_deck=False).start()
    try:
        async with flying_setup(peer) as (robot, _sink):
            await robot.set_led(Led((255, 0, 0)))
            assert peer.counts["param_writes"] == 0
    finally:
        peer.stop()


async def test_commands_before_connect_raise():
    robot = create_robot({"name": "cf", "kind": "crazyflie", "uri": "udp://127.0.0.1:9"})
    with pytest.raises(DeviceError, match="not connected"):
        await robot.takeoff(0.5)
    with pytest.raises(DeviceError):
        await robot.emergency_stop()
    robot.send_setpoint(Setpoint(t=0.0, position=(0, 0, 1)))  # never raises
    assert robot.stats["setpoints_ignored"] == 1


@contextlib.contextmanager
def plain_cflib(uri: str):
    """An unmodified cflib Crazyflie connected to `uri` (no driver in between)."""
    import cflib.crtp
    from cflib.crazyflie import Crazyflie

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()
    cf = Crazyflie()
    ready = threading.Event()
    cf.fully_connected.add_callback(lambda uri: ready.set())
    cf.open_link(uri)
    try:
        assert ready.wait(5.0), "cflib did not connect"
        yield cf
    finally:
        cf.close_link()


def test_peer_ignores_high_level_until_notify_setpoint_stop(peer):
    """The fake's firmware rule the driver relies on, checked with plain cflib."""
    with plain_cflib(peer.uri) as cf:
        cf.commander.send_position_setpoint(0.0, 0.0, 0.4, 0.0)
        cf.high_level_commander.land(0.0, 1.0)
        deadline = time.monotonic() + 1.0
        while peer.counts["hl_commands"] < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert peer.counts["hl_ignored"] == 1 and peer.mode == "ll"
        cf.commander.send_notify_setpoint_stop()
        cf.high_level_commander.land(0.0, 1.0)
        while peer.counts["hl_commands"] < 2 and time.monotonic() < deadline + 1.0:
            time.sleep(0.01)
        assert peer.counts["hl_ignored"] == 1 and peer.mode == "hl"


def test_daemon_flies_the_crazyflie_through_study3d(peer, tmp_path):
    """The runtime's Supervisor, the simulated person and this driver, against the peer.

    The first 10 s of the 3D study: takeoff, engagement by pointing (jump, LED), then
    following; at the end the daemon's on_stop = "land" lands it. (The whole study,
    86 s wall clock, clears all four targets; too long for the test budget.)
    """
    from pointd.sim.runner import run_with_config

    text = (REPO / "config" / "crazyflie.toml").read_text()
    cfg = tmp_path / "crazyflie.toml"
    cfg.write_text(text.replace("udp://127.0.0.1:19850", peer.uri))
    res = run_with_config("study3d", str(cfg), 0, lambda line: None, time_limit_s=10.0)
    snap = peer.snapshot()
    assert res["engaged_at_s"] is not None and res["refusals"] == 0
    assert 0.0 < res["engaged_at_s"] < 10.0  # seconds since the run's start
    assert snap["counts"]["position_setpoints"] > 150  # it followed the pointing
    assert snap["counts"]["param_writes"] >= 4  # LED ring set on engagement
    assert snap["counts"]["hl_ignored"] == 0 and snap["counts"]["watchdog_level"] == 0
    assert math.hypot(snap["pos"][0], snap["pos"][1]) > 0.5
    assert not snap["motors_on"] and snap["pos"][2] < 0.05  # landed on shutdown


# ---------------------------------------------------------------------- firmware supervisor
# The peer's supervisor follows crazyflie-firmware supervisor.c / supervisor_state_machine.c: the
# is-flying bit stays set 2 s after the motors stop, boards built with CONFIG_MOTORS_REQUIRE_ARMING
# must be armed (and a landing disarms them), and can-fly is clear while the pre-flight checks fail.
# Also: the cflib floor, the emergency stop's order, and an unreachable Crazyflie.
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

    def until(cond, timeout, what):
        deadline = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < deadline, what
            time.sleep(0.005)

    with plain_cflib(brushless.uri) as cf:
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


# ---------------------------------------------------------------------- land
async def test_land_waits_out_the_is_flying_hysteresis(peer):
    async with flying_setup(peer) as (robot, sink):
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
    async with flying_setup(brushless) as (robot, _sink):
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
    async with flying_setup(peer) as (robot, _sink):
        await robot.takeoff(0.3)
        await robot.land()
        assert peer.arm_requests == []


async def test_takeoff_says_why_it_cannot_fly(peer):
    async with flying_setup(peer) as (robot, _sink):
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
    async with flying_setup(brushless) as (robot, _sink):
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
        async with flying_setup(peer) as (robot, _sink):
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
    async with flying_setup(peer) as (robot, _sink):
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


# ---------------------------------------------------------------------- config
def test_example_config_builds_robot():
    cfg = tomllib.loads((REPO / "config" / "crazyflie.toml").read_text())
    tables = [r for r in cfg["robots"] if r["kind"] == "crazyflie"]
    assert tables and cfg["users"]
    robot = create_robot(tables[0])
    assert robot.uri.startswith("udp://127.0.0.1:")
    assert robot.options.max_speed == tables[0].get("max_speed", 1.0)


@pytest.mark.parametrize(
    ("cfg", "key"),
    [
        ({"name": "a", "kind": "crazyflie", "uri": "udp://127.0.0.1:1", "speed": 1}, "speed"),
        (
            {"name": "a", "kind": "crazyflie", "uri": "udp://127.0.0.1:1", "max_speed": -1},
            "max_speed",
        ),
        (
            {"name": "a", "kind": "crazyflie", "uri": "udp://127.0.0.1:1", "bounds": [1, 2]},
            "bounds",
        ),
        ({"name": "a", "kind": "crazyflie", "uri": "http://x"}, "uri"),
        ({"kind": "crazyflie", "uri": "udp://127.0.0.1:1"}, "name"),
        ({"name": "a", "kind": "mavlink", "uri": "udp://127.0.0.1:1"}, "kind"),
    ],
)
def test_bad_config_names_key(cfg, key):
    with pytest.raises(ValueError, match=key):
        create_robot(cfg)


# ---------------------------------------------------------------------- pure helpers
vec = st.tuples(*[st.floats(-50, 50)] * 3)


@given(vec, vec, st.floats(0.001, 5))
def test_step_toward_respects_speed_limit_and_converges(a, b, step):
    nxt = step_toward(a, b, step)
    assert math.dist(a, nxt) <= step + 1e-9
    assert math.dist(nxt, b) <= max(math.dist(a, b) - step, 0.0) + 1e-6


@given(st.floats(-1, 2), st.floats(0.01, 0.2))
def test_jump_offset_bounded_and_returns(t, h):
    z = jump_offset(t, h)
    assert 0.0 <= z <= h + 1e-12
    assert jump_offset(0.15, h) == pytest.approx(h)
    assert jump_offset(0.65, h) == 0.0


@given(vec)
def test_clamp_box_inside(p):
    lo, hi = (-1.0, -2.0, 0.0), (1.0, 2.0, 2.5)
    q = clamp_box(p, (lo, hi))
    assert all(lo[i] <= q[i] <= hi[i] for i in range(3))
    assert clamp_box(q, (lo, hi)) == q
    assert clamp_box(p, None) == p


def test_classify_packet():
    sizes = {1: 18}
    assert classify_packet(5, 2, bytes([1]) + bytes(3 + 18), sizes) is None
    assert "expected 18" in classify_packet(5, 2, bytes([1]) + bytes(3 + 5), sizes)
    assert "unknown log block" in classify_packet(5, 2, bytes([9]) + bytes(21), sizes)
    assert classify_packet(5, 2, b"", sizes) == "short log data"
    assert "unknown port" in classify_packet(10, 0, b"\x01", sizes)
    assert classify_packet(15, 0, bytes(9), sizes) is None
    assert classify_packet(15, 0, bytes(3), sizes) == "bad echo length"


def test_derive_flight_state():
    flying, locked = 1 << 4, 1 << 6
    assert derive_flight_state(None, flying, 0.5) is FlightState.FLYING
    assert derive_flight_state(None, 0, 0.5) is FlightState.LANDED
    assert derive_flight_state(FlightState.LANDING, flying, 0.3) is FlightState.LANDING
    assert derive_flight_state(FlightState.TAKING_OFF, locked, 0.3) is FlightState.EMERGENCY
    assert derive_flight_state(None, None, 0.3) is FlightState.FLYING


def test_one_line_cuts_cflib_tracebacks():
    msg = (
        "Error communicating with the Crazyflie\nException:[Errno 111] Connection refused\n\n"
        'Traceback (most recent call last):\n  File "udpdriver.py", line 285, in run\n'
        "ConnectionRefusedError: [Errno 111] Connection refused\n"
    )
    assert one_line(msg) == (
        "Error communicating with the Crazyflie: [Errno 111] Connection refused"
    )
    assert one_line("x" * 500, limit=50).endswith("...") and len(one_line("x" * 500, 50)) == 50
    assert one_line("") == "unknown error"


def test_why_cannot_fly_and_describe_info():
    assert why_cannot_fly(0b1111) is None  # can be armed, armed, auto-arm, can fly
    assert "locked" in why_cannot_fly(1 << 6 | 1 << 5)  # the lock is the first reason
    assert "tumbled" in why_cannot_fly(1 << 5)
    assert "deck" in why_cannot_fly(1 << 11)
    assert describe_info(0b1001) == "0x0009: can be armed, can fly"
    assert describe_info(0) == "0x0000: none set"


def test_clock_map_takes_least_delayed_packet_and_unwraps():
    cm = _ClockMap()
    assert cm.map(1000, 100.020) == pytest.approx(100.020)
    assert cm.map(1010, 100.031) == pytest.approx(100.030)  # offset keeps the earlier minimum
    assert cm.map(1020, 100.035) == pytest.approx(100.035)  # a faster packet lowers it
    t = cm.map((1 << 24) - 10, 200.0)
    assert cm.map(5, 200.015) == pytest.approx(t + 0.015)  # 24-bit wrap
