"""External pose sources (pointd.runtime.poses): a robot's pose from a mocap bridge over Zenoh
or from a mocap system through `motioncapture`, instead of its own odometry."""

from __future__ import annotations

import asyncio
import json
import math
import time
from types import SimpleNamespace

import pytest

from pointd.core.types import Pose
from pointd.runtime.config import ConfigError, build_robots, parse_config
from pointd.runtime.poses import (
    ExternalPoseRobot,
    PoseFeed,
    PoseMessageError,
    PoseSourceConfig,
    PoseSourceError,
    parse_pose_message,
    run_mocap_source,
    wrap_robot,
    yaw_of,
)
from pointd.sim import devices as sim_devices
from tests.peers import RobotRecorder, wait_until
from tests.peers.mocap_bridge import mocap_bridge


def _config(pose: dict) -> dict:
    return {
        "users": [{"name": "ann", "imu": {"kind": "sim"}}],
        "robots": [{"name": "cf1", "kind": "sim", "pose": pose}],
    }


def test_message_forms_and_rejections() -> None:
    p = parse_pose_message(b'{"position": [1, 2, 0.5], "yaw": 0.3}', 7.0)
    assert p == Pose(7.0, (1.0, 2.0, 0.5), 0.3)
    half = math.sqrt(0.5)  # 90 deg about z
    q = parse_pose_message(json.dumps({"position": [0, 0, 1], "orientation": [half, 0, 0, half]}).encode(), 1.0)
    assert q.yaw == pytest.approx(math.pi / 2)
    for bad in (b"", b"[1,2]", b"not json", b'{"position": [1, 2]}', b'{"position": [1, 2, "x"], "yaw": 0}',
                b'{"position": [1, 2, 3]}', b'{"position": [1, 2, 3], "yaw": NaN}',
                b'{"position": [1, 2, 3], "orientation": [2, 0, 0, 0]}', b"[" * 5000 + b"]" * 5000):  # fmt: skip
        with pytest.raises(PoseMessageError):
            parse_pose_message(bad, 0.0)


def test_yaw_of_matches_axis_angle() -> None:
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.9):
        assert yaw_of(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)) == pytest.approx(yaw)


def test_feed_is_stale_after_stale_s() -> None:
    feed = PoseFeed(stale_s=0.2)
    assert feed(0.0) is None
    feed.push(Pose(10.0, (0.0, 0.0, 1.0), 0.0))
    assert feed(10.1) is not None
    assert feed(10.21) is None


def test_config_validates_the_pose_table_with_its_path() -> None:
    cfg = parse_config(_config({"source": "zenoh:mocap/cf1"}))
    assert cfg.robots[0].table["pose"]["source"] == "zenoh:mocap/cf1"
    for pose, key in (
        ({"source": "udp:1"}, "robots[0].pose.source"),
        ({"source": "mocap:nonesuch", "host": "h"}, "robots[0].pose.source"),
        ({"source": "mocap:vicon"}, "robots[0].pose.host"),
        ({"source": "zenoh:a", "stale_s": 0}, "robots[0].pose.stale_s"),
        ({"source": "zenoh:a", "colour": 1}, "robots[0].pose.colour"),
    ):
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            parse_config(_config(pose))


def test_build_wraps_a_driver_that_forwards_poses() -> None:
    robots = build_robots(parse_config(_config({"source": "zenoh:mocap/cf1", "stale_s": 0.3})))
    robot = robots["cf1"]
    assert isinstance(robot, ExternalPoseRobot)
    assert isinstance(robot.inner, sim_devices.SimRobotDevice)
    assert robot.feed.stale_s == 0.3
    robot.feed.push(Pose(0.0, (0.0, 0.0, 1.0), 0.0))
    assert robot.inner.external_poses == 1  # the autopilot got it


def test_a_driver_that_cannot_use_the_pose_is_refused() -> None:
    class Plain:
        name = "x"

    with pytest.raises(PoseSourceError, match="neither fly on an external pose"):
        wrap_robot(lambda table: Plain(), {}, {"source": "zenoh:a"}, "x")


def test_missing_motioncapture_names_the_extra(monkeypatch) -> None:
    import builtins

    real = builtins.__import__

    def no_mocap(name, *a, **kw):
        if name == "motioncapture":
            raise ImportError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_mocap)
    with pytest.raises(ConfigError, match=r"pointd\[mocap\]"):
        build_robots(parse_config(_config({"source": "mocap:optitrack", "host": "10.0.0.2"})))


async def test_zenoh_bridge_poses_replace_odometry_and_stop_when_the_bridge_stops() -> None:
    """A mocap bridge on loopback publishes the robot's pose; the engine-side sink sees those
    poses and none of the simulated odometry; bad messages are counted; when the bridge stops
    the feed goes stale (and the sink gets no further pose)."""
    with mocap_bridge() as (bridge, endpoint):
        pub = bridge.declare_publisher("mocap/cf1")
        table = {"name": "cf1", "kind": "sim", "position": [5.0, 5.0, 0.0]}
        robot = wrap_robot(sim_devices.create_robot, table, {"source": "zenoh:mocap/cf1", "connect": [endpoint]}, "cf1")
        sink = RobotRecorder()
        task = asyncio.create_task(robot.run(sink))
        try:
            async def publish_until_seen() -> None:
                k = 0
                while not sink.poses:
                    pub.put(json.dumps({"position": [1.0, 2.0, 0.5 + 0.001 * k], "yaw": 0.25}))
                    pub.put(b"garbage")
                    k += 1
                    await asyncio.sleep(0.02)

            await asyncio.wait_for(publish_until_seen(), timeout=30.0)
            await wait_until(lambda: robot.feed.bad >= 1, 10.0, "a bad message counted")
            assert sink.states, "the driver's own flight state still reaches the engine"
            assert all(p.position[:2] == (1.0, 2.0) and p.yaw == 0.25 for p in sink.poses), "no odometry pose"
            seen = len(sink.poses)
            bridge.close()
            await wait_until(lambda: robot.feed(time.monotonic()) is None, 10.0, "the feed going stale")
            assert len(sink.poses) == seen or all(p.position[:2] == (1.0, 2.0) for p in sink.poses)
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task


async def test_mocap_source_reads_the_rigid_body() -> None:
    """The motioncapture adapter: the named rigid body's position and heading reach the feed;
    other bodies do not (the package ships no simulated system, so connect is replaced)."""
    yaw = 0.7
    frames = {"n": 0}

    class FakeMocap:
        def __init__(self) -> None:
            self.rigidBodies: dict = {}

        def waitForNextFrame(self) -> None:
            time.sleep(0.005)
            frames["n"] += 1
            q = SimpleNamespace(w=math.cos(yaw / 2), x=0.0, y=0.0, z=math.sin(yaw / 2))
            self.rigidBodies = {
                "cf1": SimpleNamespace(position=(0.1 * frames["n"], 0.0, 1.0), rotation=q),
                "other": SimpleNamespace(position=(9.0, 9.0, 9.0), rotation=q),
            }

    opened = []

    def connect(system: str, args: dict) -> FakeMocap:
        opened.append((system, args))
        return FakeMocap()

    cfg = PoseSourceConfig.from_table({"source": "mocap:optitrack", "host": "10.0.0.2"}, "cf1")
    feed = PoseFeed()
    task = asyncio.create_task(run_mocap_source(cfg, feed, connect=connect))
    try:
        await wait_until(lambda: feed.count >= 5, 20.0, "five mocap poses")
    finally:
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    assert opened == [("optitrack", {"hostname": "10.0.0.2"})]
    assert feed.latest.yaw == pytest.approx(yaw)
    assert feed.latest.position[1:] == (0.0, 1.0)
    assert feed.latest.orientation == pytest.approx((math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))
