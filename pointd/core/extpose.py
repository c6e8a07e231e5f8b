"""Which external (motion-capture) poses a driver passes on to its vehicle's estimator.

A mocap system may publish faster than the vehicle's link or estimator wants them, and a pose
that waited behind a slow radio send is wrong by the time it arrives (neither the Crazyflie's
extpos nor a late VISION_POSITION_ESTIMATE is compensated for that wait). So a driver admits a
pose only if it is fresh and its rate budget has room. Pure: times are arguments.
"""

from __future__ import annotations

import math

#: Counter names, in the order drivers report them (as `external_poses_<name>`).
COUNTS = ("in", "sent", "stale", "rate_limited", "superseded", "no_link", "nonfinite")


class ExternalPoseGate:
    """At most `rate_hz` poses a second, none older than `stale_s`.

    The rate is a schedule, not a minimum interval: each admitted pose books the next slot one
    period on (never more than one period in the past), so a 120 Hz source capped at 100 Hz
    passes 100 poses a second rather than every other one. `counts` holds what the driver
    reports (`COUNTS`); the driver counts `sent`, `superseded`, `no_link` and `nonfinite`.
    """

    def __init__(self, rate_hz: float, stale_s: float) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz: must be > 0, got {rate_hz!r}")
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise ValueError(f"stale_s: must be > 0, got {stale_s!r}")
        self.period = 1.0 / rate_hz
        self.stale_s = stale_s
        self._next = -math.inf
        self.counts: dict[str, int] = dict.fromkeys(COUNTS, 0)

    def is_stale(self, pose_t: float, now: float) -> bool:
        """Whether a pose stamped `pose_t` is too old to send at `now`."""
        return now - pose_t > self.stale_s

    def admit(self, pose_t: float, now: float) -> bool:
        """Count one pose in; True if it should go to the vehicle now (else it was counted as
        stale or rate-limited)."""
        self.counts["in"] += 1
        if self.is_stale(pose_t, now):
            self.counts["stale"] += 1
            return False
        if now < self._next:
            self.counts["rate_limited"] += 1
            return False
        self._next = max(self._next, now - self.period) + self.period
        return True

    def stats(self) -> dict[str, int]:
        """The counters as `external_poses_<name>`, plus their dropped total."""
        out = {f"external_poses_{k}": v for k, v in self.counts.items()}
        out["external_poses_dropped"] = sum(
            self.counts[k] for k in ("stale", "rate_limited", "superseded", "no_link", "nonfinite")
        )
        return out
