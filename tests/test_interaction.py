"""Unit tests of the interaction state machine, driven through the Engine facade.

`World` is a tiny deterministic stand-in for the devices: robots move toward
their last setpoint at a bounded speed and report poses in their own frame; the
person's IMU quaternion is the exact one for pointing at a given {H} point
with the same body the engine models (so rays are exact unless a test adds
error). It lets each test state what the user does and check what the engine
asks the devices to do.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from benchmarks import lfm_cases
from pointd.core.actions import (
    EmergencyStop,
    Hover,
    Jump,
    Land,
    RobotLed,
    SendSetpoint,
    Takeoff,
    UserLed,
    Vibrate,
)
from pointd.core.engine import (
    CommandError,
    Engine,
    EngineConfig,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.geometry import rot_z
from pointd.core.interaction import (
    PATTERN_RATES,
    PATTERNS,
    VERTICAL_AMPLITUDE,
    VERTICAL_RATE,
    pattern_offset,
    session_patterns,
    to_h,
    to_r,
)
from pointd.core.localization import identify
from pointd.core.pointing import BodyModel
from pointd.core.types import ButtonEvent, FlightState, LinkState, LinkStatus, Pose, Sample
from pointd.sim.person import true_arm_quaternion

DT = 0.02
BODY = BodyModel(shoulder_height=1.45, shoulder_to_eye=0.25, arm_length=0.69, shoulder_offset=0.18)


class World:
    """Ideal robots + an exact pointer, stepped at 50 Hz."""

    def __init__(self, frames: dict[str, tuple], known: bool = True, **engine_kw) -> None:
        self.true_frames = frames
        robots = tuple(
            RobotSpec(name, frame=frame if known else None) for name, frame in frames.items()
        )
        interaction = engine_kw.pop("interaction", InteractionConfig())
        safety = engine_kw.pop("safety", SafetyConfig())
        self.engine = Engine(
            EngineConfig((UserSpec("alice", BODY),), robots, safety, interaction, **engine_kw)
        )
        self.pos = {name: np.zeros(3) for name in frames}
        self.goal: dict[str, np.ndarray | None] = {name: None for name in frames}
        self.flight = {name: FlightState.LANDED for name in frames}
        self.t = 0.0
        self.actions: list = []
        self.events: list = []
        self.imu_alive = True
        self.speed = 1.0

    def robot_h(self, name: str) -> np.ndarray:
        return to_h(self.true_frames[name], self.pos[name])

    def press(self, button: int = 0) -> None:
        self.engine.on_button("alice", ButtonEvent(self.t, True, button))

    def release(self, button: int = 0) -> None:
        self.engine.on_button("alice", ButtonEvent(self.t, False, button))

    def click(self, button: int = 0) -> None:
        self.press(button)
        self.step(None)
        self.release(button)

    def step(self, aim: np.ndarray | None) -> list:
        if aim is not None and self.imu_alive:
            q = true_arm_quaternion(BODY, aim)
            self.engine.on_sample("alice", Sample(self.t, q))
        for name in self.pos:
            self.engine.on_pose(name, Pose(self.t, tuple(self.pos[name])))
            self.engine.on_flight_state(name, self.flight[name])
        acts = self.engine.tick(self.t)
        self.actions.extend(acts)
        self.events.extend(self.engine.drain_events())
        for a in acts:
            name = getattr(a, "robot", None)
            if isinstance(a, Takeoff):
                self.goal[name] = self.pos[name] + np.array([0, 0, a.height])
                self.flight[name] = FlightState.TAKING_OFF
            elif isinstance(a, SendSetpoint):
                self.goal[name] = np.array(a.setpoint.position)
            elif isinstance(a, Hover):
                self.goal[name] = self.pos[name].copy()
            elif isinstance(a, Land | EmergencyStop):
                self.goal[name] = np.array([*self.pos[name][:2], 0.0])
                self.flight[name] = FlightState.LANDING
        for name, goal in self.goal.items():
            if goal is None:
                continue
            d = goal - self.pos[name]
            n = float(np.linalg.norm(d))
            s = self.speed * DT
            self.pos[name] = goal.copy() if n <= s else self.pos[name] + d / n * s
            if self.flight[name] == FlightState.TAKING_OFF and n <= s:
                self.flight[name] = FlightState.FLYING
            if self.flight[name] == FlightState.LANDING and self.pos[name][2] <= 1e-9:
                self.flight[name] = FlightState.LANDED
                self.goal[name] = None
        self.t = round(self.t + DT, 10)
        return acts

    def run(self, seconds: float, aim) -> None:
        """Step for `seconds`; `aim` is a point, or a callable of the world."""
        for _ in range(int(round(seconds / DT))):
            self.step(aim(self) if callable(aim) else aim)

    def kinds(self) -> list[str]:
        return [e.kind for e in self.events]

    def of(self, cls, since: int = 0) -> list:
        return [a for a in self.actions[since:] if isinstance(a, cls)]

    def state(self) -> dict:
        return self.engine.snapshot(self.t)


FRAME = (2.5, 0.0, 0.0, 0.0)


def airborne_world(**kw) -> World:
    """One co-localized robot, taken off by the first press."""
    w = World({"cf1": FRAME}, **kw)
    w.click()
    w.run(2.0, lambda w: w.robot_h("cf1"))
    return w


def engaged_world(**kw) -> World:
    w = airborne_world(**kw)
    w.click()
    w.run(3.5, lambda w: w.robot_h("cf1"))
    assert w.state()["users"]["alice"]["state"] == "following"
    return w


# ----------------------------------------------------------------------------- frames, patterns


def test_frame_round_trip():
    frame = (1.0, -2.0, 0.3, 0.7)
    p = np.array([0.4, 1.1, 1.0])
    np.testing.assert_allclose(to_r(frame, to_h(frame, p)), p, atol=1e-12)
    np.testing.assert_allclose(to_h(frame, p), rot_z(0.7) @ p + np.array([1.0, -2.0, 0.3]))


@pytest.mark.parametrize("shape", PATTERNS)
@pytest.mark.parametrize("phase", [0.0, 1.0, math.pi])
def test_patterns_start_at_zero_and_loop(shape, phase):
    period, radius = 7.0, 0.5
    np.testing.assert_allclose(pattern_offset(shape, 0.0, radius, period, phase), 0.0, atol=1e-12)
    # The shape loops every period x rate, the vertical signature every VERTICAL_RATE x period.
    loop = period * PATTERN_RATES[shape]
    np.testing.assert_allclose(pattern_offset(shape, loop, radius, period, phase)[:2], 0, atol=1e-9)
    pts = np.array(
        [pattern_offset(shape, x, radius, period, phase) for x in np.linspace(0, loop, 200)]
    )
    assert np.ptp(pts[:, 0]) > 0.4 or np.ptp(pts[:, 1]) > 0.4  # it really moves
    if shape != "arc":  # flat shapes: z is the signature alone, within +-amplitude
        wave = VERTICAL_RATE * period
        tau = np.linspace(0.0, 4 * wave, 400)
        z = np.array([pattern_offset(shape, x, radius, period, phase)[2] for x in tau])
        assert np.max(np.abs(z)) <= VERTICAL_AMPLITUDE * radius + 1e-12
        late = tau >= wave / 2  # after the ramp: a plain sine at the given phase
        want = VERTICAL_AMPLITUDE * radius * np.sin(2 * math.pi * tau[late] / wave + phase)
        np.testing.assert_allclose(z[late], want, atol=1e-12)


def test_vertical_signature_of_a_session():
    """Two robots of one session carry opposite vertical signatures of the stated size."""
    period, radius = 7.0, 0.6
    (s0, p0), (s1, p1) = session_patterns(2)
    assert (s0, s1) == ("circle", "triangle") and (p0, p1) == (0.0, math.pi)
    tau = np.linspace(0.0, 20.0, 1001)
    z0 = np.array([pattern_offset(s0, x, radius, period, p0)[2] for x in tau])
    z1 = np.array([pattern_offset(s1, x, radius, period, p1)[2] for x in tau])
    amp = VERTICAL_AMPLITUDE * radius
    np.testing.assert_allclose(np.ptp(z0), 2 * amp, rtol=1e-3)
    np.testing.assert_allclose(z0, -z1, atol=1e-12)
    # Every pair of a four-robot session differs in phase by at least a quarter turn.
    phases = [p for _, p in session_patterns(4)]
    assert [s for s, _ in session_patterns(4)] == list(PATTERNS)
    gaps = [abs(a - b) for a in phases for b in phases if a != b]
    assert min(gaps) == pytest.approx(math.pi / 2)


def test_session_patterns_are_identifiable_from_two_seconds():
    """The benchmark's operator follows one of two robots flying their session patterns: from
    2 s windows (sigma 0.005) identify() picks the followed one in at least 19 of 20 sessions
    (the benchmark measures the rate; on the thesis's flat sessions it is about 80%)."""
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(20):
        case = lfm_cases.make_pattern_case(rng, 2, 2.0)
        cands = {k: case.robot(rng, k, 0.005).points for k in range(2)}
        hits += identify(case.origins, case.directions, cands)[0][0] == case.followed
    assert hits >= 19


def test_pattern_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown pattern shape"):
        pattern_offset("square", 0.0, 0.5, 7.0)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="period"):
            pattern_offset("circle", 1.0, 0.5, bad)


def test_patterns_are_distinct():
    tau = np.linspace(0, 7.0, 100)
    shapes = {n: np.array([pattern_offset(n, x, 0.5, 7.0) for x in tau]) for n in PATTERNS}
    for a in PATTERNS:
        for b in PATTERNS:
            if a < b:
                assert np.max(np.linalg.norm(shapes[a] - shapes[b], axis=1)) > 0.2


# ----------------------------------------------------------------------------- take off, engage


def test_first_press_takes_off_and_shows_blue():
    w = World({"cf1": FRAME, "cf2": (0.0, 2.5, 0.0, 1.0)})
    w.click()
    assert {a.robot for a in w.of(Takeoff)} == {"cf1", "cf2"}
    w.run(1.5, (3.0, 0.0, 1.0))
    assert w.state()["robots"]["cf1"]["state"] == "autonomous"
    leds = [a.led.rgb for a in w.of(RobotLed) if a.robot == "cf1"]
    assert leds[-1] == (0, 0, 255)


def test_point_and_hold_three_seconds_engages():
    w = airborne_world()
    w.click()
    assert w.state()["users"]["alice"]["state"] == "selecting"
    mark = len(w.actions)
    w.run(2.8, lambda w: w.robot_h("cf1"))
    assert "engaged" not in w.kinds()  # not before 3 s of stillness
    assert not w.of(Jump, mark)
    w.run(0.4, lambda w: w.robot_h("cf1"))
    assert "engaged" in w.kinds()
    assert len(w.of(Jump, mark)) == 1
    vib = w.of(Vibrate, mark)
    assert vib and vib[0].haptic.duration_ms == 200.0
    user = w.state()["users"]["alice"]
    assert user["engaged_robot"] == "cf1" and user["workspace"] == "cylinder"
    green = [a for a in w.of(RobotLed, mark) if a.led.rgb == (0, 255, 0)]
    assert green and str(green[-1].led.mode) == "blink"


def test_point_to_select_picks_the_pointed_robot():
    w = World({"cf1": FRAME, "cf2": (0.5, 2.5, 0.0, 0.8)})
    w.click()
    w.run(2.0, (3.0, 0.0, 1.0))
    w.click()
    w.run(3.5, lambda w: w.robot_h("cf2"))
    assert w.state()["users"]["alice"]["engaged_robot"] == "cf2"
    assert w.state()["robots"]["cf1"]["state"] == "autonomous"
    assert w.state()["robots"]["cf2"]["owner"] == "alice"


def test_holding_still_away_from_the_robot_does_not_engage():
    w = airborne_world()
    w.click()
    w.run(5.0, (2.0, 2.5, 1.0))  # ~45 deg off
    assert "engaged" not in w.kinds()
    assert w.state()["users"]["alice"]["state"] == "selecting"


def test_a_moving_arm_does_not_engage():
    w = airborne_world()
    w.click()
    w.run(5.0, lambda w: w.robot_h("cf1") + np.array([0.0, 0.3 * math.sin(3 * w.t), 0.0]))
    assert "engaged" not in w.kinds()


# ----------------------------------------------------------------------------- following


def _last_setpoint_h(w: World, name: str = "cf1") -> np.ndarray:
    sp = [a for a in w.of(SendSetpoint) if a.robot == name][-1]
    return to_h(w.true_frames[name], np.array(sp.setpoint.position))


def test_cylinder_changes_height_not_distance():
    w = engaged_world()
    w.run(4.0, (2.5, 0.8, 1.6))
    p = _last_setpoint_h(w)
    assert math.hypot(p[0] - 0.0, p[1] - 0.0) == pytest.approx(2.5, abs=0.02)
    assert p[2] > 1.4  # the ray through (2.5, 0.8, 1.6) meets the r=2.5 cylinder high up


def test_trigger_held_switches_to_hplane_and_back():
    w = engaged_world()
    w.run(3.0, (2.5, 0.0, 1.4))  # climb on the cylinder, away from eye level... below it
    z0 = w.robot_h("cf1")[2]
    w.press()
    w.run(3.0, (3.5, 1.0, z0))
    assert w.state()["users"]["alice"]["workspace"] == "hplane"
    p = _last_setpoint_h(w)
    assert p[2] == pytest.approx(z0, abs=0.02)
    assert math.hypot(p[0], p[1]) > 3.0  # moved outward: impossible on the cylinder
    w.release()
    w.step((3.5, 1.0, z0))
    assert w.state()["users"]["alice"]["workspace"] == "cylinder"


def test_switch_refused_near_eye_height_vibrates():
    w = engaged_world()
    eye = BODY.eyes[2]
    w.run(4.0, (2.5, 0.0, eye))  # the robot climbs to eye height on the cylinder
    assert abs(w.robot_h("cf1")[2] - eye) < 0.1
    mark = len(w.actions)
    w.press()
    w.step((2.5, 0.0, eye))
    assert "refused" in w.kinds()
    assert any(v.haptic.duration_ms >= 400 for v in w.of(Vibrate, mark))
    assert w.state()["users"]["alice"]["workspace"] == "cylinder"


def test_geofence_clamps_setpoints():
    safety = SafetyConfig(geofence_min=(-3, -3, 0.2), geofence_max=(3.0, 3, 1.5))
    w = engaged_world(safety=safety)
    w.run(4.0, (2.5, 0.0, 2.4))
    sps = [to_h(FRAME, np.array(a.setpoint.position)) for a in w.of(SendSetpoint)]
    assert max(p[2] for p in sps) <= 1.5 + 1e-9
    assert w.robot_h("cf1")[2] == pytest.approx(1.5, abs=1e-6)


def test_setpoint_speed_is_limited():
    safety = SafetyConfig(max_speed=0.5)
    w = engaged_world(safety=safety)
    w.run(2.0, (2.5, 2.0, 1.0))
    sps = [a.setpoint for a in w.of(SendSetpoint)]
    for a, b in zip(sps, sps[1:], strict=False):
        step = np.linalg.norm(np.subtract(b.position, a.position))
        assert step <= 0.5 * (b.t - a.t) + 1e-9


# ----------------------------------------------------------------------------- landing


def test_landing_countdown_then_land_at_the_spot():
    w = engaged_world()
    spot_aim = np.array([2.0, 1.2, 1.0])
    w.run(3.0, spot_aim)
    kinds = w.kinds()
    assert "landing_countdown" in kinds
    w.run(5.0, spot_aim)
    ticks = [e for e in w.events if e.kind == "landing_tick"]
    assert [e.data["tick"] for e in ticks] == [1, 2, 3]
    assert ticks[1].t - ticks[0].t == pytest.approx(1.0, abs=0.03)
    assert len(w.of(Land)) == 1
    w.run(2.0, spot_aim)
    landing = next(e for e in w.events if e.kind == "landing")
    p = w.robot_h("cf1")
    assert p[2] == pytest.approx(0.0, abs=1e-6)
    assert math.hypot(p[0] - landing.data["spot"][0], p[1] - landing.data["spot"][1]) < 0.12
    assert w.state()["robots"]["cf1"]["state"] == "landed"
    assert any(v.haptic.duration_ms == 300.0 for v in w.of(Vibrate))  # "landed" buzz


def test_moving_the_arm_cancels_the_countdown():
    w = engaged_world()
    aim = np.array([2.0, 1.2, 1.0])
    w.run(3.6, aim)  # still long enough to start and tick at least once
    assert "landing_tick" in w.kinds()
    w.run(0.3, aim + np.array([0.0, 0.6, 0.0]))  # move away
    assert "landing_cancelled" in w.kinds()
    w.run(0.2, aim + np.array([0.0, 0.6, 0.0]))
    assert not w.of(Land)
    assert w.state()["users"]["alice"]["state"] == "following"


def test_landing_spot_never_inside_the_keep_out():
    w = engaged_world(interaction=InteractionConfig(follow_mode="ground"))
    w.run(12.0, (0.4, 0.2, 0.0))  # pointing at the floor next to the user's feet
    assert w.of(Land)
    spot = next(e for e in w.events if e.kind == "landing").data["spot"]
    assert math.hypot(spot[0], spot[1]) >= 1.2 - 1e-6  # keep-out plus its margin
    w.run(2.0, (0.4, 0.2, 0.0))
    p = w.robot_h("cf1")
    assert p[2] == pytest.approx(0.0, abs=1e-6) and math.hypot(p[0], p[1]) >= 1.0 - 0.05


def test_ground_mode_hovers_over_the_pointed_floor_spot():
    w = engaged_world(interaction=InteractionConfig(follow_mode="ground", land_by_pointing=False))
    w.run(6.0, (3.0, -1.0, 0.0))
    p = w.robot_h("cf1")
    assert p[:2] == pytest.approx([3.0, -1.0], abs=0.02)
    assert p[2] == pytest.approx(1.0, abs=0.02)  # the height at engagement


def test_no_landing_right_after_engaging():
    w = engaged_world()
    assert "landing_countdown" not in w.kinds()


# ----------------------------------------------------------------------------- stale, clutch, estop


def test_stale_imu_holds_and_needs_reengage():
    w = engaged_world()
    w.run(1.0, (2.5, 0.5, 1.2))
    w.imu_alive = False
    mark = len(w.actions)
    w.run(0.2, None)
    assert w.of(Hover, mark)
    assert "imu_stale" in w.kinds()
    assert w.state()["robots"]["cf1"]["state"] == "hold"
    hover_at = next(i for i, a in enumerate(w.actions) if i >= mark and isinstance(a, Hover))
    sent = [a.setpoint.t for a in w.of(SendSetpoint, mark)]
    assert max(sent) <= w.t - 0.2 + 0.1 + 1e-9  # nothing later than the stale timeout
    held = w.robot_h("cf1").copy()
    w.run(1.0, None)
    assert not w.of(SendSetpoint, hover_at)
    w.imu_alive = True
    mark = len(w.actions)
    w.run(1.0, (2.5, 1.5, 1.5))  # fresh data again, but no re-engage yet
    assert not w.of(SendSetpoint, mark)
    np.testing.assert_allclose(w.robot_h("cf1"), held, atol=1e-9)
    w.click()
    w.run(3.5, lambda w: w.robot_h("cf1"))
    assert w.state()["users"]["alice"]["state"] == "following"


def test_stale_after_exactly_the_timeout():
    w = engaged_world()
    w.imu_alive = False
    w.run(0.08, None)
    assert "imu_stale" not in w.kinds()
    w.run(0.06, None)
    assert "imu_stale" in w.kinds()


def test_clutch_follows_only_while_held():
    w = airborne_world(interaction=InteractionConfig(clutch=True, clutch_button=1))
    w.click()
    w.run(3.5, lambda w: w.robot_h("cf1"))
    assert w.state()["users"]["alice"]["state"] == "paused"
    mark = len(w.actions)
    w.run(1.0, (2.5, 1.0, 1.2))
    assert not w.of(SendSetpoint, mark)
    w.press(1)
    w.run(1.0, (2.5, 1.0, 1.2))
    assert w.of(SendSetpoint, mark)
    w.release(1)
    mark = len(w.actions)
    w.run(0.5, (2.5, -1.0, 1.2))
    assert w.of(Hover, mark) and not w.of(SendSetpoint, mark + 1)


def test_estop_command_and_release():
    w = engaged_world()
    with pytest.raises(CommandError, match="unknown robot"):
        w.engine.command("estop", {"robot": "nope"}, w.t)
    reply = w.engine.command("estop", {}, w.t)
    assert reply["robots"] == ["cf1"]
    w.step((2.5, 0.0, 1.0))
    assert w.of(EmergencyStop)
    assert w.state()["robots"]["cf1"]["state"] == "emergency"
    assert w.state()["users"]["alice"]["engaged_robot"] is None


def test_release_command_hovers():
    w = engaged_world()
    mark = len(w.actions)
    w.engine.command("release", {"user": "alice"}, w.t)
    w.step((2.5, 0.0, 1.0))
    assert w.of(Hover, mark)
    assert w.state()["robots"]["cf1"]["state"] == "autonomous"
    with pytest.raises(CommandError, match="not engaged"):
        w.engine.command("release", {"user": "alice"}, w.t)


def test_robot_link_loss_releases_the_user():
    w = engaged_world()
    w.engine.on_robot_link("cf1", LinkStatus(LinkState.DISCONNECTED))
    w.step((2.5, 0.0, 1.0))
    assert w.state()["robots"]["cf1"]["state"] == "lost"
    assert w.state()["users"]["alice"]["engaged_robot"] is None


def test_user_led_follows_phase():
    w = engaged_world()
    leds = [a.led.rgb for a in w.of(UserLed)]
    assert leds[-1] == (0, 255, 0)
    assert (160, 0, 255) in leds  # selecting


def test_snapshot_is_json():
    w = engaged_world()
    snap = w.state()
    json.dumps(snap)
    assert snap["robots"]["cf1"]["frame"]["T_hr"] == list(FRAME)
    assert snap["users"]["alice"]["target"] is not None


finite = st.floats(-10, 10, allow_nan=False)


@given(
    st.tuples(finite, finite, finite, st.floats(-math.pi, math.pi)),
    st.tuples(finite, finite, finite),
)
def test_frame_round_trip_property(frame, p):
    np.testing.assert_allclose(to_r(frame, to_h(frame, np.array(p))), p, atol=1e-9)
