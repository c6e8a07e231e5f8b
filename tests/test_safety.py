"""Safety filter properties: geofence, keep-out radius, setpoint speed limit."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.safety import (
    SafetyFilter,
    SafetyLimits,
    guard_path,
    in_geofence,
    is_safe,
    outside_keep_out,
    path_clear,
    project_safe,
)

LIMITS = SafetyLimits((-4.0, -3.0, 0.2), (4.0, 3.0, 2.5), keep_out_radius=1.0, max_speed=1.5)

coord = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord, st.floats(-5.0, 8.0, allow_nan=False))
dts = st.floats(0.0, 0.2, allow_nan=False)


@given(point)
def test_projection_is_safe(p):
    q = project_safe(p, LIMITS)
    assert in_geofence(q, LIMITS)
    assert outside_keep_out(q, LIMITS)


@given(st.tuples(st.floats(-4, 4), st.floats(-3, 3), st.floats(0.2, 2.5)))
def test_projection_keeps_safe_points(p):
    if not is_safe(p, LIMITS):
        return
    np.testing.assert_allclose(project_safe(p, LIMITS), p, atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(point, st.lists(st.tuples(point, dts), min_size=1, max_size=40))
def test_filtered_stream_never_leaves_the_safe_set(seed, steps):
    f = SafetyFilter(LIMITS)
    f.reset(seed, 0.0)
    prev = f.previous
    t = 0.0
    for target, dt in steps:
        t += dt
        out = f.apply(t, target)
        assert in_geofence(out, LIMITS), out
        assert outside_keep_out(out, LIMITS), out
        assert np.linalg.norm(out - prev) <= LIMITS.max_speed * dt + 1e-6
        prev = out


def test_first_setpoint_without_seed_is_projected():
    f = SafetyFilter(LIMITS)
    out = f.apply(0.0, (0.1, 0.0, 9.0))
    assert is_safe(out, LIMITS)
    assert out[2] == 2.5
    assert math.hypot(out[0], out[1]) >= 1.0 - 1e-9


def test_crossing_the_user_slides_around_the_keep_out():
    """A target straight through the user is reached by going around, never through."""
    f = SafetyFilter(LIMITS)
    f.reset((2.0, 0.0, 1.0), 0.0)
    t, goal = 0.0, np.array([-2.0, 0.0, 1.0])
    closest = math.inf
    for _ in range(1000):
        t += 0.02
        out = f.apply(t, goal)
        closest = min(closest, math.hypot(out[0], out[1]))
        if np.linalg.norm(out - goal) < 1e-6:
            break
    assert np.linalg.norm(out - goal) < 1e-6, "never arrived"
    assert closest >= 1.0 - 1e-9
    assert t < 6.0


def test_speed_limit_on_a_far_target():
    f = SafetyFilter(LIMITS)
    f.reset((2.0, 0.0, 1.0), 0.0)
    out = f.apply(0.1, (3.9, 2.9, 2.4))
    step = np.linalg.norm(out - np.array([2.0, 0.0, 1.0]))
    assert abs(step - 0.15) < 1e-9  # moved exactly max_speed * dt toward the target
    assert f.last_clipped


def test_geofence_clamps_out_of_box_targets():
    f = SafetyFilter(LIMITS)
    f.reset((3.5, 0.0, 1.0), 0.0)
    t = 0.0
    for _ in range(200):
        t += 0.02
        out = f.apply(t, (10.0, 0.0, 1.0))
    np.testing.assert_allclose(out, (4.0, 0.0, 1.0), atol=1e-9)


@given(point, point)
def test_guarded_path_clears_the_keep_out(robot, target):
    robot = np.array(robot)
    if math.hypot(robot[0], robot[1]) < LIMITS.keep_out_radius:
        return
    out = guard_path(robot, np.array(target), LIMITS)
    assert path_clear(robot, out, LIMITS.keep_out_radius)
    assert outside_keep_out(out, LIMITS)


def test_guard_sends_an_intruding_robot_outward():
    out = guard_path(np.array([0.3, 0.0, 1.0]), np.array([-2.0, 0.0, 1.0]), LIMITS)
    assert out[0] > 1.0 and abs(out[1]) < 1e-9


def test_path_clear_geometry():
    assert not path_clear(np.array([2.0, 0.1, 0]), np.array([-2.0, 0.1, 0]), 1.0)
    assert path_clear(np.array([2.0, 1.5, 0]), np.array([-2.0, 1.5, 0]), 1.0)
    assert path_clear(np.array([2.0, 0.0, 0]), np.array([3.0, 0.0, 0]), 1.0)


@settings(max_examples=100, deadline=None)
@given(point, st.lists(st.tuples(point, dts, point), min_size=1, max_size=30))
def test_guarantees_hold_with_robot_positions(seed, steps):
    f = SafetyFilter(LIMITS)
    f.reset(seed, 0.0)
    prev, t = f.previous, 0.0
    for target, dt, robot in steps:
        t += dt
        out = f.apply(t, target, robot)
        assert is_safe(out, LIMITS)
        assert np.linalg.norm(out - prev) <= LIMITS.max_speed * dt + 1e-6
        prev = out
