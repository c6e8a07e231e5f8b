"""The simulated population (pointd.sim.population) and the body-from-stature model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pointd.core.pointing import BodyModel, PointingModel
from pointd.sim.population import (
    LAG_MAX_S,
    STATURE_RANGE,
    deciles,
    draw_person,
    parse_people,
    population,
)


def test_people_are_deterministic_and_distinct():
    a, b = draw_person(7), draw_person(7)
    assert a == b
    assert draw_person(8) != a


def test_population_matches_its_documented_distribution():
    people = population(600)
    heights = np.array([p.height for p in people])
    lags = np.array([p.lag_s for p in people])
    wobble = np.array([p.wobble_deg for p in people])
    assert heights.min() >= STATURE_RANGE[0] and heights.max() <= STATURE_RANGE[1]
    assert 1.64 < np.median(heights) < 1.75  # half women, half men (ANSUR II means)
    assert lags.min() >= 0 and lags.max() <= LAG_MAX_S
    assert np.mean((lags >= 0.05) & (lags <= 0.15)) > 0.6  # most mass at 0.05-0.15 s
    assert wobble.min() >= 0.3 and wobble.max() <= 1.5
    left = np.mean([p.handedness == "left" for p in people])
    assert 0.06 < left < 0.16
    # Bodies follow stature: shoulder height within a few percent of 0.818 H.
    ratio = np.array([p.body.shoulder_height / p.height for p in people])
    assert abs(np.median(ratio) - 0.818) < 0.005 and ratio.std() < 0.03


def test_person_sim_carries_the_traits():
    p = draw_person(3)
    sim = p.sim()
    assert sim.lag_s == p.lag_s and sim.body == p.body
    assert math.isclose(math.degrees(sim.wobble), p.wobble_deg)


def test_parse_people_and_deciles():
    assert parse_people("3") == [0, 1, 2]
    assert parse_people("5-7") == [5, 6, 7]
    with pytest.raises(ValueError):
        parse_people("0")
    groups = deciles(range(20), range(20, 0, -1))
    assert len(groups) == 10 and sorted(groups[-1]) == [0.0, 1.0]  # the largest keys last


@given(st.floats(1.4, 2.2))
def test_body_from_height_scales_with_stature(h):
    b = BodyModel.from_height(h)
    assert math.isclose(b.shoulder_height + b.shoulder_to_eye, 0.936 * h, rel_tol=1e-3)
    assert math.isclose(b.shoulder_height, 0.818 * h, rel_tol=1e-3)
    assert 0.3 * h < b.arm_length < 0.45 * h
    PointingModel(b)  # valid: the fingertip is never at the eyes


def test_body_from_height_overrides_and_rejects():
    b = BodyModel.from_height(1.80, arm_length=0.75, shoulder_offset=0.0)
    assert b.arm_length == 0.75 and b.shoulder_offset == 0.0
    assert math.isclose(b.shoulder_height, 1.4724, abs_tol=1e-4)
    with pytest.raises(ValueError, match="height"):
        BodyModel.from_height(18.0)
    with pytest.raises(ValueError, match="legs"):
        BodyModel.from_height(1.8, legs=1.0)


def test_pitch_offset_raises_the_ray():
    q = (1.0, 0.0, 0.0, 0.0)  # arm level, straight ahead
    flat = PointingModel(model="shoulder-finger").ray(q).direction
    up = PointingModel(model="shoulder-finger", pitch_offset=math.radians(3.0)).ray(q).direction
    assert math.isclose(math.degrees(math.atan2(up[2], up[0])), 3.0, abs_tol=1e-9)
    assert abs(flat[2]) < 1e-12
    with pytest.raises(ValueError, match="pitch_offset"):
        PointingModel(pitch_offset=1.0)


def test_sim_scenarios_take_people(capsys):
    from pointd.sim.runner import run_people_cli

    assert run_people_cli("identify", "2") == 0
    out = capsys.readouterr().out
    assert "2 simulated people: head position error [m]" in out
    assert "person    1 (" in out and "worst person" in out
    assert run_people_cli("identify", "0") == 2  # refused with a one-line reason
