"""Tests for pointd.core.geometry: rotations, quaternions, angles."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pointd.core.geometry import (
    angle_between,
    elevation,
    matrix_to_quat,
    quat_to_matrix,
    rot_z,
    wrap_angle,
)

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
vecs = st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3)


def test_rot_z_quarter_turn_maps_x_to_y():
    np.testing.assert_allclose(rot_z(math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@given(quats)
def test_quat_to_matrix_matches_scipy(q):
    w, x, y, z = q
    expected = Rotation.from_quat([x, y, z, w]).as_matrix()
    np.testing.assert_allclose(quat_to_matrix(q), expected, atol=1e-9)


def test_quat_to_matrix_huge_components_do_not_overflow():
    R = quat_to_matrix((1e308, 0, 0, 1e308))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_quat_to_matrix_vectorised_shape():
    qs = np.array([[1, 0, 0, 0], [0, 0, 0, 1.0]])
    out = quat_to_matrix(qs)
    assert out.shape == (2, 3, 3)
    np.testing.assert_allclose(out[1], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


@pytest.mark.parametrize(
    "bad", [(0, 0, 0, 0), (1e-9, 0, 0, 0), (math.nan, 0, 0, 1), (1, math.inf, 0, 0), (1, 0, 0)]
)
def test_quat_to_matrix_rejects_bad(bad):
    with pytest.raises(ValueError):
        quat_to_matrix(bad)


@given(quats)
def test_matrix_quat_roundtrip(q):
    R = quat_to_matrix(q)
    q2 = matrix_to_quat(R)
    assert q2[0] >= 0
    assert math.isclose(np.linalg.norm(q2), 1.0, rel_tol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(q2), R, atol=1e-9)
    # Same rotation up to sign of the quaternion.
    qn = np.asarray(q) / np.linalg.norm(q)
    assert min(np.linalg.norm(qn - q2), np.linalg.norm(qn + q2)) < 1e-6


def test_matrix_to_quat_rejects_non_rotation():
    with pytest.raises(ValueError):
        matrix_to_quat(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError):
        matrix_to_quat(np.eye(2))


@given(vecs, vecs)
def test_angle_between_in_range_and_symmetric(a, b):
    ang = angle_between(a, b)
    assert 0.0 <= ang <= math.pi
    assert math.isclose(ang, angle_between(b, a), abs_tol=1e-12)
    cos = np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)
    assert math.isclose(math.cos(ang), cos, abs_tol=1e-6)


def test_angle_between_vectorised_and_zero_safe():
    a = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 0]])
    b = np.array([[0, 1.0, 0], [-1.0, 0, 0], [1.0, 0, 0]])
    np.testing.assert_allclose(angle_between(a, b), [math.pi / 2, math.pi, 0.0], atol=1e-12)


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-6)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-6)


def test_wrap_angle_boundaries():
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


@settings(max_examples=50)
@given(vecs, st.floats(-80, 80))
def test_elevation_recovers_angle(v, deg):
    base = np.asarray(v)
    r = 2.0
    to = base + r * np.array([math.cos(math.radians(deg)), 0.0, math.sin(math.radians(deg))])
    assert math.isclose(elevation(base, to), math.radians(deg), abs_tol=1e-6)


def test_elevation_straight_up_and_coincident():
    assert elevation([0, 0, 0], [0, 0, 5]) == pytest.approx(math.pi / 2)
    assert elevation([1, 2, 3], [1, 2, 3]) == 0.0
