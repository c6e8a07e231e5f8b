"""Localization patterns (thesis 5.2): the shapes robots fly while the user follows one, each
with a vertical signature so that short windows identify the followed robot.
"""

from __future__ import annotations

import math

import numpy as np

#: Pattern shapes flown for localization: the k-th robot of a localization session flies
#: PATTERNS[k % 4], with a period of `pattern_period_s` times its rate (different rates make
#: the shapes distinct in time as well as in space, which is what the residual test sees).
PATTERNS = ("circle", "triangle", "eight", "arc")
PATTERN_RATES = {"circle": 1.0, "triangle": 0.7, "eight": 1.3, "arc": 0.85}

#: The vertical signature every pattern carries on top of its shape: a sine of amplitude
#: VERTICAL_AMPLITUDE x radius and period VERTICAL_RATE x pattern_period_s, with the robots of
#: one session spread evenly in phase (two robots: opposite). Why: a horizontal shape seen from
#: about its own height is edge-on, and then any other shape explains the same rays (on the
#: thesis's sessions 2 s identification stops near 80%); vertical motion is seen the same from
#: every bearing, and a yaw turn of the robot frame cannot flip or shift it, so opposite
#: signatures cannot be confused. Measured by benchmarks/localization.py (patterns section).
#: The wave also makes the arm's lag observable: on a circle alone a lag is the same as turning
#: the frame about the circle's centre. At 0.4 x radius (was 0.25) and radius 0.75 m (was
#: 0.6) the held-out lag estimate (pointd.core.localization.held_out_lag) is within 0.07 s of
#: the truth for 90% of 20 simulated people x 2 sessions (0.12 s before), and the median 5 s
#: head error with it drops from 0.29 to 0.19 m (lag 0: 0.31 m either way).
VERTICAL_AMPLITUDE = 0.4
VERTICAL_RATE = 0.35

# --------------------------------------------------------------------------- patterns

def _polygon(vertices: np.ndarray, s: float) -> np.ndarray:
    n = len(vertices)
    u = (s % 1.0) * n
    i = int(u) % n
    f = u - int(u)
    return vertices[i] * (1.0 - f) + vertices[(i + 1) % n] * f

def pattern_offset(
    shape: str, tau: float, radius: float, period: float, phase: float = 0.0
) -> np.ndarray:
    """Offset (m) of a localization pattern `tau` seconds after it started; zero at tau = 0.

    Shapes are distinct so the localizer can tell robots apart by residual (ch. 5.2): a circle,
    a triangle and a figure eight in the horizontal plane, and an arc, a small circle in the
    vertical plane; each loops every `period` x PATTERN_RATES[shape] seconds. On top comes the
    vertical signature (see VERTICAL_AMPLITUDE) at `phase` radians, which repeats every
    VERTICAL_RATE x `period` seconds; its amplitude ramps up over the first half wave, so the
    pattern starts where the robot hovers and never leaves that height by more than the
    amplitude, whatever the phase.
    """
    if shape not in PATTERN_RATES:
        raise ValueError(f"unknown pattern shape {shape!r} (known: {', '.join(PATTERNS)})")
    if not (period > 0.0 and math.isfinite(period)):
        raise ValueError(f"pattern period must be a positive number of seconds, got {period!r}")
    a = 2.0 * math.pi * tau / (period * PATTERN_RATES[shape])
    if shape == "arc":
        p = np.array([0.0, math.sin(a), 1.0 - math.cos(a)]) * 0.6 * radius
    elif shape == "circle":
        p = np.array([math.cos(a) - 1.0, math.sin(a), 0.0]) * radius
    elif shape == "eight":
        p = np.array([math.sin(a), math.sin(a) * math.cos(a), 0.0]) * radius
    else:
        angles = [2.0 * math.pi * k / 3 for k in range(3)]
        verts = np.array([[math.cos(b) - 1.0, math.sin(b), 0.0] for b in angles]) * radius
        p = _polygon(verts, a / (2.0 * math.pi))
    wave = period * VERTICAL_RATE
    ramp = min(1.0, max(tau, 0.0) / (0.5 * wave))  # from 0, and never beyond +-amplitude
    p[2] += VERTICAL_AMPLITUDE * radius * ramp * math.sin(2.0 * math.pi * tau / wave + phase)
    return p

def session_patterns(n: int) -> list[tuple[str, float]]:
    """(shape, vertical phase) for the n robots of one localization session, in order."""
    return [(PATTERNS[k % len(PATTERNS)], 2.0 * math.pi * k / n) for k in range(n)]
