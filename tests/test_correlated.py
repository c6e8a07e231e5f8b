"""Tests for the correlated-pointing-noise refinement: PointingNoise, refine_correlated and
identify_lagged(noise=...)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks import lfm_cases
from pointd.core.localization import (
    DEFAULT_LAGS,
    Estimate,
    MultiLocalizer,
    PointingNoise,
    identify_lagged,
    localize,
    pair_by_time,
    refine_correlated,
)
from tests.test_localization import path_h, rays_to, rz, to_robot, yaw_error


def reference_nll(t, o, d, p, x, noise: PointingNoise) -> float:
    """(r^T K^-1 r / 2 + log det K) / N from first principles (dense solve, no Cholesky reuse)."""
    q = p @ rz(x[3]).T + x[:3] - o
    up = np.array([0.0, 0.0, 1.0])
    e1 = np.cross(up, d)
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    e2 = np.cross(d, e1)
    depth = np.sum(q * d, axis=1)
    k = noise.covariance(t)
    total = 0.0
    for e in (e1, e2):
        r = np.sum(q * e, axis=1) / depth
        total += r @ np.linalg.solve(k, r)
    return (total / 2.0 + np.linalg.slogdet(k)[1]) / len(t)


WOBBLE = math.radians(0.8)


def wobbly_rays(targets, t, rng, wobble=WOBBLE, tau=0.5):
    """Eye rays to targets, each rotated by a slow AR(1) rotation vector (the pointing wobble)."""
    o, d = rays_to(targets)
    a = math.exp(-(t[1] - t[0]) / tau)
    w = np.empty((len(t), 3))
    w[0] = rng.normal(0.0, wobble, 3)
    for i in range(1, len(t)):
        w[i] = a * w[i - 1] + rng.normal(0.0, wobble * math.sqrt(1 - a * a), 3)
    d = d + np.cross(w, d)
    return o, d / np.linalg.norm(d, axis=1)[:, None]


FOLLOWED_CENTRE = np.array([2.5, 0.5, 1.2])


def followed(tt):
    return path_h(tt, "triangle", FOLLOWED_CENTRE, 0.8)


def decoy(tt):
    return path_h(tt + 3.0, "circle", np.array([-1.0, 3.0, 1.4]))


# ---------------------------------------------------------------------------------------------


def test_pointing_noise_covariance_is_the_sum_of_its_processes():
    noise = PointingNoise(wobble=0.02, wobble_tau=0.5, tremor=0.005, tremor_tau=0.05, white=0.001)
    t = np.array([0.0, 0.5, 0.5, 2.0])
    k = noise.covariance(t)
    assert k[0, 0] == pytest.approx(0.02**2 + 0.005**2 + 0.001**2)
    assert k[0, 1] == pytest.approx(0.02**2 * math.exp(-1) + 0.005**2 * math.exp(-10))
    # Two rays at the same instant share the processes but not the white floor.
    assert k[1, 2] == pytest.approx(0.02**2 + 0.005**2)
    np.testing.assert_allclose(k, k.T)
    assert np.all(np.linalg.eigvalsh(k) > 0)
    chol = noise.cholesky(t)
    np.testing.assert_allclose(chol @ chol.T, k, atol=1e-11)
    assert np.allclose(np.triu(chol, 1), 0.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"wobble": -0.1},
        {"wobble_tau": math.nan},
        {"tremor": math.inf},
        {"wobble": 0.0, "tremor": 0.0, "white": 0.0},
    ],
)
def test_pointing_noise_rejects_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        PointingNoise(**kwargs)


def test_pointing_noise_rejects_non_finite_times():
    with pytest.raises(ValueError, match="non-finite"):
        PointingNoise().covariance([0.0, math.nan])


def test_refine_correlated_recovers_exact_transform_from_a_nearby_start():
    yaw, trans = 1.1, np.array([-3.0, 4.0, 0.3])
    t = np.arange(0.0, 3.0, 0.02)
    ph = followed(t)
    o, d = rays_to(ph)
    p = to_robot(ph, yaw, trans)
    start = Estimate(yaw + 0.03, trans + [0.08, -0.05, 0.04], residual=0.0)
    est = refine_correlated(t, o, d, p, start)
    assert yaw_error(est.yaw, yaw) < 1e-7
    np.testing.assert_allclose(est.translation, trans, atol=1e-6)
    assert est.residual < 1e-8
    noise = PointingNoise()
    # Exact data: the whitened residual vanishes and the score is log det K / N.
    assert est.score == pytest.approx(np.linalg.slogdet(noise.covariance(t))[1] / len(t), abs=1e-6)


def test_refine_correlated_reaches_a_local_minimum_of_the_likelihood():
    rng = np.random.default_rng(3)
    yaw, trans = -0.4, np.array([2.0, -1.0, -0.2])
    t = np.arange(0.0, 2.0, 0.02)
    ph = followed(t)
    o, d = wobbly_rays(ph, t, rng)
    p = to_robot(ph, yaw, trans)
    start = localize(o, d, p)
    noise = PointingNoise()
    est = refine_correlated(t, o, d, p, start, noise)
    at_best = reference_nll(t, o, d, p, est.params, noise)
    assert est.score == pytest.approx(at_best, rel=1e-7)
    assert at_best <= reference_nll(t, o, d, p, start.params, noise)
    for _ in range(20):
        nudged = est.params + rng.normal(0.0, 1e-3, 4)
        assert reference_nll(t, o, d, p, nudged, noise) >= at_best - 1e-12
    # A precomputed factor gives the same result.
    again = refine_correlated(t, o, d, p, start, noise, chol=noise.cholesky(t))
    np.testing.assert_allclose(again.params, est.params, atol=1e-12)


def test_refine_correlated_rejects_bad_input():
    t = np.arange(0.0, 1.0, 0.02)
    ph = followed(t)
    o, d = rays_to(ph)
    start = localize(o, d, ph)
    with pytest.raises(ValueError, match="times"):
        refine_correlated(t[:-1], o, d, ph, start)
    with pytest.raises(ValueError, match="chol"):
        refine_correlated(t, o, d, ph, start, chol=np.eye(3))
    behind = Estimate(math.pi, np.array([0.0, 0.0, 3.4]), residual=0.0)
    with pytest.raises(ValueError, match="behind"):
        refine_correlated(t, o, d, ph, behind)


def test_identify_lagged_with_noise_ranks_followed_robot_and_finds_its_lag():
    rng = np.random.default_rng(6)
    lag = 0.15
    ray_t = np.arange(1.0, 4.0, 0.02)
    o, d = wobbly_rays(followed(ray_t - lag), ray_t, rng, wobble=math.radians(0.3))
    pose_t = np.arange(0.0, 4.5, 1 / 30)
    candidates = {
        "decoy": (pose_t, to_robot(decoy(pose_t), -2.0, np.array([4.0, 1.0, 0.2]))),
        "cf1": (pose_t, to_robot(followed(pose_t), 0.7, np.array([-2.0, 3.0, -0.3]))),
    }
    ranked = identify_lagged(ray_t, o, d, candidates, noise=PointingNoise())
    assert [name for name, _, _ in ranked] == ["cf1", "decoy"]
    assert ranked[0][1].score < ranked[1][1].score
    assert ranked[0][2] == pytest.approx(lag)
    assert yaw_error(ranked[0][1].yaw, 0.7) < math.radians(2)
    # Every lag is tried even in this 3 s window; min_duration restores the floor.
    short = identify_lagged(ray_t, o, d, candidates, noise=PointingNoise(), min_duration=5.0)
    assert all(found == DEFAULT_LAGS[0] for _, _, found in short)
    valid, pts = pair_by_time(ray_t, *candidates["cf1"])
    assert valid.all()
    best = next(est for name, est, _ in short if name == "cf1")
    assert best.score == pytest.approx(
        refine_correlated(ray_t, o, d, pts, localize(o, d, pts)).score, rel=1e-6
    )


def test_noise_model_identifies_better_than_mean_angle_on_thesis_cases():
    """On the benchmark's simulated 2 s windows (sigma 0.005), whitened scoring with lag search
    picks the followed robot more often than the mean angle (benchmark: 85% vs 77%)."""
    rng = np.random.default_rng(2024)
    plain = noisy = 0
    cases = 40
    for rep in range(cases):
        session = lfm_cases.SESSIONS[rep % len(lfm_cases.SESSIONS)]
        rays = lfm_cases.make_rays(rng, session, 2.0)
        other = lfm_cases.other_session(rng, session)
        robot = lfm_cases.make_robot(rng, session, rays.t, rays.phase0, 0.005)
        dec = lfm_cases.make_robot(rng, other, rays.t, float(rng.uniform()), 0.005)
        cands = {"robot": (robot.vo_t, robot.vo), "decoy": (dec.vo_t, dec.vo)}
        mean_angle_first = identify_lagged(rays.t, rays.origins, rays.directions, cands)[0][0]
        noise_first = identify_lagged(
            rays.t, rays.origins, rays.directions, cands, noise=PointingNoise()
        )[0][0]
        plain += mean_angle_first == "robot"
        noisy += noise_first == "robot"
    assert noisy > plain
    assert noisy >= 0.75 * cases  # here 33 of 40 against 30


def test_multilocalizer_refines_the_chosen_robot_under_the_noise_model():
    rng = np.random.default_rng(9)
    ray_t, pose_t = np.arange(0.0, 6.0, 0.02), np.arange(0.0, 6.0, 1 / 30)
    o, d = wobbly_rays(followed(ray_t), ray_t, rng, wobble=math.radians(0.3))
    frames = {"cf1": (0.7, np.array([-2.0, 3.0, -0.3])), "decoy": (-2.0, np.array([4.0, 1.0, 0.2]))}
    paths = {"cf1": followed(pose_t), "decoy": decoy(pose_t)}
    results = {}
    for noise in (None, PointingNoise()):
        multi = MultiLocalizer(["cf1", "decoy"], noise=noise, uncertainty_bound=0.5)
        for name, (yaw, trans) in frames.items():
            for tk, pk in zip(pose_t, to_robot(paths[name], yaw, trans), strict=True):
                multi.add_pose(name, tk, pk)
        for k, tk in enumerate(ray_t):
            multi.add_ray(tk, o[k], d[k])
        ident = multi.estimate(6.0)
        assert ident.chosen == "cf1", ident.reason
        results[noise is None] = (multi, ident.ranking[0][1])
    multi, plain = results[True]
    multi_noise, refined = results[False]
    assert math.isnan(plain.score) and math.isfinite(refined.score)
    # It is exactly refine_correlated on the chosen robot's buffered pairs, from the plain fit.
    tr, oo, dd, pp = multi_noise.localizer("cf1").pairs(0.0)
    direct = refine_correlated(tr, oo, dd, pp, plain)
    np.testing.assert_allclose(refined.params, direct.params, atol=1e-9)
    assert yaw_error(refined.yaw, 0.7) < math.radians(2)
    assert np.linalg.norm(refined.translation - frames["cf1"][1]) < 0.2
