"""A simulated person who points with a real (offset-shoulder) eye-finger stance.

`true_arm_quaternion` is the geometry: what the IMU reports when a person with a
given body points at a target the way people really do (fingertip on the
eye-target line, straight arm from a possibly offset shoulder).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from pointd.core.geometry import angle_between, rot_z, rotation_to_quat, unit
from pointd.core.pointing import BodyModel, mount_rotation
from pointd.core.types import ButtonEvent, Sample

log = logging.getLogger(__name__)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def arm_direction_to(body: BodyModel, target: ArrayLike) -> np.ndarray:
    """Unit arm direction (in {H}) that puts the fingertip on the eye-target line.

    Solves |eyes + s u - shoulder| = arm_length for the forward root s > 0, where u
    is the unit eye -> target direction. Raises ValueError if target == eyes.
    """
    u = unit(np.asarray(target, dtype=float) - body.eyes)
    w = body.eyes - body.shoulder
    uw = float(u @ w)
    disc = uw * uw - float(w @ w) + body.arm_length**2  # > 0 since arm_length > |w|
    s = -uw + math.sqrt(disc)
    return (w + s * u) / body.arm_length


def arm_quaternion(
    direction: ArrayLike, mount: object = None, yaw_drift: float = 0.0, roll: float = 0.0
) -> tuple[float, float, float, float]:
    """Quaternion an IMU reports for an arm pointing along `direction` in {H}.

    `yaw_drift` rotates the IMU world frame's heading against {H}; `roll` turns the
    wrist about the arm axis (which the pointing model must ignore).
    """
    return _arm_quaternion(unit(direction), mount_rotation(mount).T, yaw_drift, roll)


def _arm_quaternion(
    d: np.ndarray, mount_t: np.ndarray, yaw_drift: float, roll: float = 0.0
) -> tuple[float, float, float, float]:
    """`arm_quaternion` for a unit `d` and a pre-parsed transposed mount (hot path)."""
    yaw = math.atan2(d[1], d[0])
    pitch = -math.asin(max(-1.0, min(1.0, float(d[2]))))
    arm_to_world = rot_z(yaw_drift + yaw) @ _rot_y(pitch)
    if roll:
        arm_to_world = arm_to_world @ _rot_x(roll)
    return rotation_to_quat(arm_to_world @ mount_t)


def true_arm_quaternion(
    body: BodyModel,
    target: ArrayLike,
    mount: object = None,
    yaw_drift: float = 0.0,
    roll: float = 0.0,
) -> tuple[float, float, float, float]:
    """The (w, x, y, z) quaternion the IMU reports when `body` points at `target` in {H}.

    The arm is straight and the fingertip lies on the eye-target line (eye-finger
    pointing as people do it); the shoulder may be offset sideways. `yaw_drift` adds
    an IMU heading drift (radians). Through ``PointingModel(body)`` the ray hits the
    target exactly; through a model with ``shoulder_offset=0`` it shows the thesis
    model's bias (eq. 3.13).
    """
    return arm_quaternion(arm_direction_to(body, target), mount, yaw_drift, roll)


def _az_el(v: np.ndarray) -> tuple[float, float]:
    return math.atan2(v[1], v[0]), math.atan2(v[2], math.hypot(v[0], v[1]))


def _from_az_el(az: float, el: float) -> np.ndarray:
    return np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])


#: Where a relaxed arm hangs: down, slightly forward.
REST_DIRECTION = np.array([0.15, 0.0, -1.0]) / math.hypot(0.15, 1.0)

INTENTS = ("relax", "point", "follow")
#: Below this perceived speed (m/s) the robot looks settled to the person.
SETTLED_SPEED = 0.1
#: How long robot and arm must look settled before a corrective sub-movement (s).
SETTLE_DWELL_S = 0.3
#: Errors below this (rad) are not worth correcting.
CORRECTION_DEADBAND = math.radians(0.2)
#: Time constant of the person's visual smoothing of the robot position (s).
PERCEPTION_TAU_S = 0.3
#: The arm counts as settled within this angle of where the person wants it (rad).
ARM_SETTLED = math.radians(3.0)


class SimPerson:
    """A simulated operator, pure and stepped with timestamps.

    Usage: choose an intent, then call ``step(t, robot_position_H)`` at the IMU
    rate; it returns the `Sample` the wearable would report. ``button_events(t)``
    returns scheduled button changes that are due.

    Intents (`set_intent` or the shortcuts):

    * ``point_at(target)``: point at a fixed world point in {H}. With
      ``feedback=True`` and a robot position given to `step`, the person corrects
      their aim (an integrator on azimuth and elevation seen from the eyes) so the
      robot reaches the target, as people do with real-time visual feedback
      (thesis 6.4: error to ~0 within 5 s). Without a robot position they keep
      pointing where they believe the target is, and the pointing model's bias
      stays (eq. 3.13).
    * ``follow(point=None)``: track a moving point; with ``point=None`` the robot
      position passed to `step`, else a callable ``t -> (3,) point in {H}``.
    * ``relax()``: arm hangs down.

    The arm is the true eye-finger stance of `body` (which may have an offset
    shoulder), reaches its desired direction through a first-order lag of
    ``lag_s``, carries band-limited tremor (``tremor_deg`` RMS per axis, cutoff
    ``tremor_hz``) and a slow wobble (``wobble_deg`` RMS per axis, correlation time
    ``wobble_tau_s``: the arm drifting off and being brought back), the IMU heading drifts by
    ``drift_deg_per_min`` and a slanted strap adds ``pitch_bias_deg`` to the reported
    elevation. pointd.sim.population draws all of these per person.
    Deterministic for a given `seed`.
    """

    def __init__(
        self,
        body: BodyModel | None = None,
        *,
        mount: object = None,
        lag_s: float = 0.3,
        tremor_deg: float = 0.5,
        tremor_hz: float = 2.0,
        drift_deg_per_min: float = 0.0,
        wobble_deg: float = 0.0,
        wobble_tau_s: float = 0.5,
        pitch_bias_deg: float = 0.0,
        correction_gain: float = 0.8,
        max_correction_deg: float = 30.0,
        seed: int | np.random.Generator | None = 0,
    ) -> None:
        for name, value in (
            ("lag_s", lag_s),
            ("tremor_deg", tremor_deg),
            ("wobble_deg", wobble_deg),
            ("correction_gain", correction_gain),
            ("max_correction_deg", max_correction_deg),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")
        if not (math.isfinite(tremor_hz) and tremor_hz > 0):
            raise ValueError(f"tremor_hz: must be positive, got {tremor_hz!r}")
        if not math.isfinite(drift_deg_per_min):
            raise ValueError("drift_deg_per_min: must be finite")
        if not (math.isfinite(wobble_tau_s) and wobble_tau_s > 0):
            raise ValueError(f"wobble_tau_s: must be positive, got {wobble_tau_s!r}")
        if not (math.isfinite(pitch_bias_deg) and abs(pitch_bias_deg) < 20):
            raise ValueError(f"pitch_bias_deg: must be within +-20, got {pitch_bias_deg!r}")
        self.body = body if body is not None else BodyModel(shoulder_offset=0.18)
        self.mount = mount_rotation(mount)
        self._mount_t = self.mount.T.copy()
        self.lag_s = float(lag_s)
        self.tremor = math.radians(tremor_deg)
        self.tremor_hz = float(tremor_hz)
        self.drift_rate = math.radians(drift_deg_per_min) / 60.0
        self.wobble = math.radians(wobble_deg)
        self.wobble_tau = float(wobble_tau_s)
        self.pitch_bias = math.radians(pitch_bias_deg)
        self._wobble_state = np.zeros(2)
        self.gain = float(correction_gain)
        self.max_correction = math.radians(max_correction_deg)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.intent = "relax"
        self.target: np.ndarray | None = None
        self.feedback = True
        self._follow_fn: object = None
        self._corr = np.zeros(2)  # aim correction (azimuth, elevation), radians
        self._arm: np.ndarray | None = None  # current true arm direction in {H}
        self._tremor_state = np.zeros(2)
        self._t_last: float | None = None
        self._t0: float | None = None
        self._buttons: list[ButtonEvent] = []
        self.last_aim: np.ndarray | None = None
        self._robot_prev: tuple[float, np.ndarray] | None = None
        self._settled_since: float | None = None

    # -- intents ---------------------------------------------------------------------------

    def set_intent(
        self,
        intent: str,
        target: ArrayLike | None = None,
        *,
        feedback: bool = True,
        point: object = None,
    ) -> None:
        """Switch intent: "point" (needs `target`), "follow" (optional `point` callable) or "relax"."""
        if intent not in INTENTS:
            raise ValueError(f"intent: must be one of {INTENTS}, got {intent!r}")
        if intent == "point":
            if target is None:
                raise ValueError("target: required for intent 'point'")
            tgt = np.asarray(target, dtype=float).reshape(3)
            if not np.all(np.isfinite(tgt)) or np.linalg.norm(tgt - self.body.eyes) < 1e-3:
                raise ValueError("target: must be finite and away from the eyes")
            if self.target is None or not np.allclose(tgt, self.target):
                self._corr[:] = 0.0  # a new target: the person starts from their belief
            self.target = tgt
        else:
            self.target = None
            self._corr[:] = 0.0
        if point is not None and not callable(point):
            raise ValueError("point: must be a callable t -> (3,) position in {H}")
        self.intent = intent
        self.feedback = feedback
        self._follow_fn = point

    def point_at(self, target: ArrayLike, feedback: bool = True) -> None:
        """Point at a fixed world point in {H}, correcting from feedback if enabled."""
        self.set_intent("point", target, feedback=feedback)

    def follow(self, point: object = None) -> None:
        """Follow the robot (positions given to `step`) or a callable ``t -> point``."""
        self.set_intent("follow", point=point)

    def relax(self) -> None:
        """Let the arm hang down."""
        self.set_intent("relax")

    # -- buttons ---------------------------------------------------------------------------

    def press(self, t: float, hold_s: float = 0.1, button: int = 0) -> None:
        """Schedule a press at `t` and its release `hold_s` later."""
        self.hold(t, t + hold_s, button)

    def hold(self, t_press: float, t_release: float | None, button: int = 0) -> None:
        """Schedule a press at `t_press` and (unless None) a release at `t_release`."""
        self._buttons.append(ButtonEvent(t_press, True, button))
        if t_release is not None:
            if t_release < t_press:
                raise ValueError("t_release: must not be before t_press")
            self._buttons.append(ButtonEvent(t_release, False, button))
        self._buttons.sort(key=lambda e: e.t)

    def release(self, t: float, button: int = 0) -> None:
        """Schedule a release at `t`."""
        self._buttons.append(ButtonEvent(t, False, button))
        self._buttons.sort(key=lambda e: e.t)

    def button_events(self, t: float) -> list[ButtonEvent]:
        """Scheduled button events with time <= t, in order (each returned once)."""
        due = [e for e in self._buttons if e.t <= t]
        self._buttons = [e for e in self._buttons if e.t > t]
        return due

    # -- stepping --------------------------------------------------------------------------

    def yaw_drift(self, t: float) -> float:
        """IMU heading drift (radians) accumulated since the first step."""
        return 0.0 if self._t0 is None else self.drift_rate * (t - self._t0)

    def _aim_point(self, t: float, robot: np.ndarray | None) -> np.ndarray | None:
        if self.intent == "point":
            return self.target
        if self.intent == "follow":
            if self._follow_fn is not None:
                return np.asarray(self._follow_fn(t), dtype=float).reshape(3)  # type: ignore[operator]
            return robot
        return None

    def _track_robot(self, t: float, robot: np.ndarray | None) -> None:
        """Perceived robot motion: smoothed position, speed, and since when it looks settled."""
        if robot is None:
            self._robot_prev, self._settled_since = None, None
            return
        if self._robot_prev is None:
            self._robot_prev, self._settled_since = (t, robot.copy()), t
            return
        dt = t - self._robot_prev[0]
        if dt <= 0:
            return
        # People see motion, not jitter: smooth the position, then differentiate.
        a = 1.0 - math.exp(-dt / PERCEPTION_TAU_S)
        smoothed = self._robot_prev[1] + a * (robot - self._robot_prev[1])
        speed = float(np.linalg.norm(smoothed - self._robot_prev[1])) / dt
        if speed >= SETTLED_SPEED:
            self._settled_since = None
        elif self._settled_since is None:
            self._settled_since = t
        self._robot_prev = (t, smoothed)

    def _correct(self, t: float, robot: np.ndarray | None, arm_error: float) -> None:
        """Corrective sub-movements from visual feedback.

        Once the robot and the arm have both looked settled for `SETTLE_DWELL_S`,
        the person shifts their aim (azimuth and elevation seen from the eyes) by
        `correction_gain` times the angle from the robot to the target, then waits
        for things to settle again. With the default gain the residual shrinks
        five-fold per sub-movement, reaching ~0 within a few seconds (thesis 6.4).
        """
        if self.intent != "point" or not self.feedback or robot is None or self.target is None:
            return
        if arm_error > ARM_SETTLED or self._settled_since is None:
            return
        if t - self._settled_since < SETTLE_DWELL_S:
            return
        eyes = self.body.eyes
        to_robot, to_target = robot - eyes, self.target - eyes
        if np.linalg.norm(to_robot) < 1e-3:
            return
        az_r, el_r = _az_el(to_robot)
        az_t, el_t = _az_el(to_target)
        err = np.array([math.remainder(az_t - az_r, math.tau), el_t - el_r])
        if float(np.max(np.abs(err))) < CORRECTION_DEADBAND:
            return
        self._corr = np.clip(
            self._corr + self.gain * err, -self.max_correction, self.max_correction
        )
        self._settled_since = None  # watch the effect before correcting again

    def _desired_direction(self, aim: np.ndarray | None) -> np.ndarray:
        if aim is None:
            self.last_aim = None
            return REST_DIRECTION
        to_aim = aim - self.body.eyes
        dist = float(np.linalg.norm(to_aim))
        if dist < 1e-3:
            self.last_aim = None
            return REST_DIRECTION
        az, el = _az_el(to_aim)
        el = max(-1.5, min(1.5, el + self._corr[1]))
        point = self.body.eyes + dist * _from_az_el(az + self._corr[0], el)
        self.last_aim = point
        return arm_direction_to(self.body, point)

    def _advance_tremor(self, dt: float) -> np.ndarray:
        if self.tremor == 0.0:
            return self._tremor_state
        a = math.exp(-dt * math.tau * self.tremor_hz)
        noise = self.rng.standard_normal(2)
        self._tremor_state = a * self._tremor_state + math.sqrt(1 - a * a) * self.tremor * noise
        return self._tremor_state

    def _advance_wobble(self, dt: float) -> np.ndarray:
        if self.wobble == 0.0:
            return self._wobble_state
        if self._t_last is None:  # start in the stationary distribution
            self._wobble_state = self.wobble * self.rng.standard_normal(2)
            return self._wobble_state
        a = math.exp(-dt / self.wobble_tau)
        noise = self.rng.standard_normal(2)
        self._wobble_state = a * self._wobble_state + math.sqrt(1 - a * a) * self.wobble * noise
        return self._wobble_state

    def step(self, t: float, robot_position_H: ArrayLike | None = None) -> Sample:
        """Advance to time `t` (seconds, non-decreasing) and return the IMU sample.

        `robot_position_H` is where the person sees the robot (true position in
        {H}); it drives the follow intent and the closed-loop correction.
        """
        if not math.isfinite(t):
            raise ValueError("t: must be finite")
        if self._t_last is not None and t < self._t_last:
            raise ValueError(f"t: time went backwards ({t} < {self._t_last})")
        robot = None if robot_position_H is None else np.asarray(robot_position_H, float).reshape(3)
        if robot is not None and not np.all(np.isfinite(robot)):
            robot = None
        dt = 0.0 if self._t_last is None else t - self._t_last
        if self._t0 is None:
            self._t0 = t
        self._track_robot(t, robot)
        aim = self._aim_point(t, robot)
        desired = self._desired_direction(aim)
        if self._arm is not None:
            before = self._corr.copy()
            self._correct(t, robot, float(angle_between(desired, self._arm)))
            if not np.array_equal(before, self._corr):
                desired = self._desired_direction(aim)
        if self._arm is None or self.lag_s == 0.0:
            self._arm = desired
        else:
            alpha = 1.0 - math.exp(-dt / self.lag_s)
            blended = self._arm + alpha * (desired - self._arm)
            n = float(np.linalg.norm(blended))
            self._arm = blended / n if n > 1e-9 else desired
        az, el = _az_el(self._arm)
        jitter = self._advance_tremor(dt) + self._advance_wobble(dt)
        el_shown = el + jitter[1] + self.pitch_bias
        shown = _from_az_el(az + jitter[0], max(-1.55, min(1.55, el_shown)))
        self._t_last = t
        q = _arm_quaternion(shown, self._mount_t, self.yaw_drift(t))
        return Sample(t=t, q=q)

    @property
    def arm_direction(self) -> np.ndarray | None:
        """The true (tremor-free) arm direction in {H}, None before the first step."""
        return None if self._arm is None else self._arm.copy()
