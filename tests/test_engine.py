"""The Engine facade: config validation, operator commands, snapshot, shutdown, determinism."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.actions import Hover, Land, SendSetpoint, Takeoff
from pointd.core.engine import (
    COMMANDS,
    CommandError,
    Engine,
    EngineConfig,
    InteractionConfig,
    RobotSpec,
    UserSpec,
)
from pointd.core.interaction import VERTICAL_AMPLITUDE
from pointd.core.pointing import BodyModel
from pointd.core.types import ButtonEvent, FlightState, Pose, Sample
from pointd.sim.scenarios import World as SimWorld
from pointd.sim.scenarios import study3d
from tests.test_interaction import BODY, FRAME, World, airborne_world, engaged_world


def test_config_validation():
    with pytest.raises(ValueError, match="on_stop"):
        Engine(EngineConfig((UserSpec("a", BODY),), (RobotSpec("r"),), on_stop="explode"))
    with pytest.raises(ValueError, match="unique"):
        Engine(EngineConfig((UserSpec("x", BODY),), (RobotSpec("x"),)))
    with pytest.raises(ValueError, match="follow_mode"):
        InteractionConfig(follow_mode="sideways")
    with pytest.raises(ValueError, match="countdown_ticks"):
        InteractionConfig(countdown_ticks=0)
    with pytest.raises(ValueError, match="primary_surface"):
        InteractionConfig(primary_surface="cube")
    with pytest.raises(ValueError, match="engage_cone_deg"):
        InteractionConfig(engage_cone_deg=120.0)


def test_unknown_and_malformed_commands():
    w = World({"cf1": FRAME})
    with pytest.raises(CommandError, match="unknown command"):
        w.engine.command("fly-to-the-moon", {}, 0.0)
    with pytest.raises(CommandError, match="JSON object"):
        w.engine.command("status", ["no"], 0.0)  # type: ignore[arg-type]
    with pytest.raises(CommandError, match="unknown user"):
        w.engine.command("calibrate", {"user": "bob"}, 0.0)
    assert set(COMMANDS) >= {"status", "takeoff", "land", "engage", "release", "workspace"}


def test_status_reply_is_json():
    w = engaged_world()
    reply = w.engine.command("status", {}, w.t)
    assert reply["ok"] is True
    text = json.dumps(reply)
    assert '"following"' in text


def test_takeoff_and_land_commands():
    w = World({"cf1": FRAME})
    w.engine.command("takeoff", {"robot": "cf1"}, w.t)
    w.step((3.0, 0.0, 1.0))
    assert w.of(Takeoff)
    w.run(2.0, (3.0, 0.0, 1.0))
    with pytest.raises(CommandError, match="not landed"):
        w.engine.command("takeoff", {"robot": "cf1"}, w.t)
    w.engine.command("land", {"robot": "cf1"}, w.t)
    w.run(2.0, (3.0, 0.0, 1.0))
    assert w.of(Land)
    assert w.state()["robots"]["cf1"]["state"] == "landed"
    with pytest.raises(CommandError, match="nothing to land"):
        w.engine.command("land", {"robot": "cf1"}, w.t)


def test_engage_command_needs_a_frame():
    w = World({"cf1": FRAME}, known=False)
    w.click()
    w.run(2.0, (3.0, 0.0, 1.0))
    with pytest.raises(CommandError, match="localize first"):
        w.engine.command("engage", {"robot": "cf1"}, w.t)


def test_engage_command_with_a_frame():
    w = airborne_world()
    w.engine.command("engage", {"user": "alice", "robot": "cf1"}, w.t)
    w.run(0.5, (2.5, 0.3, 1.2))
    assert w.state()["users"]["alice"]["engaged_robot"] == "cf1"
    assert w.of(SendSetpoint)


def test_workspace_command_reports_refusal():
    w = engaged_world(interaction=InteractionConfig(land_by_pointing=False))
    eye = BODY.eyes[2]
    w.run(4.0, (2.5, 0.0, eye))
    reply = w.engine.command("workspace", {"surface": "hplane"}, w.t)
    assert reply["accepted"] is False and "eye level" in reply["reason"]
    w.run(4.0, (2.5, 0.0, 0.8))
    reply = w.engine.command("workspace", {"surface": "hplane"}, w.t)
    assert reply["accepted"] is True and reply["surface"] == "hplane"
    with pytest.raises(CommandError, match="surface must be"):
        w.engine.command("workspace", {"surface": "sphere-ish"}, w.t)


def test_calibrate_sets_heading_forward():
    w = World({"cf1": FRAME})
    aim = np.array([2.0 * math.cos(0.6), 2.0 * math.sin(0.6), 1.0])
    w.run(0.2, aim)
    before = w.state()["users"]["alice"]["ray"]["direction"]
    assert math.atan2(before[1], before[0]) > 0.3
    reply = w.engine.command("calibrate", {}, w.t)
    after = w.state()["users"]["alice"]["ray"]["direction"]
    # The arm's current heading becomes the +x of {H}.
    u = w.engine.core.users["alice"]
    arm = u.model.arm_direction(u.sample.q)
    assert abs(math.atan2(arm[1], arm[0])) < 1e-9
    assert math.atan2(after[1], after[0]) < math.atan2(before[1], before[0]) - 0.5
    assert -60.0 < reply["yaw_offset_deg"] < -30.0
    w.run(0.2, aim)
    again = w.state()["users"]["alice"]["ray"]["direction"]
    np.testing.assert_allclose(again, after, atol=1e-9)  # new samples use the new offset


def test_localize_command_starts_patterns():
    w = World({"cf1": FRAME}, known=False)
    w.click()
    w.run(2.0, (3.0, 0.0, 1.0))
    reply = w.engine.command("localize", {}, w.t)
    assert reply["robots"] == ["cf1"]
    w.run(1.0, lambda w: w.robot_h("cf1"))
    snap = w.state()
    assert snap["robots"]["cf1"]["state"] == "localizing"
    assert snap["robots"]["cf1"]["pattern"] == "circle"
    sps = [a.setpoint.position for a in w.of(SendSetpoint)]
    assert len(sps) > 10 and np.ptp(np.array(sps)[:, 1]) > 0.1  # it flies the pattern


def test_two_robots_localize_with_opposite_vertical_waves():
    w = World({"cf1": FRAME, "cf2": (0.0, 2.5, 0.0, 1.0)}, known=False)
    w.click()
    w.run(2.0, (3.0, 0.0, 1.0))
    assert w.engine.command("localize", {}, w.t)["robots"] == ["cf1", "cf2"]
    n0 = len(w.actions)
    w.run(1.0, lambda w: w.robot_h("cf1"))
    snap = w.state()["robots"]
    assert (snap["cf1"]["pattern"], snap["cf2"]["pattern"]) == ("circle", "triangle")
    w.run(2.8, lambda w: w.robot_h("cf1"))  # more than a wave, less than loc_min_duration_s
    assert w.state()["robots"]["cf1"]["state"] == "localizing"
    z = {
        name: np.array(
            [
                a.setpoint.position[2]
                for a in w.actions[n0:]
                if isinstance(a, SendSetpoint) and a.robot == name
            ]
        )
        for name in ("cf1", "cf2")
    }
    n = min(len(z["cf1"]), len(z["cf2"]))
    assert n > 100
    # Each robot's height wave is VERTICAL_AMPLITUDE x the radius and the two move opposite.
    wave = VERTICAL_AMPLITUDE * InteractionConfig().pattern_radius
    for name in z:
        assert np.ptp(z[name][:n]) == pytest.approx(2 * wave, abs=0.02)
    a, b = z["cf1"][:n] - z["cf1"][:n].mean(), z["cf2"][:n] - z["cf2"][:n].mean()
    assert float(np.corrcoef(a, b)[0, 1]) < -0.95


def test_shutdown_hovers_or_lands():
    w = engaged_world()
    acts = w.engine.shutdown(w.t)
    assert any(isinstance(a, Hover) for a in acts)
    assert not any(isinstance(a, Land) for a in acts)
    w2 = engaged_world(on_stop="land")
    acts = w2.engine.shutdown(w2.t)
    assert any(isinstance(a, Land) for a in acts)


def test_unknown_inputs_and_bad_samples_are_ignored():
    e = Engine(EngineConfig((UserSpec("a", BodyModel()),), (RobotSpec("r"),)))
    e.on_sample("ghost", Sample(0.0, (1.0, 0.0, 0.0, 0.0)))
    e.on_pose("ghost", Pose(0.0, (0.0, 0.0, 0.0)))
    e.on_sample("a", Sample(0.0, (0.0, 0.0, 0.0, 0.0)))  # zero quaternion: dropped
    e.on_button("a", ButtonEvent(0.0, True))
    e.on_flight_state("r", FlightState.LANDED)
    acts = e.tick(0.01)
    assert e.snapshot(0.01)["users"]["a"]["ray"] is None
    assert not any(isinstance(a, SendSetpoint) for a in acts)


def test_events_are_drained_once():
    w = engaged_world()
    w.engine.command("release", {}, w.t)
    first = w.engine.drain_events()
    assert any(e.kind == "released" for e in first)
    assert w.engine.drain_events() == []


def test_engine_is_deterministic():
    def run() -> list:
        w = SimWorld(study3d(), seed=5)
        w.person.follow()
        w.watch = "cf1"
        w.person.press(0.2)
        w.person.press(3.0)
        out = []
        for _ in range(400):
            w.step()
            out.extend(w.events[-len(w.new_events) :] if w.new_events else [])
        return [(e.t, e.kind) for e in out] + [tuple(np.round(w.robot_h("cf1"), 12))]

    assert run() == run()


def test_robots_added_and_removed_while_running():
    """A robot that joins later (fleet discovery) is tracked with its frame for every user; a
    taken name is refused; an engaged robot cannot be removed, a free one can."""
    w = engaged_world()
    eng = w.engine
    eng.add_robot(RobotSpec("lab.cf2", frame=(1.0, 2.0, 0.0, 0.5)))
    assert eng.core.robots["lab.cf2"].frames == {"alice": (1.0, 2.0, 0.0, 0.5)}
    for taken in ("lab.cf2", "cf1", "alice"):
        with pytest.raises(ValueError, match="the name is taken"):
            eng.add_robot(RobotSpec(taken))
    with pytest.raises(ValueError, match="engaged"):
        eng.remove_robot("cf1")
    eng.remove_robot("lab.cf2")
    eng.remove_robot("never-there")
    assert set(eng.core.robots) == {"cf1"}
    assert w.state()["users"]["alice"]["state"] == "following"


_ARGS = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4)
    | st.tuples(inner, inner)
    | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=6), _ARGS, max_size=5))
def test_command_event_args_are_the_same_copy_either_way(args):
    # The command event copies its arguments through C JSON (fast) and falls back to the walk;
    # both give the same plain copy of what arrives from the bus (tuples become lists).
    from pointd.core.engine import _jsonable, _walk

    assert _jsonable(args) == _walk(args)
    odd = {"k": {1: (2, {"x"})}, "f": float("inf")}  # what JSON refuses or spells differently
    assert _jsonable(odd) == _walk(odd) == {"k": {"1": [2, "{'x'}"]}, "f": float("inf")}
