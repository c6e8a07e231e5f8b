"""The pointing model (thesis 3.1): IMU orientation -> pointing ray in the user frame {H}.

Frames and conventions
----------------------
* {H}: the user frame at the feet, x forward (at the yaw origin), y left, z up.
* A sample's quaternion ``q`` (w, x, y, z) rotates *sensor* axes into the IMU's
  world frame (z up, arbitrary yaw): ``v_world = R(q) @ v_sensor``.
* ``mount`` is the rotation from *arm* axes to *sensor* axes: the arm's long
  axis (arm x, shoulder -> fingertip) expressed in sensor axes is ``mount @ e_x``.
  Identity suits a MetaWear on the wrist with its x along the forearm; the Myo
  preset is a half turn about z because the Myo's forearm axis is its -x.
* ``yaw_offset`` rotates the IMU world frame into {H} about z.

So the arm direction in {H} is ``Rz(yaw_offset) @ R(q) @ mount @ e_x``. Roll
about the arm axis does not change it, which is why roll is ignored.

Body model: the shoulder is ``shoulder_height`` above the feet, the eyes
``shoulder_to_eye`` above the shoulder (vertically aligned, as in the thesis),
and the fingertip ``arm_length`` from the shoulder along the arm. An optional
lateral ``shoulder_offset`` moves the shoulder sideways (to the right for a
right-handed user, i.e. -y); 0 reproduces the thesis model exactly.

The eye-finger ray starts at the eyes and passes through the fingertip; the
shoulder-finger (arm-rooted) ray starts at the shoulder along the arm.

Body from stature (`BodyModel.from_height`): segment lengths as fractions of standing height H
from Drillis & Contini (1966), the table reproduced in Winter, *Biomechanics and Motor Control
of Human Movement* (4th ed. 2009, fig. 4.1): shoulder (acromion) height 0.818 H, eye height
0.936 H, upper arm 0.186 H, forearm 0.146 H, hand 0.108 H, shoulder breadth 0.259 H. The
shoulder-to-fingertip length of a straight arm is then 0.440 H; for the thesis's operator
(head top 1.83 m, 4.4.4) that is 0.81 m against the 0.69 m of eq. 3.13. People point with a
slightly bent elbow and a curled finger, so `ARM_REACH` (0.88: the thesis's 0.69 m over the
0.78 m a straight arm has at the stature its shoulder height of 1.45 m implies) shortens it;
the per-person truth is what body calibration (pointd.core.calibration) fits. `pitch_offset` adds a constant elevation bias
to the arm (radians, up positive): an IMU strapped at a slant, fitted by the same calibration.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from pointd.core.geometry import check_rotation, quat_to_matrix, rot_z, wrap_angle

log = logging.getLogger(__name__)

E_X = np.array([1.0, 0.0, 0.0])

#: Named mounting presets (rotation from arm axes to sensor axes).
MOUNT_PRESETS: dict[str, np.ndarray] = {
    "metawear": np.eye(3),
    "identity": np.eye(3),
    "myo": np.diag([-1.0, -1.0, 1.0]),  # forearm axis is sensor -x: half turn about z
}

MODELS = ("eye-finger", "shoulder-finger")

#: Drillis & Contini (1966) proportions of stature H (see the module docstring).
SHOULDER_HEIGHT_RATIO = 0.818
EYE_HEIGHT_RATIO = 0.936
ARM_RATIO = 0.186 + 0.146 + 0.108
SHOULDER_BREADTH_RATIO = 0.259
#: The pointing shoulder joint's distance from the body's midline: half the shoulder breadth
#: less the joint centre's depth under the acromion (0.19 m at 1.80 m; eq. 3.13 uses 0.18 m).
SHOULDER_OFFSET_RATIO = 0.105
#: A pointing arm's eye-finger reach as a share of its straight shoulder-fingertip length.
ARM_REACH = 0.88


@dataclass(frozen=True)
class BodyModel:
    """Body lengths (metres) of the thesis's minimal kinematic model (fig. 3.1)."""

    shoulder_height: float = 1.45
    shoulder_to_eye: float = 0.25
    arm_length: float = 0.69
    shoulder_offset: float = 0.0
    handedness: str = "right"

    def __post_init__(self) -> None:
        for name in ("shoulder_height", "shoulder_to_eye", "arm_length", "shoulder_offset"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"{name}: must be a finite number, got {value!r}")
        for name in ("shoulder_height", "shoulder_to_eye", "arm_length"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)!r}")
        if self.shoulder_offset < 0:
            raise ValueError(f"shoulder_offset: must be >= 0, got {self.shoulder_offset!r}")
        if self.handedness not in ("right", "left"):
            raise ValueError(f"handedness: must be 'right' or 'left', got {self.handedness!r}")
        # The fingertip must never coincide with the eyes, else the ray is undefined.
        if self.arm_length <= math.hypot(self.shoulder_to_eye, self.shoulder_offset):
            raise ValueError(
                "arm_length: must exceed the shoulder-to-eye distance "
                f"({math.hypot(self.shoulder_to_eye, self.shoulder_offset):.3f} m)"
            )

    @classmethod
    def from_height(
        cls, height: float, handedness: str = "right", **overrides: float
    ) -> BodyModel:
        """The body of a person `height` metres tall from standard proportions (module
        docstring); any of shoulder_height, shoulder_to_eye, arm_length, shoulder_offset in
        `overrides` (not None) replaces the derived value. The lateral shoulder offset is
        derived too: with it 0 (the thesis model), the eye-finger bias of eq. 3.13 changes with
        the bearing and height of the target, and on the simulated population that alone raised
        the median localization head error from 0.05 to 0.31 m (benchmarks/localization.py)."""
        if not (isinstance(height, int | float) and math.isfinite(height) and 0.5 < height < 2.6):
            raise ValueError(f"height: must be a stature in metres (0.5-2.6), got {height!r}")
        derived = {
            "shoulder_height": SHOULDER_HEIGHT_RATIO * height,
            "shoulder_to_eye": (EYE_HEIGHT_RATIO - SHOULDER_HEIGHT_RATIO) * height,
            "arm_length": ARM_REACH * ARM_RATIO * height,
            "shoulder_offset": SHOULDER_OFFSET_RATIO * height,
        }
        for key, value in overrides.items():
            if key not in derived:
                raise ValueError(f"{key}: not a body length")
            if value is not None:
                derived[key] = value
        return cls(**{k: round(float(v), 4) for k, v in derived.items()}, handedness=handedness)

    @property
    def shoulder(self) -> np.ndarray:
        """Shoulder position in {H}, shape (3,)."""
        side = -1.0 if self.handedness == "right" else 1.0
        return np.array([0.0, side * self.shoulder_offset, self.shoulder_height])

    @property
    def eyes(self) -> np.ndarray:
        """Eye midpoint ("cyclops eye") in {H}, shape (3,)."""
        return np.array([0.0, 0.0, self.shoulder_height + self.shoulder_to_eye])


@dataclass(frozen=True, eq=False)  # array fields: compare by identity
class Ray:
    """A half-line: points ``origin + s * direction`` for s >= 0; direction is unit."""

    origin: np.ndarray
    direction: np.ndarray

    def at(self, s: float) -> np.ndarray:
        """The point at distance `s` along the ray."""
        return self.origin + s * self.direction


def mount_rotation(spec: object) -> np.ndarray:
    """Parse a mounting spec into a 3x3 rotation from arm axes to sensor axes.

    Accepts None (identity), a preset name ("metawear", "myo", "identity"), a
    (w, x, y, z) quaternion, or a 3x3 rotation matrix. Raises ValueError otherwise.
    """
    if spec is None:
        return np.eye(3)
    if isinstance(spec, str):
        try:
            return MOUNT_PRESETS[spec.lower()].copy()
        except KeyError:
            raise ValueError(
                f"mount: unknown preset {spec!r} (known: {', '.join(sorted(MOUNT_PRESETS))})"
            ) from None
    try:
        arr = np.asarray(spec, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"mount: cannot interpret {spec!r}") from None
    if arr.shape == (4,):
        return quat_to_matrix(arr)
    if arr.shape == (3, 3):
        return check_rotation(arr)
    raise ValueError(
        f"mount: expected a preset, a quaternion or a 3x3 matrix, got shape {arr.shape}"
    )


class PointingModel:
    """Turns IMU quaternions into pointing rays in {H}; immutable apart from construction."""

    def __init__(
        self,
        body: BodyModel | None = None,
        mount: object = None,
        model: str = "eye-finger",
        yaw_offset: float = 0.0,
        pitch_offset: float = 0.0,
    ) -> None:
        if model not in MODELS:
            raise ValueError(f"model: must be one of {MODELS}, got {model!r}")
        if not math.isfinite(yaw_offset):
            raise ValueError(f"yaw_offset: must be finite, got {yaw_offset!r}")
        if not (math.isfinite(pitch_offset) and abs(pitch_offset) < 0.5):
            raise ValueError(f"pitch_offset: must be within +-0.5 rad, got {pitch_offset!r}")
        self.pitch_offset = float(pitch_offset)
        self.body = body if body is not None else BodyModel()
        self.mount = mount_rotation(mount)
        self.model = model
        self.yaw_offset = float(wrap_angle(yaw_offset))
        # Arm axis in sensor axes, and the full sensor -> {H} yaw rotation.
        self._arm_sensor = self.mount @ E_X
        self._rz = rot_z(self.yaw_offset)

    def __repr__(self) -> str:
        return (
            f"PointingModel(body={self.body!r}, model={self.model!r}, "
            f"yaw_offset={self.yaw_offset:.4f}, pitch_offset={self.pitch_offset:.4f})"
        )

    def arm_directions(self, qs: ArrayLike) -> np.ndarray:
        """Unit arm vectors in {H} for quaternions of shape (..., 4)."""
        R = quat_to_matrix(qs)
        d_world = R @ self._arm_sensor
        d = d_world @ self._rz.T
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        if self.pitch_offset:
            d = _pitched(d, self.pitch_offset)
        return d

    def arm_direction(self, q: ArrayLike) -> np.ndarray:
        """Unit arm vector (shoulder -> fingertip) in {H}, yaw offset applied."""
        return self.arm_directions(np.asarray(q, dtype=float).reshape(4))

    def fingertip(self, q: ArrayLike) -> np.ndarray:
        """Fingertip position in {H}."""
        return self.body.shoulder + self.body.arm_length * self.arm_direction(q)

    def rays(self, qs: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised rays: (N, 4) quaternions -> origins (N, 3), unit directions (N, 3)."""
        arr = np.asarray(qs, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 4:
            raise ValueError(f"expected quaternions of shape (N, 4), got {arr.shape}")
        arm = self.arm_directions(arr)
        if self.model == "shoulder-finger":
            origins = np.broadcast_to(self.body.shoulder, arm.shape).copy()
            return origins, arm
        tips = self.body.shoulder + self.body.arm_length * arm
        v = tips - self.body.eyes
        dirs = v / np.linalg.norm(v, axis=-1, keepdims=True)
        origins = np.broadcast_to(self.body.eyes, dirs.shape).copy()
        return origins, dirs

    def ray(self, q: ArrayLike) -> Ray:
        """The pointing ray for one quaternion; ValueError on a bad quaternion."""
        origins, dirs = self.rays(np.asarray(q, dtype=float).reshape(1, 4))
        return Ray(origins[0], dirs[0])

    def calibrated(self, q: ArrayLike) -> PointingModel:
        """A new model whose yaw offset makes the current arm heading the +x of {H}.

        Raises ValueError if the arm points (almost) straight up or down, where the
        heading is undefined.
        """
        d_world = quat_to_matrix(q) @ self._arm_sensor
        if math.hypot(d_world[0], d_world[1]) < 1e-3:
            raise ValueError("cannot calibrate yaw: the arm is vertical")
        yaw = math.atan2(d_world[1], d_world[0])
        return self.with_yaw_offset(-yaw)

    def with_yaw_offset(self, yaw_offset: float) -> PointingModel:
        """A copy of this model with another yaw offset."""
        return PointingModel(self.body, self.mount, self.model, yaw_offset, self.pitch_offset)

    def with_body(self, body: BodyModel) -> PointingModel:
        """A copy of this model with another body model."""
        return PointingModel(body, self.mount, self.model, self.yaw_offset, self.pitch_offset)

    def with_pitch_offset(self, pitch_offset: float) -> PointingModel:
        """A copy of this model with another pitch offset (radians, up positive)."""
        return PointingModel(self.body, self.mount, self.model, self.yaw_offset, pitch_offset)


def _pitched(d: np.ndarray, pitch: float) -> np.ndarray:
    """Unit vectors (..., 3) with their elevation raised by `pitch`, clamped short of vertical."""
    horiz = np.hypot(d[..., 0], d[..., 1])
    el = np.clip(np.arctan2(d[..., 2], horiz) + pitch, -1.55, 1.55)
    az = np.arctan2(d[..., 1], d[..., 0])
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1)
