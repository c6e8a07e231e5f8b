"""Tests for pointd.core.pointing: body model, mounts, eye-finger and shoulder-finger rays."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.geometry import angle_between, quat_to_matrix
from pointd.core.pointing import BodyModel, PointingModel, Ray, mount_rotation
from pointd.sim.person import arm_quaternion, true_arm_quaternion

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
targets = st.tuples(st.floats(-8, 8), st.floats(-8, 8), st.floats(0, 4)).filter(
    lambda p: math.hypot(p[0], p[1]) > 0.5
)
mounts = st.sampled_from([None, "metawear", "myo", (0.5, 0.5, 0.5, 0.5)])


def test_body_defaults_and_points():
    b = BodyModel()
    np.testing.assert_allclose(b.eyes, [0, 0, 1.70])
    np.testing.assert_allclose(b.shoulder, [0, 0, 1.45])
    right = BodyModel(shoulder_offset=0.18)
    left = BodyModel(shoulder_offset=0.18, handedness="left")
    assert right.shoulder[1] == pytest.approx(-0.18)
    assert left.shoulder[1] == pytest.approx(0.18)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"shoulder_height": 0}, "shoulder_height"),
        ({"shoulder_to_eye": -1}, "shoulder_to_eye"),
        ({"arm_length": math.nan}, "arm_length"),
        ({"arm_length": 0.2}, "arm_length"),
        ({"shoulder_offset": -0.1}, "shoulder_offset"),
        ({"handedness": "both"}, "handedness"),
    ],
)
def test_body_validation_names_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        BodyModel(**kwargs)


def test_level_arm_ray_matches_thesis_formula():
    # Arm horizontal forward: fingertip (0.69, 0, 1.45), eyes (0, 0, 1.70).
    ray = PointingModel().ray((1, 0, 0, 0))
    np.testing.assert_allclose(ray.origin, [0, 0, 1.70])
    expected = np.array([0.69, 0, -0.25]) / math.hypot(0.69, 0.25)
    np.testing.assert_allclose(ray.direction, expected, atol=1e-12)
    np.testing.assert_allclose(ray.at(2.0), ray.origin + 2 * expected)


def test_shoulder_finger_model_uses_arm_axis():
    m = PointingModel(model="shoulder-finger")
    ray = m.ray((1, 0, 0, 0))
    np.testing.assert_allclose(ray.origin, [0, 0, 1.45])
    np.testing.assert_allclose(ray.direction, [1, 0, 0], atol=1e-12)


def test_myo_preset_uses_minus_x():
    # Sensor rotated a half turn about z: the sensor's -x points along world +x.
    q_half_turn = (0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(
        PointingModel(mount="myo").arm_direction(q_half_turn), [1, 0, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        PointingModel(mount="metawear").arm_direction(q_half_turn), [-1, 0, 0], atol=1e-12
    )
    # Identity orientation: the Myo's arm points along world -x.
    np.testing.assert_allclose(
        PointingModel(mount="myo").arm_direction((1, 0, 0, 0)), [-1, 0, 0], atol=1e-12
    )


def test_mount_rotation_parsing():
    np.testing.assert_allclose(mount_rotation(None), np.eye(3))
    np.testing.assert_allclose(mount_rotation("MYO"), np.diag([-1.0, -1, 1]))
    np.testing.assert_allclose(mount_rotation((0, 0, 0, 2.0)), np.diag([-1.0, -1, 1]), atol=1e-12)
    np.testing.assert_allclose(mount_rotation(np.eye(3)), np.eye(3))
    for bad in ("wristwatch", np.eye(3) * 2, (1, 2), "", [[1, 0], [0, 1]], (0, 0, 0, 0)):
        with pytest.raises(ValueError):
            mount_rotation(bad)


def test_bad_model_and_bad_quaternions():
    with pytest.raises(ValueError, match="model"):
        PointingModel(model="laser")
    m = PointingModel()
    for bad in ((0, 0, 0, 0), (math.nan, 0, 0, 1), (1, 0, math.inf, 0)):
        with pytest.raises(ValueError):
            m.ray(bad)
    with pytest.raises(ValueError):
        m.rays(np.array([[1, 0, 0, 0], [0, 0, 0, 0.0]]))


@given(quats, mounts, st.sampled_from(["eye-finger", "shoulder-finger"]))
def test_ray_is_unit_and_never_nan(q, mount, model):
    ray = PointingModel(BodyModel(shoulder_offset=0.2), mount, model).ray(q)
    assert isinstance(ray, Ray)
    assert np.all(np.isfinite(ray.origin)) and np.all(np.isfinite(ray.direction))
    assert math.isclose(np.linalg.norm(ray.direction), 1.0, rel_tol=1e-9)


@given(quats, st.floats(-math.pi, math.pi), mounts)
def test_roll_about_arm_axis_is_ignored(q, roll, mount):
    m = PointingModel(mount=mount)
    # Roll the sensor about the arm axis expressed in sensor axes.
    axis = m.mount @ np.array([1.0, 0, 0])
    half = roll / 2
    q_roll = np.array([math.cos(half), *(math.sin(half) * axis)])
    w1, v1 = q_roll[0], q_roll[1:]
    qn = np.asarray(q) / np.linalg.norm(q)
    w0, v0 = qn[0], qn[1:]
    prod = np.array([w0 * w1 - v0 @ v1, *(w0 * v1 + w1 * v0 + np.cross(v0, v1))])
    np.testing.assert_allclose(m.ray(prod).direction, m.ray(q).direction, atol=1e-9)


@settings(max_examples=50)
@given(st.lists(quats, min_size=1, max_size=8), mounts)
def test_rays_vectorised_match_single(qs, mount):
    m = PointingModel(BodyModel(shoulder_offset=0.1), mount, yaw_offset=0.3)
    origins, dirs = m.rays(np.array(qs))
    for i, q in enumerate(qs):
        r = m.ray(q)
        np.testing.assert_allclose(origins[i], r.origin)
        np.testing.assert_allclose(dirs[i], r.direction, atol=1e-12)


@given(quats, st.floats(-math.pi, math.pi))
def test_yaw_offset_rotates_about_z(q, yaw):
    d0 = PointingModel().arm_direction(q)
    d1 = PointingModel(yaw_offset=yaw).arm_direction(q)
    assert math.isclose(d0[2], d1[2], abs_tol=1e-12)
    if math.hypot(d0[0], d0[1]) > 1e-6:
        got = math.atan2(d1[1], d1[0]) - math.atan2(d0[1], d0[0])
        assert math.isclose(math.cos(got), math.cos(yaw), abs_tol=1e-6)
        assert math.isclose(math.sin(got), math.sin(yaw), abs_tol=1e-6)


@given(targets, st.floats(-3, 3), mounts)
def test_calibration_makes_current_heading_forward(target, drift, mount):
    q = true_arm_quaternion(BodyModel(), np.asarray(target), mount=mount, yaw_drift=drift)
    cal = PointingModel(mount=mount).calibrated(q)
    d = cal.arm_direction(q)
    assert d[0] > 0 and abs(d[1]) < 1e-9


def test_calibration_rejects_vertical_arm():
    q_up = arm_quaternion([0, 0, 1.0])
    with pytest.raises(ValueError):
        PointingModel().calibrated(q_up)


@given(targets, st.floats(0.0, 0.25), st.sampled_from(["right", "left"]), mounts)
def test_true_arm_quaternion_hits_target_with_true_body(target, offset, hand, mount):
    body = BodyModel(shoulder_offset=offset, handedness=hand)
    p = np.asarray(target)
    q = true_arm_quaternion(body, p, mount=mount, roll=0.7)
    # Fingertip is exactly one arm length from the shoulder.
    m = PointingModel(body, mount)
    assert math.isclose(np.linalg.norm(m.fingertip(q) - body.shoulder), body.arm_length)
    ray = m.ray(q)
    to_target = p - ray.origin
    assert angle_between(ray.direction, to_target) < 1e-7


def test_thesis_model_is_biased_with_offset_shoulder():
    body = BodyModel(shoulder_offset=0.18)
    target = np.array([2.0, 0.0, 0.0])
    q = true_arm_quaternion(body, target)
    biased = PointingModel(BodyModel()).ray(q)
    exact = PointingModel(body).ray(q)
    assert angle_between(exact.direction, target - exact.origin) < 1e-9
    err = angle_between(biased.direction, target - biased.origin)
    # A right shoulder 18 cm off-centre aims the arm inwards (to the left), so the
    # naive centred-shoulder model points well left of the target (eq. 3.13).
    assert math.radians(3) < err < math.radians(20)
    assert biased.direction[1] > 0


def test_true_arm_quaternion_yaw_drift_shows_up_as_heading():
    body = BodyModel()
    target = np.array([3.0, 0.0, 1.0])
    q = true_arm_quaternion(body, target, yaw_drift=0.2)
    d = PointingModel(body).arm_direction(q)
    assert math.atan2(d[1], d[0]) == pytest.approx(0.2, abs=1e-9)
    # Compensating with the yaw offset recovers the exact ray.
    ray = PointingModel(body, yaw_offset=-0.2).ray(q)
    assert angle_between(ray.direction, target - ray.origin) < 1e-9


def test_quaternion_convention_sensor_to_world():
    # 90 deg about z: sensor x -> world y; the arm (sensor x) then points left in {H}.
    q = (math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4))
    np.testing.assert_allclose(quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(PointingModel().arm_direction(q), [0, 1, 0], atol=1e-12)
