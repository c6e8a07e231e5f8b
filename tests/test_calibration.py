"""Body calibration: the fit (pointd.core.calibration), the engine flow, the stored file and its
use at the next start (config and the `calibrate` sim scenario)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pointd.core.calibration import BodyCalibration, fit_body
from pointd.core.engine import CommandError
from pointd.core.interaction.calibrating import calibration_waypoints
from pointd.core.pointing import BodyModel, PointingModel, _pitched
from pointd.runtime import calibrations
from pointd.runtime.config import load_config
from pointd.sim.person import arm_direction_to
from pointd.sim.runner import run_scenario
from tests.test_interaction import FRAME, World, airborne_world

SHORT = BodyModel(shoulder_height=1.30, shoulder_to_eye=0.19, arm_length=0.62, shoulder_offset=0.17)


def _points(body: BodyModel, pitch_deg: float = 0.0, noise_deg: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    targets = calibration_waypoints(np.array([2.4, 0.6, 1.3]), 5)
    arms = []
    for p in targets:
        a = _pitched(arm_direction_to(body, p), math.radians(pitch_deg))
        a = a + rng.normal(0.0, math.radians(noise_deg), 3)
        arms.append(a / np.linalg.norm(a))
    return np.array(arms), np.array(targets)


def test_fit_corrects_a_body_unlike_the_default():
    arms, targets = _points(SHORT, pitch_deg=3.0, noise_deg=0.3)
    cal = fit_body(PointingModel(BodyModel()), arms, targets)
    assert cal.before_deg > 8.0  # the default body misses this person by ~15 deg
    assert cal.held_out_deg < 2.0 and cal.after_deg < 1.5
    assert cal.improved
    assert math.isclose(math.degrees(cal.pitch_offset), -3.0, abs_tol=1.5)


def test_fit_that_cannot_improve_is_refused():
    # The model is already the truth: noise only; a fit can explain its own points, not others.
    arms, targets = _points(SHORT, noise_deg=0.5, seed=3)
    cal = fit_body(PointingModel(SHORT), arms, targets)
    assert not cal.improved
    assert cal.held_out_deg >= cal.before_deg


def test_fit_needs_enough_points():
    arms, targets = _points(SHORT)
    with pytest.raises(ValueError, match="at least 3"):
        fit_body(PointingModel(), arms[:2], targets[:2])


def test_calibration_round_trips_through_the_store(tmp_path):
    arms, targets = _points(SHORT, pitch_deg=2.0)
    cal = fit_body(PointingModel(BodyModel()), arms, targets)
    path = calibrations.save(tmp_path, "alice", cal.to_dict())
    json.loads(path.read_text())  # plain JSON
    back = calibrations.load(tmp_path, "alice")
    assert back is not None and back.body == cal.body
    assert math.isclose(back.pitch_offset, cal.pitch_offset)
    assert calibrations.load(tmp_path, "bob") is None
    (tmp_path / "carol.json").write_text("{broken")
    assert calibrations.load(tmp_path, "carol") is None  # logged and ignored
    with pytest.raises(ValueError):
        calibrations.save(tmp_path, "dave", {"points": 3})  # never store what cannot load


def test_stored_calibration_is_used_at_the_next_start(tmp_path, monkeypatch):
    cal = BodyCalibration(0.1, 0.02, SHORT, 4, 12.0, 1.0, 1.2)
    store = tmp_path / "state" / "calibration"
    calibrations.save(store, "alice", cal.to_dict())
    conf = tmp_path / "p.toml"
    conf.write_text(
        '[[users]]\nname = "alice"\n[users.body]\nheight = 1.8\n[users.imu]\nkind = "sim"\n'
        '[[robots]]\nname = "cf1"\nkind = "sim"\n'
    )
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    config = load_config(conf)
    user = config.engine.users[0]
    assert config.calibrated == frozenset({"alice"})
    assert user.body == SHORT
    assert math.isclose(user.yaw_offset, 0.1) and math.isclose(user.pitch_offset, 0.02)
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "elsewhere"))
    fresh = load_config(conf)
    assert not fresh.calibrated and fresh.engine.users[0].body == BodyModel.from_height(1.8)


def test_calibrate_command_needs_a_robot_with_a_known_frame():
    w = World({"cf1": FRAME}, known=False)
    w.click()
    w.run(2.0, np.array([2.5, 0.0, 1.0]))
    with pytest.raises(CommandError, match="known frame"):
        w.engine.command("calibrate", {"body": True}, w.t)
    w = airborne_world()
    with pytest.raises(CommandError, match="points"):
        w.engine.command("calibrate", {"body": True, "points": "many"}, w.t)
    with pytest.raises(CommandError, match="3-5"):
        w.engine.command("calibrate", {"body": True, "points": 9}, w.t)


def test_engine_flow_visits_positions_and_refuses_a_fit_that_cannot_help():
    """An exact pointer with the configured body: nothing to improve, so the fit is refused,
    the model is kept and the robot returns to where it hovered."""
    w = airborne_world()
    start = w.robot_h("cf1").copy()
    model = w.engine.core.users["alice"].model
    reply = w.engine.command("calibrate", {"body": True, "points": 3}, w.t)
    assert reply["started"] and reply["robot"] == "cf1"
    assert w.state()["users"]["alice"]["state"] == "calibrating"
    heights = []
    for _ in range(40 * 50):
        w.step(w.robot_h("cf1"))
        heights.append(w.robot_h("cf1")[2])
        if w.state()["users"]["alice"]["state"] == "ready":
            break
    refused = [e for e in w.events if e.kind == "refused"]
    assert refused and "would not improve" in refused[-1].data["reason"]
    assert refused[-1].data["calibration"]["before_deg"] < 0.5
    assert w.engine.core.users["alice"].model is model
    assert max(heights) - min(heights) > 0.5  # it flew to other heights
    w.run(3.0, lambda w: w.robot_h("cf1"))
    assert np.linalg.norm(w.robot_h("cf1") - start) < 0.05
    assert w.state()["robots"]["cf1"]["state"] == "autonomous"


def test_calibrate_scenario_end_to_end():
    """pointd sim calibrate: a short person, the default body; the fit is stored, a restarted
    engine loads it and points better than the default did."""
    res = run_scenario("calibrate")
    assert res["completed"], res.get("failure")
    assert res["before_deg"] > 8.0
    assert res["after_deg"] < res["before_deg"] / 3
    assert res["restored_deg"] < res["before_deg"] / 3  # the restart used the stored file
