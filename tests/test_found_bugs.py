"""Bugs the fuzzers and the randomized safety sessions found in other people's files.

Each test is the smallest exact reproduction and asserts the documented contract (it
failed until the owner fixed the code; it now guards against a regression). The fuzz
harnesses also count these faults (`escaped`, `nonfinite_poses`, `pattern_violations`,
`unusable`...) so a regression shows in their counts and in results/fuzz.json.
"""

from __future__ import annotations

import logging
import math
import tomllib

import numpy as np
import pytest

from drivers import arsdk
from drivers.bebop import BebopConfig, BebopDriver
from drivers.mavlink import MavlinkOptions, MavlinkRobot, mav2
from pointd.core.actions import SendSetpoint
from pointd.core.engine import (
    CommandError,
    Engine,
    EngineConfig,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.pointing import BodyModel
from pointd.core.types import ButtonEvent, FlightState, Pose, Sample
from pointd.runtime.bus import parse_args
from pointd.runtime.config import ConfigError, load_config, parse_config
from pointd.sim.person import true_arm_quaternion
from pointd.sim.scenarios import identify
from tests.peers import RobotRecorder
from tests.test_fuzz_config import CONFIG_DIR
from tests.test_fuzz_radio import SIGNING_KEY, _mavlink_setup, _signer, _vehicle

pytestmark = pytest.mark.timeout(60)


# -- pointd/core/engine.py: Engine.command -------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "args"),
    [
        ("engage", {"user": ["participant"]}),
        ("workspace", {"user": {"a": 1}, "surface": "hplane"}),
        ("takeoff", {"robot": ["cf1"]}),
        ("estop", {"robot": {"x": 1}}),
    ],
)
def test_engine_command_unhashable_name_is_a_command_error(name, args):
    """A JSON list/object as `user` or `robot` raises TypeError (unhashable) out of
    `Engine._arg_user/_arg_robot` (`name not in self.core.users`), not CommandError."""
    engine = Engine(identify().engine_config())
    with pytest.raises(CommandError):
        engine.command(name, args, 0.0)


# -- pointd/runtime/bus.py: parse_args ----------------------------------------------------------------


def test_parse_args_deep_nesting_is_a_command_error():
    """`json.loads` raises RecursionError on deeply nested input; parse_args lets it out
    (Bus._answer then fails the query without a reply)."""
    with pytest.raises(CommandError):
        parse_args(b"[" * 100_000)


# -- pointd/runtime/config.py: load_config -----------------------------------------------------------


def test_load_config_non_utf8_file_is_a_config_error(tmp_path):
    """tomllib raises UnicodeDecodeError on a file that is not UTF-8; load_config only
    maps OSError and TOMLDecodeError."""
    path = tmp_path / "pointd.toml"
    path.write_bytes(b'node = "lab\xff"\n')
    with pytest.raises(ConfigError):
        load_config(path)


def test_config_user_and_robot_with_one_name_is_refused():
    """parse_config checks names unique within [[users]] and within [[robots]] but not
    across them; the Engine then refuses the accepted config ("user and robot names
    must be unique"), so the daemon fails after validation said the file was fine.
    Found by benchmarks/fuzz.py (config_tables, 100,000 inputs)."""
    doc = tomllib.loads((CONFIG_DIR / "sim.toml").read_text())
    doc["robots"][0]["name"] = doc["users"][0]["name"]
    with pytest.raises(ConfigError):
        parse_config(doc)


# -- drivers/arsdk.py: ArsdkLink.datagram_received --------------------------------------------


def test_arsdk_ack_for_a_high_buffer_does_not_raise():
    """A DATA_WITH_ACK frame on buffer >= 128 makes the link ACK on buffer + 128 > 255:
    `encode_frame` raises struct.error out of datagram_received (the rest of the
    datagram is lost). It should be counted as malformed and dropped."""
    link = arsdk.ArsdkLink(lambda cmd, buf, t: None, clock=lambda: 0.0)
    frame = arsdk.Frame(arsdk.FRAME_DATA_WITH_ACK, 200, 0, b"\x00\x05\x01\x00\x50")
    link.datagram_received(arsdk.encode_frame(frame), ("127.0.0.1", 1))
    assert link.stats.malformed == 1


# -- drivers/bebop.py ------------------------------------------------------------------------


def test_bebop_nan_speed_does_not_poison_odometry():
    """SpeedChanged with a NaN component is integrated: the odometry position is NaN
    from then on, for every later pose (until a reconnect)."""
    driver = BebopDriver(BebopConfig.from_table({"name": "b", "kind": "bebop", "uri": "127.0.0.1"}))
    sink = RobotRecorder()
    driver._sink = sink
    speed = "PilotingState.SpeedChanged"
    driver._on_command(
        arsdk.Command(speed, {"speedX": 0.0, "speedY": 0.0, "speedZ": 0.0}), 127, 0.0
    )
    driver._on_command(
        arsdk.Command(speed, {"speedX": math.nan, "speedY": 0.0, "speedZ": 0.0}), 127, 0.1
    )
    driver._on_command(
        arsdk.Command(speed, {"speedX": 0.0, "speedY": 0.0, "speedZ": 0.0}), 127, 0.2
    )
    assert all(math.isfinite(v) for v in sink.poses[-1].position), sink.poses[-1]


def test_bebop_config_default_host():
    """`uri` is optional, but leaving it out fails with "expected a host, got <member
    'host' of 'BebopConfig' objects>": `cls.host` on a slots dataclass is a descriptor."""
    conf = BebopConfig.from_table({"name": "b", "kind": "bebop"})
    assert isinstance(conf.host, str) and conf.host


# -- drivers/mavlink.py ----------------------------------------------------------------------


def _bound_vehicle() -> tuple:
    """A MavlinkRobot that has seen its vehicle's heartbeat, its sink, and the vehicle encoder."""
    robot, sink = _mavlink_setup()
    mav = _vehicle()
    hb = mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    robot._on_bytes(hb.pack(mav))
    return robot, sink, mav


def test_mavlink_non_finite_position_is_dropped():
    """LOCAL_POSITION_NED with NaN x reaches the sink as a NaN pose (the Crazyflie driver
    drops non-finite poses and counts them as malformed; MAVLink should too)."""
    robot, sink, mav = _bound_vehicle()
    robot._on_bytes(
        mav2.MAVLink_local_position_ned_message(1, math.nan, 0.0, -1.0, 0, 0, 0).pack(mav)
    )
    assert all(all(math.isfinite(v) for v in (*p.position, p.yaw)) for p in sink.poses), sink.poses


def test_mavlink_infinite_attitude_yaw_is_dropped_quietly(caplog):
    """ATTITUDE with yaw=inf raises ValueError (math.remainder) inside the handler; the
    receive loop contains it but logs a traceback at ERROR for a malformed value."""
    robot, _sink, mav = _bound_vehicle()
    with caplog.at_level(logging.ERROR, logger="drivers.mavlink"):
        robot._on_bytes(mav2.MAVLink_attitude_message(1, 0.0, 0.0, math.inf, 0, 0, 0).pack(mav))
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert math.isfinite(robot._yaw)


def test_mavlink_signed_link_survives_a_corrupted_signature(tmp_path):
    """pymavlink's `MAVLink.check_signature` stores the stream's timestamp BEFORE it
    compares the signature, so one frame whose signature block is corrupted (or forged
    by anyone on the network, no key needed) with a larger timestamp makes every later
    genuine frame "old": the signed vehicle is locked out until it restarts. The driver
    enables signing (MavlinkRobot with signing_key_file) and inherits this; it needs a
    check that verifies the signature before the timestamp is recorded. Found by
    tests/test_fuzz_radio.py::fuzz_mavlink_signed (only ~10 % of genuine probes survive)."""
    key_file = tmp_path / "mav.key"
    key_file.write_bytes(SIGNING_KEY)
    opts = MavlinkOptions.from_config(
        {"name": "m", "kind": "mavlink", "uri": "udpout:127.0.0.1:9"}
        | {"signing_key_file": str(key_file)}
    )
    robot, sink = MavlinkRobot(opts, clock=lambda: 100.0), RobotRecorder()
    robot._sink = sink
    robot._update_signing_time()
    vehicle = _signer(SIGNING_KEY)
    vehicle.signing.timestamp = robot._mav.signing.timestamp
    hb = mav2.MAVLink_heartbeat_message(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    robot._on_bytes(hb.pack(vehicle))

    def position(x: float) -> bytes:
        return mav2.MAVLink_local_position_ned_message(0, 0.0, x, -1.0, 0, 0, 0).pack(vehicle)

    robot._on_bytes(position(1.0))
    corrupted = bytearray(position(2.0))
    corrupted[-7] ^= 0x80  # the top byte of the 48-bit signature timestamp
    robot._on_bytes(bytes(corrupted))
    robot._on_bytes(position(3.0))
    assert [p.position[0] for p in sink.poses] == [1.0, 3.0]


# -- pointd/core/interaction: localization patterns bypass the safety filter ---------------------


BODY = BodyModel()
FENCE = SafetyConfig(geofence_min=(-3.0, -3.0, 0.0), geofence_max=(3.0, 3.0, 2.5))


def _fly(
    start: tuple[float, float, float],
    script: dict,
    ticks: int,
    aim: tuple[float, float, float] | None = None,
    glitches: tuple[int, ...] = (),
    **interaction: object,
) -> list[SendSetpoint]:
    """One user, one robot hovering at `start` ({R} = {H}), pointing at `aim` (or the
    robot); `script[k](engine, t)` runs before tick k, a NaN pose replaces the pose at
    ticks in `glitches`. Returns every SendSetpoint the engine emitted."""
    cfg = EngineConfig(
        (UserSpec("u", BODY),),
        (RobotSpec("r", frame=(0.0, 0.0, 0.0, 0.0)),),
        FENCE,
        InteractionConfig(**interaction),
    )
    engine = Engine(cfg)
    engine.on_flight_state("r", FlightState.FLYING)
    engine.on_pose("r", Pose(0.0, start))
    engine.command("takeoff", {}, 0.0)
    q = true_arm_quaternion(BODY, np.array(aim or start))
    sent = []
    for k in range(1, ticks):
        t = k * 0.02
        engine.on_sample("u", Sample(t, q))
        engine.on_pose("r", Pose(t, (math.nan, start[1], start[2]) if k in glitches else start))
        if k in script:
            script[k](engine, t)
        sent += [a for a in engine.tick(t) if isinstance(a, SendSetpoint)]  # must not raise
    return sent


def _localize(engine: Engine, t: float) -> None:
    engine.command("localize", {}, t)


def _engage(engine: Engine, t: float) -> None:
    assert engine.command("engage", {}, t)["ok"]


def test_localization_pattern_setpoints_respect_the_geofence():
    """`Interaction._robot_motion` streams the localization pattern (and
    `end_localization` the return to its start) as raw SendSetpoints, without
    `SafetyFilter`: a robot hovering 0.2 m inside the fence (and one 1.3 m from the
    user, keep-out 1 m) flies its 0.6 m pattern outside it / into the keep-out (found
    by tests/test_safety_invariants.py: ~1,000 of ~20,000 setpoints in 1,000 sessions).
    With a known frame the pattern could be filtered like any other setpoint."""
    unsafe = [
        a.setpoint.position
        for start in ((0.0, 2.8, 1.0), (1.3, 0.0, 1.0))
        for a in _fly(start, {5: _localize}, 400)
        if max(map(abs, a.setpoint.position[:2])) > 3.0
        or math.hypot(*a.setpoint.position[:2]) < FENCE.keep_out_radius
    ]
    assert not unsafe, f"{len(unsafe)} pattern setpoints outside the safe set, e.g. {unsafe[0]}"


def test_nan_pose_during_localization_does_not_crash_the_tick():
    """`Engine.on_pose` queues every pose for a running localization unchecked; at the
    next tick `MultiLocalizer.add_pose` raises ValueError ("position must be 3 finite
    numbers") out of `Engine.tick`: one odometry glitch while localizing stops the loop.
    Found by tests/test_safety_invariants.py (NaN pose fault)."""
    _fly((2.0, 0.0, 1.0), {5: _localize}, 60, glitches=(30,))


def test_nan_pose_at_clutch_engage_does_not_crash_the_tick():
    """With the clutch, pressing it while PAUSED re-anchors the workspace at the robot's
    position: a NaN pose makes `WorkspaceSwitcher.anchor` raise ValueError ("eyes and
    robot_position must be finite") out of `Engine.tick` (engage has the same path).
    `Engine.on_pose` should drop non-finite poses. Found by the randomized sessions
    with NaN odometry poses (`run_session(6000441, pose_glitches=True)`)."""

    def press_clutch(engine: Engine, t: float) -> None:
        engine.on_button("u", ButtonEvent(t, True, 1))

    script = {10: _engage, 20: press_clutch}  # engaged paused: the clutch is not held
    _fly((2.0, 0.0, 1.0), script, 30, glitches=(20,), clutch=True, clutch_button=1)


def test_nan_pose_keeps_setpoints_finite():
    """Control: an odometry glitch (NaN pose) does NOT reach the setpoints (passes today)."""
    sent = _fly((2.0, 0.0, 1.0), {10: _engage}, 120, aim=(2.5, 1.0, 1.0), glitches=(20, 40, 60))
    assert sent and all(math.isfinite(v) for a in sent for v in a.setpoint.position)
