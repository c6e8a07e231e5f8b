"""Bebop 2 driver: pure controller/odometry/config, then the driver against the fake Bebop on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import bebop
from drivers.bebop import BebopConfig, ControlParams, Odometry, position_control
from pointd.core.types import FlightState, Led, LinkState, Pose, Setpoint
from pointd.runtime.devices import DeviceError, DeviceTimeout, Robot
from tests.peers import RobotRecorder, wait_until
from tests.peers.bebop_peer import Airframe, FakeBebop, VehicleModel

P = ControlParams()
finite = st.floats(-20, 20, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
vec = st.tuples(finite, finite, st.floats(0, 5))

# --- pure parts -----------------------------------------------------------------------------------


@given(vec, st.tuples(finite, finite, finite), angle, vec, st.one_of(st.none(), angle))
def test_pcmd_always_within_limits(pos, vel, yaw, target, tyaw):
    cmd = position_control(pos, vel, yaw, target, P, tyaw)
    assert cmd.flag == 1
    assert all(-100 <= v <= 100 for v in (cmd.roll, cmd.pitch, cmd.yaw, cmd.gaz))


@given(vec, angle, st.floats(-10, 10), st.floats(-10, 10), angle)
def test_controller_is_rotation_invariant(pos, yaw, dx, dy, rot):
    """Turning the world and the drone together leaves the body-frame command unchanged."""
    target = (pos[0] + dx, pos[1] + dy, pos[2])
    a = position_control(pos, (0.0, 0.0, 0.0), yaw, target, P)
    c, s = math.cos(rot), math.sin(rot)
    rpos = (c * pos[0] - s * pos[1], s * pos[0] + c * pos[1], pos[2])
    rtgt = (c * target[0] - s * target[1], s * target[0] + c * target[1], target[2])
    b = position_control(rpos, (0.0, 0.0, 0.0), yaw + rot, rtgt, P)
    assert abs(a.roll - b.roll) <= 1 and abs(a.pitch - b.pitch) <= 1


@given(angle, st.floats(0.2, 5.0))
def test_controller_pushes_towards_target_in_body_frame(yaw, dist):
    pos = (0.0, 0.0, 1.0)
    ahead = (dist * math.cos(yaw), dist * math.sin(yaw), 1.0)
    cmd = position_control(pos, (0.0, 0.0, 0.0), yaw, ahead, P)
    assert cmd.pitch > 0 and abs(cmd.roll) <= 1  # straight ahead: pitch forward only
    right = (dist * math.sin(yaw), -dist * math.cos(yaw), 1.0)
    cmd = position_control(pos, (0.0, 0.0, 0.0), yaw, right, P)
    assert cmd.roll > 0 and abs(cmd.pitch) <= 1
    up = position_control(pos, (0.0, 0.0, 0.0), yaw, (0.0, 0.0, 1.0 + dist), P)
    assert up.gaz > 0 and up.roll == up.pitch == 0


def test_controller_details():
    at_rest = position_control((1, 2, 1), (0, 0, 0), 0.3, (1, 2, 1), P, 0.3)
    assert (at_rest.roll, at_rest.pitch, at_rest.yaw, at_rest.gaz) == (0, 0, 0, 0)
    ccw = position_control((0, 0, 1), (0, 0, 0), 0.0, (0, 0, 1), P, 0.5)
    assert ccw.yaw < 0  # PCMD yaw is clockwise-positive; a CCW (ENU) turn is negative
    moving = position_control((0, 0, 1), (1.0, 0, 0), 0.0, (0, 0, 1), P)
    assert moving.pitch < 0  # damping: moving forward at the target -> pitch back
    far = position_control((0, 0, 1), (0, 0, 0), 0.0, (100, 0, 1), P)
    assert far.pitch < 100  # speed limit: the drone is not asked for full tilt from rest
    assert bebop.pcmd_stamp(1.5, 3) == (3 << 24) | 1500


def test_closed_loop_converges_with_5hz_feedback():
    """The controller on the peer's vehicle model, fed by 5 Hz odometry, reaches the target."""
    m = VehicleModel(state="hovering", position=[0.0, 0.0, 1.0], yaw=0.4)
    odo = Odometry()
    target = (2.0, -1.0, 1.5)
    t = 0.0
    for k in range(20 * 12):  # 12 s at 20 Hz
        if k % 4 == 0:
            ned = (m.velocity[1], m.velocity[0], -m.velocity[2])
            odo.on_speed(t, ned)
            odo.on_altitude(m.position[2])
            odo.on_attitude(math.pi / 2 - m.yaw)
        cmd = position_control(odo.predict(t), odo.velocity, odo.yaw, target, P, 1.0)
        pcmd = {"flag": 1, "roll": cmd.roll, "pitch": cmd.pitch, "yaw": cmd.yaw, "gaz": cmd.gaz}
        for _ in range(5):
            m.step(t, 0.01, pcmd)
            t += 0.01
    assert math.dist(m.position, target) < 0.1
    assert math.dist(odo.predict(t), m.position) < 0.1
    assert abs(bebop.wrap_angle(m.yaw - 1.0)) < 0.05


@pytest.mark.parametrize(("tau", "latency"), [(0.08, 0.0), (0.18, 0.1), (0.38, 0.25)])
def test_lag_identifier_learns_lag_age_and_authority(tau, latency):
    """Commands through a first-order lag `tau`, reported `latency` s late at 5 Hz with 70 %
    authority: the bank picks that lag and age and the gain."""
    ident = bebop.LagIdentifier(memory=10.0, tau=0.3, latency=0.3)
    actual = [0.0, 0.0]
    reports: list[tuple[float, tuple[float, float]]] = []
    t, dt = 0.0, 0.05
    for k in range(400):  # 20 s of a varying command at 20 Hz, the plant at 1 kHz
        t = k * dt
        ident.advance(t, dt)
        cmd = (1.5 * math.sin(1.3 * t) + math.copysign(0.5, math.sin(0.4 * t)), math.cos(0.9 * t))
        ident.sent(cmd)
        for _ in range(50):
            for i in range(2):
                actual[i] += (0.7 * cmd[i] - actual[i]) * (0.001 / tau)
        if k % 4 == 0:
            reports.append((t + dt + latency, (actual[0], actual[1])))
        while reports and reports[0][0] <= t + dt + 1e-9:
            ident.observe(*reports.pop(0))
    print(f"tau {tau} -> {ident.tau}, latency {latency} -> {ident.latency}, {ident.authority:.3f}")
    assert ident.tau + ident.latency == pytest.approx(tau + latency, abs=0.08)  # the total lag
    assert ident.latency == pytest.approx(latency, abs=0.1)
    assert ident.authority == pytest.approx(0.7, abs=0.05)


def test_lag_identifier_keeps_its_prior_in_a_still_hover():
    ident = bebop.LagIdentifier(memory=10.0, tau=0.26, latency=0.2)
    for k in range(200):
        ident.advance(k * 0.05, 0.05)
        ident.sent((0.8, -0.2))  # a steady lean (wind): says nothing about the lag
        if k % 4 == 0:
            ident.observe(k * 0.05, (0.8, -0.2))
    assert (ident.tau, ident.latency) == (0.26, 0.2)


@pytest.mark.parametrize(
    "airframe",
    [
        Airframe(0.3, 0.3, 5.0, 0.2, (2.0, 0.0), 0.4, 0.5, 0.01),  # slow, late, windy, sagging
        Airframe(0.8, 0.08, 10.0, 0.0, (0.0, -2.0)),  # brisk and draggy, headwind on y
        Airframe(0.8, 0.3, 5.0, 0.2, (-1.4, 1.4), 0.4, 0.5, 0.01),
    ],
    ids=["slow-late-tailwind", "brisk-draggy", "slow-late-draggy"],
)
def test_position_loop_holds_across_the_airframe_family(airframe):
    """The driver's controller, in simulated time on airframes unlike the nominal one
    (benchmarks/robots_bebop_family.py runs the whole family): a 1 m step settles within 5 cm
    in 3 s with < 20 % overshoot, as the memoryless PD loop with its old gains did not."""
    from benchmarks.robots_bebop_family import new_controller, old_controller, step_response

    new = step_response(airframe, new_controller)
    assert new["settle_s"] <= 3.0 and new["overshoot_pct"] < 20.0, new
    old = step_response(airframe, old_controller)
    assert old["settle_s"] > 3.0 or old["overshoot_pct"] >= 20.0, old


@given(st.tuples(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(-0.5, 0.5)))
def test_target_velocity_estimate(v):
    est = bebop.TargetVelocity(limit=1.5)
    prev = None
    for k in range(40):  # setpoints at 50 Hz moving at constant velocity v
        sp = Setpoint(k * 0.02, (v[0] * k * 0.02, v[1] * k * 0.02, 1.0 + v[2] * k * 0.02))
        out = est.update(prev, sp)
        prev = sp
    assert math.dist(out, v) < 1e-3
    assert est.update(prev, Setpoint(prev.t + 1.0, (9.0, 9.0, 9.0))) == (0.0, 0.0, 0.0)  # gap
    jump = est.update(Setpoint(0.0, (0, 0, 0)), Setpoint(0.02, (5.0, 0, 0)))
    assert math.hypot(*jump) <= 0.3 * 1.5 + 1e-9  # a jump is clipped to the limit, then smoothed


def test_odometry_integrates_ned_speed_into_enu():
    odo = Odometry()
    for i in range(11):
        odo.on_speed(i * 0.1, (1.0, 2.0, -0.5))  # north 1, east 2, climbing 0.5 m/s
    x, y, _ = odo.pose().position
    assert x == pytest.approx(2.0) and y == pytest.approx(1.0)
    assert odo.velocity == (2.0, 1.0, 0.5)
    assert odo.predict(1.2)[0] == pytest.approx(2.4)
    odo.on_attitude(0.0)  # facing north
    assert odo.yaw == pytest.approx(math.pi / 2)
    odo.on_attitude(math.pi / 2)  # facing east
    assert odo.yaw == pytest.approx(0.0)


def test_config_validation():
    conf = BebopConfig.from_table(
        {"name": "b", "kind": "bebop", "uri": "10.0.0.2:5555", "max_altitude": 4}
    )
    assert (conf.host, conf.discovery_port, conf.max_altitude) == ("10.0.0.2", 5555, 4.0)
    assert BebopConfig.from_table({"name": "b", "uri": "192.168.42.1"}).discovery_port == 44444
    with pytest.raises(ValueError, match="max_altitud"):
        BebopConfig.from_table({"name": "b", "uri": "x", "max_altitud": 3})
    with pytest.raises(ValueError, match="kp"):
        BebopConfig.from_table({"name": "b", "uri": "x", "kp": "fast"})
    with pytest.raises(ValueError, match="no_fly_over_max_distance"):
        BebopConfig.from_table({"name": "b", "uri": "x", "no_fly_over_max_distance": 1})
    with pytest.raises(ValueError, match="name"):
        BebopConfig.from_table({"uri": "x"})
    with pytest.raises(ValueError, match="link_lost_s"):
        BebopConfig.from_table({"name": "b", "uri": "x", "link_lost_s": 0.1})
    assert isinstance(bebop.create_robot({"name": "b", "kind": "bebop", "uri": "127.0.0.1"}), Robot)


# --- against the fake Bebop -----------------------------------------------------------------------


@contextlib.asynccontextmanager
async def flying_rig(pose_source=None, robot_cfg=None, **peer_kw):
    peer = FakeBebop(**peer_kw)
    await peer.start()
    robot = bebop.create_robot(
        pose_source=pose_source,
        cfg={
            "name": "bebop1",
            "kind": "bebop",
            "uri": f"127.0.0.1:{peer.discovery_port}",
            "max_altitude": 2.5,
            "max_distance": 12,
            "return_home_delay": 30,
            "link_stale_s": 0.4,
            "link_lost_s": 1.2,
            "ack_timeout_s": 0.1,
            "ack_retries": 4,
            "command_timeout_s": 6.0,
            "reconnect_max_s": 0.5,
            **(robot_cfg or {}),
        },
    )
    sink = RobotRecorder()
    task = asyncio.create_task(robot.run(sink))
    try:
        await wait_until(
            lambda: sink.links and sink.links[-1].state == LinkState.CONNECTED, what="connect"
        )
        yield peer, robot, sink
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await peer.stop()


async def test_connect_handshake_settings_and_states():
    async with flying_rig() as (peer, robot, sink):
        hs = peer.handshakes[0]
        assert hs["controller_type"] and hs["d2c_port"] > 0
        assert peer.settings["MaxAltitude"] == pytest.approx(2.5)
        assert peer.settings["MaxDistance"] == pytest.approx(12.0)
        assert peer.settings["NoFlyOverMaxDistance"] == 1
        assert peer.settings["ReturnHomeDelay"] == 30
        assert peer.received["Common.AllStates"] == 1 and peer.received["Settings.AllSettings"] == 1
        await wait_until(
            lambda: "ReturnHomeDelay" in robot.settings and sink.batteries and sink.states,
            what="echoed states",
        )
        assert robot.settings["MaxAltitude"] == pytest.approx(2.5)
        assert sink.batteries[-1].fraction == pytest.approx(0.8)
        assert sink.states[-1] == FlightState.LANDED == robot.flight_state
        assert robot.link_state == LinkState.CONNECTED and robot.pose is not None
        # streaming: the Bebop's ~5 Hz odometry, our 20 Hz PCMD (rates: benchmarks/robots_bebop)
        n_pose, n_pcmd = len(sink.poses), len(peer.pcmd_log)
        await wait_until(lambda: len(sink.poses) - n_pose >= 10, 30.0, "10 odometry events")
        await wait_until(lambda: robot.stats["pongs_received"] >= 3, 30.0, "3 pongs")
        assert len(peer.pcmd_log) - n_pcmd > 2 * (len(sink.poses) - n_pose)
        assert all(a["flag"] == 0 for _, a in peer.pcmd_log)  # landed: hover-neutral PCMD only
        status = sink.links[-1]
        assert (
            status.state == LinkState.CONNECTED
            and status.latency_ms is not None
            and status.quality > 0.9
        )
        assert robot.stats["malformed"] == 0 and robot.stats["pongs_received"] >= 3


async def test_pcmd_scaled_by_the_settings_the_drone_applied():
    """arsdk-xml: PCMD roll/pitch/yaw/gaz are percentages of the max tilt, rotation and vertical
    speed the drone applies, which it echoes as *Changed (current, min, max). Here the drone's
    ranges are narrower than what we ask, so it applies less; the driver must scale by the echo."""
    ranges = {
        "MaxTilt": (5.0, 20.0),
        "MaxVerticalSpeed": (0.5, 2.0),
        "MaxRotationSpeed": (10.0, 90.0),
    }
    asked = {"max_tilt_deg": 30.0, "max_vertical_speed": 4.0, "max_rotation_speed_deg": 180.0}
    async with flying_rig(robot_cfg=asked, setting_ranges=ranges) as (peer, robot, sink):
        assert peer.settings["MaxTilt"] == 30.0  # asked for
        await wait_until(
            lambda: robot.settings.get("MaxRotationSpeed") == pytest.approx(90.0), 10.0, "echo"
        )
        assert robot.settings["MaxTilt"] == pytest.approx(20.0)
        assert robot.settings["MaxVerticalSpeed"] == pytest.approx(2.0)
        await robot.takeoff(1.0)
        # yaw: the rate the drone turns at is what the yaw gain asks for
        pose = robot.current_pose()
        n = len(peer.pcmd_log)
        robot.send_setpoint(Setpoint(time.monotonic(), pose.position, pose.yaw + 0.4))
        await wait_until(lambda: any(a["yaw"] for _, a in peer.pcmd_log[n:]), 10.0, "yaw PCMD")
        first = next(a for _, a in peer.pcmd_log[n:] if a["yaw"])
        applied = -first["yaw"] / 100.0 * peer.vehicle.max_rotation_speed
        assert applied == pytest.approx(robot.config.kp_yaw * 0.4, rel=0.15)
        # jump: the climb rate the drone applies is jump_height / 0.15 s
        await robot.hover()
        n = len(peer.pcmd_log)
        await robot.jump()
        ups = [a["gaz"] for _, a in peer.pcmd_log[n:] if a["gaz"] > 0]
        assert ups, "no climb PCMD during the jump"
        climb = ups[0] / 100.0 * peer.vehicle.max_vertical_speed
        assert climb == pytest.approx(robot.config.jump_height / 0.15, rel=0.1)


async def test_takeoff_follow_jump_land():
    async with flying_rig() as (peer, robot, sink):
        await robot.takeoff(1.2)
        assert peer.vehicle.state in ("hovering", "flying")
        assert abs(peer.vehicle.position[2] - 1.2) < 0.2
        assert FlightState.TAKING_OFF in sink.states and sink.states[-1] == FlightState.FLYING
        # follow a target moving on a circle (r = 0.8 m, 0.35 rad/s) for 6 s
        t0 = time.monotonic()
        errors, odo_errors = [], []
        while (t := time.monotonic() - t0) < 6.0:
            target = (
                0.8 * math.cos(0.35 * t) - 0.8,
                0.8 * math.sin(0.35 * t),
                1.2 + 0.2 * math.sin(0.5 * t),
            )
            robot.send_setpoint(Setpoint(time.monotonic(), target))
            await asyncio.sleep(0.05)
            if t > 2.5:
                errors.append(math.dist(peer.vehicle.position, target))
                odo_errors.append(math.dist(robot.current_pose().position, peer.vehicle.position))
        rms = math.sqrt(sum(e * e for e in errors) / len(errors))
        print(f"tracking rms {rms:.3f} m, odometry error max {max(odo_errors):.3f} m")
        assert rms < 0.2, rms
        assert max(odo_errors) < 0.3
        moved = max(math.dist(p, (0, 0, p[2])) for _, p in peer.history)
        assert moved > 1.0  # it really flew around the circle
        # jump: a few cm up within ~0.15 s, and back
        await robot.hover()
        await wait_until(lambda: abs(peer.vehicle.velocity[2]) < 0.02, 10.0, "steady height")
        z0 = peer.vehicle.position[2]
        t_jump = time.monotonic()
        await robot.jump()
        await wait_until(lambda: abs(peer.vehicle.position[2] - z0) < 0.04, 10.0, "back down")
        zs = [p[2] for t, p in peer.history if t >= t_jump]
        assert 0.02 < max(zs) - z0 < 0.12
        await robot.set_led(Led((255, 0, 0)))  # no LED on a Bebop 2: accepted, nothing sent
        assert set(peer.received) <= {
            "Piloting.PCMD",
            "Piloting.TakeOff",
            "Common.AllStates",
            "Settings.AllSettings",
            *[k for k in peer.received if "Settings." in k],
        }
        await robot.land()
        assert peer.vehicle.state == "landed" and peer.vehicle.position[2] == 0.0
        assert sink.states[-2:] == [FlightState.LANDING, FlightState.LANDED]


async def test_step_on_a_slow_windy_sagging_airframe_over_the_wire():
    """The peer flies a hard family member (slow tilt, late 5 Hz odometry, 2 m/s wind, sagging
    battery): after a 1 m step the drone comes to rest within 5 cm without a large overshoot.
    A PD loop without a wind estimate hangs ~1 m downwind and never arrives."""
    airframe = Airframe(0.4, 0.3, 5.0, 0.2, (0.0, 2.0), 0.4, 0.6, 0.005)
    async with flying_rig(airframe=airframe) as (peer, robot, sink):
        await robot.takeoff(1.0)
        start = robot.current_pose().position
        goal = (start[0] + 1.0, 0.0, 1.0)

        async def stream():
            while True:
                robot.send_setpoint(Setpoint(time.monotonic(), goal))
                await asyncio.sleep(0.05)

        def settled() -> bool:
            recent = [p for t, p in peer.history if t > time.monotonic() - 1.0]
            return bool(recent) and all(math.dist(p[:2], goal[:2]) < 0.05 for p in recent)

        streamer = asyncio.create_task(stream())
        t_step = time.monotonic()
        try:
            await wait_until(settled, 40.0, "at rest within 5 cm of the goal")
        finally:
            streamer.cancel()
        overshoot = max(p[0] - goal[0] for t, p in peer.history if t >= t_step)
        print(f"settled after {time.monotonic() - t_step - 1.0:.2f} s, overshoot {overshoot:.3f} m")
        assert overshoot < 0.3


async def test_link_loss_reported_then_recovered():
    async with flying_rig() as (peer, robot, sink):
        await robot.takeoff(1.0)
        peer.silent = True
        n = len(sink.links)
        await wait_until(
            lambda: any(s.state == LinkState.STALE for s in sink.links[n:]), 10.0, "stale"
        )
        sent_when_stale = robot.stats["pcmd_sent"]
        await asyncio.sleep(0.3)
        assert robot.stats["pcmd_sent"] == sent_when_stale  # no streaming into a dead link
        with pytest.raises(DeviceError, match="not connected"):
            await robot.land()
        await wait_until(
            lambda: sink.links[-1].state == LinkState.DISCONNECTED, 10.0, "disconnected"
        )
        assert "link lost" in sink.links[-1].detail
        peer.silent = False
        await wait_until(lambda: sink.links[-1].state == LinkState.CONNECTED, 20.0, "reconnect")
        assert robot.stats["connects"] == 2 and len(peer.handshakes) == 2
        await robot.land()
        assert peer.vehicle.state == "landed"


async def test_drone_power_off_is_reported_at_once():
    async with flying_rig() as (peer, robot, sink):
        peer.power_off()  # announced: reported as the cause, not found later as a silence
        await wait_until(lambda: sink.links[-1].state == LinkState.DISCONNECTED, 10.0, "disconnect")
        assert "off_button" in sink.links[-1].detail


async def test_refused_and_unanswered_commands():
    async with flying_rig(battery=5) as (peer, robot, sink):
        with pytest.raises(DeviceError, match="critical_battery"):
            await robot.takeoff(1.0)
        assert peer.vehicle.state == "landed"
        with pytest.raises(DeviceError, match="max_altitude"):
            await robot.takeoff(10.0)
        with pytest.raises(DeviceError, match="not flying"):
            await robot.jump()
        peer.deaf = True  # hears nothing, still talks: the link stays up but no ACK comes
        with pytest.raises(DeviceTimeout):
            await robot.takeoff(1.0)  # an ordinary command gives up after its retries
        assert robot.stats["retries"] >= 4 and robot.stats["ack_timeouts"] == 1
    robot = bebop.create_robot({"name": "x", "kind": "bebop", "uri": "127.0.0.1"})
    with pytest.raises(DeviceError, match="not connected"):
        await robot.takeoff(1.0)


async def test_emergency_is_repeated_until_the_drone_hears_it(caplog):
    """Parrot's emergency buffer (libARDiscovery: 100 ms ack timeout, infinite retries) repeats
    Emergency until it is acknowledged: an outage longer than an ordinary command's retry budget
    must not lose it, and every repeat is logged."""
    async with flying_rig() as (peer, robot, sink):
        await robot.takeoff(1.0)
        retries0 = robot.stats["retries"]
        peer.deaf = True  # hears nothing, still talks: the link is not declared lost
        stop = asyncio.create_task(robot.emergency_stop())
        await wait_until(lambda: robot.stats["retries"] - retries0 >= 12, 20.0, "12 repeats")
        assert not stop.done() and peer.vehicle.state in ("hovering", "flying")
        assert not peer.emergency_rx  # nothing reached the drone yet
        peer.deaf = False
        await wait_until(stop.done, 10.0, "emergency acknowledged")
        stop.result()  # acknowledged: no exception
        await wait_until(lambda: FlightState.EMERGENCY in sink.states, 10.0, "emergency state")
        retry_logs = [r for r in caplog.records if "emergency" in r.getMessage().lower()]
        assert len(retry_logs) >= 12
        # every copy repeats the same frame: the drone acts on it once
        assert peer.received["Piloting.Emergency"] == 1


async def test_emergency_gives_up_only_when_the_link_is_lost():
    async with flying_rig() as (peer, robot, sink):
        await robot.takeoff(1.0)
        t0 = time.monotonic()
        peer.silent = True
        with pytest.raises(DeviceError, match="link lost"):
            await asyncio.wait_for(robot.emergency_stop(), 30.0)
        assert time.monotonic() - t0 >= 1.0  # kept trying up to link_lost_s (1.2 s)
        assert robot.stats["retries"] >= 8


async def test_malformed_and_unknown_frames_dropped_and_counted():
    async with flying_rig() as (peer, robot, sink):
        n = peer.send_malformed()
        peer.send_unknown(3)
        poses = len(sink.poses)
        await wait_until(lambda: robot.stats["unknown_commands"] == 3, 10.0, "unknown counted")
        await wait_until(lambda: len(sink.poses) > poses, 10.0, "odometry goes on")
        assert robot.stats["malformed"] == n
        assert sink.links[-1].state == LinkState.CONNECTED


async def test_lossy_link_emergency_and_move_by():
    async with flying_rig() as (peer, robot, sink):
        peer.drop_fraction = 0.25
        await robot.takeoff(1.0)
        assert (
            robot.stats["retries"] > 0
            or peer.link_stats.retries > 0
            or robot.stats["duplicates"] > 0
        )
        peer.drop_fraction = 0.0
        x0 = peer.vehicle.position[0]
        await robot.move_by(0.5, 0.0, 0.0)  # forward; the drone faces east (+x) in the model
        await wait_until(lambda: peer.vehicle.position[0] - x0 > 0.45, 20.0, "moveBy")
        await robot.emergency_stop()
        await wait_until(lambda: FlightState.EMERGENCY in sink.states, 10.0, "emergency state")
        assert peer.vehicle.position[2] == 0.0 and peer.received["Piloting.Emergency"] == 1


async def test_external_pose_source_drives_the_controller():
    """With an external pose 1 m east of the truth, holding x = 0 puts the drone at x = -1."""
    box = {}

    def mocap(t):
        p = box["peer"].vehicle.position
        return Pose(t, (p[0] + 1.0, p[1], p[2]), box["peer"].vehicle.yaw)

    async with flying_rig(pose_source=mocap) as (peer, robot, sink):
        box["peer"] = peer
        await robot.takeoff(1.0)

        async def hold_origin():
            while True:
                robot.send_setpoint(Setpoint(time.monotonic(), (0.0, 0.0, 1.0)))
                await asyncio.sleep(0.05)

        holder = asyncio.create_task(hold_origin())
        try:
            await wait_until(
                lambda: (
                    abs(peer.vehicle.position[0] + 1.0) < 0.1
                    and abs(peer.vehicle.velocity[0]) < 0.1
                ),
                30.0,
                "holding x = -1",
            )
        finally:
            holder.cancel()
        assert sink.poses[-1].position[0] == pytest.approx(peer.vehicle.position[0] + 1.0, abs=0.2)


@settings(deadline=None)
@given(st.floats(0.0, 1.0))
def test_jump_percentages_are_sane(h):
    conf = BebopConfig.from_table({"name": "b", "uri": "x", "jump_height": h * 0.1})
    up = conf.jump_height / 0.15 / conf.max_vertical_speed * 100
    assert 0 <= up <= 100


def test_study3d_with_the_simulated_person_on_the_bebop(tmp_path):
    """`pointd sim study3d --config config/bebop.toml`, the fake drone in its own process.

    The runtime's Supervisor, config loader and engine drive the driver: the simulated person
    takes off with the button, engages by pointing (vibration + jump), and steers the Bebop to
    the first target; at the time limit the daemon stops and lands it (on_stop = "land").
    """
    from pathlib import Path

    from pointd.sim.runner import run_with_config
    from tests.peers.bebop_peer import peer_process

    repo = Path(__file__).resolve().parents[1]
    with peer_process(timeout=15) as (port, drone):
        text = (repo / "config" / "bebop.toml").read_text()
        assert "discovery_port = 44444" in text
        config = tmp_path / "bebop.toml"
        config.write_text(text.replace("discovery_port = 44444", f"discovery_port = {port}"))
        lines: list[str] = []
        res = run_with_config("study3d", str(config), 0, lines.append, time_limit_s=40.0)
    log = "\n".join(lines)
    assert res["engaged_at_s"] is not None and 0.0 < res["engaged_at_s"] < 40.0, log
    assert res["targets_cleared"] >= 1, log
    # Times count from the run's start, not from the system clock's origin.
    assert 0.0 < res["cleared"][0]["t"] < 40.0 and res["clock_start_s"] > 0.0, res["cleared"]
    assert drone["received"].get("Piloting.TakeOff") == 1 and drone["max_height"] > 0.8
    assert drone["rate_hz"] == pytest.approx(20.0, abs=1.0)  # PCMD stream while following
    assert drone["state"] == "landed" and drone["received"].get("Piloting.Landing", 0) >= 1
