"""A simulated quadrotor: a pure point mass in its odometry frame {R}, stepped with timestamps.

The vehicle tracks its latest position target with a proportional velocity
controller under speed and acceleration limits; it takes off, lands, hovers,
jumps (the ch. 6.4 feedback hop: up over 0.15 s, down over 0.5 s), drains its
battery, shows an LED and can be emergency-stopped (motors off: it falls).

Two positions are kept: the ground truth in {R} (`true_position`) and the
odometry estimate of thesis 4.4.3 (`odometry_position`): at a fixed 30 Hz grid
the odometry adds the true displacement since the previous grid point plus
N(0, sigma^2) noise per axis, so its error is a random walk. `step` reports the
odometry pose. With a `frame` (T_hr as x, y, z, yaw) the true position is also
available in the user frame {H} (`true_position_h`), which is what a simulated
person sees.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from pointd.core.geometry import rot_z, wrap_angle
from pointd.core.types import Battery, FlightState, Led, LedMode, Pose, Setpoint

log = logging.getLogger(__name__)

GRAVITY = 9.81
#: Integration sub-step (s).
MAX_DT = 0.01
#: Jump profile: rise time, fall time (s).
JUMP_UP_S = 0.15
JUMP_DOWN_S = 0.5


class SimRobot:
    """Point-mass quadrotor with odometry drift; see the module docstring."""

    def __init__(
        self,
        position: ArrayLike = (0.0, 0.0, 0.0),
        *,
        yaw: float = 0.0,
        max_speed: float = 1.0,
        max_accel: float = 2.0,
        kp: float = 2.5,
        yaw_rate: float = 2.0,
        odometry_sigma: float = 0.0,
        odometry_hz: float = 30.0,
        jump_height: float = 0.05,
        battery_flight_s: float = 420.0,
        battery_idle_s: float = 7200.0,
        frame: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        seed: int | np.random.Generator | None = 0,
    ) -> None:
        p = np.asarray(position, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError("position: must be finite")
        for name, value in (
            ("max_speed", max_speed),
            ("max_accel", max_accel),
            ("kp", kp),
            ("yaw_rate", yaw_rate),
            ("odometry_hz", odometry_hz),
            ("battery_flight_s", battery_flight_s),
            ("battery_idle_s", battery_idle_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be positive, got {value!r}")
        for name, value in (("odometry_sigma", odometry_sigma), ("jump_height", jump_height)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be >= 0, got {value!r}")
        if len(frame) != 4 or not all(math.isfinite(v) for v in frame):
            raise ValueError("frame: must be four finite numbers (x, y, z, yaw)")
        self.max_speed, self.max_accel, self.kp = float(max_speed), float(max_accel), float(kp)
        self.yaw_rate = float(yaw_rate)
        self.sigma = float(odometry_sigma)
        self.odom_period = 1.0 / odometry_hz
        self.jump_height = float(jump_height)
        self.frame = tuple(float(v) for v in frame)
        self._frame_rot = rot_z(self.frame[3])
        self._flight_drain = 1.0 / battery_flight_s
        self._idle_drain = 1.0 / battery_idle_s
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

        self._pos = p.copy()  # point-mass position (without the jump offset)
        self._vel = np.zeros(3)
        self.yaw = float(wrap_angle(yaw))
        self._yaw_target = self.yaw
        self._target: np.ndarray | None = None
        self._state = FlightState.LANDED
        self._jump_t0: float | None = None
        self._jump_offset = 0.0
        self.battery_fraction = 1.0
        self.led = Led((0, 0, 0), LedMode.OFF)
        self._t: float | None = None
        # Odometry (thesis 4.4.3): estimate and the ground truth at the last grid point.
        self._odom_t: float | None = None
        self._odom_pos = p.copy()
        self._odom_gt = p.copy()

    # -- state -----------------------------------------------------------------------------

    @property
    def time(self) -> float | None:
        """Time of the latest `step`, None before the first."""
        return self._t

    @property
    def flight_state(self) -> FlightState:
        """Current flight state."""
        return self._state

    @property
    def true_position(self) -> np.ndarray:
        """Ground-truth position in {R} (including any jump offset)."""
        return self._pos + np.array([0.0, 0.0, self._jump_offset])

    @property
    def true_position_h(self) -> np.ndarray:
        """Ground-truth position in the user frame {H} via `frame` (p_H = Rz(yaw) p_R + t)."""
        return self._frame_rot @ self.true_position + np.array(self.frame[:3])

    @property
    def odometry_position(self) -> np.ndarray:
        """What the robot believes its position is in {R} (drifting estimate)."""
        return self._odom_pos + (self.true_position - self._odom_gt)

    @property
    def velocity(self) -> np.ndarray:
        """Point-mass velocity in {R}."""
        return self._vel.copy()

    @property
    def target(self) -> np.ndarray | None:
        """The position the controller tracks, None when landed or stopped."""
        return None if self._target is None else self._target.copy()

    @property
    def battery(self) -> Battery:
        """Battery fraction and a nominal LiPo voltage."""
        return Battery(self.battery_fraction, 3.0 + 1.2 * self.battery_fraction)

    @property
    def airborne(self) -> bool:
        """Whether the motors are running under control (taking off, flying, landing)."""
        return self._state in (FlightState.TAKING_OFF, FlightState.FLYING, FlightState.LANDING)

    # -- commands (each returns whether it was accepted) ------------------------------------

    def takeoff(self, t: float, height: float = 1.0) -> bool:
        """Climb to `height` above the current spot; refused unless landed."""
        if self._state != FlightState.LANDED or not (math.isfinite(height) and height > 0):
            return False
        if self.battery_fraction <= 0.02:
            log.info("takeoff refused: battery empty")
            return False
        self._target = np.array([self._pos[0], self._pos[1], float(height)])
        self._state = FlightState.TAKING_OFF
        return True

    def land(self, t: float) -> bool:
        """Descend to the ground below the current position; refused unless airborne."""
        if self._state not in (FlightState.TAKING_OFF, FlightState.FLYING):
            return False
        self._target = np.array([self._pos[0], self._pos[1], 0.0])
        self._state = FlightState.LANDING
        return True

    def hover(self, t: float) -> bool:
        """Hold the current position; refused unless flying (or taking off)."""
        if self._state not in (FlightState.TAKING_OFF, FlightState.FLYING):
            return False
        self._target = self._pos.copy()
        if self._state == FlightState.TAKING_OFF:
            self._state = FlightState.FLYING
        return True

    def setpoint(self, t: float, setpoint: Setpoint) -> bool:
        """Track `setpoint` (position in {R}, optional yaw); refused unless flying."""
        if self._state != FlightState.FLYING:
            return False
        p = np.asarray(setpoint.position, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)):
            return False
        p[2] = max(p[2], 0.0)
        self._target = p
        if setpoint.yaw is not None and math.isfinite(setpoint.yaw):
            self._yaw_target = float(wrap_angle(setpoint.yaw))
        return True

    def jump(self, t: float) -> bool:
        """Start the feedback hop; refused unless flying."""
        if self._state != FlightState.FLYING:
            return False
        self._jump_t0 = float(t)
        return True

    def set_led(self, led: Led) -> None:
        """Show an LED state."""
        self.led = led

    def emergency_stop(self, t: float) -> bool:
        """Motors off: the vehicle falls and stays in EMERGENCY."""
        self._state = FlightState.EMERGENCY
        self._target = None
        self._jump_t0, self._jump_offset = None, 0.0
        return True

    def reset_emergency(self, t: float) -> bool:
        """Motors may start again: back to LANDED once it lies on the ground."""
        if self._state != FlightState.EMERGENCY or self._pos[2] > 0:
            return False
        self._state = FlightState.LANDED
        return True

    # -- dynamics --------------------------------------------------------------------------

    def _jump_profile(self, t: float) -> float:
        if self._jump_t0 is None:
            return 0.0
        dt = t - self._jump_t0
        if dt < 0:
            return 0.0
        if dt < JUMP_UP_S:
            return self.jump_height * dt / JUMP_UP_S
        if dt < JUMP_UP_S + JUMP_DOWN_S:
            return self.jump_height * (1.0 - (dt - JUMP_UP_S) / JUMP_DOWN_S)
        self._jump_t0 = None
        return 0.0

    def _integrate(self, dt: float) -> None:
        if self._state == FlightState.EMERGENCY:
            if self._pos[2] > 0:
                self._vel[2] -= GRAVITY * dt
                self._vel[:2] *= math.exp(-dt)
                self._pos += self._vel * dt
            if self._pos[2] <= 0:
                self._pos[2], self._vel[:] = 0.0, 0.0
            return
        if self._target is None or self._state == FlightState.LANDED:
            self._vel[:] = 0.0
            return
        err = self._target - self._pos
        dist = float(np.linalg.norm(err))
        # Approach speed: proportional near the goal, capped by the speed limit and by
        # what the acceleration limit can still brake from (sqrt profile), so no overshoot.
        speed = min(self.kp * dist, self.max_speed, math.sqrt(1.6 * self.max_accel * dist))
        v_des = err * (speed / dist) if dist > 1e-12 else np.zeros(3)
        dv = v_des - self._vel
        dv_max = self.max_accel * dt
        n = float(np.linalg.norm(dv))
        if n > dv_max:
            dv *= dv_max / n
        self._vel += dv
        self._pos += self._vel * dt
        if self._pos[2] < 0:
            self._pos[2] = 0.0
            self._vel[2] = max(self._vel[2], 0.0)
        yaw_err = math.remainder(self._yaw_target - self.yaw, math.tau)
        yaw_step = max(-self.yaw_rate * dt, min(self.yaw_rate * dt, yaw_err))
        self.yaw = float(wrap_angle(self.yaw + yaw_step))

    def _update_state(self) -> None:
        if self._target is None:
            return
        close = float(np.linalg.norm(self._target - self._pos)) < 0.03
        if self._state == FlightState.TAKING_OFF and close:
            self._state = FlightState.FLYING
        elif self._state == FlightState.LANDING and self._pos[2] < 0.01:
            self._pos[2] = 0.0
            self._vel[:] = 0.0
            self._target = None
            self._state = FlightState.LANDED

    def _drain(self, dt: float) -> None:
        rate = self._flight_drain if self.airborne else self._idle_drain
        self.battery_fraction = max(0.0, self.battery_fraction - rate * dt)
        if self.battery_fraction <= 0.0 and self._state in (
            FlightState.TAKING_OFF,
            FlightState.FLYING,
        ):
            log.warning("battery empty: landing")
            self.land(0.0)

    def _odometry_tick(self, t_grid: float, gt: np.ndarray) -> None:
        noise = self.rng.normal(0.0, self.sigma, 3) if self.sigma > 0 else 0.0
        self._odom_pos = self._odom_pos + (gt - self._odom_gt) + noise
        self._odom_gt = gt.copy()
        self._odom_t = t_grid

    def step(self, t: float) -> Pose:
        """Advance the simulation to `t` (non-decreasing) and return the odometry pose."""
        if not math.isfinite(t):
            raise ValueError("t: must be finite")
        if self._t is None:
            self._t = self._odom_t = float(t)
            self._jump_offset = self._jump_profile(t)
            return self.pose(t)
        if t < self._t:
            raise ValueError(f"t: time went backwards ({t} < {self._t})")
        while self._t < t - 1e-12:
            dt = min(MAX_DT, t - self._t)
            # Stop exactly on odometry grid points so they sample the ground truth there.
            next_grid = self._odom_t + self.odom_period
            if self._t + dt > next_grid - 1e-12:
                dt = max(next_grid - self._t, 0.0)
            self._integrate(dt)
            self._update_state()
            self._drain(dt)
            self._t += dt
            self._jump_offset = self._jump_profile(self._t)
            if self._t >= next_grid - 1e-12:
                self._odometry_tick(next_grid, self.true_position)
        return self.pose(t)

    def pose(self, t: float) -> Pose:
        """The odometry pose at the current state, stamped `t`."""
        p = self.odometry_position
        return Pose(t=t, position=(float(p[0]), float(p[1]), float(p[2])), yaw=self.yaw)
