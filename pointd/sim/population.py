"""A population of simulated people: the operators pointd must work for, not one of them.

`draw_person(seed)` (and `population(n, seed0)`) draw a `Person`: stature, a true body that
follows standard proportions plus an individual deviation, handedness, arm lag, pointing wobble
and tremor, IMU heading drift and strap slant. `Person.sim(...)` builds the `SimPerson` that
acts it out. The same seed always gives the same person, so benchmarks and scenarios that take
`--people N` (seeds 0..N-1, or a range) score the same people.

Where the numbers come from:

* Stature: ANSUR II (Gordon et al. 2014, US Army anthropometric survey, 2012): women
  162.9 +- 6.4 cm, men 175.6 +- 6.9 cm; equal shares, truncated to 1.55-1.95 m (NASA-STD-3000
  vol. I sec. 3 designs for the 5th-95th percentile of a similar range).
* Body from stature: Drillis & Contini (1966) proportions (reproduced in Winter, Biomechanics
  and Motor Control of Human Movement, fig. 4.1; see pointd.core.pointing): shoulder height
  0.818 H, eye height 0.936 H, upper arm + forearm + hand 0.440 H; pointing reach
  pointd.core.pointing.ARM_REACH of that. Individual deviation from those proportions at the
  same stature: coefficient of variation 1.5% for shoulder height, 8% for the short
  shoulder-to-eye distance and 4% for the arm (ANSUR II: acromial height, and the sum of
  acromion-radiale, radiale-stylion and hand length, regressed on stature leave residuals of
  about 2-4% of the segment). The lateral shoulder offset of the pointing shoulder joint is
  0.105 H +- 8% (half the 0.259 H shoulder breadth less the joint's depth under the acromion;
  0.19 m at 1.80 m, the thesis's eq. 3.13 uses 0.18 m).
* Handedness: 10.6% left-handed (Papadatou-Pastou et al. 2020, meta-analysis, Psychol. Bull.).
* Arm lag behind a followed robot: lognormal, median 0.09 s, log-sd 0.55, capped at 0.35 s,
  so 68% of people lie in 0.05-0.15 s. The anchor is the 0.03-0.13 s measured on recorded
  sessions of the thesis's protocol (a Myo wearer following a motion-captured drone); the
  tail to 0.35 s covers slower followers (unpredictable-target visuomotor lags of 0.15-0.3 s,
  Poulton 1974, Tracking Skill and Manual Control).
* Pointing wobble (slow, the arm drifting off and being corrected): 0.3-1.5 deg RMS,
  log-uniform, correlation time 0.3-0.8 s. Tremor: 0.1-0.5 deg RMS, band-limited at 2-4 Hz,
  the lower of the two tremor peaks the thesis cites (2-4 and 8-12 Hz, Morrison & Keogh, ch. 3).
* IMU heading drift: uniform within +-3 deg/min (gyro-only fusion of a MetaWear or Myo;
  the localization benchmark uses +-5). Strap slant (the sensor's pitch against the arm's
  axis): normal, sd 2 deg.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import numpy as np

from pointd.core.pointing import (
    ARM_RATIO,
    ARM_REACH,
    EYE_HEIGHT_RATIO,
    SHOULDER_HEIGHT_RATIO,
    SHOULDER_OFFSET_RATIO,
    BodyModel,
)
from pointd.sim.person import SimPerson

STATURE_RANGE = (1.55, 1.95)
STATURE_WOMEN = (1.629, 0.064)
STATURE_MEN = (1.756, 0.069)
LEFT_HANDED = 0.106
#: Coefficients of variation at a given stature: shoulder height, shoulder-eye, arm, offset.
BODY_CV = (0.015, 0.08, 0.04, 0.08)
LAG_MEDIAN_S, LAG_LOG_SD, LAG_MAX_S = 0.09, 0.55, 0.35
WOBBLE_DEG = (0.3, 1.5)
WOBBLE_TAU_S = (0.3, 0.8)
TREMOR_DEG = (0.1, 0.5)
TREMOR_HZ = (2.0, 4.0)
DRIFT_DEG_PER_MIN = 3.0
PITCH_BIAS_SD_DEG = 2.0


@dataclass(frozen=True)
class Person:
    """One simulated operator's traits (see the module docstring for the distributions)."""

    seed: int
    height: float
    body: BodyModel
    lag_s: float
    wobble_deg: float
    wobble_tau_s: float
    tremor_deg: float
    tremor_hz: float
    drift_deg_per_min: float
    pitch_bias_deg: float

    @property
    def handedness(self) -> str:
        """"right" or "left": the pointing arm."""
        return self.body.handedness

    def traits(self) -> dict:
        """SimPerson keyword arguments (all but the body), e.g. a Scenario's `person`."""
        return {
            "lag_s": self.lag_s,
            "tremor_deg": self.tremor_deg,
            "tremor_hz": self.tremor_hz,
            "wobble_deg": self.wobble_deg,
            "wobble_tau_s": self.wobble_tau_s,
            "drift_deg_per_min": self.drift_deg_per_min,
            "pitch_bias_deg": self.pitch_bias_deg,
        }

    def sim(self, rng: np.random.Generator | int | None = None) -> SimPerson:
        """The SimPerson acting out this person (its noise from `rng`, default the seed)."""
        return SimPerson(self.body, **self.traits(), seed=self.seed if rng is None else rng)

    def summary(self) -> dict:
        """JSON-able traits (the body as its lengths)."""
        out = asdict(self)
        out["body"] = {k: round(float(v), 4) if isinstance(v, float) else v
                       for k, v in asdict(self.body).items()}
        return out


def _stature(rng: np.random.Generator) -> float:
    mean, sd = STATURE_MEN if rng.uniform() < 0.5 else STATURE_WOMEN
    while True:  # truncate by rejection: no pile-up at the ends
        h = float(rng.normal(mean, sd))
        if STATURE_RANGE[0] <= h <= STATURE_RANGE[1]:
            return h


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw_person(seed: int) -> Person:
    """The person with this seed (deterministic)."""
    rng = np.random.default_rng([0x504F, int(seed)])  # its own stream: not the session's
    h = _stature(rng)
    dev = 1.0 + rng.normal(0.0, BODY_CV)
    shoulder = SHOULDER_HEIGHT_RATIO * h * dev[0]
    eye = (EYE_HEIGHT_RATIO - SHOULDER_HEIGHT_RATIO) * h * dev[1]
    arm = ARM_REACH * ARM_RATIO * h * dev[2]
    offset = SHOULDER_OFFSET_RATIO * h * dev[3]
    hand = "left" if rng.uniform() < LEFT_HANDED else "right"
    body = BodyModel(shoulder, eye, arm, offset, hand)
    lag = min(LAG_MAX_S, float(LAG_MEDIAN_S * math.exp(rng.normal(0.0, LAG_LOG_SD))))
    return Person(
        seed=int(seed),
        height=h,
        body=body,
        lag_s=lag,
        wobble_deg=_log_uniform(rng, *WOBBLE_DEG),
        wobble_tau_s=float(rng.uniform(*WOBBLE_TAU_S)),
        tremor_deg=float(rng.uniform(*TREMOR_DEG)),
        tremor_hz=float(rng.uniform(*TREMOR_HZ)),
        drift_deg_per_min=float(rng.uniform(-DRIFT_DEG_PER_MIN, DRIFT_DEG_PER_MIN)),
        pitch_bias_deg=float(rng.normal(0.0, PITCH_BIAS_SD_DEG)),
    )


def population(n: int, seed0: int = 0) -> list[Person]:
    """People with seeds seed0 .. seed0 + n - 1."""
    if n < 1:
        raise ValueError(f"people: need at least 1, got {n!r}")
    return [draw_person(s) for s in range(seed0, seed0 + n)]


def parse_people(spec: str | int) -> list[int]:
    """Seeds from a `--people` value: "N" (0..N-1) or "A-B" / "A:B" (A..B inclusive)."""
    text = str(spec).strip()
    for sep in ("-", ":"):
        if sep in text[1:]:
            a, b = text.split(sep, 1)
            lo, hi = int(a), int(b)
            if hi < lo:
                raise ValueError(f"people: empty range {text!r}")
            return list(range(lo, hi + 1))
    n = int(text)
    if n < 1:
        raise ValueError(f"people: need at least 1, got {text!r}")
    return list(range(n))


def deciles(values: Iterable[float], keys: Iterable[float]) -> list[list[float]]:
    """`values` split into ten groups by `keys` (ascending): decile 10 has the largest keys."""
    v, k = np.asarray(list(values), float), np.asarray(list(keys), float)
    order = np.argsort(k, kind="stable")
    return [list(map(float, v[chunk])) for chunk in np.array_split(order, 10)]
