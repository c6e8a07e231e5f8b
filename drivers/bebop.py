"""Parrot Bebop 2 robot driver over ARSDK3 (asyncio, no Parrot SDK).

The Bebop has no position setpoint, so the driver closes the position loop itself:
`PositionController` turns the target position in {R} into PCMD roll/pitch/yaw/gaz percentages
in the drone's body frame, streamed at 20 Hz. Its feedback is the drone's own odometry
(`Odometry`: integration of SpeedChanged, altitude from AltitudeChanged, heading and tilt from
AttitudeChanged) or an external pose source. Real airframes differ (drag, tilt lag, odometry
age, wind, battery), so the loop learns the tilt lag, odometry age and tilt authority from the
attitude the drone reports (`LagIdentifier`) and the wind and drag error from its speed, and
predicts the late odometry to now; benchmarks/robots_bebop_family.py checks it across the
family (drag 0.3-0.8 /s, tilt lag 0.08-0.3 s, 5-10 Hz odometry 0-0.2 s late, 0-2 m/s wind,
a sagging battery). PCMD percentages are of the settings the drone echoes as applied.

Frames: the drone reports NED (x north, y east, z down, yaw clockwise from north). {R} is ENU:
x east, y north, z up, yaw counter-clockwise from east; `ned_to_enu` is the one conversion.

`[[robots]]` options (kind = "bebop"; `frame` is the runtime's and ignored here):
  uri                       drone address, "192.168.42.1" or "host:discovery_port"
  discovery_port            TCP port of the JSON handshake (44444)
  d2c_port                  local UDP port we receive on (0 = any free port)
  takeoff_height            default height in m for takeoff(height<=0) (1.0)
  max_altitude, max_distance        safety settings in m sent at connect (3.0, 10.0)
  no_fly_over_max_distance  bool sent at connect (true)
  return_home_delay         s before return-home on link loss, sent at connect (60)
  max_tilt_deg, max_vertical_speed, max_rotation_speed_deg   PCMD scaling, sent at connect
                            (25 deg, 1.0 m/s, 100 deg/s); PCMD is scaled by what the drone
                            echoes back as applied (*Changed current), not by the request
  max_speed, max_climb      controller limits in m/s (1.0, 0.8)
  kp, kd, kp_z, kp_yaw      controller gains (1.5 1/s, 4.0 1/s, 1.5 1/s, 1.5 1/s)
  brake                     m/s^2 braking of the sqrt position law (1.0)
  model_drag                1/s drag fed forward before the fit corrects it (0.55)
  model_tilt_tau_s, model_latency_s   tilt lag and odometry age assumed until the attitude
                            reports have taught them (0.3 s, 0.3 s: the slow end of the family)
  adapt_memory_s            s memory of that fit (10; 0 = keep the assumed values)
  lead_tau_s                s tilt lag left after the command leads the learnt one (0.1; 0 = off)
  wind_tau_s                s memory of the wind and drag fit (5; 0 = off)
  pcmd_rate_hz              PCMD stream rate (20)
  link_stale_s, link_lost_s no traffic for this long: STALE (stop streaming) / reconnect (0.5, 3)
  ack_timeout_s, ack_retries   acknowledged command retry policy (0.15, 5); Emergency is
                            repeated every 0.1 s until acknowledged or the link is lost
  command_timeout_s         how long takeoff/land may take (10)
  jump_height               m of the feedback hop (0.06)
  reconnect_max_s           cap of the reconnect backoff (5)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

from drivers import arsdk
from pointd.core.types import (
    Battery,
    FlightState,
    Led,
    LinkState,
    LinkStatus,
    Pose,
    Setpoint,
    Vec3,
)
from pointd.runtime.devices import DeviceError, DeviceTimeout, RobotSink, honour_cancellation

log = logging.getLogger(__name__)
GRAVITY = 9.81


# --- pure core: frames, odometry, controller ---------------------------------------------------
def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def ned_to_enu(v: Vec3) -> Vec3:
    """Convert a NED vector (north, east, down) to ENU (east, north, up)."""
    return (v[1], v[0], -v[2])


def ned_yaw_to_enu(yaw_ned: float) -> float:
    """Heading clockwise from north -> yaw counter-clockwise from east."""
    return wrap_angle(math.pi / 2 - yaw_ned)


class Odometry:
    """Dead reckoning from the drone's own state events, in {R} (ENU, origin at first fix).

    Pure: every update takes its timestamp. Horizontal position integrates SpeedChanged
    (trapezoid between consecutive speeds); z is AltitudeChanged (above take-off point).
    """

    def __init__(self, max_gap: float = 0.6) -> None:
        self.max_gap = max_gap
        self.position: list[float] = [0.0, 0.0, 0.0]
        self.velocity: Vec3 = (0.0, 0.0, 0.0)
        self.yaw = 0.0
        self.t: float | None = None
        self.tilt: tuple[float, float] | None = None

    def on_speed(self, t: float, speed_ned: Vec3) -> None:
        """Integrate a SpeedChanged event received at time t."""
        v = ned_to_enu(speed_ned)
        if self.t is not None and 0.0 < t - self.t <= self.max_gap:  # never across a link gap
            dt = t - self.t
            self.position[0] += 0.5 * (self.velocity[0] + v[0]) * dt
            self.position[1] += 0.5 * (self.velocity[1] + v[1]) * dt
        self.velocity = v
        self.t = t

    def on_altitude(self, altitude: float) -> None:
        """Take z from AltitudeChanged (metres above take-off)."""
        self.position[2] = altitude

    def on_attitude(
        self, yaw_ned: float, roll: float | None = None, pitch: float | None = None
    ) -> None:
        """Take the heading from AttitudeChanged, and the tilt the drone reports (roll right
        wing down, pitch nose up, rad) as `tilt` = (roll, forward pitch)."""
        self.yaw = ned_yaw_to_enu(yaw_ned)
        if roll is not None and pitch is not None:
            self.tilt = (roll, -pitch)

    def predict(self, t: float) -> Vec3:
        """Position extrapolated to time t with the last velocity (at most 0.5 s ahead)."""
        dt = 0.0 if self.t is None else max(0.0, min(t - self.t, 0.5))
        p = self.position
        return (
            p[0] + self.velocity[0] * dt,
            p[1] + self.velocity[1] * dt,
            p[2] + self.velocity[2] * dt,
        )

    def pose(self) -> Pose:
        """The latest pose at the time of the last speed update."""
        return Pose(self.t or 0.0, (self.position[0], self.position[1], self.position[2]), self.yaw)


@dataclass(frozen=True, slots=True)
class Pcmd:
    """One PCMD: flag (use roll/pitch), roll/pitch/yaw/gaz in percent [-100, 100]."""

    flag: int = 0
    roll: int = 0
    pitch: int = 0
    yaw: int = 0
    gaz: int = 0


HOVER = Pcmd()


@dataclass(frozen=True, slots=True)
class ControlParams:
    """Gains and limits of the position controller, and the drone's PCMD scaling."""

    kp: float = 1.0  # 1/s: position error -> desired speed
    kd: float = 1.6  # 1/s: speed error -> acceleration
    kp_z: float = 1.5
    kp_yaw: float = 1.5
    max_speed: float = 1.0  # m/s horizontal
    max_climb: float = 0.8  # m/s vertical
    max_tilt: float = math.radians(15.0)  # rad at 100 % roll/pitch (MaxTilt)
    max_vertical_speed: float = 1.0  # m/s at 100 % gaz (MaxVerticalSpeed)
    max_rotation_speed: float = math.radians(100.0)  # rad/s at 100 % yaw (MaxRotationSpeed)
    # PositionController only (see there; position_control keeps the PD law above). The
    # assumed lag and age are the slow end of the family: until the attitude reports teach
    # the real ones, over-predicting the lag is safer than under-predicting it.
    a_dec: float = 1.0  # m/s^2 braking of the sqrt position law; 0 = linear kp law
    drag: float = 0.55  # 1/s linear drag fed forward
    tilt_tau: float = 0.3  # s commanded -> actual tilt
    latency: float = 0.3  # s age of an odometry event when it arrives
    t_dob: float = 5.0  # s time constant of the disturbance (wind) estimate; 0 = off
    dob_limit: float = 2.0  # m/s^2 largest disturbance it compensates (2 m/s wind at 1 /s)
    lag_memory: float = 10.0  # s memory of the tilt lag / age / authority fit; 0 = off
    lead_tau: float = 0.1  # s tilt lag left after the lead; 0 = no lead


def _pct(value: float) -> int:
    return int(round(max(-100.0, min(100.0, value))))


def position_control(
    position: Vec3,
    velocity: Vec3,
    yaw: float,
    target: Vec3,
    params: ControlParams,
    target_yaw: float | None = None,
    target_velocity: Vec3 | None = None,
) -> Pcmd:
    """PD position controller in {R} -> PCMD in the drone's body frame, with limits.

    Desired horizontal speed = kp * error (+ feed-forward), clipped to max_speed; the speed error
    times kd is the wanted acceleration, turned into a tilt (tan(tilt) = a / g) in the body frame
    (pitch forward, roll right) and scaled by MaxTilt. Climb is kp_z * dz as a gaz percentage of
    MaxVerticalSpeed; yaw rate kp_yaw * heading error (PCMD yaw is clockwise-positive).
    """
    ff = target_velocity or (0.0, 0.0, 0.0)
    vx = params.kp * (target[0] - position[0]) + ff[0]
    vy = params.kp * (target[1] - position[1]) + ff[1]
    speed = math.hypot(vx, vy)
    if speed > params.max_speed:
        vx, vy = vx * params.max_speed / speed, vy * params.max_speed / speed
    ax = params.kd * (vx - velocity[0])
    ay = params.kd * (vy - velocity[1])
    c, s = math.cos(yaw), math.sin(yaw)
    forward = c * ax + s * ay
    right = s * ax - c * ay
    pitch = math.atan2(forward, GRAVITY) / params.max_tilt * 100.0
    roll = math.atan2(right, GRAVITY) / params.max_tilt * 100.0
    vz = params.kp_z * (target[2] - position[2]) + ff[2]
    vz = max(-params.max_climb, min(params.max_climb, vz))
    gaz = vz / params.max_vertical_speed * 100.0
    yaw_pct = 0.0
    if target_yaw is not None:
        rate = params.kp_yaw * wrap_angle(target_yaw - yaw)
        yaw_pct = -rate / params.max_rotation_speed * 100.0
    return Pcmd(1, _pct(roll), _pct(pitch), _pct(yaw_pct), _pct(gaz))


def sqrt_speed(error: float, kp: float, a_dec: float) -> float:
    """Speed towards a target `error` m away: kp * error near it, and beyond a / kp^2 the speed
    from which braking at a_dec stops on it (ArduPilot AC_PosControl's sqrt_controller)."""
    if a_dec <= 0.0:
        return kp * error
    linear = a_dec / (kp * kp)
    if error <= linear:
        return kp * error
    return math.sqrt(2.0 * a_dec * (error - linear / 2.0))


TAU_CANDIDATES = (0.08, 0.12, 0.18, 0.26, 0.38)  # s, commanded -> reported tilt
LATENCY_CANDIDATES = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3)  # s, age of a report on arrival
Accel = tuple[float, float]


TAKEOVER_SPEED = 0.2  # m/s: slower than this the drone's own lean is taken as the wind
TAKEOVER_WEIGHT = 10  # that lean counts as this many speed-change measurements
DRAG_PRIOR = 10.0  # (m/s)^2: speed variation the drag fit needs before it moves off the model


def _solve3(m: list[list[float]], b: list[float]) -> tuple[float, float, float]:
    """Solve a 3x3 linear system (Cramer's rule; the caller keeps it well conditioned)."""

    def det(a: list[list[float]]) -> float:
        return (
            a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
        )

    d = det(m)
    if abs(d) < 1e-12:
        return (0.0, 0.0, 0.0)
    out = []
    for k in range(3):
        mk = [[b[i] if j == k else m[i][j] for j in range(3)] for i in range(3)]
        out.append(det(mk) / d)
    return (out[0], out[1], out[2])


class LagIdentifier:
    """Which tilt lag and report age explain the tilt the drone reports (pure).

    A bank of first-order models of the commanded tilt (one per `TAU_CANDIDATES`), each read
    `LATENCY_CANDIDATES` earlier, is compared with the tilt in AttitudeChanged (as the
    acceleration it gives, in {R}) by least squares with forgetting: the changes between
    reports pick the lag and age (`tau`, `latency`), the levels give the `authority` (tilt
    reached / commanded: < 1 with a sagging battery). Until the commands have varied enough
    (a still hover, a steady lean into the wind do not), it keeps the prior values.
    """

    EXCITATION = 2.0  # (m/s^2)^2 of summed changes before the lag fit is trusted
    LEVEL = 0.05  # (m/s^2)^2 prior weight pulling the authority towards 1

    def __init__(self, memory: float, tau: float, latency: float) -> None:
        self.memory = memory
        self.tau, self.latency, self.authority = tau, latency, 1.0
        self.index = min(range(len(TAU_CANDIDATES)), key=lambda j: abs(TAU_CANDIDATES[j] - tau))
        self._lat_index = min(
            range(len(LATENCY_CANDIDATES)), key=lambda i: abs(LATENCY_CANDIDATES[i] - latency)
        )
        n = len(TAU_CANDIDATES) * len(LATENCY_CANDIDATES)
        self._smp, self._spp = [0.0] * n, [0.0] * n  # levels
        self._dmp, self._dpp = [0.0] * n, [0.0] * n  # changes
        self._dmm = 0.0
        self._t_obs: float | None = None
        self._prev: tuple[Accel, list[Accel]] | None = None
        self.restart()

    def restart(self) -> None:
        """Commands stopped (the drone held itself): forget the command history."""
        self.filtered: list[Accel] = [(0.0, 0.0)] * len(TAU_CANDIDATES)
        self.history: list[tuple[float, list[Accel]]] = []
        self._sent: Accel = (0.0, 0.0)
        self._prev = None

    def advance(self, t: float, dt: float) -> None:
        """Run the model bank over dt with the command held since the last tick."""
        sx, sy = self._sent
        out = []
        for tau, (fx, fy) in zip(TAU_CANDIDATES, self.filtered, strict=True):
            k = 1.0 - math.exp(-dt / tau)
            out.append((fx + (sx - fx) * k, fy + (sy - fy) * k))
        self.filtered = out
        self.history.append((t, out))
        while self.history and self.history[0][0] < t - 1.5:
            self.history.pop(0)

    def sent(self, accel: Accel) -> None:
        """The acceleration just commanded (held until the next tick)."""
        self._sent = accel

    def seed(self, accel: Accel) -> None:
        """Start the model bank from a tilt already held (the drone's own hover)."""
        self.filtered = [accel] * len(TAU_CANDIDATES)
        self._sent = accel

    def model(self) -> Accel:
        """The modelled actual acceleration now (authority included)."""
        fx, fy = self.filtered[self.index]
        return (self.authority * fx, self.authority * fy)

    def observe(self, t_rx: float, reported: Accel) -> None:
        """Fold in one reported tilt received at t_rx."""
        if self.memory <= 0.0 or not self.history:
            return
        if t_rx - LATENCY_CANDIDATES[-1] < self.history[0][0]:
            return  # not enough command history to compare with
        forget = 1.0
        if self._t_obs is not None:
            forget = math.exp(-max(0.0, t_rx - self._t_obs) / self.memory)
        self._t_obs = t_rx
        nt = len(TAU_CANDIDATES)
        now = [p for lat in LATENCY_CANDIDATES for p in self._at(t_rx - lat)]
        mx, my = reported
        prev = self._prev
        self._prev = (reported, now)
        for n, (px, py) in enumerate(now):
            self._smp[n] = forget * self._smp[n] + mx * px + my * py
            self._spp[n] = forget * self._spp[n] + px * px + py * py
        if prev is not None:
            (qx, qy), before = prev
            dx, dy = mx - qx, my - qy
            self._dmm = forget * self._dmm + dx * dx + dy * dy
            for n, ((px, py), (bx, by)) in enumerate(zip(now, before, strict=True)):
                ex, ey = px - bx, py - by
                self._dmp[n] = forget * self._dmp[n] + dx * ex + dy * ey
                self._dpp[n] = forget * self._dpp[n] + ex * ex + ey * ey
        best, best_res = self._lat_index * nt + self.index, math.inf
        for n in range(len(now)):
            if self._dpp[n] < self.EXCITATION:
                continue
            k = self._gain(n)
            res = self._dmm - 2.0 * k * self._dmp[n] + k * k * self._dpp[n]
            if res < best_res:
                best, best_res = n, res
        self._lat_index, self.index = divmod(best, nt)
        self.latency, self.tau = LATENCY_CANDIDATES[self._lat_index], TAU_CANDIDATES[self.index]
        self.authority = self._gain(best)

    def _gain(self, n: int) -> float:
        k = (self._smp[n] + self.LEVEL) / (self._spp[n] + self.LEVEL)
        return max(0.5, min(1.5, k))

    def _at(self, t: float) -> list[Accel]:
        for ti, filt in reversed(self.history):
            if ti <= t:
                return filt
        return self.history[0][1]


class PositionController:
    """The driver's horizontal position loop, with memory (pure: times are arguments).

    Odometry from a Bebop arrives late (5-10 Hz events plus transport and processing), the
    tilt follows the command with a lag, and both differ between airframes, batteries and
    firmware; a PD loop tuned on one overshoots or crawls on another. So:
    * `LagIdentifier` learns the tilt lag, the report age and the tilt authority from the
      attitude the drone reports against what was commanded;
    * the state is predicted to now from the last odometry event with the commands sent since
      (a Smith-style predictor with that model, `drag` and the disturbance estimate);
    * position error -> wanted speed with the sqrt law (`sqrt_speed`), clipped to max_speed;
      speed error * kd + drag feed-forward - disturbance -> the acceleration wanted;
    * the tilt lag is cancelled down to `lead_tau` (the command leads by tau / lead_tau) and
      divided by the authority, so every airframe answers like the same one;
    * the disturbance (steady wind, drag mismatch) is the low-passed difference between the
      measured and the modelled speed change between events (`t_dob`).
    Vertical and yaw are as in `position_control`.
    """

    def __init__(self, params: ControlParams) -> None:
        self.params = params
        self.lag = LagIdentifier(params.lag_memory, params.tilt_tau, params.latency)
        self.disturbance: Accel = (0.0, 0.0)
        self.drag = params.drag
        # least squares of the speed-change residual = wind_x, wind_y - (drag error) * speed
        self._normal = [[0.0] * 3 for _ in range(3)]
        self._rhs = [0.0] * 3
        self.reset()

    @property
    def authority(self) -> float:
        """Tilt reached / tilt commanded, as learnt."""
        return self.lag.authority

    def reset(self) -> None:
        """Commands stop (PCMD flag 0: the drone holds itself); what was learnt stays."""
        self._t: float | None = None
        self._last_meas: tuple[float, float, float] | None = None
        self._obs_t: float | None = None
        self._t_start: float | None = None
        self.lag.restart()

    def _take_over(self, t: float, odo: Odometry) -> None:
        """Taking over from the drone's own hover, which leans into the wind: start the model
        from that lean and take it as a first measurement of the wind."""
        self._t_start = t
        if odo.tilt is None or math.hypot(odo.velocity[0], odo.velocity[1]) > TAKEOVER_SPEED:
            return
        roll, pitch = odo.tilt
        c, s = math.cos(odo.yaw), math.sin(odo.yaw)
        fwd, right = GRAVITY * math.tan(pitch), GRAVITY * math.tan(roll)
        ax, ay = c * fwd + s * right, s * fwd - c * right
        k = self.lag.authority
        self.lag.seed((ax / k, ay / k))
        lean = (((1.0, 0.0, 0.0), -ax), ((0.0, 1.0, 0.0), -ay))
        for _ in range(TAKEOVER_WEIGHT):
            self._fit_disturbance(lean, 1.0)

    def _window(self, t0: float, t1: float) -> list[tuple[float, Accel]]:
        """(dt, modelled actual acceleration) of the ticks in (t0, t1]."""
        j, k = self.lag.index, self.lag.authority
        out = []
        prev = None
        for ti, filt in self.lag.history:  # each value holds over (previous tick, ti]
            if prev is not None and ti > t0 and prev < t1:
                fx, fy = filt[j]
                out.append((min(ti, t1) - max(prev, t0), (k * fx, k * fy)))
            prev = ti
        return out

    def _observe(self, odo: Odometry) -> None:
        p = self.params
        if odo.t is None or odo.t == self._obs_t:
            return
        self._obs_t = odo.t
        if odo.tilt is not None:
            roll, pitch = odo.tilt
            c, s = math.cos(odo.yaw), math.sin(odo.yaw)
            fwd, right = GRAVITY * math.tan(pitch), GRAVITY * math.tan(roll)
            before = self.lag.latency
            self.lag.observe(odo.t, (c * fwd + s * right, s * fwd - c * right))
            if self.lag.latency != before:
                self._last_meas = None  # the events' times moved: do not pair across
        if p.t_dob <= 0.0:
            return
        tm = odo.t - self.lag.latency
        last, v = self._last_meas, odo.velocity
        self._last_meas = (tm, v[0], v[1])
        if last is None or not 0.0 < tm - last[0] < 0.6:
            return
        t0, v0x, v0y = last
        win = tm - t0
        mx = my = 0.0
        for dti, (ax, ay) in self._window(t0, tm):
            mx += (ax - p.drag * v0x) * dti
            my += (ay - p.drag * v0y) * dti
        samples = (  # (regressors wind_x, wind_y, -speed; residual) per axis
            ((1.0, 0.0, -0.5 * (v0x + v[0])), (v[0] - v0x - mx) / win),
            ((0.0, 1.0, -0.5 * (v0y + v[1])), (v[1] - v0y - my) / win),
        )
        if max(abs(samples[0][1]), abs(samples[1][1])) > 2.0 * p.dob_limit:
            return  # a glitch (a lost event, a jump in the model), not wind
        self._fit_disturbance(samples, math.exp(-win / p.t_dob))

    def _fit_disturbance(
        self, samples: tuple[tuple[tuple[float, float, float], float], ...], forget: float
    ) -> None:
        """Wind and drag error by least squares with forgetting; the drag error is pulled to 0
        unless the speed varied enough to tell it from the wind."""
        p = self.params
        a, b = self._normal, self._rhs
        for i in range(3):
            b[i] *= forget
            for j in range(3):
                a[i][j] *= forget
        for phi, y in samples:
            for i in range(3):
                b[i] += phi[i] * y
                for j in range(3):
                    a[i][j] += phi[i] * phi[j]
        prior = (1e-3, 1e-3, DRAG_PRIOR)  # wind free; the drag error stays near 0 unless seen
        m = [[a[i][j] + (prior[i] if i == j else 0.0) for j in range(3)] for i in range(3)]
        wx, wy, dd = _solve3(m, b)
        lim = p.dob_limit
        self.disturbance = (max(-lim, min(lim, wx)), max(-lim, min(lim, wy)))
        self.drag = max(0.5 * p.drag, min(2.0 * p.drag, p.drag + dd))

    def _predict(self, t: float, odo: Odometry) -> tuple[float, float, float, float]:
        x, y = odo.position[0], odo.position[1]
        vx, vy = odo.velocity[0], odo.velocity[1]
        if odo.t is None:
            return x, y, vx, vy
        dx, dy = self.disturbance
        for dti, (ax, ay) in self._window(odo.t - self.lag.latency, t):
            vx += (ax - self.drag * vx + dx) * dti
            vy += (ay - self.drag * vy + dy) * dti
            x += vx * dti
            y += vy * dti
        return x, y, vx, vy

    def update(
        self,
        t: float,
        odo: Odometry,
        target: Vec3,
        target_yaw: float | None = None,
        target_velocity: Vec3 | None = None,
        pose: Pose | None = None,
    ) -> Pcmd:
        """The PCMD for time t; `pose` (an external source) replaces the predicted position."""
        p = self.params
        dt = 1.0 / 20.0 if self._t is None else max(1e-3, min(0.2, t - self._t))
        self._t = t
        if self._t_start is None:
            self._take_over(t, odo)
        self.lag.advance(t, dt)
        self._observe(odo)
        x, y, vx, vy = self._predict(t, odo)
        if pose is not None:
            x, y = pose.position[0], pose.position[1]
        ff = target_velocity or (0.0, 0.0, 0.0)
        ex, ey = target[0] - x, target[1] - y
        dist = math.hypot(ex, ey)
        speed = sqrt_speed(dist, p.kp, p.a_dec)
        wx = ex / dist * speed + ff[0] if dist > 1e-9 else ff[0]
        wy = ey / dist * speed + ff[1] if dist > 1e-9 else ff[1]
        norm = math.hypot(wx, wy)
        if norm > p.max_speed:
            wx, wy = wx * p.max_speed / norm, wy * p.max_speed / norm
        dx, dy = self.disturbance
        ux = p.kd * (wx - vx) + self.drag * vx - dx  # the actual acceleration wanted
        uy = p.kd * (wy - vy) + self.drag * vy - dy
        lead = max(1.0, self.lag.tau / p.lead_tau) if p.lead_tau > 0 else 1.0
        kk = self.lag.authority
        mx, my = self.lag.model()
        ax = (mx + lead * (ux - mx)) / kk
        ay = (my + lead * (uy - my)) / kk
        a_max = GRAVITY * math.tan(p.max_tilt)
        norm = math.hypot(ax, ay)
        if norm > a_max:
            ax, ay = ax * a_max / norm, ay * a_max / norm
        self.lag.sent((ax, ay))
        yaw = odo.yaw if pose is None else pose.yaw
        c, s = math.cos(yaw), math.sin(yaw)
        pitch = math.atan2(c * ax + s * ay, GRAVITY) / p.max_tilt * 100.0
        roll = math.atan2(s * ax - c * ay, GRAVITY) / p.max_tilt * 100.0
        z = odo.predict(t)[2] if pose is None else pose.position[2]
        vertical = position_control(
            (x, y, z), (vx, vy, odo.velocity[2]), yaw, target, p, target_yaw, target_velocity
        )
        return Pcmd(1, _pct(roll), _pct(pitch), vertical.yaw, vertical.gaz)


class TargetVelocity:
    """Velocity of a moving target from consecutive setpoints (pure; times from the setpoints).

    An exponential average of finite differences, clipped to `limit` m/s; a gap longer than
    `max_gap` s restarts it at zero so a new gesture does not inherit an old motion.
    """

    def __init__(self, limit: float, alpha: float = 0.3, max_gap: float = 0.5) -> None:
        self.limit = limit
        self.alpha = alpha
        self.max_gap = max_gap
        self.value: Vec3 = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Forget the motion."""
        self.value = (0.0, 0.0, 0.0)

    def update(self, prev: Setpoint | None, new: Setpoint) -> Vec3:
        """Fold in the step prev -> new and return the smoothed velocity."""
        if prev is None or not 0.0 < new.t - prev.t <= self.max_gap:
            if prev is None or new.t - prev.t > self.max_gap:
                self.reset()
            return self.value
        dt = new.t - prev.t
        raw = [(n - p) / dt for n, p in zip(new.position, prev.position, strict=True)]
        norm = math.sqrt(sum(r * r for r in raw))
        if norm > self.limit:
            raw = [r * self.limit / norm for r in raw]
        a = self.alpha
        v = self.value
        self.value = (
            v[0] + a * (raw[0] - v[0]),
            v[1] + a * (raw[1] - v[1]),
            v[2] + a * (raw[2] - v[2]),
        )
        return self.value


def pcmd_stamp(t: float, seq: int) -> int:
    """PCMD timestampAndSeqNum: milliseconds in the low 24 bits, sequence in the high 8."""
    return ((seq & 0xFF) << 24) | (int(t * 1000.0) & 0xFFFFFF)


FLYING_STATE_MAP = {
    "landed": FlightState.LANDED,
    "takingoff": FlightState.TAKING_OFF,
    "usertakeoff": FlightState.TAKING_OFF,
    "motor_ramping": FlightState.TAKING_OFF,
    "hovering": FlightState.FLYING,
    "flying": FlightState.FLYING,
    "landing": FlightState.LANDING,
    "emergency": FlightState.EMERGENCY,
    "emergency_landing": FlightState.EMERGENCY,
}


# --- configuration -----------------------------------------------------------------------------
RUNTIME_KEYS = frozenset({"kind", "uri", "frame"})  # read by the runtime (frame = known T_hr)


@dataclass(frozen=True, slots=True)
class BebopConfig:
    """Validated `[[robots]]` table of kind "bebop" (see the module docstring)."""

    name: str
    host: str = "192.168.42.1"
    discovery_port: int = arsdk.DISCOVERY_PORT
    d2c_port: int = 0
    takeoff_height: float = 1.0
    max_altitude: float = 3.0
    max_distance: float = 10.0
    no_fly_over_max_distance: bool = True
    return_home_delay: int = 60
    max_tilt_deg: float = 25.0
    max_vertical_speed: float = 1.0
    max_rotation_speed_deg: float = 100.0
    max_speed: float = 1.0
    max_climb: float = 0.8
    kp: float = 1.5
    kd: float = 4.0
    kp_z: float = 1.5
    kp_yaw: float = 1.5
    brake: float = 1.0
    model_drag: float = 0.55
    model_tilt_tau_s: float = 0.3
    model_latency_s: float = 0.3
    adapt_memory_s: float = 10.0
    lead_tau_s: float = 0.1
    wind_tau_s: float = 5.0
    pcmd_rate_hz: float = 20.0
    link_stale_s: float = 0.5
    link_lost_s: float = 3.0
    ack_timeout_s: float = 0.15
    ack_retries: int = 5
    command_timeout_s: float = 10.0
    jump_height: float = 0.06
    reconnect_max_s: float = 5.0

    @classmethod
    def from_table(cls, cfg: dict[str, Any]) -> BebopConfig:
        """Validate a TOML table; an unknown key or a wrong type raises ValueError naming it."""
        known = {f.name: f for f in fields(cls)}
        values: dict[str, Any] = {}
        for key, value in cfg.items():
            if key in RUNTIME_KEYS:
                continue
            if key not in known or key == "host":
                raise ValueError(f"robots.{key}: unknown option for kind 'bebop'")
            default = known[key].default
            want = type(default) if key != "name" else str
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, want) or (want is int and isinstance(value, bool)):
                raise ValueError(f"robots.{key}: expected {want.__name__}, got {value!r}")
            values[key] = value
        if cfg.get("kind", "bebop") != "bebop":
            raise ValueError(f"robots.kind: expected 'bebop', got {cfg.get('kind')!r}")
        if not isinstance(values.get("name"), str) or not values["name"]:
            raise ValueError("robots.name: required")
        uri = cfg.get("uri", known["host"].default)  # cls.host is a slot descriptor
        if not isinstance(uri, str) or not uri:
            raise ValueError(f"robots.uri: expected a host, got {uri!r}")
        host, _, port = uri.removeprefix("bebop://").partition(":")
        values["host"] = host
        if port:
            if not port.isdigit():
                raise ValueError(f"robots.uri: bad port in {uri!r}")
            values.setdefault("discovery_port", int(port))
        conf = cls(**values)
        for key in (
            "pcmd_rate_hz",
            "link_stale_s",
            "link_lost_s",
            "ack_timeout_s",
            "max_speed",
            "kd",
            "model_tilt_tau_s",
        ):
            if getattr(conf, key) <= 0:
                raise ValueError(f"robots.{key}: must be > 0")
        if conf.link_lost_s <= conf.link_stale_s:
            raise ValueError("robots.link_lost_s: must exceed link_stale_s")
        return conf

    def control_params(self) -> ControlParams:
        """The controller parameters this configuration implies."""
        return ControlParams(
            kp=self.kp,
            kd=self.kd,
            kp_z=self.kp_z,
            kp_yaw=self.kp_yaw,
            max_speed=self.max_speed,
            max_climb=self.max_climb,
            max_tilt=math.radians(self.max_tilt_deg),
            max_vertical_speed=self.max_vertical_speed,
            max_rotation_speed=math.radians(self.max_rotation_speed_deg),
            a_dec=self.brake,
            drag=self.model_drag,
            tilt_tau=self.model_tilt_tau_s,
            latency=self.model_latency_s,
            t_dob=self.wind_tau_s,
            lag_memory=self.adapt_memory_s,
            lead_tau=self.lead_tau_s,
        )


# --- the driver --------------------------------------------------------------------------------
PoseSource = Callable[[float], Pose | None]
CONNECT_WAIT_S = 3.0  # a command issued while connecting waits this long for the link
EMERGENCY_ACK_TIMEOUT_S = 0.1  # libARDiscovery's Bebop emergency buffer: 100 ms, retried forever


class BebopDriver:
    """pointd Robot for a Parrot Bebop 2 (see the module docstring for options)."""

    def __init__(
        self,
        config: BebopConfig,
        *,
        pose_source: PoseSource | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.name = config.name
        self._pose_source = pose_source
        self._clock = clock
        self._params = config.control_params()
        self._controller = PositionController(self._params)
        self.odometry = Odometry()
        self._link: arsdk.ArsdkLink | None = None
        self._link_state = LinkState.DISCONNECTED
        self._sink: RobotSink | None = None
        self._flying = "unknown"  # until the drone tells (AllStates at connect)
        self._reported_state: FlightState | None = None
        self._last_pose: Pose | None = None
        self._state_changed = asyncio.Event()
        self._connected = asyncio.Event()
        self._drone_disconnect: str | None = None
        self._alert = "none"
        self._target: Setpoint | None = None
        self._target_velocity: Vec3 | None = None
        self._velocity_estimate = TargetVelocity(config.max_speed)
        self._following = False
        self._jump_phase: tuple[float, float, int, int] | None = None
        self._pcmd_seq = 0
        self._stats_base: dict[str, int] = {}
        self._counters = {"pcmd_sent": 0, "connects": 0, "pose_updates": 0, "nonfinite": 0}
        self._settings: dict[str, Any] = {}
        self._led_warned = False
        self._emergency: asyncio.Future[None] | None = None

    # status ------------------------------------------------------------------------------------
    @property
    def stats(self) -> dict[str, int]:
        """Counters across reconnects: frames, malformed (dropped), unknown commands, retries..."""
        out = dict(self._stats_base)
        if self._link is not None:
            for k, v in self._link.stats.as_dict().items():
                out[k] = out.get(k, 0) + v
        out.update(self._counters)
        return out

    @property
    def pose(self) -> Pose | None:
        """The latest pose published to the sink (None before the first odometry event)."""
        return self._last_pose

    @property
    def flight_state(self) -> FlightState:
        """The latest flight state."""
        return self._reported_state or FlightState.UNKNOWN

    @property
    def link_state(self) -> LinkState:
        """The latest link state."""
        return self._link_state

    @property
    def flying_state(self) -> str:
        """The drone's last FlyingStateChanged value (arsdk-xml enum name)."""
        return self._flying

    @property
    def alert(self) -> str:
        """The drone's last AlertStateChanged value."""
        return self._alert

    @property
    def settings(self) -> dict[str, Any]:
        """Safety/scaling settings as the drone echoed them (*Changed states)."""
        return dict(self._settings)

    def current_pose(self) -> Pose:
        """Best pose estimate now: the external source if any, else odometry extrapolated."""
        now = self._clock()
        if self._pose_source is not None:
            ext = self._pose_source(now)
            if ext is not None:
                return ext
        return Pose(now, self.odometry.predict(now), self.odometry.yaw)

    # Robot protocol ----------------------------------------------------------------------------
    async def run(self, sink: RobotSink) -> None:
        """Connect, stream telemetry and PCMD, reconnect with backoff; returns only if cancelled."""
        self._sink = sink
        backoff = 0.2
        while True:
            honour_cancellation()
            self._set_link(LinkState.CONNECTING)
            detail = ""
            connects = self._counters["connects"]
            try:
                await self._session()
            except (DeviceError, OSError) as exc:
                detail = str(exc)
                log.warning("%s: link down: %s", self.name, exc)
            except Exception as exc:  # a bug or a surprise from the drone: a state, not a crash
                detail = f"unexpected: {exc!r}"
                log.exception("%s: session failed", self.name)
            finally:
                self._teardown()
            if self._counters["connects"] > connects:
                backoff = 0.2  # the session worked: start the backoff again from short
            self._set_link(LinkState.DISCONNECTED, detail=detail)
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2.0, self.config.reconnect_max_s)

    async def takeoff(self, height: float) -> None:
        """Take off and climb to `height` m (config takeoff_height if <= 0); refusals raise."""
        link = await self._await_link()
        if height <= 0:
            height = self.config.takeoff_height
        ceiling = min(self.config.max_altitude, self._settings.get("MaxAltitude") or math.inf)
        if height > ceiling:
            raise DeviceError(f"takeoff to {height} m exceeds max_altitude {ceiling:g} m")
        if self._flying == "unknown":  # the state of AllStates may still be on its way
            await self._await_state(
                tuple(arsdk.FLYING_STATES), self.config.command_timeout_s, what="takeoff"
            )
        if self._flying == "emergency":
            raise DeviceError("takeoff refused: drone in emergency state")
        if self._flying not in ("hovering", "flying"):
            alert_before = self._alert
            await link.send_ack(arsdk.BUF_C2D_ACK, arsdk.encode_command("Piloting.TakeOff"))
            await self._await_state(
                ("takingoff", "hovering", "flying", "motor_ramping", "usertakeoff"),
                timeout=self.config.command_timeout_s,
                refusal=lambda: self._alert != alert_before and self._alert != "none",
                what="takeoff",
            )
            await self._await_state(
                ("hovering", "flying"), self.config.command_timeout_s, what="takeoff"
            )
        pose = self.current_pose()
        self._hold((pose.position[0], pose.position[1], height), pose.yaw)
        deadline = self._clock() + self.config.command_timeout_s
        while abs(self.current_pose().position[2] - height) > 0.15:
            if self._clock() > deadline:
                raise DeviceTimeout(f"takeoff: did not reach {height} m")
            await asyncio.sleep(0.05)

    async def land(self) -> None:
        """Land where it is and wait until landed."""
        link = await self._await_link()
        self._following = False
        if self._flying == "landed":
            return
        await link.send_ack(arsdk.BUF_C2D_ACK, arsdk.encode_command("Piloting.Landing"))
        await self._await_state(("landed",), self.config.command_timeout_s, what="landing")

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Latest position target wins; the 20 Hz loop steers towards it.

        Without an explicit velocity, the target's velocity is estimated from consecutive
        setpoints (smoothed, limited to max_speed) and fed forward, so a moving target is tracked
        without the lag a pure position loop would have.
        """
        prev = self._target if self._following else None
        if setpoint.velocity is None:
            self._target_velocity = self._velocity_estimate.update(prev, setpoint)
        else:
            self._velocity_estimate.reset()
            self._target_velocity = setpoint.velocity
        self._target = setpoint
        self._following = True

    async def hover(self) -> None:
        """Stop following: PCMD flag 0 makes the Bebop hold itself."""
        self._following = False

    async def jump(self) -> None:
        """Feedback hop (ch. 6.4): climb for 0.15 s, come back down over 0.5 s."""
        if self._flying not in ("hovering", "flying"):
            raise DeviceError(f"jump refused: not flying ({self._flying})")
        self._require_link()
        up_s, down_s = 0.15, 0.5
        up = self.config.jump_height / up_s / self._params.max_vertical_speed * 100.0
        down = self.config.jump_height / down_s / self._params.max_vertical_speed * 100.0
        now = self._clock()
        self._jump_phase = (now + up_s, now + up_s + down_s, _pct(up), -_pct(down))
        await asyncio.sleep(up_s + down_s)
        self._jump_phase = None

    async def set_led(self, led: Led) -> None:
        """The Bebop 2 has no controllable LED (arsdk-xml Headlights is for other models)."""
        if not self._led_warned:
            log.info("%s: Bebop 2 has no LED; set_led(%s) ignored", self.name, led)
            self._led_warned = True

    async def emergency_stop(self) -> None:
        """Cut the motors now (Piloting.Emergency on the high-priority buffer).

        Repeated every 100 ms until the drone acknowledges it, however long that takes, as
        Parrot's emergency buffer does (libARDiscovery: infinite retries); each repeat is
        logged. Returns once acknowledged; DeviceError only if the link is declared lost first.
        A second call while one is in flight waits for the same one.
        """
        link = await self._await_link()
        self._following = False
        if self._emergency is None or self._emergency.done():
            self._emergency = asyncio.ensure_future(self._send_emergency(link))
            self._emergency.add_done_callback(lambda f: f.cancelled() or f.exception())
        await asyncio.shield(self._emergency)  # a cancelled caller does not stop the repeats

    async def _send_emergency(self, link: arsdk.ArsdkLink) -> None:
        tries = 1

        def repeated(attempt: int) -> None:
            nonlocal tries
            tries = attempt + 1
            log.warning(
                "%s: emergency stop not acknowledged yet, sending again (try %d)", self.name, tries
            )

        try:
            await link.send_ack(
                arsdk.BUF_C2D_EMERGENCY,
                arsdk.encode_command("Piloting.Emergency"),
                ack_timeout=EMERGENCY_ACK_TIMEOUT_S,
                retries=-1,
                on_retry=repeated,
            )
        except DeviceError as exc:
            raise DeviceError(
                f"emergency stop: link lost before the drone acknowledged it ({tries} tries); "
                f"it may still be flying and returns home after {self.config.return_home_delay} s"
            ) from exc
        if tries > 1:
            log.warning("%s: emergency stop acknowledged after %d tries", self.name, tries)

    async def reset_emergency(self) -> None:
        """Nothing to send: after Piloting.Emergency the drone reports its own flying state
        (ardrone3 PilotingState.FlyingStateChanged) and takes off again when asked."""

    async def move_by(self, dx: float, dy: float, dz: float, dyaw: float = 0.0) -> None:
        """Relative move in the body frame (x forward, y right, z down, as moveBy defines)."""
        link = await self._await_link()
        self._following = False
        await link.send_ack(
            arsdk.BUF_C2D_ACK,
            arsdk.encode_command("Piloting.moveBy", dX=dx, dY=dy, dZ=dz, dPsi=dyaw),
        )

    # internals ---------------------------------------------------------------------------------
    def _require_link(self) -> arsdk.ArsdkLink:
        if self._link is None or self._link_state != LinkState.CONNECTED:
            raise DeviceError(f"{self.name}: not connected ({self._link_state})")
        return self._link

    async def _await_link(self) -> arsdk.ArsdkLink:
        """The live link; while (re)connecting wait for it a little, else DeviceError."""
        if self._link_state == LinkState.CONNECTING:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._connected.wait(), CONNECT_WAIT_S)
        return self._require_link()

    def _hold(self, position: Vec3, yaw: float | None) -> None:
        self._target = Setpoint(self._clock(), position, yaw)
        self._velocity_estimate.reset()
        self._target_velocity = None
        self._following = True

    async def _await_state(
        self,
        states: tuple[str, ...],
        timeout: float,
        what: str,
        refusal: Callable[[], bool] | None = None,
    ) -> None:
        deadline = self._clock() + timeout
        while self._flying not in states:
            if refusal is not None and refusal():
                raise DeviceError(f"{what} refused: {self._alert}")
            if self._link is None:
                raise DeviceError(f"{what}: link lost")
            remaining = deadline - self._clock()
            if remaining <= 0:
                raise DeviceTimeout(f"{what}: drone still {self._flying} after {timeout} s")
            self._state_changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._state_changed.wait(), min(remaining, 0.1))

    def _set_link(self, state: LinkState, detail: str = "", quality: float | None = None) -> None:
        self._link_state = state
        if state == LinkState.CONNECTED:
            self._connected.set()
        else:
            self._connected.clear()
        if self._sink is not None:
            rtt = None if self._link is None or self._link.rtt is None else self._link.rtt * 1000.0
            latency = rtt if state in (LinkState.CONNECTED, LinkState.STALE) else None
            self._sink.on_link(LinkStatus(state, quality, latency, detail))

    async def _session(self) -> None:
        cfg = self.config
        loop = asyncio.get_running_loop()
        link = arsdk.ArsdkLink(
            self._on_command,
            ack_timeout=cfg.ack_timeout_s,
            retries=cfg.ack_retries,
            clock=self._clock,
        )
        bind = "127.0.0.1" if cfg.host in ("127.0.0.1", "localhost") else "0.0.0.0"
        await loop.create_datagram_endpoint(lambda: link, local_addr=(bind, cfg.d2c_port))
        self._link = link
        assert link.transport is not None
        d2c_port = link.transport.get_extra_info("sockname")[1]
        reply = await arsdk.discovery_handshake(
            cfg.host, cfg.discovery_port, d2c_port, controller_name="pointd"
        )
        link.remote = (cfg.host, int(reply["c2d_port"]))
        link.last_rx = self._clock()
        for name, args in self._connect_commands():
            await link.send_ack(arsdk.BUF_C2D_ACK, arsdk.encode_command(name, **args))
        self._counters["connects"] += 1
        log.info(
            "%s: connected to %s (c2d %s, d2c %s)", self.name, cfg.host, reply["c2d_port"], d2c_port
        )
        self._set_link(LinkState.CONNECTED, quality=1.0)
        await self._stream(link)

    def _connect_commands(self) -> list[tuple[str, dict[str, Any]]]:
        cfg = self.config
        return [
            ("PilotingSettings.MaxAltitude", {"current": cfg.max_altitude}),
            ("PilotingSettings.MaxDistance", {"value": cfg.max_distance}),
            (
                "PilotingSettings.NoFlyOverMaxDistance",
                {"shouldNotFlyOver": int(cfg.no_fly_over_max_distance)},
            ),
            ("GPSSettings.ReturnHomeDelay", {"delay": cfg.return_home_delay}),
            ("PilotingSettings.MaxTilt", {"current": cfg.max_tilt_deg}),
            ("SpeedSettings.MaxVerticalSpeed", {"current": cfg.max_vertical_speed}),
            ("SpeedSettings.MaxRotationSpeed", {"current": cfg.max_rotation_speed_deg}),
            ("Settings.AllSettings", {}),
            ("Common.AllStates", {}),
        ]

    async def _stream(self, link: arsdk.ArsdkLink) -> None:
        """The 20 Hz loop: PCMD while fresh, pings, link health; raises when the link is lost."""
        cfg = self.config
        period = 1.0 / cfg.pcmd_rate_hz
        next_tick = self._clock()
        next_ping = next_tick
        pings_at_last, pongs_at_last = 0, 0
        quality = 1.0
        while True:
            if self._drone_disconnect is not None:
                cause, self._drone_disconnect = self._drone_disconnect, None
                raise DeviceError(f"drone disconnected: {cause}")
            now = self._clock()
            silence = now - (link.last_rx or now)
            if silence > cfg.link_lost_s:
                raise DeviceError(f"link lost: no data for {silence:.1f} s")
            if silence > cfg.link_stale_s:
                if self._link_state != LinkState.STALE:
                    self._set_link(
                        LinkState.STALE, detail=f"no data for {silence:.1f} s", quality=0.0
                    )
            else:
                if self._link_state == LinkState.STALE:
                    self._set_link(LinkState.CONNECTED, quality=quality)
                self._send_pcmd(link, now)
            if now >= next_ping:
                sent = link.stats.pings_sent - pings_at_last
                got = link.stats.pongs_received - pongs_at_last
                if sent:
                    quality = 0.5 * quality + 0.5 * min(1.0, got / sent)
                pings_at_last, pongs_at_last = link.stats.pings_sent, link.stats.pongs_received
                link.send_ping()
                next_ping = now + 0.5
                if self._link_state == LinkState.CONNECTED:
                    self._set_link(LinkState.CONNECTED, quality=round(quality, 3))
            next_tick += period
            delay = next_tick - self._clock()
            if delay < -period:  # fell behind (loop stall): resynchronise instead of bursting
                next_tick = self._clock()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    def _pcmd_now(self, now: float) -> Pcmd:
        if self._flying not in ("hovering", "flying"):
            self._controller.reset()
            return HOVER
        cmd = HOVER
        if self._following and self._target is not None:
            external = self._pose_source(now) if self._pose_source is not None else None
            tgt = self._target
            cmd = self._controller.update(
                now, self.odometry, tgt.position, tgt.yaw, self._target_velocity, external
            )
        else:
            self._controller.reset()  # flag 0: the drone holds itself
        if self._jump_phase is not None:
            up_until, down_until, up, down = self._jump_phase
            if now < up_until:
                cmd = replace(cmd, gaz=up)
            elif now < down_until:
                cmd = replace(cmd, gaz=down)
        return cmd

    def _send_pcmd(self, link: arsdk.ArsdkLink, now: float) -> None:
        cmd = self._pcmd_now(now)
        self._pcmd_seq = (self._pcmd_seq + 1) & 0xFF
        payload = arsdk.encode_command(
            "Piloting.PCMD",
            flag=cmd.flag,
            roll=cmd.roll,
            pitch=cmd.pitch,
            yaw=cmd.yaw,
            gaz=cmd.gaz,
            timestampAndSeqNum=pcmd_stamp(now, self._pcmd_seq),
        )
        link.send_nonack(arsdk.BUF_C2D_NONACK, payload)
        self._counters["pcmd_sent"] += 1

    def _teardown(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            for k, v in link.stats.as_dict().items():
                self._stats_base[k] = self._stats_base.get(k, 0) + v
            link.close()
        self._jump_phase = None
        self._reported_state = None

    def _on_command(self, cmd: arsdk.Command, buffer: int, t: float) -> None:
        """Map drone events onto the sink; everything else is recorded or ignored."""
        sink = self._sink
        a = cmd.args
        name = cmd.name
        if not all(math.isfinite(v) for v in a.values() if isinstance(v, float)):
            self._counters["nonfinite"] += 1  # a NaN speed would poison the odometry for good
            log.debug("%s: dropped %s with a non-finite argument: %s", self.name, name, a)
            return
        if name == "PilotingState.SpeedChanged":
            self.odometry.on_speed(t, (a["speedX"], a["speedY"], a["speedZ"]))
            self._counters["pose_updates"] += 1
            if sink is not None:
                pose = self.odometry.pose()
                if self._pose_source is not None:
                    pose = self._pose_source(t) or pose
                self._last_pose = pose
                sink.on_pose(pose)
        elif name == "PilotingState.AltitudeChanged":
            self.odometry.on_altitude(a["altitude"])
        elif name == "PilotingState.AttitudeChanged":
            self.odometry.on_attitude(a["yaw"], a["roll"], a["pitch"])
        elif name == "PilotingState.FlyingStateChanged":
            idx = a["state"]
            self._flying = (
                arsdk.FLYING_STATES[idx] if 0 <= idx < len(arsdk.FLYING_STATES) else "unknown"
            )
            self._state_changed.set()
            state = FLYING_STATE_MAP.get(self._flying, FlightState.UNKNOWN)
            if sink is not None and state != self._reported_state:
                sink.on_flight_state(state)
            self._reported_state = state
        elif name == "PilotingState.AlertStateChanged":
            idx = a["state"]
            self._alert = (
                arsdk.ALERT_STATES[idx] if 0 <= idx < len(arsdk.ALERT_STATES) else "unknown"
            )
            self._state_changed.set()
            if self._alert != "none":
                log.warning("%s: drone alert %s", self.name, self._alert)
        elif name == "NetworkEvent.Disconnection":
            idx = a["cause"]
            causes = ("off_button", "unknown", "reset_factory")  # common.xml 0-1-0 cause
            self._drone_disconnect = causes[idx] if 0 <= idx < len(causes) else "unknown"
        elif name == "CommonState.BatteryStateChanged":
            if sink is not None:
                sink.on_battery(Battery(a["percent"] / 100.0))
        elif name.endswith("Changed") and name.split(".")[0].endswith("SettingsState"):
            setting = name.split(".")[1].removesuffix("Changed")
            self._settings[setting] = a.get("current", next(iter(a.values()), None))
            if "current" in a:
                self._apply_echo(setting, a["current"], a["min"], a["max"])

    def _apply_echo(self, setting: str, current: float, lo: float, hi: float) -> None:
        """Scale PCMD by what the drone says it applied (arsdk-xml: PCMD percentages are of the
        drone's max tilt / vertical speed / rotation speed), and say when it differs."""
        cfg = self.config
        asked = {
            "MaxTilt": cfg.max_tilt_deg,
            "MaxVerticalSpeed": cfg.max_vertical_speed,
            "MaxRotationSpeed": cfg.max_rotation_speed_deg,
            "MaxAltitude": cfg.max_altitude,
        }.get(setting)
        if asked is None or current <= 0.0:
            return
        if abs(current - asked) > 1e-3 * max(1.0, abs(asked)):
            log.warning(
                "%s: drone applied %s = %g (asked %g, its range %g-%g); using %g",
                self.name, setting, current, asked, lo, hi, current,
            )  # fmt: skip
        if setting == "MaxTilt":
            self._params = replace(self._params, max_tilt=math.radians(current))
        elif setting == "MaxVerticalSpeed":
            self._params = replace(self._params, max_vertical_speed=current)
        elif setting == "MaxRotationSpeed":
            self._params = replace(self._params, max_rotation_speed=math.radians(current))
        self._controller.params = self._params


def create_robot(cfg: dict[str, Any], *, pose_source: PoseSource | None = None) -> BebopDriver:
    """Factory for a `[[robots]]` table of kind "bebop"; bad keys raise ValueError naming them.

    `pose_source(t)` optionally supplies the pose in {R} (motion capture, ...) instead of the
    drone's own odometry, for the position controller and the published poses.
    """
    return BebopDriver(BebopConfig.from_table(cfg), pose_source=pose_source)
