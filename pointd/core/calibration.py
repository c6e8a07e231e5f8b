"""Body calibration: fit a user's pointing model to a few robot positions they pointed at.

The user points at a robot that hovers, in turn, at 3-5 positions of known place in {H} (its
frame known from localization or configuration). Each position gives the arm's mean direction
in the IMU's world frame once arm and robot have settled. The fit adjusts what the stature
alone cannot know (pointd.core.pointing):

* the yaw origin (the IMU heading that is {H}'s +x), free;
* a pitch bias (a slanted strap), prior sd `PITCH_PRIOR_DEG`;
* the eye height, where the ray starts: prior sd `EYE_PRIOR_M` around the configured one
  (0.936 x stature, Drillis & Contini 1966; the sd is that of the stature of one sex, ANSUR II,
  so a user who never gave their height is still pulled toward the default);
* the body proportions that set the eye-finger ray's direction: with the arm length kept,
  the ray's direction depends only on shoulder_to_eye / arm_length and
  shoulder_offset / arm_length; each gets a Gaussian prior around the configured body (sd
  `RATIO_PRIOR_SD`: a few times the population's individual spread, so points decide), the
  offset around the population's (SHOULDER_OFFSET_RATIO of stature over the arm's
  ARM_REACH x ARM_RATIO) when none is configured: with the thesis model's 0 the yaw origin
  alone would absorb the eq. 3.13 bias, which it does only at one bearing.

Maximum a posteriori by scipy's least_squares on the angular residuals (two tangent components
per position, in units of `POINT_SD_DEG`: how far a 1.5 s average of a settled arm strays from
where the person means, wobble and the model's remaining error together). The result reports the mean angle before (configured model), after
(fitted, in sample) and held out (each position predicted by a fit to the others), and is
`improved` only if the held-out mean angle is below the one before: a fit that would only
explain its own points is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from pointd.core.geometry import quat_to_matrix, wrap_angle
from pointd.core.pointing import (
    ARM_RATIO,
    ARM_REACH,
    E_X,
    SHOULDER_OFFSET_RATIO,
    BodyModel,
    PointingModel,
    _pitched,
)

MIN_POINTS = 3
POINT_SD_DEG = 1.0
PITCH_PRIOR_DEG = 5.0
EYE_PRIOR_M = 0.07
RATIO_PRIOR_SD = (0.08, 0.12)  # shoulder_to_eye / arm, shoulder_offset / arm
RATIO_BOUNDS = ((0.05, 0.6), (0.0, 0.5))
POPULATION_OFFSET_RATIO = SHOULDER_OFFSET_RATIO / (ARM_REACH * ARM_RATIO)


@dataclass(frozen=True)
class BodyCalibration:
    """A fitted pointing model and the evidence for it (angles in degrees)."""

    yaw_offset: float  # rad, the model's yaw origin
    pitch_offset: float  # rad
    body: BodyModel
    points: int
    before_deg: float
    after_deg: float
    held_out_deg: float

    @property
    def improved(self) -> bool:
        """Whether the fit predicts positions it did not see better than the model before."""
        return self.held_out_deg < self.before_deg

    def apply(self, model: PointingModel) -> PointingModel:
        """`model` with this calibration's body, yaw origin and pitch bias."""
        return PointingModel(self.body, model.mount, model.model, self.yaw_offset, self.pitch_offset)

    def to_dict(self) -> dict:
        """JSON-able form (what the state directory stores)."""
        b = self.body
        return {
            "yaw_offset_deg": math.degrees(self.yaw_offset),
            "pitch_offset_deg": math.degrees(self.pitch_offset),
            "body": {
                "shoulder_height": b.shoulder_height,
                "shoulder_to_eye": b.shoulder_to_eye,
                "arm_length": b.arm_length,
                "shoulder_offset": b.shoulder_offset,
                "handedness": b.handedness,
            },
            "points": self.points,
            "before_deg": self.before_deg,
            "after_deg": self.after_deg,
            "held_out_deg": self.held_out_deg,
        }

    @classmethod
    def from_dict(cls, data: dict) -> BodyCalibration:
        """Inverse of to_dict; ValueError (naming the key) on anything malformed."""
        try:
            body = BodyModel(**dict(data["body"]))
            return cls(
                math.radians(float(data["yaw_offset_deg"])),
                math.radians(float(data["pitch_offset_deg"])),
                body,
                int(data["points"]),
                float(data["before_deg"]),
                float(data["after_deg"]),
                float(data["held_out_deg"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"calibration: missing or malformed {exc}") from None


def arm_world(model: PointingModel, qs: ArrayLike) -> NDArray[np.float64]:
    """Mean unit arm direction in the IMU's world frame (no yaw or pitch applied) of samples."""
    q = np.asarray(qs, dtype=float).reshape(-1, 4)
    d = quat_to_matrix(q) @ (model.mount @ E_X)
    m = d.mean(axis=0)
    return m / np.linalg.norm(m)


def _tangent(ray: NDArray, to_target: NDArray) -> NDArray:
    """Two angular components (rad) of the target direction seen from the ray: az, el."""
    az_r, az_t = np.arctan2(ray[:, 1], ray[:, 0]), np.arctan2(to_target[:, 1], to_target[:, 0])
    el_r = np.arctan2(ray[:, 2], np.hypot(ray[:, 0], ray[:, 1]))
    el_t = np.arctan2(to_target[:, 2], np.hypot(to_target[:, 0], to_target[:, 1]))
    daz = np.remainder(az_t - az_r + math.pi, 2 * math.pi) - math.pi
    return np.column_stack([daz * np.cos(0.5 * (el_r + el_t)), el_t - el_r])


class _Fit:
    def __init__(self, model: PointingModel, arms: NDArray, targets: NDArray) -> None:
        self.model, self.arms, self.targets = model, arms, targets
        b = model.body
        self.eye_height = b.shoulder_height + b.shoulder_to_eye
        self.arm = b.arm_length
        self.side = -1.0 if b.handedness == "right" else 1.0
        offset = b.shoulder_offset / self.arm if b.shoulder_offset > 0 else POPULATION_OFFSET_RATIO
        self.prior = np.array([b.shoulder_to_eye / self.arm, offset])
        self.configured = np.array([b.shoulder_to_eye / self.arm, b.shoulder_offset / self.arm])
        self.body_free = model.model == "eye-finger"

    def rays(self, x: NDArray, arms: NDArray) -> tuple[NDArray, NDArray]:
        yaw, pitch, re, ro, eye_h = x
        c, s = math.cos(yaw), math.sin(yaw)
        a = arms @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
        a = _pitched(a, pitch) if pitch else a
        eyes = np.array([0.0, 0.0, eye_h])
        if not self.body_free:
            shoulder = self.model.body.shoulder
            return np.broadcast_to(shoulder, a.shape), a
        d = a + np.array([0.0, self.side * ro, -re])  # (tip - eyes) / arm length
        return np.broadcast_to(eyes, a.shape), d / np.linalg.norm(d, axis=1, keepdims=True)

    def residuals(self, x: NDArray, idx: NDArray) -> NDArray:
        o, d = self.rays(x, self.arms[idx])
        r = _tangent(d, self.targets[idx] - o).ravel() / math.radians(POINT_SD_DEG)
        prior = [x[1] / math.radians(PITCH_PRIOR_DEG)]
        if self.body_free:
            prior += list((x[2:4] - self.prior) / np.array(RATIO_PRIOR_SD))
            prior.append((x[4] - self.eye_height) / EYE_PRIOR_M)
        return np.concatenate([r, prior])

    def solve(self, idx: NDArray, x0: NDArray) -> NDArray:
        lo = [-np.inf, -0.4, RATIO_BOUNDS[0][0], RATIO_BOUNDS[1][0], 0.8 * self.eye_height]
        hi = [np.inf, 0.4, RATIO_BOUNDS[0][1], RATIO_BOUNDS[1][1], 1.2 * self.eye_height]
        x0 = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
        if not self.body_free:
            lo[2:], hi[2:] = list(x0[2:] - 1e-9), list(x0[2:] + 1e-9)
        return least_squares(self.residuals, x0, bounds=(lo, hi), args=(idx,)).x

    def mean_angle(self, x: NDArray, idx: NDArray) -> float:
        o, d = self.rays(x, self.arms[idx])
        v = self.targets[idx] - o
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        return float(np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", d, v), -1, 1))).mean())


def fit_body(model: PointingModel, arms_world: ArrayLike, targets_h: ArrayLike) -> BodyCalibration:
    """Fit `model` to arm directions (K,3, IMU world frame, see arm_world) pointing at targets
    (K,3, in {H}); K >= MIN_POINTS. See the module docstring."""
    arms = np.asarray(arms_world, dtype=float).reshape(-1, 3)
    targets = np.asarray(targets_h, dtype=float).reshape(-1, 3)
    if len(arms) != len(targets):
        raise ValueError(f"{len(arms)} arm directions for {len(targets)} targets")
    if len(arms) < MIN_POINTS:
        raise ValueError(f"need at least {MIN_POINTS} calibration points, got {len(arms)}")
    if not (np.all(np.isfinite(arms)) and np.all(np.isfinite(targets))):
        raise ValueError("calibration points must be finite")
    fit = _Fit(model, arms / np.linalg.norm(arms, axis=1, keepdims=True), targets)
    every = np.arange(len(arms))
    start = [model.yaw_offset, model.pitch_offset]
    before = fit.mean_angle(np.array([*start, *fit.configured, fit.eye_height]), every)
    x = fit.solve(every, np.array([*start, *fit.prior, fit.eye_height]))
    after = fit.mean_angle(x, every)
    held = [fit.mean_angle(fit.solve(np.delete(every, k), x), np.array([k])) for k in every]
    re, ro, eye_h = (x[2], x[3], x[4]) if fit.body_free else (*fit.configured, fit.eye_height)
    b = model.body
    body = BodyModel(
        shoulder_height=round(float(eye_h - re * fit.arm), 4),
        shoulder_to_eye=round(float(re * fit.arm), 4),
        arm_length=b.arm_length,
        shoulder_offset=round(float(ro * fit.arm), 4),
        handedness=b.handedness,
    )
    return BodyCalibration(
        float(wrap_angle(x[0])),
        float(x[1]),
        body,
        len(arms),
        before,
        after,
        float(np.mean(held)),
    )
