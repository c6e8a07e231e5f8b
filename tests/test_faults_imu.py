"""IMU faults the daemon survives: disconnect, silence, bursts and gaps, quaternion jumps.

Each test injects one fault while a robot follows and checks the contract of issue 6: the
robot holds position within `safety.stale_timeout_s` (+ one tick) of the last good sample,
the user is told (a `reconnected` vibration and the LED sent again when the wearable is
back), and control resumes only after the person re-engages. Quaternion jumps are
*rejected* (dropped and counted; see SafetyConfig): an isolated one never reaches the
robot, a persistent one starves the stream, so it becomes an ordinary stale-IMU hold.

First at the engine level (pure, timestamps are arguments; the `World` of test_interaction),
then through the Supervisor with the simulated wearable (`SimImu` + `SimPerson`) wrapped in a
fault injector, in real time.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.actions import Hover, SendSetpoint, UserLed, Vibrate
from pointd.core.engine import Engine, EngineConfig, SafetyConfig, UserSpec
from pointd.core.engine import RobotSpec as Spec
from pointd.core.pointing import BodyModel
from pointd.core.types import LinkState, LinkStatus, Sample
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.sdnotify import Notifier
from pointd.sim.devices import SimImu
from pointd.sim.person import SimPerson, true_arm_quaternion
from tests.test_daemon import FakeRobot
from tests.test_interaction import BODY, DT, engaged_world

AIM = (2.5, 0.5, 1.2)


def _q_yawed(q: tuple, deg: float) -> tuple:
    """`q` turned by `deg` about the world z axis (a heading jump)."""
    h = math.radians(deg) / 2.0
    w0, x0, y0, z0 = q
    c, s = math.cos(h), math.sin(h)  # (c, 0, 0, s) * q
    return (c * w0 - s * z0, c * x0 - s * y0, c * y0 + s * x0, c * z0 + s * w0)


def _hover_time(w, mark: int) -> float:
    """Engine time of the first Hover issued after action index `mark`."""
    for t, a in zip(w.tick_times[mark:], w.actions[mark:], strict=True):
        if isinstance(a, Hover):
            return t
    raise AssertionError("no Hover")


def _timed(w) -> None:
    """Make the World remember the tick time of every action it collected."""
    w.tick_times = [0.0] * len(w.actions)
    step = w.step

    def timed_step(aim):
        t = w.t
        acts = step(aim)
        w.tick_times.extend([t] * len(acts))
        return acts

    w.step = timed_step


def _reengage(w) -> None:
    w.click()
    w.run(3.5, lambda w: w.robot_h("cf1"))


# ----------------------------------------------------------------------------- engine level


def test_disconnect_mid_flight_holds_on_the_next_tick_and_buzzes_on_reconnect():
    w = engaged_world()
    _timed(w)
    w.run(0.5, AIM)
    last_good = w.t - DT
    w.engine.on_imu_link("alice", LinkStatus(LinkState.DISCONNECTED, detail="ble gone"))
    w.imu_alive = False
    mark = len(w.actions)
    w.run(0.3, None)
    assert _hover_time(w, mark) <= last_good + DT + 1e-9  # the link state alone is enough
    assert w.state()["robots"]["cf1"]["state"] == "hold"
    assert w.state()["users"]["alice"]["engaged_robot"] is None
    held_at = len(w.actions)
    w.run(0.5, None)
    assert not w.of(SendSetpoint, held_at)  # nothing streamed while the user is gone
    # the wearable is back: told by a vibration and its LED, but no control yet
    w.engine.on_imu_link("alice", LinkStatus(LinkState.CONNECTED))
    w.imu_alive = True
    mark = len(w.actions)
    w.run(1.0, (2.5, -1.0, 1.6))
    assert "reconnected" in w.kinds()
    assert any(isinstance(a, Vibrate) for a in w.actions[mark:])
    assert [a.led.rgb for a in w.of(UserLed, mark)] == [(0, 0, 255)]  # "ready", sent again
    assert not w.of(SendSetpoint, mark)
    assert w.state()["robots"]["cf1"]["state"] == "hold"
    _reengage(w)
    assert w.state()["users"]["alice"]["state"] == "following"
    assert w.of(SendSetpoint, mark)


@pytest.mark.parametrize("timeout", [0.1, 0.25])
def test_silent_notifications_hold_within_the_configured_timeout(timeout: float):
    w = engaged_world(safety=SafetyConfig(stale_timeout_s=timeout))
    _timed(w)
    w.run(0.5, AIM)
    last_good = w.t - DT
    w.imu_alive = False  # no disconnect reported: the notifications just stop
    mark = len(w.actions)
    w.run(timeout + 0.2, None)
    hover_t = _hover_time(w, mark)
    assert timeout - 1e-6 < hover_t - last_good <= timeout + DT + 1e-6
    assert all(a.setpoint.t < hover_t for a in w.of(SendSetpoint, mark))  # none after it
    w.imu_alive = True
    w.run(0.5, AIM)
    assert w.kinds().count("reconnected") == 1
    assert w.state()["users"]["alice"]["state"] == "ready"


def test_bursts_keep_control_and_late_samples_are_rejected():
    w = engaged_world()
    e = w.engine
    # deliver the stream in bursts: 4 samples (20 ms apart) every 80 ms, the target moving
    for k in range(10):
        for i in range(4):
            aim = (2.5, 0.4 * math.sin(0.1 * (4 * k + i)), 1.2)
            e.on_sample("alice", Sample(w.t - 0.06 + 0.02 * i, true_arm_quaternion(BODY, aim)))
        w.run(0.08, None)
    assert w.state()["users"]["alice"]["state"] == "following"
    assert "imu_stale" not in w.kinds()
    user = e.core.users["alice"]
    before, late = user.sample, user.rejected["late"]
    # a late burst from the past must not move the pointing backwards
    for i in range(5):
        e.on_sample("alice", Sample(before.t - 0.5 + 0.02 * i, true_arm_quaternion(BODY, AIM)))
    assert user.sample is before and user.rejected["late"] == late + 5
    # and a gap longer than the timeout is a hold, like silence
    w.run(0.2, None)
    assert w.state()["robots"]["cf1"]["state"] == "hold"


def test_an_isolated_quaternion_jump_is_rejected_and_never_reaches_the_robot():
    w = engaged_world()
    w.run(0.5, AIM)
    e = w.engine
    q = true_arm_quaternion(BODY, AIM)
    target_before = np.array(w.state()["users"]["alice"]["target"])
    e.on_sample("alice", Sample(w.t, _q_yawed(q, 120.0)))  # 120 deg in one sample period
    mark = len(w.actions)
    w.step(None)
    assert "imu_jump" in w.kinds()
    np.testing.assert_allclose(w.state()["users"]["alice"]["target"], target_before, atol=1e-9)
    for a in w.of(SendSetpoint, mark):  # the setpoint did not swing toward the jump
        assert np.linalg.norm(np.array(a.setpoint.position) - w.pos["cf1"]) < 0.1
    w.run(0.5, AIM)  # the stream goes on as before: still following, no hold
    assert w.state()["users"]["alice"]["state"] == "following"
    assert "imu_stale" not in w.kinds()


def test_a_confirmed_jump_is_a_fault_the_robot_holds_and_needs_reengage():
    w = engaged_world()
    _timed(w)
    w.run(0.5, AIM)
    e = w.engine
    q = true_arm_quaternion(BODY, AIM)
    w.imu_alive = False
    mark = len(w.actions)
    first = w.t
    for _ in range(10):  # the fusion reset its heading: every sample is now 150 deg off
        e.on_sample("alice", Sample(w.t, _q_yawed(q, 150.0)))
        w.step(None)
    assert _hover_time(w, mark) <= first + DT + 1e-9  # the second agreeing sample holds it
    jumps = [ev for ev in w.events if ev.kind == "imu_jump"]
    assert jumps[0].data["confirmed"] is False and jumps[1].data["confirmed"] is True
    hold = next(ev for ev in w.events if ev.kind == "hold")
    assert hold.data["reason"] == "quaternion jump"
    snap = w.state()
    assert snap["robots"]["cf1"]["state"] == "hold"
    assert snap["users"]["alice"]["stale"] is False  # the new heading is the reference
    assert snap["users"]["alice"]["state"] == "ready"
    held = len(w.actions)
    for _ in range(25):
        e.on_sample("alice", Sample(w.t, _q_yawed(q, 150.0)))
        w.step(None)
    assert not w.of(SendSetpoint, held)  # no control until the person re-engages


@settings(max_examples=60, deadline=None)
@given(
    rate=st.floats(10.0, 1000.0),
    axis=st.sampled_from([(0, 0, 1), (0, 1, 0), (1, 0, 0)]),
    dt=st.floats(0.005, 0.02),
)
def test_jump_threshold_is_a_rate(rate: float, axis: tuple, dt: float):
    """Below the configured rate every sample is accepted; a multiple of it is rejected."""
    cfg = EngineConfig((UserSpec("u", BodyModel()),), (Spec("r"),), SafetyConfig())
    e = Engine(cfg)
    limit = cfg.safety.max_imu_rate_deg_s
    ax = np.array(axis, dtype=float)

    def q_at(angle_deg: float) -> tuple:
        h = math.radians(angle_deg) / 2.0
        return (math.cos(h), *(math.sin(h) * ax))

    angle, t = 0.0, 0.0
    e.on_sample("u", Sample(t, q_at(angle)))
    for _ in range(10):
        t += dt
        angle += min(rate, limit * 0.9) * dt
        e.on_sample("u", Sample(t, q_at(angle)))
    u = e.core.users["u"]
    assert u.rejected["jump"] == 0 and u.sample.t == pytest.approx(t)
    e.on_sample("u", Sample(t + dt, q_at(angle + 1.5 * limit * max(dt, 0.01))))
    assert u.rejected["jump"] == 1 and u.sample.t == pytest.approx(t)


# ----------------------------------------------------------------------------- supervisor level


class FaultyImu:
    """Wraps an ImuSource and injects faults into what it delivers (real time).

    `mode`: "ok", "silent" (samples dropped, no link change), "jump" (samples turned 150 deg
    about z), or "down" (the link reported DISCONNECTED and samples dropped).
    """

    def __init__(self, inner: SimImu) -> None:
        self.inner = inner
        self.name = inner.name
        self.mode = "ok"
        self.vibrations: list[tuple[float, object]] = []
        self.leds: list[object] = []
        self._sink = None
        self.delivered: list[float] = []

    def set_mode(self, mode: str) -> None:
        if self._sink is not None and (mode == "down") != (self.mode == "down"):
            state = LinkState.DISCONNECTED if mode == "down" else LinkState.CONNECTED
            self._sink.on_link(LinkStatus(state, detail="injected"))
        self.mode = mode

    async def run(self, sink) -> None:
        self._sink = sink
        imu = self

        class _Filter:
            def on_sample(self, s: Sample) -> None:
                if imu.mode == "jump":
                    s = Sample(s.t, _q_yawed(s.q, 150.0))
                elif imu.mode in ("silent", "down"):
                    return
                imu.delivered.append(s.t)
                sink.on_sample(s)

            def on_button(self, ev) -> None:
                sink.on_button(ev)

            def on_link(self, status) -> None:
                sink.on_link(status)

            def on_battery(self, b) -> None:
                sink.on_battery(b)

        await self.inner.run(_Filter())

    async def set_led(self, led) -> None:
        self.leds.append(led)

    async def vibrate(self, haptic) -> None:
        self.vibrations.append((asyncio.get_running_loop().time(), haptic))


class HoverClock(FakeRobot):
    """A FakeRobot that notes the loop time of each hover and of each setpoint."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.hovers: list[float] = []
        self.sp_times: list[float] = []

    async def hover(self) -> None:
        self.hovers.append(asyncio.get_running_loop().time())
        await super().hover()

    def send_setpoint(self, setpoint) -> None:
        self.sp_times.append(asyncio.get_running_loop().time())
        super().send_setpoint(setpoint)


def _supervisor(timeout: float = 0.1) -> tuple[Supervisor, FaultyImu, HoverClock]:
    cfg = parse_config(
        {
            "node": "faults",
            "safety": {"stale_timeout_s": timeout},
            "users": [{"name": "alice", "imu": {"kind": "sim"}}],
            "robots": [{"name": "r0", "kind": "sim", "frame": {"x": 2.0}}],
        }
    )
    person = SimPerson(cfg.engine.users[0].body, tremor_deg=0.2, seed=1)
    person.point_at((2.0, 0.3, 1.2), feedback=False)
    imu = FaultyImu(SimImu("alice", person, rate_hz=100.0))
    robot = HoverClock("r0")
    sup = Supervisor(cfg, imus={"alice": imu}, robots={"r0": robot}, notifier=Notifier({}))
    return sup, imu, robot


async def _engaged(sup: Supervisor) -> asyncio.Task:
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    task.stop = stop  # type: ignore[attr-defined]
    await asyncio.sleep(0.1)
    sup.command("takeoff", {"robot": "r0"})
    await asyncio.sleep(0.2)
    sup.command("engage", {"user": "alice", "robot": "r0"})
    await asyncio.sleep(0.3)
    assert sup.engine.snapshot(sup.clock())["users"]["alice"]["state"] == "following"
    return task


async def _finish(task: asyncio.Task) -> None:
    task.stop.set()  # type: ignore[attr-defined]
    assert await asyncio.wait_for(task, 10) == 0


@pytest.mark.parametrize("fault", ["silent", "down", "jump"])
async def test_supervisor_holds_the_robot_and_needs_reengage(fault: str):
    sup, imu, robot = _supervisor()
    task = await _engaged(sup)
    try:
        assert robot.sp_times  # it was following
        loop = asyncio.get_running_loop()
        imu.set_mode(fault)
        cut = loop.time()
        await asyncio.sleep(0.4)
        assert robot.hovers, "the robot was never told to hold"
        last_good = max(imu.delivered)
        bound = sup.config.engine.safety.stale_timeout_s + 2 * sup.period + 0.03
        assert robot.hovers[-1] - max(last_good, cut - 0.011) <= bound
        assert sup.engine.snapshot(sup.clock())["robots"]["r0"]["state"] == "hold"
        assert not [t for t in robot.sp_times if t > robot.hovers[-1]]  # stopped streaming
        assert [t for t, _ in imu.vibrations if t >= cut]  # the "hold" buzz
        buzzes = len(imu.vibrations)
        imu.set_mode("ok")
        await asyncio.sleep(0.3)
        if fault != "jump":  # told that it is back (after a jump the stream never stopped)
            assert len(imu.vibrations) > buzzes
        assert not [t for t in robot.sp_times if t > robot.hovers[-1]]  # still not in control
        sup.command("engage", {"user": "alice", "robot": "r0"})
        await asyncio.sleep(0.2)
        assert [t for t in robot.sp_times if t > robot.hovers[-1]]  # control resumed
    finally:
        await _finish(task)
