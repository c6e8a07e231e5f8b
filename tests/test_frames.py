"""The frame without localization from motion: predefined heading (4.3) and global frame (4.1)
-- the geometry (property tests), the engine flows, the scenarios and the config key."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pointd.core.frames import compose, frame_from_heading, frame_from_world, invert
from pointd.core.geometry import rot_z
from pointd.core.interaction import to_h, to_r
from pointd.core.pointing import Ray
from pointd.runtime.config import ConfigError, build_robots, parse_config
from pointd.sim import modalities
from pointd.sim.runner import run_scenario
from pointd.sim.scenarios import World

REPO = Path(__file__).resolve().parents[1]
angle = st.floats(-math.pi, math.pi)
coord = st.floats(-5, 5)
frames = st.tuples(coord, coord, st.floats(-1, 1), angle)


@given(frames, frames, st.tuples(coord, coord, coord))
def test_compose_and_invert_act_on_points(a, b, p):
    p = np.asarray(p)
    np.testing.assert_allclose(to_h(compose(a, b), p), to_h(a, to_h(b, p)), atol=1e-9)
    np.testing.assert_allclose(to_h(invert(a), to_h(a, p)), p, atol=1e-9)


@given(frames, st.tuples(coord, coord, coord))
def test_global_frame_maps_world_points_to_the_user_frame(user_w, p_w):
    """A robot at p_w in {W} is where the user sees it: T_wh^-1 p_w."""
    p_w = np.asarray(p_w)
    x, y, z, yaw = user_w
    expected = rot_z(-yaw) @ (p_w - np.array([x, y, z]))
    np.testing.assert_allclose(to_h(frame_from_world(user_w), p_w), expected, atol=1e-9)


@given(st.floats(1.0, 6.0), angle, st.floats(0.0, 2.0), angle, angle, coord, coord)
def test_heading_recovers_the_frame_from_an_exact_ray(dist, bearing, z, robot_yaw_r, _u, ox, oy):
    """A robot that faces away from the user, pointed at exactly: the true frame comes back."""
    p_h = np.array([dist * math.cos(bearing), dist * math.sin(bearing), z])
    frame_yaw = bearing - robot_yaw_r  # its heading in {H} is the bearing
    t = p_h - rot_z(frame_yaw) @ np.array([ox, oy, z])
    true = (t[0], t[1], 0.0, frame_yaw)
    p_r = to_r(true, p_h)
    eyes = np.array([0.0, 0.0, 1.6])
    ray = Ray(eyes, (p_h - eyes) / np.linalg.norm(p_h - eyes))
    if abs(ray.direction[2]) < 1e-3:
        return  # level with the eyes: no intersection with the robot's height to speak of
    est = frame_from_heading(ray, p_r, robot_yaw_r)
    assert est is not None
    np.testing.assert_allclose(to_h(est, p_r), p_h, atol=1e-6)
    assert math.isclose(math.cos(est[3] - frame_yaw), 1.0, abs_tol=1e-9)


def test_heading_refuses_a_ray_that_misses_the_robots_height():
    up = Ray(np.array([0.0, 0.0, 1.6]), np.array([0.8, 0.0, 0.6]))
    assert frame_from_heading(up, np.array([1.0, 0.0, 0.0]), 0.0) is None  # robot on the floor


def test_heading_scenario_end_to_end():
    res = run_scenario("heading", seed=4)
    assert res["completed"], res["failure"]
    assert res["method"] == "heading"
    assert res["time_to_engage_s"] == pytest.approx(3.0, abs=0.2)  # engage_hold_s of stillness
    # a 10 deg placement error and the pointing ray's own: decimetres, not metres
    assert res["robot_error_m"] < 0.6
    assert abs(res["yaw_error_deg"]) < 20


def test_global_scenario_end_to_end():
    res = run_scenario("global", seed=4)
    assert res["completed"], res["failure"]
    # the tracker is 5 cm / 2 deg off: so is the frame, nothing else
    assert res["head_error_m"] < 0.1
    assert res["yaw_error_deg"] == pytest.approx(-2.0, abs=1e-6)


def test_trigger_with_two_unknown_robots_localizes_from_motion():
    """Heading needs one unambiguous robot: with a second unknown robot the patterns start."""
    sc = modalities.heading()
    two = modalities.HeadingScenario(
        **{**sc.__dict__, "robots": (*sc.robots, modalities.RobotSetup("cf2", (1.5, -2.0, 0.0), (0, 0, 0, 0), known=False))}
    )
    w = World(two, seed=0)
    w.person.press(0.1)
    for _ in range(300):
        w.step()
    w.person.press(w.t + 0.1)
    for _ in range(20):
        w.step()
    kinds = [e.kind for e in w.events]
    assert "localizing" in kinds
    assert w.engine.snapshot(w.t)["frames"]["heading"] == {}


def _config(robot_extra: str, user_extra: str = "") -> dict:
    text = (REPO / "config" / "sim.toml").read_text()
    text = text.replace('name = "sim2"\n', 'name = "sim2"\n' + robot_extra)
    text = text.replace('model = "eye-finger"\n', 'model = "eye-finger"\n' + user_extra)
    data = tomllib.loads(text)
    data["bus"] = {"enabled": False}
    return data


def test_localization_key_reaches_the_engine_not_the_driver():
    cfg = parse_config(
        _config('localization = "global"\n', "world_pose = { x = 1.0, y = 2.0, yaw_deg = 90.0 }\n")
    )
    spec = {r.name: r for r in cfg.engine.robots}["sim2"]
    assert spec.localization == "global"
    assert cfg.engine.users[0].world_pose == pytest.approx((1.0, 2.0, 0.0, math.pi / 2))
    assert "sim2" in build_robots(cfg)  # the sim driver, strict about keys, never saw it
    with pytest.raises(ConfigError, match=r"^robots\[1\].localization"):
        parse_config(_config('localization = "magic"\n'))
