"""The Crazyflie driver against a fake Crazyflie speaking CRTP over cflib's UDP transport."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
import tomllib
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.crazyflie import (
    CrazyflieRobot,
    _ClockMap,
    clamp_box,
    classify_packet,
    create_robot,
    derive_flight_state,
    jump_offset,
    step_toward,
)
from pointd.core.types import FlightState, Led, LedMode, LinkState, Setpoint
from pointd.runtime.devices import DeviceError, DeviceTimeout, Robot
from tests.peers import RobotRecorder, wait_until
from tests.peers.crazyflie_peer import FakeCrazyflie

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
    assert first == 15  # 8 log + 7 param entries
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
        assert 0.6 <= time.monotonic() - t0 < 0.9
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


def test_peer_ignores_high_level_until_notify_setpoint_stop(peer):
    """The fake's firmware rule the driver relies on, checked with plain cflib."""
    import threading

    import cflib.crtp
    from cflib.crazyflie import Crazyflie

    if not cflib.crtp.CLASSES:
        cflib.crtp.init_drivers()
    cf = Crazyflie()
    ready = threading.Event()
    cf.fully_connected.add_callback(lambda uri: ready.set())
    cf.open_link(peer.uri)
    try:
        assert ready.wait(3.0)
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
    finally:
        cf.close_link()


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


def test_clock_map_takes_least_delayed_packet_and_unwraps():
    cm = _ClockMap()
    assert cm.map(1000, 100.020) == pytest.approx(100.020)
    assert cm.map(1010, 100.031) == pytest.approx(100.030)  # offset keeps the earlier minimum
    assert cm.map(1020, 100.035) == pytest.approx(100.035)  # a faster packet lowers it
    t = cm.map((1 << 24) - 10, 200.0)
    assert cm.map(5, 200.015) == pytest.approx(t + 0.015)  # 24-bit wrap
