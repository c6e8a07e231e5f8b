"""The per-sample fast path (Engine.step_user, Supervisor._fast_setpoint).

A fresh sample of a following user becomes its robot's setpoint at once instead of at the
next tick; the tick keeps everything else. These tests check that it is deterministic, sends
exactly one setpoint per sample (never a second one from the tick), still runs every setpoint
through the safety filter with the true time between setpoints, and leaves stale, link, button
and jump handling to the tick exactly as before.
"""

from __future__ import annotations

import copy
import functools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.actions import Hover, SendSetpoint
from pointd.core.engine import InteractionConfig, SafetyConfig
from pointd.core.interaction import to_h
from pointd.core.safety import is_safe
from pointd.core.types import (
    ButtonEvent,
    FlightState,
    LinkState,
    LinkStatus,
    Pose,
    Sample,
    Setpoint,
)
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor, _ImuSink, _RobotSink
from pointd.runtime.sdnotify import Notifier
from pointd.sim.person import true_arm_quaternion
from tests.test_interaction import BODY, DT, FRAME, airborne_world, engaged_world

AIM = (2.5, 0.4, 1.1)


def sample_at(t: float, aim=AIM) -> Sample:
    """The exact sample of pointing at `aim` ({H}) at time `t`."""
    return Sample(t, true_arm_quaternion(BODY, np.asarray(aim, dtype=float)))


def setpoints(actions: list, robot: str = "cf1") -> list[SendSetpoint]:
    return [a for a in actions if isinstance(a, SendSetpoint) and a.robot == robot]


def fast(w, t: float, aim=AIM) -> list:
    """A sample arriving between ticks at `t`, handled by the fast path as the daemon does."""
    w.engine.on_sample("alice", sample_at(t, aim))
    return w.engine.step_user("alice", t)


# ----------------------------------------------------------------------------- one per sample


def test_fast_path_sends_one_setpoint_per_sample_and_the_tick_none():
    w = engaged_world()
    t = w.t + 0.007  # between two ticks
    out = fast(w, t)
    sps = setpoints(out)
    assert len(sps) == 1 and sps[0].setpoint.t == t
    assert sps[0].setpoint.extra == {"user": "alice"}
    assert w.engine.step_user("alice", t + 0.001) == []  # same sample: nothing new
    for k in range(3):  # no new sample: no tick resends it
        assert setpoints(w.engine.tick(w.t + k * DT)) == []
    assert len(setpoints(fast(w, w.t + 2 * DT + 0.005))) == 1  # the next sample does


def test_tick_only_callers_keep_the_old_stream():
    """Without step_user (simulator, replay) the tick still sends every tick."""
    w = engaged_world()
    w.engine.on_sample("alice", sample_at(w.t))
    for k in range(3):
        assert len(setpoints(w.engine.tick(w.t + k * DT))) == 1


def test_fast_target_is_the_ticks_target():
    w = engaged_world()
    fast(w, w.t + 0.003, aim=(2.2, -0.5, 1.3))
    u = w.engine.core.users["alice"]
    before = u.target_h.copy()
    w.engine.tick(w.t + 0.02)
    np.testing.assert_allclose(u.target_h, before, atol=1e-12)
    assert w.state()["users"]["alice"]["target"] == [float(v) for v in before]


def test_nothing_for_unknown_or_idle_users():
    w = engaged_world()
    assert w.engine.step_user("bob", w.t) == []
    w.engine.command("release", {"user": "alice"}, w.t)
    w.engine.tick(w.t)
    assert w.state()["users"]["alice"]["state"] == "ready"
    assert fast(w, w.t + 0.005) == []


def test_fast_path_is_deterministic():
    """Same inputs at the same times, interleaved with ticks: identical outputs, bit for bit."""

    def session() -> tuple[list, list]:
        w = engaged_world()
        out: list = []
        rng = np.random.default_rng(7)
        t = w.t
        for k in range(60):
            aim = (2.5, 0.6 * math.sin(k / 9), 1.0 + 0.3 * math.cos(k / 7))
            t += 0.013 + 0.01 * rng.random()  # the wearable's own, irregular phase
            out.extend(fast(w, t, aim))
            if k % 2:
                w.engine.on_pose("cf1", Pose(t + 0.002, tuple(w.pos["cf1"])))
                out.extend(w.engine.tick(t + 0.004))
        return out, [(e.t, e.kind, e.data) for e in w.engine.drain_events()]

    a, b = session(), session()
    assert a[0] == b[0] and a[1] == b[1]
    assert len(setpoints(a[0])) == 60  # one per sample, none from the ticks


# ----------------------------------------------------------------------------- safety


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(0.002, 0.05),  # time since the previous sample (s)
            st.floats(-6.0, 6.0),
            st.floats(-6.0, 6.0),
            st.floats(-1.0, 4.0),
        ),
        min_size=5,
        max_size=30,
    )
)
def test_fast_setpoints_stay_safe_with_the_true_time_between_them(steps):
    base = _engaged_base()
    w = copy.deepcopy(base.world)
    limits = w.engine.core.robots["cf1"].limits
    sent: list[Setpoint] = []
    t = w.t
    for dt, x, y, z in steps:
        t += dt
        sent.extend(a.setpoint for a in setpoints(fast(w, t, (x, y, z))))
    assert sent, "a following user's fresh samples must produce setpoints"
    prev = np.asarray(base.last_h, dtype=float)
    prev_t = base.last_t
    for sp in sent:
        p_h = to_h(FRAME, np.asarray(sp.position))
        assert is_safe(p_h, limits)
        # The speed limit uses the real time since the previous setpoint, not a tick period.
        assert np.linalg.norm(p_h - prev) <= limits.max_speed * (sp.t - prev_t) + 1e-6
        prev, prev_t = p_h, sp.t


class _Engaged:
    """An engaged world (slow speed limit) and its last tick setpoint; copied per example."""

    def __init__(self) -> None:
        self.world = engaged_world(safety=SafetyConfig(max_speed=1.0))
        self.world.engine.on_sample("alice", sample_at(self.world.t))
        sps = setpoints(self.world.engine.tick(self.world.t))
        assert len(sps) == 1
        self.last_t = sps[0].setpoint.t
        self.last_h = to_h(FRAME, np.asarray(sps[0].setpoint.position))
        self.world.t = round(self.world.t + DT, 10)


@functools.cache
def _engaged_base() -> _Engaged:
    return _Engaged()


# ----------------------------------------------------------------------------- faults unchanged


def test_stale_stream_still_holds_at_the_tick():
    w = engaged_world()
    t = w.t + 0.005
    assert len(setpoints(fast(w, t))) == 1
    later = t + SafetyConfig().stale_timeout_s + 0.03
    assert w.engine.step_user("alice", later) == []  # no new sample, nothing sent
    acts = w.engine.tick(later)
    assert any(isinstance(a, Hover) and a.robot == "cf1" for a in acts)
    assert not setpoints(acts)
    assert w.state()["users"]["alice"]["state"] == "ready"
    assert "hold" in [e.kind for e in w.engine.drain_events()]
    assert fast(w, later + 0.01) == []  # fresh again, but the user must re-engage


def test_link_down_between_ticks_sends_nothing():
    w = engaged_world()
    w.engine.on_imu_link("alice", LinkStatus(LinkState.DISCONNECTED))
    assert fast(w, w.t + 0.004) == []
    w2 = engaged_world()
    w2.engine.on_robot_link("cf1", LinkStatus(LinkState.DISCONNECTED))
    assert fast(w2, w2.t + 0.004) == []
    w2.engine.tick(w2.t + 0.01)
    assert w2.state()["robots"]["cf1"]["state"] == "lost"


def test_pending_button_and_jump_fault_wait_for_the_tick():
    w = airborne_world(interaction=InteractionConfig(clutch=True))
    # Clutch: the robot follows only while button 1 is held.
    w.press(1)
    w.click(0)
    w.run(3.5, lambda w: w.robot_h("cf1"))
    assert w.state()["robots"]["cf1"]["state"] == "following"
    w.engine.on_button("alice", ButtonEvent(w.t, False, 1))
    assert fast(w, w.t + 0.004) == []  # the release comes first, at the tick
    acts = w.engine.tick(w.t + 0.01)
    assert any(isinstance(a, Hover) for a in acts) and not setpoints(acts)
    assert w.state()["robots"]["cf1"]["state"] == "paused"

    w = engaged_world()
    u = w.engine.core.users["alice"]
    t = w.t + 0.004
    fast(w, t)
    # Two agreeing samples half a turn away within 10 ms: a real jump (fusion reset).
    behind = (-2.5, 0.0, 1.1)
    assert fast(w, t + 0.005, behind) == []  # rejected as a glitch
    assert fast(w, t + 0.010, behind) == []  # confirmed: a fault, the tick holds
    assert u.jump_fault
    acts = w.engine.tick(t + 0.012)
    assert any(isinstance(a, Hover) for a in acts) and not setpoints(acts)
    assert w.state()["users"]["alice"]["state"] == "ready"


def test_countdown_keeps_streaming():
    w = engaged_world()
    u = w.engine.core.users["alice"]
    w.run(3.0, lambda w: w.robot_h("cf1"))  # hold still on the robot: the countdown starts
    assert u.phase == "countdown"
    assert len(setpoints(fast(w, w.t + 0.004, w.robot_h("cf1")))) == 1


# ----------------------------------------------------------------------------- the Supervisor


class _Robot:
    """A Robot that only records setpoints (no run(): the test feeds its telemetry)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.setpoints: list[Setpoint] = []

    def send_setpoint(self, setpoint: Setpoint) -> None:
        self.setpoints.append(setpoint)

    async def _nothing(self, *args: object) -> None:
        return None

    takeoff = land = hover = jump = set_led = emergency_stop = _nothing


class _Imu:
    name = "alice"

    async def _nothing(self, *args: object) -> None:
        return None

    vibrate = set_led = _nothing


class _Seen:
    """Observer keeping the actions each tick reports."""

    def __init__(self) -> None:
        self.actions: list = []

    def on_input(self, t, kind, name, obj) -> None:
        pass

    def on_tick(self, t, snapshot, actions) -> None:
        self.actions.extend(actions)

    def on_events(self, events) -> None:
        pass

    def close(self) -> None:
        pass


async def test_supervisor_hands_the_setpoint_over_on_arrival():
    config = parse_config(
        {
            "node": "latency",
            "tick_hz": 50,
            "recording": {"enabled": False},
            "users": [{"name": "alice", "imu": {"kind": "sim"}}],
            "robots": [
                {"name": "cf1", "kind": "sim", "frame": {"x": 2.5, "y": 0.0, "yaw_deg": 0.0}}
            ],
        }
    )
    now = [100.0]
    robot, seen = _Robot("cf1"), _Seen()
    sup = Supervisor(
        config,
        imus={"alice": _Imu()},
        robots={"cf1": robot},
        clock=lambda: now[0],
        observers=[seen],
        notifier=Notifier({}),
    )
    imu, rob = _ImuSink(sup, "alice"), _RobotSink(sup, "cf1")
    rob.on_link(LinkStatus(LinkState.CONNECTED))
    rob.on_flight_state(FlightState.FLYING)  # adopted in hover
    for _ in range(5):
        rob.on_pose(Pose(now[0], (0.0, 0.0, 1.0)))
        imu.on_sample(sample_at(now[0], (2.5, 0.0, 1.0)))
        sup.tick(now[0])
        now[0] += DT
    sup.command("engage", {"user": "alice", "robot": "cf1"})
    sup.tick(now[0])
    assert sup.engine.snapshot(now[0])["users"]["alice"]["state"] == "following"
    before = len(robot.setpoints)
    now[0] += 0.006  # a sample between ticks
    rob.on_pose(Pose(now[0], (0.0, 0.0, 1.0)))
    imu.on_sample(sample_at(now[0], AIM))
    assert len(robot.setpoints) == before + 1  # handed over at once, not at the tick
    assert robot.setpoints[-1].t == now[0]
    seen.actions.clear()
    now[0] += 0.014
    sup.tick(now[0])
    assert len(robot.setpoints) == before + 1  # the tick sends no second one for that sample
    assert len(setpoints(seen.actions)) == 1  # but observers (the recorder) still see it

    sup.fast_path = False  # the old way: setpoints at the tick only
    now[0] += 0.006
    imu.on_sample(sample_at(now[0], AIM))
    assert len(robot.setpoints) == before + 1
    now[0] += 0.014
    sup.tick(now[0])
    assert len(robot.setpoints) == before + 2
