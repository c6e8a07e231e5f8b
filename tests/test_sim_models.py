"""Tests for the simulated person, robot and their async device adapters."""

import asyncio
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.geometry import angle_between
from pointd.core.pointing import BodyModel, PointingModel
from pointd.core.surfaces import make_surface
from pointd.core.types import FlightState, Haptic, Led, LinkState, Setpoint
from pointd.runtime.devices import DeviceError, ImuSource, Robot
from pointd.sim.devices import SimImu, SimRobotDevice, create_imu, create_robot
from pointd.sim.person import SimPerson
from pointd.sim.robot import SimRobot

RATE = 50.0


def flying_robot(position=(2.0, -1.0, 0.0), t_end=2.0, **kw):
    """A robot that took off at t=0 and has settled into a hover (at least `t_end` s)."""
    r = SimRobot(position, **kw)
    r.step(0.0)
    assert r.takeoff(0.0, 1.0)
    i = 0
    while (
        i < t_end * RATE
        or r.flight_state != FlightState.FLYING
        or np.linalg.norm(r.velocity) > 1e-4
    ):
        i += 1
        r.step(i / RATE)
        assert i < (t_end + 60) * RATE
    return r


# --- SimRobot -----------------------------------------------------------------------


def test_takeoff_hover_land_cycle():
    r = SimRobot((1.0, 2.0, 0.0))
    r.step(0.0)
    assert r.flight_state == FlightState.LANDED
    assert not r.setpoint(0.0, Setpoint(0.0, (0, 0, 1)))  # refused on the ground
    assert not r.land(0.0)
    assert r.takeoff(0.0, 1.2)
    assert r.flight_state == FlightState.TAKING_OFF
    assert not r.takeoff(0.1, 1.0)
    for i in range(1, 200):
        r.step(i / RATE)
    assert r.flight_state == FlightState.FLYING
    np.testing.assert_allclose(r.true_position, [1.0, 2.0, 1.2], atol=0.03)
    assert r.land(4.0)
    for i in range(200, 500):
        r.step(i / RATE)
    assert r.flight_state == FlightState.LANDED
    assert r.true_position[2] == 0.0


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(0.3, 3)),
    st.floats(0.3, 2.0),
    st.floats(0.5, 4.0),
)
def test_speed_and_acceleration_limits_hold(goal, vmax, amax):
    r = flying_robot(max_speed=vmax, max_accel=amax, t_end=3.0)
    t0 = r.time
    assert r.setpoint(t0, Setpoint(t0, goal))
    prev_v = r.velocity
    duration = np.linalg.norm(np.subtract(goal, r.true_position)) / vmax + vmax / amax + 2.0
    for i in range(1, int(duration * RATE)):
        r.step(t0 + i / RATE)
        v = r.velocity
        assert np.linalg.norm(v) <= vmax + 1e-9
        assert np.linalg.norm(v - prev_v) <= amax / RATE + 1e-9
        prev_v = v
    np.testing.assert_allclose(r.true_position, goal, atol=0.02)


def test_odometry_model_matches_thesis_random_walk():
    # Without noise the odometry equals the ground truth.
    r0 = flying_robot(odometry_sigma=0.0)
    np.testing.assert_allclose(r0.odometry_position, r0.true_position, atol=1e-12)
    # With noise sigma per 30 Hz step the error is a random walk: var = n sigma^2.
    sigma, T, errs = 0.005, 10.0, []
    for seed in range(40):
        r = SimRobot(odometry_sigma=sigma, seed=seed)
        r.step(0.0)
        for i in range(1, int(T * RATE) + 1):
            r.step(i / RATE)
        errs.append(r.odometry_position - r.true_position)
    errs = np.array(errs)
    expected_std = sigma * math.sqrt(30 * T)
    assert 0.7 * expected_std < errs.std() < 1.3 * expected_std
    pose = r.step(T)
    np.testing.assert_allclose(pose.position, r.odometry_position)


def test_robot_is_deterministic_for_a_seed():
    def run(seed):
        r = flying_robot(odometry_sigma=0.01, seed=seed)
        return r.odometry_position

    np.testing.assert_array_equal(run(3), run(3))
    assert not np.allclose(run(3), run(4))


def test_jump_goes_up_and_comes_back():
    r = flying_robot(jump_height=0.05)
    t0 = r.time
    z0 = r.true_position[2]
    assert r.jump(t0)
    zs = []
    for i in range(1, 60):
        r.step(t0 + i / 100)
        zs.append(r.true_position[2] - z0)
    k = int(np.argmax(zs))
    assert 0.04 < zs[k] <= 0.051
    assert 0.12 <= (k + 1) / 100 <= 0.17  # peak at ~0.15 s
    r.step(t0 + 0.7)
    assert abs(r.true_position[2] - z0) < 0.005
    assert not SimRobot().jump(0.0)  # not flying


def test_emergency_stop_falls_and_refuses_commands():
    r = flying_robot()
    t0 = r.time
    r.emergency_stop(t0)
    for i in range(1, 100):
        r.step(t0 + i / RATE)
    assert r.flight_state == FlightState.EMERGENCY
    assert r.true_position[2] == 0.0
    assert not r.takeoff(t0 + 2, 1.0)
    assert not r.setpoint(t0 + 2, Setpoint(t0 + 2, (0, 0, 1)))


def test_battery_drains_faster_in_flight_and_led_kept():
    idle = SimRobot()
    idle.step(0.0)
    idle.step(60.0)
    r = flying_robot(t_end=60.0)
    assert r.battery.fraction < idle.battery.fraction < 1.0
    assert r.battery.volts == pytest.approx(3.0 + 1.2 * r.battery.fraction)
    r.set_led(Led((0, 0, 255)))
    assert r.led.rgb == (0, 0, 255)


def test_frame_maps_true_position_into_user_frame():
    r = SimRobot((1.0, 0.0, 0.5), frame=(2.0, 1.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(r.true_position_h, [2.0, 2.0, 0.5], atol=1e-12)


def test_robot_rejects_bad_input():
    with pytest.raises(ValueError):
        SimRobot(max_speed=0)
    with pytest.raises(ValueError):
        SimRobot((0, math.nan, 0))
    r = SimRobot()
    r.step(1.0)
    with pytest.raises(ValueError):
        r.step(0.5)


# --- SimPerson ----------------------------------------------------------------------


def test_person_hits_target_with_true_model_and_is_biased_with_thesis_model():
    body = BodyModel(shoulder_offset=0.18)
    p = SimPerson(body, lag_s=0.3, tremor_deg=0.0)
    target = np.array([3.0, 1.0, 0.0])
    p.point_at(target, feedback=False)
    for i in range(100):
        s = p.step(i / RATE)
    true_ray = PointingModel(body).ray(s.q)
    assert angle_between(true_ray.direction, target - true_ray.origin) < 1e-6
    naive = PointingModel(BodyModel()).ray(s.q)
    assert angle_between(naive.direction, target - naive.origin) > math.radians(5)


def test_person_lag_tremor_and_drift():
    p = SimPerson(lag_s=0.3, tremor_deg=0.0, drift_deg_per_min=6.0)
    p.step(0.0)  # starts relaxed (arm down)
    assert p.arm_direction[2] < -0.9
    target = np.array([3.0, 0.0, 1.5])
    p.point_at(target)
    p.step(0.3)
    desired_ok = []
    for t in (0.3, 1.5):
        p.step(t)
        desired_ok.append(p.arm_direction[2] > -0.2)
    assert desired_ok == [False, True]  # one time constant in: not there; five: there
    # Drift: the IMU heading moves at 6 deg/min = 0.1 deg/s.
    s = p.step(60.0)
    arm_imu = PointingModel(p.body).arm_direction(s.q)
    drift = math.atan2(arm_imu[1], arm_imu[0]) - math.atan2(*p.arm_direction[[1, 0]])
    assert math.degrees(drift) == pytest.approx(6.0, abs=1e-6)

    shaky = SimPerson(tremor_deg=0.5, seed=2)
    shaky.point_at(target)
    dirs = [PointingModel(shaky.body).arm_direction(shaky.step(i / RATE).q) for i in range(500)]
    spread = np.degrees(angle_between(np.array(dirs), shaky.arm_direction))
    assert 0.2 < np.sqrt(np.mean(spread**2)) < 1.5


def test_person_is_deterministic_for_a_seed():
    def run(seed):
        p = SimPerson(seed=seed)
        p.point_at([2.0, 1.0, 1.0])
        return [p.step(i / RATE).q for i in range(50)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def closed_loop(feedback, seconds=12.0, seed=1, workspace="hplane"):
    """Person points at a target; the robot flies to the thesis model's pointed location."""
    person = SimPerson(BodyModel(shoulder_offset=0.18), tremor_deg=0.1, seed=seed)
    robot = flying_robot()
    model = PointingModel(BodyModel())
    target = np.array([3.0, 1.0, robot.true_position[2]])
    if workspace == "cylinder":  # a target on the cylinder through the robot, higher up
        rho = math.hypot(*robot.true_position[:2])
        target = np.array([rho * math.cos(0.4), rho * math.sin(0.4), 1.6])
    person.point_at(target, feedback=feedback)
    surface = make_surface(workspace, model.body.eyes, robot.true_position)
    t0, errors = robot.time, []
    for i in range(int(seconds * RATE)):
        t = t0 + i / RATE
        s = person.step(t, robot.true_position if feedback else None)
        hit = surface.intersect(model.ray(s.q))
        if hit is not None:
            robot.setpoint(t, Setpoint(t, tuple(hit)))
        robot.step(t)
        errors.append(float(np.linalg.norm(robot.true_position - target)))
    return np.array(errors)


@pytest.mark.parametrize("workspace", ["hplane", "cylinder"])
def test_feedback_drives_error_to_near_zero(workspace):
    with_fb = closed_loop(True, workspace=workspace)
    without = closed_loop(False, workspace=workspace)
    late = slice(-int(2 * RATE), None)
    assert np.mean(without[late]) > 0.5  # the model's bias stays without feedback
    assert np.mean(with_fb[late]) < 0.1
    # Within 5 s of the robot first settling where the person pointed, the error is ~0.
    first_settle = int(np.nonzero(np.abs(without - without[-1]) >= 0.05)[0][-1]) + 1
    assert np.max(with_fb[first_settle + int(5 * RATE) :]) < 0.15


def test_follow_and_relax_and_buttons():
    p = SimPerson(lag_s=0.0, tremor_deg=0.0)
    p.follow()
    robot_h = np.array([2.0, -1.0, 1.0])
    s = p.step(0.0, robot_h)
    ray = PointingModel(p.body).ray(s.q)
    assert angle_between(ray.direction, robot_h - ray.origin) < 1e-6
    p.follow(lambda t: np.array([1.0 + t, 0.0, 0.5]))
    s = p.step(1.0)
    ray = PointingModel(p.body).ray(s.q)
    assert angle_between(ray.direction, np.array([2.0, 0, 0.5]) - ray.origin) < 1e-6
    p.relax()
    p.step(1.1)
    assert p.arm_direction[2] < -0.9
    p.press(2.0, hold_s=0.5)
    p.hold(5.0, None, button=1)
    assert p.button_events(1.9) == []
    evs = p.button_events(2.6)
    assert [(e.t, e.pressed) for e in evs] == [(2.0, True), (2.5, False)]
    assert p.button_events(2.7) == []
    assert [(e.pressed, e.button) for e in p.button_events(10.0)] == [(True, 1)]
    with pytest.raises(ValueError):
        p.set_intent("dance")
    with pytest.raises(ValueError):
        p.set_intent("point")
    with pytest.raises(ValueError):
        p.step(0.5)  # backwards


# --- async device adapters ------------------------------------------------------------


class Sink:
    def __init__(self):
        self.samples, self.buttons, self.links, self.batteries = [], [], [], []
        self.poses, self.states = [], []

    def on_sample(self, s):
        self.samples.append(s)

    def on_button(self, e):
        self.buttons.append(e)

    def on_link(self, s):
        self.links.append(s)

    def on_battery(self, b):
        self.batteries.append(b)

    def on_pose(self, p):
        self.poses.append(p)

    def on_flight_state(self, s):
        self.states.append(s)


async def run_for(dev, sink, seconds):
    task = asyncio.create_task(dev.run(sink))
    await asyncio.sleep(seconds)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def test_sim_imu_streams_samples_buttons_and_records_outputs():
    imu = create_imu({"name": "alice", "kind": "sim", "rate_hz": 100, "target": [2, 0, 1]})
    assert isinstance(imu, ImuSource) and imu.name == "alice"
    imu.person.press(imu.clock() + 0.05)
    sink = Sink()
    await run_for(imu, sink, 0.3)
    assert 15 <= len(sink.samples) <= 40
    ts = [s.t for s in sink.samples]
    assert all(b > a for a, b in zip(ts, ts[1:], strict=False))
    assert [e.pressed for e in sink.buttons] == [True, False]
    assert sink.links[0].state == LinkState.CONNECTED
    assert sink.links[-1].state == LinkState.DISCONNECTED
    ray = PointingModel(imu.person.body).ray(sink.samples[-1].q)
    assert angle_between(ray.direction, np.array([2, 0, 1]) - ray.origin) < math.radians(3)
    await imu.vibrate(Haptic(50, 200))
    await imu.set_led(Led((255, 0, 0)))
    assert imu.haptics[-1][1].strength_pct == 50 and imu.led.rgb == (255, 0, 0)


async def test_sim_robot_device_flies_and_refuses():
    dev = create_robot({"name": "cf1", "kind": "sim", "rate_hz": 100, "max_speed": 2.0})
    assert isinstance(dev, Robot)
    sink = Sink()
    task = asyncio.create_task(dev.run(sink))
    await asyncio.sleep(0.05)
    with pytest.raises(DeviceError, match="land"):
        await dev.land()
    await dev.takeoff(0.3)
    await asyncio.sleep(1.5)
    assert dev.robot.flight_state == FlightState.FLYING
    dev.send_setpoint(Setpoint(0.0, (0.2, 0.0, 0.3)))
    await dev.jump()
    await dev.hover()
    await dev.set_led(Led((0, 255, 0)))
    await dev.emergency_stop()
    await asyncio.sleep(0.05)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert sink.states[:3] == [FlightState.LANDED, FlightState.TAKING_OFF, FlightState.FLYING]
    assert sink.states[-1] == FlightState.EMERGENCY
    assert sink.poses[-1].position[2] < 0.3
    assert max(p.position[2] for p in sink.poses) > 0.25
    assert dev.robot.led.rgb == (0, 255, 0)
    assert sink.batteries and sink.batteries[0].fraction == pytest.approx(1.0, abs=1e-3)


async def test_fake_clock_drives_devices():
    now = [100.0]
    robot = SimRobot()
    dev = SimRobotDevice("r", robot, rate_hz=200, clock=lambda: now[0])
    person = SimPerson()
    imu = SimImu("u", person, rate_hz=200, clock=lambda: now[0])
    sink = Sink()
    tasks = [asyncio.create_task(d.run(sink)) for d in (dev, imu)]
    for _ in range(10):
        now[0] += 0.01
        await asyncio.sleep(0.006)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    assert all(100.0 <= s.t <= now[0] for s in sink.samples)
    assert sink.poses[-1].t <= now[0]


def test_factories_validate_tables():
    with pytest.raises(ValueError, match="rate_hz"):
        create_imu({"name": "u", "rate_hz": 0})
    with pytest.raises(ValueError, match="target"):
        create_imu({"name": "u", "target": [1, 2]})
    with pytest.raises(ValueError, match="tremor_dge"):
        create_imu({"name": "u", "tremor_dge": 1.0})
    with pytest.raises(ValueError, match="max_sped"):
        create_robot({"name": "r", "max_sped": 1.0})
    with pytest.raises(ValueError, match="frame"):
        create_robot({"name": "r", "frame": {"yaw": 1}})
    r = create_robot({"name": "r", "position": [1, 2, 0], "frame": {"x": 1, "yaw_deg": 90}})
    np.testing.assert_allclose(r.robot.true_position_h, [-1.0, 1.0, 0.0], atol=1e-12)
    imu = create_imu({"name": "u", "arm": "left", "mount": "myo", "shoulder_offset": 0.2})
    assert imu.person.body.handedness == "left" and imu.person.body.shoulder[1] == 0.2


def test_setpoint_yaw_is_tracked_at_the_rate_limit():
    r = flying_robot(yaw_rate=1.0)
    t0 = r.time
    assert r.setpoint(t0, Setpoint(t0, tuple(r.true_position), yaw=3.0))
    pose = r.step(t0 + 1.0)
    assert pose.yaw == pytest.approx(1.0, abs=0.02)  # 1 rad/s for 1 s
    # The short way round: from 3.0 to -3.0 is 0.28 rad through +-pi, not 6 rad.
    pose = r.step(t0 + 4.0)
    assert pose.yaw == pytest.approx(3.0, abs=1e-6)
    r.setpoint(t0 + 4.0, Setpoint(t0 + 4.0, tuple(r.true_position), yaw=-3.0))
    assert r.step(t0 + 4.1).yaw == pytest.approx(3.1, abs=0.01)
    assert r.step(t0 + 4.5).yaw == pytest.approx(-3.0, abs=1e-6)
