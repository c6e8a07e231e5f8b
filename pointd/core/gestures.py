"""Gesture detectors driven by timestamps (thesis 5.1.2, 6.4.1).

`StillnessDetector`: the arm is still when, over a sliding window (1.5 s by
default), the largest angle between any pointing direction in the window and
the window's mean direction stays under a threshold. It reports True once, at
the start of each still period; the period ends when the deviation exceeds the
threshold times `release_factor` (hysteresis against double events).

`Countdown`: once started (typically on stillness), it ticks every period for N
ticks (landing: 3, one vibration each) and completes one period after the last
tick, unless the direction moves more than `cancel_deg` from where it started,
which cancels it. Ticks are at ``t0, t0 + p, ..., t0 + (N-1) p``; done is at
``t0 + N p``, so with the defaults the user has 3 s to change their mind.

Both are pure: no clock, no I/O; the caller passes the time of each sample.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pointd.core.geometry import angle_between

log = logging.getLogger(__name__)

#: Slack for floating-point timestamps (seconds).
TIME_EPS = 1e-9


def _unit_or_none(direction: ArrayLike) -> np.ndarray | None:
    d = np.asarray(direction, dtype=float).reshape(3)
    n = float(np.linalg.norm(d))
    if not math.isfinite(n) or n < 1e-12:
        return None
    return d / n


class StillnessDetector:
    """Detects a still pointing arm over a sliding time window."""

    def __init__(
        self, window_s: float = 1.5, threshold_deg: float = 3.0, release_factor: float = 1.25
    ) -> None:
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s: must be positive, got {window_s!r}")
        if not (math.isfinite(threshold_deg) and threshold_deg > 0):
            raise ValueError(f"threshold_deg: must be positive, got {threshold_deg!r}")
        if not (math.isfinite(release_factor) and release_factor >= 1):
            raise ValueError(f"release_factor: must be >= 1, got {release_factor!r}")
        self.window_s = float(window_s)
        self.threshold = math.radians(threshold_deg)
        # Hysteresis: a still period ends only above threshold * release_factor, so
        # noise right at the threshold cannot fire twice for one still period.
        self.release = self.threshold * release_factor
        self._buf: deque[tuple[float, np.ndarray]] = deque()
        self._still = False

    @property
    def is_still(self) -> bool:
        """Whether the last update found the window still."""
        return self._still

    def reset(self) -> None:
        """Forget all samples; the next still period needs a full window again."""
        self._buf.clear()
        self._still = False

    def max_deviation(self) -> float:
        """Largest angle (radians) between a buffered direction and the mean; 0 if empty."""
        if not self._buf:
            return 0.0
        dirs = np.array([d for _, d in self._buf])
        mean = dirs.sum(axis=0)
        if np.linalg.norm(mean) < 1e-12:
            return math.pi
        return float(np.max(angle_between(dirs, mean)))

    def update(self, t: float, direction: ArrayLike) -> bool:
        """Add a direction at time `t`; True exactly once when a still period begins.

        The window counts as full when the buffer reaches back at least `window_s`
        (one sample at or before ``t - window_s`` is kept as the boundary). Time
        going backwards or an invalid direction resets the detector.
        """
        d = _unit_or_none(direction)
        if d is None or not math.isfinite(t):
            log.debug("stillness reset: invalid sample")
            self.reset()
            return False
        if self._buf and t < self._buf[-1][0]:
            log.debug("stillness reset: time went backwards")
            self.reset()
        self._buf.append((t, d))
        horizon = t - self.window_s + TIME_EPS
        while len(self._buf) >= 2 and self._buf[1][0] <= horizon:
            self._buf.popleft()
        full = self._buf[0][0] <= horizon
        was = self._still
        limit = self.release if was else self.threshold
        self._still = full and self.max_deviation() < limit
        return self._still and not was


@dataclass(frozen=True)
class CountdownEvent:
    """A countdown event: kind "tick" (n = 1..N), "done" or "cancelled", at time t."""

    kind: str
    t: float
    n: int = 0
    remaining: int = 0


class Countdown:
    """An N-tick countdown that any arm movement cancels."""

    def __init__(self, ticks: int = 3, period_s: float = 1.0, cancel_deg: float = 5.0) -> None:
        if not (isinstance(ticks, int) and ticks >= 1):
            raise ValueError(f"ticks: must be an integer >= 1, got {ticks!r}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: must be positive, got {period_s!r}")
        if not (math.isfinite(cancel_deg) and cancel_deg > 0):
            raise ValueError(f"cancel_deg: must be positive, got {cancel_deg!r}")
        self.ticks = ticks
        self.period_s = float(period_s)
        self.cancel = math.radians(cancel_deg)
        self._t0: float | None = None
        self._ref: np.ndarray | None = None
        self._emitted = 0

    @property
    def active(self) -> bool:
        """Whether a countdown is running."""
        return self._t0 is not None

    def start(self, t: float, direction: ArrayLike) -> None:
        """Start (or restart) the countdown at `t`, anchored at `direction`."""
        d = _unit_or_none(direction)
        if d is None:
            raise ValueError("direction: must be a finite non-zero vector")
        self._t0, self._ref, self._emitted = float(t), d, 0

    def stop(self) -> None:
        """Abandon the countdown silently."""
        self._t0, self._ref, self._emitted = None, None, 0

    def update(self, t: float, direction: ArrayLike) -> list[CountdownEvent]:
        """Advance to time `t` with the current direction; returns the events due.

        Movement beyond `cancel_deg` from the start direction (or an invalid
        direction) cancels; otherwise ticks due by `t` are emitted in order, then
        "done" at ``t0 + ticks * period``. Inactive countdowns return [].
        """
        if self._t0 is None or self._ref is None:
            return []
        d = _unit_or_none(direction)
        if d is None or angle_between(d, self._ref) > self.cancel:
            self.stop()
            return [CountdownEvent("cancelled", t)]
        events: list[CountdownEvent] = []
        while self._emitted < self.ticks:
            due = self._t0 + self._emitted * self.period_s
            if t + TIME_EPS < due:
                break
            self._emitted += 1
            events.append(CountdownEvent("tick", t, self._emitted, self.ticks - self._emitted))
        if self._emitted == self.ticks and t + TIME_EPS >= self._t0 + self.ticks * self.period_s:
            events.append(CountdownEvent("done", t))
            self.stop()
        return events
