"""The robot daemon's gate for remote setpoints (pointd.core.fleetgate): property tests."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.fleetgate import FleetGate, GateLimits, _to_d, person_in_r

LIM = GateLimits((-4.0, -4.0, 0.3), (4.0, 4.0, 2.5), 0.8, 1.0)
coord = st.floats(-10, 10, allow_nan=False)
point = st.tuples(coord, coord, st.floats(-2, 5, allow_nan=False))
frame = st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.just(0.0), st.floats(-math.pi, math.pi))
people = st.lists(st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.just(0.0)), max_size=3)


def safe(p_d: np.ndarray, people_d: list[np.ndarray]) -> bool:
    lo, hi = np.array(LIM.geofence_min), np.array(LIM.geofence_max)
    inside = bool(np.all(p_d >= lo - 1e-6) and np.all(p_d <= hi + 1e-6))
    return inside and all(math.hypot(*(p_d - q)[:2]) >= LIM.keep_out_radius - 1e-6 for q in people_d)


@settings(max_examples=300, deadline=None)
@given(frame, people, st.lists(point, min_size=1, max_size=60))
def test_outputs_stay_in_the_fence_out_of_every_keep_out_and_within_speed(f, ppl, targets):
    gate = FleetGate(LIM, f)
    people_d = [_to_d(f, np.asarray(q, float)) for q in ppl]
    # the robot starts somewhere safe for these people (the gate never makes a safe robot unsafe)
    start_d = next((c for c in (np.array([x, y, 1.0]) for x in np.linspace(-3.5, 3.5, 8) for y in np.linspace(-3.5, 3.5, 8)) if safe(c, people_d)), None)
    if start_d is None:
        return
    x, y, z, yaw = f
    c, s = math.cos(yaw), math.sin(yaw)
    d = start_d - np.array([x, y, z])
    start_r = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    gate.reset(start_r, 0.0)
    prev = start_d
    for k, target in enumerate(targets, start=1):
        out_d = _to_d(f, np.asarray(gate.apply(target, 0.2 * k, ppl), float))
        assert safe(out_d, people_d), (out_d, people_d)
        assert np.linalg.norm(out_d - prev) <= LIM.max_speed * 0.2 + 1e-6
        prev = out_d


def test_person_in_r_inverts_the_frame():
    f = (2.0, 0.5, 0.0, math.pi / 2)
    p = person_in_r(f)  # the person's origin of {H}, in {R}
    assert np.allclose(_to_d(f, p), [0.0, 0.0, 0.0])


def test_a_target_inside_a_keep_out_is_pushed_out_and_counted():
    gate = FleetGate(LIM)
    gate.reset((2.0, 0.0, 1.0), 0.0)
    out = None
    for k in range(1, 200):
        out = gate.apply((0.1, 0.0, 1.0), 0.02 * k, [(0.0, 0.0, 0.0)])
    assert math.hypot(out[0], out[1]) >= LIM.keep_out_radius - 1e-9
    assert gate.clipped > 0
