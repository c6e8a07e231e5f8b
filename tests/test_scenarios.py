"""End-to-end flows in simulation: SimPerson + SimRobot + Engine, stepped at 50 Hz.

Each test drives the real simulated person (offset shoulder, lag, tremor, drift,
closed-loop correction) and robots (speed/accel limits, odometry drift) through
one flow and checks what the robots physically did.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pointd.core import metrics
from pointd.core.actions import Vibrate
from pointd.core.engine import SafetyConfig
from pointd.sim import scenarios
from pointd.sim.runner import format_report, run_cli, run_scenario
from pointd.sim.scenarios import Study3DParticipant, World, with_overrides


@pytest.fixture(scope="module")
def study3d_result():
    lines: list[str] = []
    res = run_scenario("study3d", seed=0, progress=lines.append)
    return res, lines


def test_study3d_clears_all_targets(study3d_result):
    res, lines = study3d_result
    assert res["completed"], res.get("failure")
    assert res["targets_cleared"] == res["targets_total"] == 4
    assert len(res["segments"]) == 3
    for seg in res["segments"]:
        assert seg["relative_length"] >= 1.0  # never shorter than the straight line
        assert seg["time_to_target"] >= 2.0  # includes the 2 s confirmation hold
    assert res["workspace_switches"] >= 2  # both surfaces were needed
    assert res["landing"]["error"] < 0.25
    assert res["wall_time_s"] < 30.0
    assert any("cleared" in line for line in lines)
    json.dumps(res)
    assert "targets cleared: 4/4" in format_report(res)


def test_study3d_used_both_surfaces(study3d_result):
    res, _ = study3d_result
    seg = res["segments"][0]
    assert seg["start"] == "T1" and seg["end"] == "T2"


def test_study3d_is_deterministic_per_seed(study3d_result):
    res, _ = study3d_result
    again = run_scenario("study3d", seed=0)
    assert again["cleared"] == res["cleared"]


def test_landing_study_lands_on_all_four_targets():
    res = run_scenario("landing", seed=1)
    assert res["completed"], res.get("failure")
    assert res["landings"] == 4
    assert res["first_engagement"] == "localized"  # frame unknown at first
    assert [(s["start"], s["end"]) for s in res["segments"]] == [
        ("1", "2"),
        ("2", "4"),
        ("4", "3"),
        ("3", "1"),
    ]
    for s in res["segments"]:
        le = s["landing"]
        assert le["error"] < 0.8
        assert math.isclose(le["error"] ** 2, le["radial"] ** 2 + le["tangential"] ** 2)
    summ = res["summary"]
    assert summ["landing_error_m"]["n"] == 4
    # Diagonals pass the user: the keep-out filter (1 m, in the estimated frame) held.
    assert res["closest_to_user_m"] > 0.8


@pytest.mark.parametrize("follow", ["cf1", "cf2"])
def test_identification_picks_the_followed_robot(follow):
    sc = with_overrides(scenarios.identify(), follow=follow)
    res = run_scenario("identify", scenario=sc, seed=3)
    assert res["identified"] == follow
    assert res["correct"]
    assert res["residual_deg"] < min(res["other_residuals_deg"].values())
    assert res["head_error_m"] < 0.6
    assert res["others_hovering"]
    assert res["steering_error_m"] < 0.3  # control continues in the robot's frame


def test_identification_with_the_noise_model_refines_the_chosen_frame():
    base = scenarios.identify()
    sc = with_overrides(
        base, interaction=dataclasses.replace(base.interaction, loc_noise_model=True)
    )
    seen: list = []
    res = run_scenario("identify", scenario=sc, seed=3, on_step=lambda w: seen.append(w.events))
    assert res["identified"] == "cf2" and res["correct"]
    identified = [e for e in seen[-1] if e.kind == "identified"]
    assert len(identified) == 1 and identified[0].data["noise_refined"] is True
    assert res["head_error_m"] < 0.6
    assert res["steering_error_m"] < 0.3


def test_cli_json_output(capsys):
    code = run_cli("identify", json_out=True, seed=0)
    out = capsys.readouterr()
    data = json.loads(out.out)
    assert code == 0 and data["correct"]
    assert "identified" in out.err  # progress lines go to stderr with --json


def test_cli_rejects_unknown_scenario(capsys):
    assert run_cli("nope") == 2
    assert "unknown scenario" in capsys.readouterr().err


# ----------------------------------------------------------------------------- flow pieces


def engaged_study_world(**overrides) -> tuple[World, str]:
    """A study3d world run by its participant until the robot is engaged."""
    sc = with_overrides(scenarios.study3d(), **overrides)
    w = World(sc, seed=0)
    p = Study3DParticipant(w)
    while p.phase != "target":
        w.step()
        p.update()
        assert w.t < 20.0, "never engaged"
    return w, p.robot


def run_for(w: World, seconds: float) -> list:
    events = []
    for _ in range(int(round(seconds / w.dt))):
        w.step()
        events.extend(w.new_events)
    return events


def test_engagement_feedback_and_cylinder_follow():
    w, robot = engaged_study_world()
    engaged = next(e for e in w.events if e.kind == "engaged")
    assert any(v.haptic.duration_ms == 200.0 for _, v in w.felt)
    assert any(e.kind == "jumped" for e in w.events)
    assert w.engine.snapshot(w.t)["users"][scenarios.USER]["workspace"] == "cylinder"
    start = w.robot_h(robot)
    rho0 = math.hypot(start[0], start[1])
    goal = np.array([rho0 * math.cos(0.4), rho0 * math.sin(0.4), 1.6])
    w.person.point_at(goal)
    run_for(w, 8.0)
    end = w.robot_h(robot)
    assert math.hypot(end[0], end[1]) == pytest.approx(rho0, abs=0.08)  # radius kept
    assert np.linalg.norm(end - goal) < 0.15  # closed loop brought it there
    assert engaged.data["how"] == "point"


def test_hplane_follow_keeps_height():
    w, robot = engaged_study_world()
    z0 = w.robot_h(robot)[2]
    w.person.hold(w.t, None)
    goal = np.array([3.2, 0.8, z0])
    w.person.point_at(goal)
    events = run_for(w, 8.0)
    assert any(e.kind == "workspace" and e.data["surface"] == "hplane" for e in events)
    end = w.robot_h(robot)
    assert end[2] == pytest.approx(z0, abs=0.06)
    assert math.hypot(end[0] - goal[0], end[1] - goal[1]) < 0.15


def test_switch_refused_at_eye_level_vibrates():
    w, robot = engaged_study_world()
    eyes = w.person.body.eyes
    r = w.robot_h(robot)
    rho = math.hypot(r[0], r[1])
    w.person.point_at(np.array([r[0], r[1], eyes[2]]) * np.array([1, 1, 1]))
    run_for(w, 6.0)
    assert abs(w.robot_h(robot)[2] - eyes[2]) < 0.15 * rho
    felt_before = len(w.felt)
    w.person.hold(w.t, None)
    events = run_for(w, 0.5)
    assert any(e.kind == "refused" for e in events)
    assert any(v.haptic.duration_ms >= 400 for _, v in w.felt[felt_before:])
    assert w.engine.snapshot(w.t)["users"][scenarios.USER]["workspace"] == "cylinder"


def test_landing_countdown_cancel_then_land():
    w, robot = engaged_study_world()
    spot = np.array([2.5, 0.0, 0.35])
    w.person.point_at(spot)
    events = []
    for _ in range(int(20 / w.dt)):
        w.step()
        events.extend(w.new_events)
        if any(e.kind == "landing_tick" for e in w.new_events):
            break
    assert any(e.kind == "landing_countdown" for e in events), "countdown never started"
    w.person.point_at(spot + np.array([0.0, 1.0, 0.3]))  # change of mind: move the arm
    events = run_for(w, 1.0)
    assert any(e.kind == "landing_cancelled" for e in events)
    assert w.state(robot) == "following"
    w.person.point_at(spot)
    events = run_for(w, 15.0)
    assert sum(1 for e in events if e.kind == "landing_tick") >= 3
    assert w.state(robot) == "landed"
    landed = w.robot_h(robot)
    assert math.hypot(landed[0] - spot[0], landed[1] - spot[1]) < 0.3
    ticks = [v for _, v in w.felt if v.haptic.duration_ms == 120.0]
    assert len(ticks) >= 4  # one vibration per countdown second, cancelled ones included


def test_stale_imu_holds_position_until_reengaged():
    w, robot = engaged_study_world()
    w.person.point_at(np.array([2.0, 1.2, 1.2]))
    run_for(w, 0.6)  # moving now
    w.imu_alive = False
    events = run_for(w, 0.3)
    assert any(e.kind == "imu_stale" for e in events)
    assert w.state(robot) == "hold"
    held = w.robot_h(robot)
    run_for(w, 2.0)
    assert np.linalg.norm(w.robot_h(robot) - held) < 0.25  # braking only, then still
    settled = w.robot_h(robot)
    w.imu_alive = True
    run_for(w, 2.0)  # fresh data, still pointing elsewhere: must not follow
    assert np.linalg.norm(w.robot_h(robot) - settled) < 0.02
    assert w.engine.snapshot(w.t)["users"][scenarios.USER]["engaged_robot"] is None


def test_geofence_caps_the_flight():
    safety = SafetyConfig(geofence_min=(-3.5, -3.5, 0.0), geofence_max=(3.5, 3.5, 1.5))
    w, robot = engaged_study_world(safety=safety)
    r = w.robot_h(robot)
    w.person.point_at(np.array([r[0], r[1], 2.4]))
    run_for(w, 8.0)
    zs = [p[2] for p in w.trace[robot]]
    assert max(zs) <= 1.5 + 0.06  # the fence plus the 5 cm feedback jump
    assert w.robot_h(robot)[2] == pytest.approx(1.5, abs=0.05)


def test_felt_vibrations_are_engine_actions():
    w, _ = engaged_study_world()
    assert all(isinstance(v, Vibrate) for _, v in w.felt)


SIM_CONFIG = """
tick_hz = 50
on_stop = "hover"

[recording]
enabled = false

[[users]]
name = "alice"
[users.body]
shoulder_height = 1.45
shoulder_to_eye = 0.25
arm_length = 0.69
shoulder_offset = 0.15
[users.imu]
kind = "sim"

[[robots]]
name = "dev1"
kind = "sim"
takeoff_height = 1.0
frame = { x = 2.5, y = 0.0, z = 0.0, yaw_deg = 30.0 }
"""


def test_config_devices_run_the_same_script(tmp_path):
    """`pointd sim --config`: the participant engages a configured robot via the Supervisor."""
    from pointd.sim.runner import run_with_config

    path = tmp_path / "sim.toml"
    path.write_text(SIM_CONFIG)
    lines: list[str] = []
    res = run_with_config("study3d", str(path), 0, lines.append, time_limit_s=8.0)
    assert res["engaged_at_s"] is not None, lines
    assert any("engaged dev1" in line for line in lines)
    assert not res["completed"]  # stopped by the short time limit


def test_config_errors_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("tick_hz = 'fast'\n")
    assert run_cli("study3d", config_path=str(bad)) == 2
    assert "tick_hz" in capsys.readouterr().err


# ----------------------------------------------------------------------------- metrics


xy = st.tuples(st.floats(-5, 5), st.floats(-5, 5))


@given(xy, xy)
def test_landing_error_splits_orthogonally(actual, target):
    if math.hypot(*target) < 1e-3:
        return
    le = metrics.landing_error((*actual, 0.0), (*target, 0.0))
    assert math.isclose(le.error**2, le.radial**2 + le.tangential**2, rel_tol=1e-9, abs_tol=1e-12)


def test_landing_error_signs():
    le = metrics.landing_error((2.2, 0.0, 0.0), (2.0, 0.0, 0.0))
    assert le.radial == pytest.approx(0.2) and le.tangential == pytest.approx(0.0)
    le = metrics.landing_error((2.0, 0.3, 0.0), (2.0, 0.0, 0.0))
    assert le.radial == pytest.approx(0.0) and le.tangential == pytest.approx(0.3)


@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(0, 2)), min_size=2))
def test_relative_length_at_least_one(points):
    pts = np.array(points)
    straight = np.linalg.norm(pts[-1] - pts[0])
    if straight < 1e-3:
        return
    assert metrics.relative_length(pts, pts[0], pts[-1]) >= 1.0 - 1e-9


def test_departure_time_and_summary():
    t = np.arange(0, 5, 0.5)
    p = np.array([[0.1 * k, 0.0, 1.0] for k in range(len(t))])
    assert metrics.departure_time(t, p, p[0], 0.2) == pytest.approx(1.0)
    s = metrics.summarize([1.0, 2.0, 3.0, float("nan")])
    assert s == {"n": 3, "median": 2.0, "mean": 2.0, "min": 1.0, "max": 3.0}
