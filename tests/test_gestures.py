"""Tests for pointd.core.gestures: stillness detection and the cancellable countdown."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.gestures import Countdown, CountdownEvent, StillnessDetector

RATE = 50.0


def direction(az_deg, el_deg=0.0):
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])


def feed(det, times, dirs):
    return [t for t, d in zip(times, dirs, strict=True) if det.update(t, d)]


def test_still_arm_fires_once_after_window():
    det = StillnessDetector(window_s=1.5, threshold_deg=2.0)
    times = np.arange(0, 5, 1 / RATE)
    fired = feed(det, times, [direction(10, -20)] * len(times))
    assert len(fired) == 1
    assert fired[0] == pytest.approx(1.5, abs=1 / RATE + 1e-9)
    assert det.is_still


@settings(max_examples=40, deadline=None)
@given(
    st.floats(0.3, 3.0),  # window
    st.floats(0.5, 1.0),  # tremor amplitude as a fraction of the threshold
    st.floats(2.0, 10.0),  # threshold deg
    st.integers(0, 2**31 - 1),
)
def test_fires_once_per_still_period_and_again_after_motion(window, frac, thr, seed):
    rng = np.random.default_rng(seed)
    det = StillnessDetector(window_s=window, threshold_deg=thr)
    amp = 0.9 * frac * thr  # jitter stays below the threshold from the mean
    t, fired = 0.0, []
    segments = [("still", 0.0), ("move", 0.0), ("still", 40.0)]
    for kind, base in segments:
        t_seg = t
        for _ in range(int((window + 1.0) * RATE)):
            if kind == "still":
                d = direction(base + amp * 0.5 * rng.uniform(-1, 1), amp * 0.5 * rng.uniform(-1, 1))
            else:  # nodding +-30 deg, one full period per window: never still
                d = direction(base, 30 * math.sin(2 * math.pi * (t - t_seg) / window))
            if det.update(t, d):
                fired.append((t, kind))
            t += 1 / RATE
    assert [k for _, k in fired] == ["still", "still"]


def test_never_fires_before_a_full_window_and_not_while_moving():
    det = StillnessDetector(window_s=1.5, threshold_deg=3.0)
    times = np.arange(0, 1.4, 1 / RATE)
    assert feed(det, times, [direction(0)] * len(times)) == []
    det.reset()
    times = np.arange(0, 6, 1 / RATE)
    sweep = [direction(10 * t) for t in times]  # 10 deg/s: 15 deg per window
    assert feed(det, times, sweep) == []
    assert not det.is_still


def test_hysteresis_keeps_one_event_near_the_threshold():
    det = StillnessDetector(window_s=1.0, threshold_deg=3.0, release_factor=1.25)
    times = np.arange(0, 4, 1 / RATE)
    # Alternating +-2.9 deg, with one outlier of 3.1 deg at t = 2 s.
    dirs = [direction((3.1 if i == 100 else 2.9) * (-1) ** i) for i in range(len(times))]
    assert len(feed(det, times, dirs)) == 1
    plain = StillnessDetector(window_s=1.0, threshold_deg=3.0, release_factor=1.0)
    assert len(feed(plain, times, dirs)) > 1
    with pytest.raises(ValueError):
        StillnessDetector(release_factor=0.5)


def test_threshold_boundary():
    # Alternating +-a around the mean: max deviation is a.
    for a, expect in ((2.9, 1), (3.1, 0)):
        det = StillnessDetector(window_s=1.0, threshold_deg=3.0)
        times = np.arange(0, 3, 1 / RATE)
        dirs = [direction(a if i % 2 else -a) for i in range(len(times))]
        assert len(feed(det, times, dirs)) == expect


def test_gap_and_time_reversal_and_invalid_input():
    det = StillnessDetector(window_s=1.0, threshold_deg=3.0)
    assert not det.update(0.0, direction(0))
    # One more sample 2 s later: the buffer reaches back a full window.
    assert det.update(2.0, direction(0.5))
    assert not det.update(1.0, direction(0))  # backwards: reset
    assert not det.is_still
    assert not det.update(1.5, [0, 0, 0])
    assert not det.update(1.6, [math.nan, 0, 0])
    with pytest.raises(ValueError):
        StillnessDetector(window_s=0)
    with pytest.raises(ValueError):
        StillnessDetector(threshold_deg=-1)


def run_countdown(cd, t0, times, dirs):
    cd.start(t0, dirs[0])
    out = []
    for t, d in zip(times, dirs, strict=True):
        out.extend(cd.update(t, d))
    return out


def test_countdown_ticks_each_period_then_done():
    cd = Countdown(ticks=3, period_s=1.0, cancel_deg=5.0)
    times = np.arange(0, 5, 1 / RATE)
    events = run_countdown(cd, 0.0, times, [direction(0)] * len(times))
    kinds = [(e.kind, e.n) for e in events]
    assert kinds == [("tick", 1), ("tick", 2), ("tick", 3), ("done", 0)]
    ts = [e.t for e in events]
    np.testing.assert_allclose(ts, [0.0, 1.0, 2.0, 3.0], atol=1 / RATE + 1e-9)
    assert [e.remaining for e in events[:3]] == [2, 1, 0]
    assert not cd.active
    assert cd.update(6.0, direction(0)) == []


@given(st.floats(0.1, 2.9), st.floats(5.5, 90))
def test_countdown_movement_cancels(move_at, deg):
    cd = Countdown(ticks=3, period_s=1.0, cancel_deg=5.0)
    times = np.arange(0, 4, 1 / RATE)
    dirs = [direction(0 if t < move_at else deg) for t in times]
    events = run_countdown(cd, 0.0, times, dirs)
    assert events[-1].kind == "cancelled"
    assert all(e.kind != "done" for e in events)
    assert events[-1].t == pytest.approx(times[np.argmax(times >= move_at)])
    ticks = [e.n for e in events if e.kind == "tick"]
    assert ticks == list(range(1, math.floor(events[-1].t + 1e-9) + 2))[: len(ticks)]
    assert not cd.active


def test_countdown_small_tremor_does_not_cancel_and_catch_up():
    cd = Countdown(ticks=2, period_s=0.5, cancel_deg=5.0)
    cd.start(10.0, direction(0))
    assert cd.active
    events = cd.update(11.2, direction(4.0))  # one late update emits all due events
    assert [e.kind for e in events] == ["tick", "tick", "done"]
    assert cd.update(11.3, direction(0)) == []


def test_countdown_restart_and_validation():
    cd = Countdown()
    cd.start(0.0, direction(0))
    cd.update(0.0, direction(0))
    cd.start(5.0, direction(90))  # restart: fresh ticks from the new time and direction
    assert cd.update(5.0, direction(90)) == [CountdownEvent("tick", 5.0, 1, 2)]
    assert cd.update(5.5, direction(0))[0].kind == "cancelled"
    for kwargs in ({"ticks": 0}, {"period_s": 0}, {"cancel_deg": math.inf}):
        with pytest.raises(ValueError):
            Countdown(**kwargs)
    with pytest.raises(ValueError):
        Countdown().start(0.0, [0, 0, 0])
