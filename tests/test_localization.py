"""Tests for pointd.core.localization: localize, identify, OnlineLocalizer, MultiLocalizer."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pointd.core.localization import (
    Estimate,
    MultiLocalizer,
    OnlineLocalizer,
    identify,
    identify_lagged,
    localize,
    localize_lagged,
    mean_angle,
    pair_by_time,
)

EYES = np.array([0.0, 0.0, 1.7])


def rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def path_h(t: np.ndarray, shape: str, centre: np.ndarray, size: float = 0.75) -> np.ndarray:
    """A drone path in the user frame: a circle (12 s loop) or a triangle (7 s loop)."""
    if shape == "circle":
        a = 2 * math.pi * t / 12.0
        xy = size * np.stack([np.cos(a), np.sin(a)], axis=1)
    else:
        corners = size * np.array([[math.cos(k * 2.094), math.sin(k * 2.094)] for k in range(3)])
        u = np.mod(t / 7.0, 1.0) * 3.0
        k = np.floor(u).astype(int) % 3
        xy = corners[k] + (u - np.floor(u))[:, None] * (corners[(k + 1) % 3] - corners[k])
    z = centre[2] + 0.1 * np.sin(2 * math.pi * t / 5.0)
    return np.column_stack([xy + centre[:2], z])


def rays_to(points_h: np.ndarray, rng: np.random.Generator | None = None, noise: float = 0.0):
    """Eye rays to user-frame points, optionally perturbed by `noise` radians (per axis)."""
    origins = np.tile(EYES, (len(points_h), 1))
    d = points_h - origins
    d /= np.linalg.norm(d, axis=1)[:, None]
    if noise and rng is not None:
        d = d + rng.normal(0.0, noise, d.shape)
        d /= np.linalg.norm(d, axis=1)[:, None]
    return origins, d


def to_robot(points_h: np.ndarray, yaw: float, t: np.ndarray) -> np.ndarray:
    """p_R = Rz(yaw)^T (p_H - t)."""
    return (points_h - t) @ rz(yaw)


def yaw_error(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


# ---------------------------------------------------------------------------------------------
# localize
# ---------------------------------------------------------------------------------------------

frames = st.tuples(
    st.floats(-math.pi, math.pi, exclude_min=True),  # yaw in (-pi, pi]
    st.floats(0.0, 10.0),  # origin radius (horizontal)
    st.floats(-math.pi, math.pi),  # origin bearing
    st.floats(-1.0, 1.0),  # origin height
)
trajectories = st.tuples(
    st.sampled_from(["circle", "triangle"]),
    st.floats(1.5, 5.0),  # distance of the path centre
    st.floats(-math.pi, math.pi),  # its bearing
    st.floats(0.5, 2.5),  # its height
    st.floats(0.0, 12.0),  # start time in the loop
    st.floats(3.0, 8.0),  # duration
    st.floats(0.4, 1.2),  # size
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames, traj=trajectories)
def test_localize_recovers_exact_transform(frame, traj):
    yaw, rad, bearing, tz = frame
    shape, dist, dbear, height, t0, duration, size = traj
    t_true = np.array([rad * math.cos(bearing), rad * math.sin(bearing), tz])
    centre = np.array([dist * math.cos(dbear), dist * math.sin(dbear), height])
    times = t0 + np.arange(0.0, duration, 0.02)
    ph = path_h(times, shape, centre, size)
    o, d = rays_to(ph)
    est = localize(o, d, to_robot(ph, yaw, t_true))
    assert yaw_error(est.yaw, yaw) < 1e-6
    np.testing.assert_allclose(est.translation, t_true, atol=1e-6)
    assert est.residual < 1e-8
    assert -math.pi < est.yaw <= math.pi
    # The transform maps the robot-frame points back onto the user-frame path.
    np.testing.assert_allclose(est.transform(to_robot(ph, yaw, t_true)), ph, atol=1e-5)


def test_rotation_and_transforms_are_consistent():
    est = Estimate(yaw=0.7, translation=np.array([1.0, -2.0, 0.5]), residual=0.0)
    r = est.rotation
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(r[2], [0, 0, 1])
    assert math.isclose(math.atan2(r[1, 0], r[0, 0]), 0.7)
    p = np.array([[0.3, 0.4, 1.0], [2.0, -1.0, 0.0]])
    np.testing.assert_allclose(est.transform(p), p @ r.T + est.translation)
    np.testing.assert_allclose(est.inverse_transform(est.transform(p)), p, atol=1e-12)
    np.testing.assert_allclose(est.params, [1.0, -2.0, 0.5, 0.7])


def test_residual_is_mean_angle_and_positive_with_noise():
    rng = np.random.default_rng(3)
    times = np.arange(0.0, 5.0, 0.02)
    ph = path_h(times, "circle", np.array([2.5, 0.5, 1.2]))
    o, d = rays_to(ph, rng, noise=math.radians(1.0))
    yaw, t = 2.0, np.array([-4.0, 6.0, 0.3])
    pr = to_robot(ph, yaw, t)
    est = localize(o, d, pr)
    assert est.residual > math.radians(0.2)
    assert math.isclose(est.residual, mean_angle(o, d, est.transform(pr)), rel_tol=1e-9)
    # It is a minimum: the true transform and nearby perturbations are no better.
    true_res = mean_angle(o, d, pr @ rz(yaw).T + t)
    assert est.residual <= true_res + 1e-12
    for k in range(4):
        dx = np.zeros(4)
        dx[k] = 1e-3
        for sign in (1, -1):
            x = est.params + sign * dx
            assert mean_angle(o, d, pr @ rz(x[3]).T + x[:3]) >= est.residual - 1e-12
    # Noisy but informative data: close to the truth, with an honest finite uncertainty.
    assert yaw_error(est.yaw, yaw) < math.radians(5)
    assert np.linalg.norm(est.translation - t) < 0.5
    assert 0.0 < est.uncertainty < 1.0
    assert not est.degenerate


def test_localize_beats_zero_guess_local_minimum():
    """A robot frame rotated by ~pi: a local optimiser from zero would be far off."""
    times = np.arange(0.0, 4.0, 0.02)
    ph = path_h(times, "triangle", np.array([3.0, -1.0, 1.0]))
    o, d = rays_to(ph)
    yaw, t = math.pi - 0.01, np.array([9.0, 3.0, -0.5])
    est = localize(o, d, to_robot(ph, yaw, t))
    assert yaw_error(est.yaw, yaw) < 1e-6
    np.testing.assert_allclose(est.translation, t, atol=1e-6)


def test_initial_guess_is_only_a_candidate():
    rng = np.random.default_rng(4)
    ph = path_h(np.arange(0, 3, 0.02), "circle", np.array([2.0, 1.0, 1.5]))
    o, d = rays_to(ph, rng, noise=0.01)
    pr = to_robot(ph, -1.0, np.array([2.0, 2.0, 0.0]))
    cold = localize(o, d, pr)
    bad = Estimate(yaw=2.0, translation=np.array([-5.0, 5.0, 3.0]), residual=1.0)
    warm = localize(o, d, pr, initial=bad)
    assert warm.residual <= cold.residual + 1e-12
    assert yaw_error(warm.yaw, cold.yaw) < 1e-4


@pytest.mark.parametrize(
    ("origins", "directions", "points", "match"),
    [
        (np.zeros((5, 3)), np.ones((4, 3)), np.ones((5, 3)), "mismatched"),
        (np.zeros((2, 3)), np.ones((2, 3)), np.ones((2, 3)), "at least 3"),
        (np.zeros((5, 2)), np.ones((5, 2)), np.ones((5, 2)), "shape"),
        (np.zeros(15), np.ones(15), np.ones(15), "shape"),
        (np.zeros((5, 3)), np.vstack([np.ones((4, 3)), [[0, 0, 0]]]), np.ones((5, 3)), "zero"),
        (
            np.zeros((5, 3)),
            np.ones((5, 3)),
            np.vstack([np.ones((4, 3)), [[np.nan, 0, 0]]]),
            "finite",
        ),
        (np.full((5, 3), np.inf), np.ones((5, 3)), np.ones((5, 3)), "finite"),
        ([["a", "b", "c"]] * 3, np.ones((3, 3)), np.ones((3, 3)), "numeric"),
    ],
)
def test_bad_input_raises_value_error(origins, directions, points, match):
    with pytest.raises(ValueError, match=match):
        localize(origins, directions, points)


def test_degenerate_static_robot_is_flagged_not_crashing():
    ph = np.tile([2.0, 0.0, 1.0], (50, 1))
    o, d = rays_to(ph)
    est = localize(o, d, np.tile([0.3, 0.3, 0.0], (50, 1)))
    assert est.degenerate
    assert math.isinf(est.uncertainty)
    assert np.all(np.isfinite(est.translation)) and math.isfinite(est.yaw)
    assert math.isfinite(est.residual)


def test_uncertainty_shrinks_with_longer_windows():
    rng = np.random.default_rng(8)
    centre = np.array([3.0, 0.0, 1.2])
    uncs = []
    for duration in (1.0, 3.0, 10.0):
        ph = path_h(np.arange(0, duration, 0.02), "circle", centre)
        o, d = rays_to(ph, rng, noise=math.radians(1.0))
        uncs.append(localize(o, d, to_robot(ph, 0.5, np.array([1.0, 2.0, 0.0]))).uncertainty)
    assert uncs[0] > uncs[1] > uncs[2] > 0


# ---------------------------------------------------------------------------------------------
# identify
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_identify_ranks_followed_robot_first(seed):
    rng = np.random.default_rng(seed)
    times = np.arange(0.0, 5.0, 0.02)
    followed = path_h(times + rng.uniform(0, 12), "circle", np.array([2.5, 1.0, 1.2]))
    other = path_h(times + rng.uniform(0, 7), "triangle", np.array([-1.0, 3.0, 1.5]), 0.8)
    o, d = rays_to(followed, rng, noise=math.radians(0.5))
    ranked = identify(
        o,
        d,
        {
            "decoy": to_robot(other, rng.uniform(-3, 3), rng.uniform(-5, 5, 3)),
            "cf1": to_robot(followed, rng.uniform(-3, 3), rng.uniform(-5, 5, 3)),
        },
    )
    assert [name for name, _ in ranked] == ["cf1", "decoy"]
    assert ranked[0][1].residual < ranked[1][1].residual


def test_identify_needs_candidates():
    with pytest.raises(ValueError):
        identify(np.zeros((5, 3)), np.ones((5, 3)), {})


# ---------------------------------------------------------------------------------------------
# OnlineLocalizer
# ---------------------------------------------------------------------------------------------


def test_online_pairs_by_interpolation_and_waits_for_poses():
    loc = OnlineLocalizer(window=100.0, min_pairs=3, max_pose_gap=2.0)
    loc.add_ray(0.5, EYES, [1, 0, 0])  # before any pose: dropped once poses arrive
    loc.add_pose(1.0, [0.0, 0.0, 0.0])
    loc.add_ray(1.25, EYES, [1, 0, 0])  # newer than the last pose: waits
    assert loc.n_pairs == 0
    loc.add_pose(2.0, [4.0, -8.0, 2.0])
    assert loc.n_pairs == 1
    tr, _, d, p = loc.pairs()
    np.testing.assert_allclose(tr, [1.25])
    np.testing.assert_allclose(p[0], [1.0, -2.0, 0.5])  # a quarter of the way
    np.testing.assert_allclose(d[0], [1, 0, 0])
    loc.add_ray(2.0, EYES, [0, 2, 0])  # exactly at a pose time
    loc.add_ray(2.5, EYES, [0, 1, 0])  # waits again
    assert loc.n_pairs == 2
    loc.add_pose(3.0, [5.0, -8.0, 2.0])
    _, _, d, p = loc.pairs()
    np.testing.assert_allclose(p, [[1.0, -2.0, 0.5], [4.0, -8.0, 2.0], [4.5, -8.0, 2.0]])
    np.testing.assert_allclose(d[1], [0, 1, 0])  # directions are normalised


def test_online_drops_rays_in_pose_gaps_and_bad_values():
    loc = OnlineLocalizer(max_pose_gap=0.5)
    loc.add_pose(0.0, [0, 0, 0])
    loc.add_pose(2.0, [1, 0, 0])  # a 2 s gap in odometry
    loc.add_ray(1.0, EYES, [1, 0, 0])
    assert loc.n_pairs == 0
    loc.add_pose(1.5, [9, 9, 9])  # out of order: ignored
    loc.add_ray(2.0, EYES, [1, 0, 0])
    _, _, _, p = loc.pairs()
    np.testing.assert_allclose(p, [[1, 0, 0]])
    with pytest.raises(ValueError):
        loc.add_ray(3.0, EYES, [0, 0, 0])
    with pytest.raises(ValueError):
        loc.add_pose(3.0, [np.nan, 0, 0])
    with pytest.raises(ValueError):
        loc.add_ray(3.0, [1, 2], [1, 0, 0])


def feed(loc, followed_h, yaw, t, times, rng, noise=0.0, pose_hz=30.0, start=0.0):
    """Feed rays at `times` (50 Hz) and robot poses at pose_hz up to the last ray time."""
    pose_t = np.arange(start, times[-1] + 1.0 / pose_hz, 1.0 / pose_hz)
    pose_p = to_robot(followed_h(pose_t), yaw, t)
    ray_o, ray_d = rays_to(followed_h(times), rng, noise)
    j = 0
    for i, tr in enumerate(times):
        while j < len(pose_t) and pose_t[j] <= tr:
            loc.add_pose(pose_t[j], pose_p[j])
            j += 1
        loc.add_ray(tr, ray_o[i], ray_d[i])
    while j < len(pose_t):
        loc.add_pose(pose_t[j], pose_p[j])
        j += 1


def test_online_converges_and_reports_good_enough_only_when_it_should():
    rng = np.random.default_rng(11)
    yaw, t = -2.5, np.array([6.0, -3.0, 0.2])

    def followed(tt):
        return path_h(tt, "circle", np.array([2.5, -0.5, 1.3]))

    loc = OnlineLocalizer(window=8.0)
    assert loc.estimate(0.0) is None and not loc.good_enough
    # 0.3 s of data: too few pairs to say anything.
    feed(loc, followed, yaw, t, np.arange(0.0, 0.3, 0.02), rng, noise=0.005)
    assert loc.estimate(0.3) is None and not loc.good_enough
    # Then 5 s of steady pointing.
    feed(loc, followed, yaw, t, np.arange(0.3, 5.0, 0.02), rng, noise=0.005, start=0.3)
    est = loc.estimate(5.0)
    assert est is not None and loc.good_enough
    assert yaw_error(est.yaw, yaw) < math.radians(2)
    assert np.linalg.norm(est.translation - t) < 0.15
    assert est.uncertainty < loc.uncertainty_bound
    assert loc.estimate(5.0) is est  # nothing new: cached
    # The window slides: after 20 s of silence everything is forgotten.
    assert loc.estimate(30.0) is None and not loc.good_enough
    loc.reset()
    assert loc.n_pairs == 0 and loc.last is None


def test_online_not_good_enough_when_rays_do_not_follow_the_robot():
    rng = np.random.default_rng(12)
    loc = OnlineLocalizer(window=10.0)
    times = np.arange(0.0, 5.0, 0.02)
    poses = to_robot(path_h(times, "circle", np.array([2.5, 0.0, 1.2])), 0.3, np.zeros(3))
    for tr, p in zip(times, poses, strict=True):
        loc.add_pose(tr, p)
        loc.add_ray(tr, EYES, rng.normal(size=3))  # pointing at random
    est = loc.estimate(5.0)
    assert est is not None
    assert est.residual > loc.residual_threshold
    assert not loc.good_enough


def test_online_window_and_buffer_are_bounded():
    loc = OnlineLocalizer(window=1.0, max_pairs=20, min_pairs=3)
    for k in range(200):
        tk = 0.02 * k
        loc.add_pose(tk, [math.cos(tk), math.sin(tk), 1.0])
        loc.add_ray(tk, EYES, [1, 0, 0])
    assert loc.n_pairs == 20
    loc.estimate(3.98)
    assert loc.duration <= 1.0


def test_pair_by_time_interpolates_with_lag_and_respects_gaps():
    tp = np.array([0.0, 1.0, 2.0, 5.0])
    pp = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 0, 0]], dtype=float)
    valid, pts = pair_by_time([0.5, 1.0, 1.2, 3.0, 6.0, -1.0], tp, pp, lag=0.0, max_gap=1.5)
    np.testing.assert_array_equal(valid, [True, True, True, False, False, False])
    np.testing.assert_allclose(pts, [[5, 0, 0], [10, 0, 0], [10, 2, 0]])
    valid, pts = pair_by_time([1.5, 2.2], tp, pp, lag=0.5, max_gap=1.5)
    np.testing.assert_array_equal(valid, [True, True])
    np.testing.assert_allclose(pts, [[10, 0, 0], [10, 7, 0]])


def test_localize_lagged_recovers_the_arm_lag():
    rng = np.random.default_rng(5)
    lag, yaw, t = 0.2, 1.2, np.array([-3.0, 5.0, 0.4])

    def followed(tt):
        return path_h(tt, "triangle", np.array([2.5, 0.5, 1.2]), 0.8)

    ray_t = np.arange(1.0, 7.0, 0.02)
    o, d = rays_to(followed(ray_t - lag), rng, noise=0.002)  # the arm trails the robot
    pose_t = np.arange(0.0, 7.0, 1 / 30)
    poses = to_robot(followed(pose_t), yaw, t)
    est, found = localize_lagged(ray_t, o, d, pose_t, poses)
    assert found == pytest.approx(lag)
    assert yaw_error(est.yaw, yaw) < math.radians(1)
    assert np.linalg.norm(est.translation - t) < 0.1
    valid, at_ray_times = pair_by_time(ray_t, pose_t, poses)
    plain = localize(o[valid], d[valid], at_ray_times)
    assert est.residual < plain.residual
    # The online localizer estimates it too when given lags to try.
    loc = OnlineLocalizer(window=10.0, lags=(0.0, 0.1, 0.2, 0.3))
    for tk, pk in zip(pose_t, poses, strict=True):
        loc.add_pose(tk, pk)
    for k, tk in enumerate(ray_t):
        loc.add_ray(tk, o[k], d[k])
    online = loc.estimate(7.0)
    assert online is not None and loc.lag == pytest.approx(lag)
    assert loc.good_enough


def test_identify_lagged_ranks_followed_robot_and_finds_its_lag():
    rng = np.random.default_rng(6)
    lag = 0.15

    def followed(tt):
        return path_h(tt, "triangle", np.array([2.5, 0.5, 1.2]), 0.8)

    def decoy(tt):
        return path_h(tt + 3.0, "circle", np.array([-1.0, 3.0, 1.4]))

    ray_t = np.arange(1.0, 6.0, 0.02)
    o, d = rays_to(followed(ray_t - lag), rng, noise=0.003)
    pose_t = np.arange(0.0, 6.5, 1 / 30)
    candidates = {
        "decoy": (pose_t, to_robot(decoy(pose_t), -2.0, np.array([4.0, 1.0, 0.2]))),
        "cf1": (pose_t, to_robot(followed(pose_t), 0.7, np.array([-2.0, 3.0, -0.3]))),
    }
    ranked = identify_lagged(ray_t, o, d, candidates)
    assert [name for name, _, _ in ranked] == ["cf1", "decoy"]
    assert ranked[0][1].residual < ranked[1][1].residual
    assert ranked[0][2] == pytest.approx(lag)
    assert yaw_error(ranked[0][1].yaw, 0.7) < math.radians(1)
    # A window shorter than min_duration cannot tell a lag from a shift: no lag, as identify.
    short = ray_t < 2.0
    ranked_short = identify_lagged(ray_t[short], o[short], d[short], candidates)
    assert all(found == 0.0 for _, _, found in ranked_short)
    valid, pts = pair_by_time(ray_t[short], *candidates["cf1"])
    plain = localize(o[short][valid], d[short][valid], pts)
    best = next(est for name, est, _ in ranked_short if name == "cf1")
    assert best.residual == pytest.approx(plain.residual, rel=1e-6)
    with pytest.raises(ValueError):
        identify_lagged(ray_t, o, d, {})


# ---------------------------------------------------------------------------------------------
# MultiLocalizer
# ---------------------------------------------------------------------------------------------


def test_multi_localizer_chooses_followed_robot():
    rng = np.random.default_rng(21)
    multi = MultiLocalizer(["cf1", "cf2"], window=10.0)
    times = np.arange(0.0, 6.0, 0.02)
    followed = path_h(times, "triangle", np.array([2.0, 1.0, 1.0]), 0.8)
    other = path_h(times, "circle", np.array([4.0, -2.0, 1.5]))
    p1 = to_robot(followed, 1.0, np.array([3.0, 0.0, 0.0]))
    p2 = to_robot(other, -2.0, np.array([-1.0, 4.0, 0.0]))
    o, d = rays_to(followed, rng, noise=0.003)
    decision = multi.estimate(0.0)
    assert decision.chosen is None
    for k, tk in enumerate(times):
        multi.add_pose("cf1", tk, p1[k])
        multi.add_pose("cf2", tk, p2[k])
        multi.add_ray(tk, o[k], d[k])
    decision = multi.estimate(times[-1])
    assert decision.chosen == "cf1", decision.reason
    assert [name for name, _ in decision.ranking] == ["cf1", "cf2"]
    multi.reset()
    assert multi.estimate(times[-1]).chosen is None


def test_multi_localizer_refuses_when_candidates_are_indistinguishable():
    rng = np.random.default_rng(22)
    multi = MultiLocalizer(["a", "b"], window=10.0)
    times = np.arange(0.0, 5.0, 0.02)
    path = path_h(times, "circle", np.array([2.5, 0.0, 1.2]))
    pa = to_robot(path, 0.5, np.array([1.0, 1.0, 0.0]))
    pb = to_robot(path, -1.5, np.array([-3.0, 2.0, 0.0]))  # same motion, other frame
    o, d = rays_to(path, rng, noise=0.003)
    for k, tk in enumerate(times):
        multi.add_pose("a", tk, pa[k])
        multi.add_pose("b", tk, pb[k])
        multi.add_ray(tk, o[k], d[k])
    decision = multi.estimate(times[-1])
    assert decision.chosen is None
    assert decision.reason == "candidates not clearly separated"
    assert len(decision.ranking) == 2
