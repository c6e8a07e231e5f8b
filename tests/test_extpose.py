"""External (motion-capture) poses forwarded to the vehicle's estimator: the Crazyflie's
localization service (EXT_POSE / EXT_POSITION) and MAVLink's VISION_POSITION_ESTIMATE, each
checked at a peer that decodes them as the vendor's firmware does, directly and through a
`[robots.pose]` Zenoh source the way the daemon builds it."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import struct
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav2

from drivers.crazyflie import create_robot as create_crazyflie
from drivers.mavlink import (
    MAVLINK2_OVERHEAD,
    VISION_PAYLOAD_BYTES,
    attitude_enu_to_ned,
    plan_link,
)
from drivers.mavlink import create_robot as create_mavlink
from pointd.core.extpose import ExternalPoseGate
from pointd.core.types import Pose
from pointd.runtime.config import build_robots, parse_config
from pointd.runtime.poses import ExternalPose, ExternalPoseRobot, parse_pose_message
from tests.peers import RobotRecorder, wait_until
from tests.peers.crazyflie_peer import FakeCrazyflie
from tests.peers.mavlink_vehicle import MavlinkVehicle
from tests.peers.mocap_bridge import mocap_bridge
from tests.test_crazyflie import FAST as CF_FAST
from tests.test_crazyflie import flying_setup
from tests.test_mavlink import FAST as MAV_FAST
from tests.test_mavlink import start, stop


def f32(v: float) -> float:
    """`v` as it travels in a float32 field."""
    return struct.unpack("<f", struct.pack("<f", v))[0]


def quat(yaw: float, nose_down: float = 0.0, roll: float = 0.0) -> tuple[float, ...]:
    """(w, x, y, z) of Rz(yaw) Ry(nose_down) Rx(roll), body x forward, y left, z up."""

    def mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
        aw, ax, ay, az = a
        bw, bx, by, bz = b
        return (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        )

    qz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    qy = (math.cos(nose_down / 2), 0.0, math.sin(nose_down / 2), 0.0)
    qx = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    return mul(mul(qz, qy), qx)


def rate_hz(times: list[float]) -> float:
    return (len(times) - 1) / (times[-1] - times[0])


async def feed(robot: object, n: int, period_s: float, make) -> list[tuple[float, Pose]]:
    """Hand `n` poses made by `make(k, t)` to the driver every `period_s`; (send time, pose)."""
    sent = []
    for k in range(n):
        t = time.monotonic()
        pose = make(k, t)
        robot.send_external_pose(pose)
        sent.append((t, pose))
        await asyncio.sleep(period_s)
    return sent


# ---------------------------------------------------------------------- the gate (pure)
def test_gate_schedule_passes_the_cap_not_every_other_pose() -> None:
    gate = ExternalPoseGate(rate_hz=100.0, stale_s=0.05)
    admitted = sum(gate.admit(k / 120.0, k / 120.0) for k in range(1200))  # 10 s at 120 Hz
    assert 995 <= admitted <= 1001
    assert gate.counts["rate_limited"] == 1200 - admitted
    slow = ExternalPoseGate(rate_hz=100.0, stale_s=0.05)
    assert all(slow.admit(k / 50.0, k / 50.0) for k in range(100))  # under the cap: all pass


def test_gate_drops_stale_and_totals_drops() -> None:
    gate = ExternalPoseGate(rate_hz=30.0, stale_s=0.1)
    assert not gate.admit(pose_t=1.0, now=1.2)
    assert gate.admit(pose_t=1.15, now=1.2)
    gate.counts["superseded"] += 1
    stats = gate.stats()
    assert stats["external_poses_in"] == 2 and stats["external_poses_stale"] == 1
    assert stats["external_poses_dropped"] == 2
    with pytest.raises(ValueError, match="rate_hz"):
        ExternalPoseGate(0.0, 0.1)


def test_a_message_with_orientation_keeps_the_quaternion_for_the_driver() -> None:
    q = quat(0.4, 0.1, -0.2)
    msg = {"position": [1, 2, 3], "orientation": [1.05 * v for v in q]}  # not quite unit
    pose = parse_pose_message(json.dumps(msg).encode(), 5.0)
    assert isinstance(pose, ExternalPose)
    assert pose.orientation == pytest.approx(q)
    assert pose.yaw == pytest.approx(0.4)
    assert type(pose.plain()) is Pose and pose.plain() == Pose(5.0, (1.0, 2.0, 3.0), pose.yaw)
    yaw_only = parse_pose_message(b'{"position": [1, 2, 3], "yaw": 0.1}', 5.0)
    assert type(yaw_only) is Pose  # no attitude to forward: the Crazyflie gets EXT_POSITION


# ---------------------------------------------------------------------- NED attitude (pure)
angle = st.floats(-1.2, 1.2)


@given(yaw=st.floats(-3.1, 3.1), nose_up=angle, right_down=angle)
def test_attitude_enu_to_ned_matches_the_aviation_angles(yaw, nose_up, right_down) -> None:
    """A body at ENU yaw `yaw`, nose up by `nose_up` and right wing down by `right_down` has NED
    heading pi/2 - yaw, pitch +nose_up and roll +right_down (FRD: nose up and right wing down
    are positive). In FLU a nose-up pitch is a negative rotation about y (left), a
    right-wing-down roll a positive one about x."""
    roll, pitch, heading = attitude_enu_to_ned(quat(yaw, -nose_up, right_down), 99.0)
    assert roll == pytest.approx(right_down, abs=1e-9)
    assert pitch == pytest.approx(nose_up, abs=1e-9)
    assert math.remainder(heading - (math.pi / 2 - yaw), 2 * math.pi) == pytest.approx(0, abs=1e-9)


def test_attitude_without_orientation_is_level_at_the_yaw() -> None:
    assert attitude_enu_to_ned(None, 0.0) == pytest.approx((0.0, 0.0, math.pi / 2))
    assert attitude_enu_to_ned(None, math.pi / 2) == pytest.approx((0.0, 0.0, 0.0))


# ---------------------------------------------------------------------- Crazyflie
@pytest.fixture
def peer():
    p = FakeCrazyflie().start()
    yield p
    p.stop()


def cf_pose(k: int, t: float) -> ExternalPose:
    yaw = -1.0 + 0.01 * k
    q = quat(yaw, 0.05, -0.03)
    return ExternalPose(t, (0.3 + 0.001 * k, -0.2 - 0.002 * k, 0.5 + 0.0005 * k), yaw, q)


async def test_crazyflie_sends_extpose_with_the_quaternion_and_extpos_without(peer) -> None:
    """Poses with an attitude arrive as EXT_POSE (x, y, z, qx, qy, qz, qw, float32, in the pose
    log's frame {R}); yaw-only poses as EXT_POSITION; in order, at the rate sent, none lost."""
    async with flying_setup(peer, external_pose_stale_s=2.0) as (robot, _sink):
        sent = await feed(robot, 100, 0.02, cf_pose)
        sent += await feed(robot, 50, 0.02, lambda k, t: Pose(t, (1.0 + 0.01 * k, 2.0, 0.4), 0.5))
        await wait_until(
            lambda: len(peer.ext_poses) >= robot.stats["external_poses_sent"] >= 150 * 0.9,
            10.0,
            "the poses at the peer",
        )
        stats = robot.stats
    assert stats["external_poses_in"] == 150
    assert stats["external_poses_sent"] + stats["external_poses_dropped"] == 150
    assert stats["external_poses_sent"] >= 140, stats  # 50 Hz is under the 100 Hz cap
    got = list(peer.ext_poses)
    assert len(got) == stats["external_poses_sent"]
    expected = {}
    for _, p in sent:
        key = tuple(f32(v) for v in p.position)
        q = getattr(p, "orientation", None)
        expected[key] = None if q is None else tuple(f32(v) for v in (q[1], q[2], q[3], q[0]))
    order = [tuple(f32(v) for v in p.position) for _, p in sent]
    indices = [order.index(rx.position) for rx in got]  # every one is a pose we sent ...
    assert indices == sorted(indices)  # ... in the order sent
    for rx in got:
        assert rx.quaternion == expected[rx.position]
        assert rx.kind == ("position" if expected[rx.position] is None else "pose")
    assert (
        sum(rx.kind == "pose" for rx in got) >= 90
        and sum(rx.kind == "position" for rx in got) >= 45
    )
    send_rate = rate_hz([t for t, _ in sent])
    peer_rate = rate_hz([rx.t for rx in got])
    assert peer_rate == pytest.approx(send_rate, rel=0.15), (peer_rate, send_rate)


async def test_crazyflie_caps_the_rate_and_drops_stale_poses(peer) -> None:
    async with flying_setup(peer) as (robot, _sink):
        robot.send_external_pose(Pose(time.monotonic() - 1.0, (9.0, 9.0, 9.0), 0.0))  # stale
        t0 = time.monotonic()
        sent = await feed(robot, 600, 0.001, cf_pose)
        elapsed = time.monotonic() - t0
        await wait_until(
            lambda: len(peer.ext_poses) >= robot.stats["external_poses_sent"] > 0,
            10.0,
            "the poses at the peer",
        )
        stats = robot.stats
    send_rate = len(sent) / elapsed
    assert send_rate > 150, send_rate  # the test needs a source faster than the cap
    assert stats["external_poses_stale"] >= 1
    assert all(rx.position != (9.0, 9.0, 9.0) for rx in peer.ext_poses)
    assert stats["external_poses_rate_limited"] > 0
    assert len(peer.ext_poses) <= 100 * elapsed + 2, (len(peer.ext_poses), elapsed)
    assert len(peer.ext_poses) >= 0.5 * 100 * elapsed  # the cap is used, not undershot
    assert stats["external_poses_in"] == len(sent) + 1
    assert stats["external_poses_sent"] + stats["external_poses_dropped"] == len(sent) + 1


async def test_crazyflie_without_a_link_counts_instead_of_raising() -> None:
    robot = create_crazyflie({"name": "cf1", "kind": "crazyflie", "uri": "udp://127.0.0.1:9"})
    robot.send_external_pose(Pose(time.monotonic(), (0.0, 0.0, 1.0), 0.0))
    assert robot.stats["external_poses_no_link"] == 1


# ---------------------------------------------------------------------- MAVLink
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
async def test_mavlink_sends_vision_position_estimate_in_ned(autopilot) -> None:
    """Each pose arrives as VISION_POSITION_ESTIMATE: NED position, FRD Euler angles, usec the
    pose's time, covariance unknown (NaN first), at the rate sent."""
    f = await start(autopilot, cfg={"external_pose_stale_s": 2.0})
    try:

        def make(k: int, t: float) -> Pose:
            if k % 2:
                return Pose(t, (1.0 + 0.01 * k, -2.0, 0.8), 0.3)
            return ExternalPose(t, (1.0 + 0.01 * k, -2.0, 0.8), 0.7, quat(0.7, -0.1, 0.05))

        sent = await feed(f.robot, 60, 0.05, make)  # 20 Hz, under the 30 Hz cap
        await wait_until(
            lambda: len(f.vehicle.vision) >= f.robot.stats["external_poses_sent"] >= 54,
            10.0,
            "the poses at the vehicle",
        )
        stats = f.robot.stats
    finally:
        await stop(f)
    got = list(f.vehicle.vision)
    assert len(got) == stats["external_poses_sent"]
    assert stats["external_poses_sent"] + stats["external_poses_dropped"] == 60
    by_usec = {int(p.t * 1e6): p for _, p in sent}
    for rx in got:
        p = by_usec[rx.usec]  # usec is the pose's own time
        x, y, z = p.position
        assert rx.position_ned == pytest.approx((y, x, -z), abs=1e-6)  # N = y, E = x, D = -z
        roll, pitch, yaw = rx.rpy
        if isinstance(p, ExternalPose):
            assert (roll, pitch) == pytest.approx((0.05, 0.1), abs=1e-6)
            assert yaw == pytest.approx(math.pi / 2 - 0.7, abs=1e-6)
        else:
            assert (roll, pitch) == (0.0, 0.0)
            assert yaw == pytest.approx(math.pi / 2 - 0.3, abs=1e-6)
        assert math.isnan(rx.covariance[0]) and not any(rx.covariance[1:])
        assert rx.reset_counter == 0
    assert [rx.usec for rx in got] == sorted(rx.usec for rx in got)
    assert rate_hz([rx.t for rx in got]) == pytest.approx(rate_hz([t for t, _ in sent]), rel=0.15)


async def test_mavlink_answers_timesync_so_px4_maps_the_pose_time() -> None:
    """PX4 maps VISION_POSITION_ESTIMATE.usec onto its own clock only after syncing on answers
    to its TIMESYNC requests: the driver answers, and the mapped usec is when the pose was
    handed over, on the autopilot's clock (within the link's few milliseconds)."""
    f = await start("px4")
    try:
        for _ in range(5):
            f.vehicle.request_timesync()
            await asyncio.sleep(0.05)
        await wait_until(lambda: len(f.vehicle.timesync_samples) >= 3, 10.0, "TIMESYNC answers")
        sent_at = f.vehicle.boot_ns() // 1000
        f.robot.send_external_pose(Pose(time.monotonic(), (0.0, 0.0, 1.0), 0.0))
        await wait_until(lambda: f.vehicle.vision, 10.0, "the pose")
    finally:
        await stop(f)
    mapped = f.vehicle.sync_stamp_us(f.vehicle.vision[0].usec)
    rtt_ns, _ = min(f.vehicle.timesync_samples)
    assert abs(mapped - sent_at) <= 1000 + rtt_ns // 1000, (mapped - sent_at, rtt_ns)


def test_link_plan_makes_room_for_vision_position_estimate() -> None:
    """The frame the driver sends is the size the plan counts (MAVLink 2 drops trailing
    zeros); on a budgeted link the external pose gets at most half the setpoints' room and the
    total stays within it; on an unlimited one nothing changes but the count."""
    mav = mav2.MAVLink(None, 255, 190)
    msg = mav.vision_position_estimate_encode(
        123456789, 0.5, -1.5, -0.8, 0.01, -0.02, 1.2, [math.nan] + [0.0] * 20, 0
    )
    assert len(msg.pack(mav)) == MAVLINK2_OVERHEAD + VISION_PAYLOAD_BYTES
    budget = 1920.0  # 19200 baud
    without = plan_link(50.0, 2.0, budget)
    with_vision = plan_link(50.0, 2.0, budget, vision_hz=30.0)
    assert 5 <= with_vision.vision_hz <= 30
    assert with_vision.setpoint_hz < without.setpoint_hz
    assert with_vision.up_bytes_s <= 0.8 * budget
    assert with_vision.vision_hz * len(msg.pack(mav)) <= 0.5 * 0.8 * budget
    free = plan_link(50.0, 2.0, None, vision_hz=30.0)
    assert (free.setpoint_hz, free.vision_hz) == (50.0, 30.0)
    robot = create_mavlink({"name": "m", "kind": "mavlink", "uri": "/dev/ttyUSB0:19200"})
    assert robot.link_plan.vision_hz == 0.0
    robot.send_external_pose(Pose(time.monotonic(), (0.0, 0.0, 1.0), 0.0))  # not connected
    assert robot.stats["external_poses_no_link"] == 1
    assert robot.link_plan == plan_link(
        50.0, 2.0, budget, source="serial 19200 baud", vision_hz=30.0
    )


async def test_mavlink_caps_the_rate() -> None:
    f = await start("ardupilot")
    try:
        t0 = time.monotonic()
        sent = await feed(f.robot, 300, 0.002, lambda k, t: Pose(t, (0.01 * k, 0.0, 1.0), 0.0))
        elapsed = time.monotonic() - t0
        await wait_until(
            lambda: len(f.vehicle.vision) >= f.robot.stats["external_poses_sent"] > 0,
            10.0,
            "the poses at the vehicle",
        )
        stats = f.robot.stats
    finally:
        await stop(f)
    assert len(sent) / elapsed > 60  # faster than the 30 Hz cap
    assert stats["external_poses_rate_limited"] > 0
    assert len(f.vehicle.vision) <= 30 * elapsed + 2
    assert len(f.vehicle.vision) >= 0.5 * 30 * elapsed


# ---------------------------------------------------------------------- the daemon path
def daemon_robot(table: dict, endpoint: str):
    pose = {"source": f"zenoh:mocap/{table['name']}", "connect": [endpoint], "stale_s": 1.0}
    cfg = {
        "users": [{"name": "ann", "imu": {"kind": "sim"}}],
        "robots": [{**table, "pose": pose}],
    }
    robot = build_robots(parse_config(cfg))[table["name"]]
    assert isinstance(robot, ExternalPoseRobot)
    return robot


async def publish_until(pub, done, k0: float = 0.0) -> list[dict]:
    """Publish mocap poses at 50 Hz until `done()`; the messages sent."""
    sent = []
    k = 0
    while not done():
        yaw = 0.2 + 0.001 * k
        w, x, y, z = quat(yaw)
        msg = {"position": [0.5 + 0.001 * k, -0.25, 0.75], "orientation": [w, x, y, z]}
        pub.put(json.dumps(msg))
        sent.append(msg)
        k += 1
        await asyncio.sleep(0.02)
    return sent


async def run_from_bridge(table: dict, done) -> tuple[ExternalPoseRobot, RobotRecorder, list]:
    """Build the robot as the daemon does, with a `[robots.pose]` source on a mocap bridge,
    run it, and publish until `done()`; the robot, what reached the engine, the messages."""
    with mocap_bridge() as (session, endpoint):
        pub = session.declare_publisher(f"mocap/{table['name']}")
        robot = daemon_robot(table, endpoint)
        sink = RobotRecorder()
        task = asyncio.create_task(robot.run(sink))
        try:
            await wait_until(lambda: robot.inner.link_state.value == "connected", 10.0, "connect")
            sent = await asyncio.wait_for(publish_until(pub, done), 30.0)
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    return robot, sink, sent


async def test_daemon_pose_source_reaches_the_crazyflie_firmware(peer) -> None:
    table = {"name": "cf1", "kind": "crazyflie", "uri": peer.uri, **CF_FAST}
    robot, sink, sent = await run_from_bridge(table, lambda: len(peer.ext_poses) >= 20)
    published = {tuple(f32(v) for v in m["position"]): m for m in sent}
    for rx in peer.ext_poses:
        m = published[rx.position]  # each one is a published pose, bit for bit in float32
        w, x, y, z = m["orientation"]
        assert rx.kind == "pose"
        assert rx.quaternion == pytest.approx((x, y, z, w), abs=1e-6)
    assert robot.inner.stats["external_poses_sent"] >= 20
    assert sink.poses and all(p.position[1:] == (-0.25, 0.75) for p in sink.poses)  # mocap only
    assert all(type(p) is Pose for p in sink.poses)  # the engine gets plain poses


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
async def test_daemon_pose_source_reaches_the_autopilot(autopilot) -> None:
    vehicle = MavlinkVehicle(autopilot).start()
    try:
        table = {"name": "m1", "kind": "mavlink", "uri": vehicle.uri, **MAV_FAST}
        _robot, sink, sent = await run_from_bridge(table, lambda: len(vehicle.vision) >= 10)
    finally:
        vehicle.stop()
    xs = {f32(m["position"][0]) for m in sent}
    for rx in vehicle.vision:
        n, e, d = rx.position_ned
        assert (n, d) == pytest.approx((-0.25, -0.75), abs=1e-6)
        assert f32(e) in xs
        assert rx.rpy[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
        assert 0.0 < math.pi / 2 - rx.rpy[2] - 0.2 < 0.001 * len(sent) + 1e-6
    assert sink.poses and all(p.position[1:] == (-0.25, 0.75) for p in sink.poses)


async def test_crazyflie_selects_the_kalman_estimator_and_resets_it_on_the_ground() -> None:
    """Without a positioning deck the firmware runs the complementary estimator, which drops
    external poses: the first pose switches to the Kalman estimator and resets it (landed), so
    the poses after it are used."""
    peer = FakeCrazyflie(estimator=1).start()
    try:
        async with flying_setup(peer, external_pose_stale_s=2.0) as (robot, _sink):
            await feed(robot, 30, 0.02, cf_pose)
            await wait_until(lambda: peer.ext_poses and peer.ext_poses[-1].fused, 10.0, "fused")
            stats = robot.stats
    finally:
        peer.stop()
    assert peer.params["stabilizer.estimator"][1] == 2
    assert peer.counts["kalman_resets"] == 1 and peer.params["kalman.resetEstimation"][1] == 0
    assert stats["estimator_switched"] == 1 and stats["kalman_resets"] == 1
    assert sum(rx.fused for rx in peer.ext_poses) >= 20


async def test_crazyflie_does_not_reset_the_estimator_in_the_air(peer) -> None:
    async with flying_setup(peer, external_pose_stale_s=2.0) as (robot, _sink):
        await robot.takeoff(0.4)
        await feed(robot, 20, 0.02, cf_pose)
        await wait_until(lambda: len(peer.ext_poses) >= 15, 10.0, "the poses")
        await robot.land()
        assert robot.stats["kalman_resets"] == 0
    assert peer.counts["kalman_resets"] == 0
