"""The held-out lag test (held_out_lag) and the engine's "auto" ray delay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pointd.core.engine import InteractionConfig
from pointd.core.localization import localize
from pointd.core.localization.lagged import held_out_lag


def _path(t: np.ndarray) -> np.ndarray:
    """A pattern like the daemon's: a circle with a vertical wave, 2.5 m in front."""
    a = 2 * math.pi * t / 7.0
    return np.column_stack(
        [2.5 + 0.75 * np.cos(a), 0.75 * np.sin(a), 1.2 + 0.3 * np.sin(2 * math.pi * t / 2.45)]
    )


def _session(lag: float, seconds: float, seed: int, wobble_deg: float = 0.7):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 0.02)
    eyes = np.array([0.0, 0.0, 1.7])
    aim = _path(t - lag) - eyes
    # Slow wobble (AR(1), 0.5 s) as a small rotation of the ray.
    a = math.exp(-0.02 / 0.5)
    w = np.zeros((len(t), 3))
    for i in range(1, len(t)):
        w[i] = a * w[i - 1] + math.sqrt(1 - a * a) * math.radians(wobble_deg) * rng.normal(size=3)
    d = aim + np.cross(w, aim)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pose_t = np.arange(-0.5, seconds + 0.1, 1 / 30)
    return t, np.broadcast_to(eyes, d.shape).copy(), d, pose_t, _path(pose_t)


def _err(est) -> float:
    head = est.transform(np.array([0.0, 0.0, 1.8]))  # frame is the identity in this test
    return math.hypot(head[0], head[1])


def test_a_real_lag_is_found_and_helps():
    found, better = [], 0
    for seed in range(6):
        t, o, d, pt, pp = _session(0.2, 6.0, seed)
        lag, est, test = held_out_lag(t, o, d, pt, pp)
        found.append(lag)
        base = localize(o, d, _path(t))  # paired at lag 0
        better += _err(est) < _err(base)
    assert np.median(found) == pytest.approx(0.2, abs=0.05)
    assert better >= 5


def test_no_lag_is_left_at_zero_and_short_windows_are_not_tested():
    chosen = [held_out_lag(*_session(0.0, 6.0, seed))[0] for seed in range(8)]
    assert np.mean(chosen) <= 0.04  # a lag fitted to wobble would wander
    lag, _, test = held_out_lag(*_session(0.2, 3.0, 0))  # 3 blocks: not constrained
    assert lag == 0.0 and test.blocks < 4 and test.held_out_deg == {}


def test_ray_delay_accepts_auto_or_seconds():
    assert InteractionConfig().loc_ray_delay_s == "auto"
    assert InteractionConfig(loc_ray_delay_s=0.1).loc_ray_delay_s == 0.1
    for bad in ("sometimes", -0.1, 3.0):
        with pytest.raises(ValueError, match="loc_ray_delay_s"):
            InteractionConfig(loc_ray_delay_s=bad)


def test_a_slow_follower_is_accepted_at_the_lag_found():
    """Population person 49 lags 0.35 s: judged at lag 0 the residuals are so correlated that
    the frame's uncertainty never fell below the bound and localization gave up at 25 s."""
    from pointd.sim.population import draw_person
    from pointd.sim.trials import run_trial

    person = draw_person(49)
    assert person.lag_s > 0.3
    trial = run_trial(person, 0)
    assert trial.accepted and trial.time_to_accept_s < 15.0
    assert trial.lag_s >= 0.2 and trial.head_error_m < 0.4
