"""Thesis-protocol cases for localization from motion (thesis 4.4.3-4.4.4, 5.2).

A simulated operator stands 1.2-4 m from a drone flying a circle (loop ~12 s) or a triangle
(loop ~7 s), sized as in Table 4.1 (10 s of trajectory ~5.2 m long, extent ~1.4 m averaged over
the five sessions). The operator's true arm puts the fingertip on the eye-target line from an
offset shoulder (`pointd.sim.person.true_arm_quaternion`), lags the drone, trembles, and the IMU
heading drifts; rays come from the thesis model (shoulder offset 0) through
`pointd.core.pointing.PointingModel`. The drone's odometry follows the 4.4.3 error model at 30 Hz
(P_vo_i = P_vo_{i-1} + dP_gt + N(0, sigma^2 I)) in a robot frame whose origin is anywhere within
10 m of the operator and whose yaw is anywhere in (-pi, pi]; robot positions are interpolated to
the 50 Hz ray times, as the online localizer does.

Also the same operator and odometry on the daemon's own localization patterns (PatternCase):
there pointd chooses what the robots fly, and identification is measured on that.

Also here: the thesis's solver (scipy BFGS, default options, numeric gradient, zero guess, on
the mean-angle objective) and the head-position error metric of 4.4.4.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from pointd.core.engine import InteractionConfig
from pointd.core.interaction import pattern_offset, session_patterns
from pointd.core.localization import mean_angle
from pointd.core.pointing import BodyModel, PointingModel
from pointd.sim.person import true_arm_quaternion
from pointd.sim.population import Person

RAY_HZ = 50.0
VO_HZ = 30.0
HEAD_HEIGHT = 1.83
SIGMAS = (0.0, 0.001, 0.005, 0.015)
DURATIONS = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 20.0)

LAG = (0.05, 0.25)  # s, range of the arm's lag behind the drone
TREMOR = math.radians(0.3)  # std of fast tremor (correlation 0.05 s)
WOBBLE = math.radians(0.8)  # std of slow pointing wobble (correlation 0.5 s)
DRIFT = math.radians(5.0) / 60.0  # rad/s, max IMU heading drift rate

CIRCLE_RADIUS = 0.75  # m; loop 12 s -> 0.39 m/s
CIRCLE_PERIOD = 12.0
TRIANGLE_SIDE = 1.4  # m; loop 7 s -> 0.6 m/s
TRIANGLE_PERIOD = 7.0

#: The operator's true body (offset shoulder) and the model the system uses (thesis: offset 0).
TRUE_BODY = BodyModel(
    shoulder_height=1.45, shoulder_to_eye=0.25, arm_length=0.69, shoulder_offset=0.18
)
MODEL = PointingModel(
    BodyModel(shoulder_height=1.45, shoulder_to_eye=0.25, arm_length=0.69, shoulder_offset=0.0)
)


@dataclass(frozen=True)
class Session:
    """One recorded session of the thesis: a trajectory shape flown at a distance from the user."""

    name: str
    shape: str  # "circle" | "triangle"
    distance: float  # operator -> trajectory centre, m
    bearing: float  # direction of the trajectory centre seen from the operator, rad
    altitude: float  # m


#: Five sessions as in fig. 4.6: three triangles, two circles, operators 1.2-4 m away.
SESSIONS = (
    Session("triangle-s1", "triangle", 1.2, 0.3, 1.0),
    Session("triangle-s2", "triangle", 2.5, -0.4, 1.2),
    Session("triangle-s3", "triangle", 4.0, 0.1, 1.5),
    Session("circle-s4", "circle", 2.2, 0.6, 1.1),
    Session("circle-s5", "circle", 3.5, -0.2, 1.4),
)


def _triangle_path(phase: NDArray[np.float64]) -> NDArray[np.float64]:
    """Equilateral triangle (centroid at 0) at constant speed, corners rounded over ~0.3 s."""
    r = TRIANGLE_SIDE / math.sqrt(3.0)
    corners = np.array(
        [[r * math.cos(k * 2 * math.pi / 3), r * math.sin(k * 2 * math.pi / 3)] for k in range(3)]
    )
    out = np.zeros((len(phase), 2))
    # Average over a short window to round the corners like a real drone does.
    offsets = np.linspace(-0.15, 0.15, 7) / TRIANGLE_PERIOD
    for off in offsets:
        u = np.mod(phase + off, 1.0) * 3.0
        k = np.floor(u).astype(int) % 3
        frac = (u - np.floor(u))[:, None]
        out += corners[k] + frac * (corners[(k + 1) % 3] - corners[k])
    return out / len(offsets)


def trajectory(session: Session, t: NDArray[np.float64], phase0: float) -> NDArray[np.float64]:
    """Ground-truth drone positions (N,3) in the user frame {H} at times t (s)."""
    if session.shape == "circle":
        a = 2 * math.pi * (phase0 + t / CIRCLE_PERIOD)
        xy = CIRCLE_RADIUS * np.stack([np.cos(a), np.sin(a)], axis=1)
    else:
        xy = _triangle_path(phase0 + t / TRIANGLE_PERIOD)
    centre = session.distance * np.array([math.cos(session.bearing), math.sin(session.bearing)])
    z = session.altitude + 0.05 * np.sin(2 * math.pi * t / 9.0 + 7 * phase0)
    return np.column_stack([xy + centre, z])


def _rz(yaw: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ar1(rng: np.random.Generator, n: int, dt: float, tau: float, std: float) -> NDArray:
    """Band-limited noise (n,3): AR(1) with correlation time tau and stationary std."""
    a = math.exp(-dt / tau)
    w = rng.normal(0.0, std * math.sqrt(1 - a * a), (n, 3))
    out = np.empty((n, 3))
    out[0] = rng.normal(0.0, std, 3)
    for i in range(1, n):
        out[i] = a * out[i - 1] + w[i]
    return out


@dataclass
class Rays:
    """Rays of one pointing segment, with the ground truth needed to score it."""

    session: Session
    t: NDArray[np.float64]  # ray times, s (segment starts at 0)
    origins: NDArray[np.float64]
    directions: NDArray[np.float64]
    phase0: float


def follow(
    rng: np.random.Generator,
    target: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    t: NDArray[np.float64],
    person: Person | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rays (origins, directions) of the operator following target(times) -> (N,3) in {H}.

    The true arm puts the fingertip on the eye-target line from the offset shoulder, lags the
    target, trembles and wobbles about it, and the IMU heading drifts from the calibration at
    t[0]; the rays come from the model the system uses (the thesis model, offset 0). With a
    `person` (pointd.sim.population) their body, lag, wobble, tremor and drift are used and the
    model is the body their stature gives (`[users.body] height`)."""
    n = len(t)
    if person is None:
        body, model = TRUE_BODY, MODEL
        lag = float(rng.uniform(LAG[0], LAG[1]))  # the arm trails the drone
        tremor, wobble_std, wobble_tau = TREMOR, WOBBLE, 0.5
    else:
        body = person.body
        model = PointingModel(BodyModel.from_height(person.height, person.handedness))
        lag, wobble_tau = person.lag_s, person.wobble_tau_s
        tremor, wobble_std = math.radians(person.tremor_deg), math.radians(person.wobble_deg)
    aim = target(t - lag)
    # Tremor (fast) and pointing wobble (slow) as small rotation vectors about the eyes.
    wobble = _ar1(rng, n, 1 / RAY_HZ, 0.05, tremor) + _ar1(rng, n, 1 / RAY_HZ, wobble_tau, wobble_std)
    if person is None:  # drawn here, after the wobble: a fixed seed gives the cases it always did
        drift_rate = float(rng.uniform(-DRIFT, DRIFT))  # IMU heading drift, rad/s
    else:
        drift_rate = math.radians(person.drift_deg_per_min) / 60.0
    drift0 = float(rng.uniform(-math.pi, math.pi))  # IMU heading vs {H}: unknown to the solver
    qs = np.empty((n, 4))
    eyes = body.eyes
    for i in range(n):
        v = aim[i] - eyes
        v = v + np.cross(wobble[i], v)
        qs[i] = true_arm_quaternion(body, eyes + v, None, drift0 + drift_rate * (t[i] - t[0]))
    # The system calibrates heading once at the start: undo the initial drift only.
    return model.with_yaw_offset(-drift0).rays(qs)


def ray_times(duration: float, start: float = 0.0) -> NDArray[np.float64]:
    """50 Hz ray times of a `duration`-second window from `start` (at least 3 rays)."""
    return start + np.arange(max(int(round(duration * RAY_HZ)), 3)) / RAY_HZ


def make_rays(
    rng: np.random.Generator, session: Session, duration: float, person: Person | None = None
) -> Rays:
    """Operator follows a random segment of the session's trajectory for `duration` seconds."""
    t = ray_times(duration)
    phase0 = float(rng.uniform())
    origins, dirs = follow(rng, lambda tt: trajectory(session, tt, phase0), t, person)
    return Rays(session, t, origins, dirs, phase0)


@dataclass
class Robot:
    """One robot's odometry for a segment, in its own frame {R}, and its true T_hr."""

    points: NDArray[np.float64]  # odometry positions at the ray times, (N,3)
    yaw: float
    translation: NDArray[np.float64]
    vo_t: NDArray[np.float64]  # the raw 30 Hz odometry: times (M,) and positions (M,3)
    vo: NDArray[np.float64]

    @property
    def head(self) -> NDArray[np.float64]:
        """The operator's head top in {R} (ground truth)."""
        return (np.array([0.0, 0.0, HEAD_HEIGHT]) - self.translation) @ _rz(self.yaw)


def random_frame(rng: np.random.Generator) -> tuple[float, NDArray[np.float64]]:
    """A random T_hr: yaw in (-pi, pi], origin anywhere within 10 m horizontally, |z| <= 1 m."""
    yaw = float(rng.uniform(-math.pi, math.pi))
    rad = 10.0 * math.sqrt(float(rng.uniform()))
    ang = float(rng.uniform(-math.pi, math.pi))
    t = np.array([rad * math.cos(ang), rad * math.sin(ang), float(rng.uniform(-1.0, 1.0))])
    return yaw, t


def odometry(
    rng: np.random.Generator,
    path_r: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    ray_t: NDArray[np.float64],
    sigma: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(vo_t, vo, points): the 4.4.3 odometry of path_r(times) -> (M,3) in {R}, at 30 Hz from
    0.4 s before the first ray (for lags), and its positions interpolated at the ray times."""
    t_vo = np.arange(ray_t[0] - 0.4, ray_t[-1] + 2.0 / VO_HZ, 1.0 / VO_HZ)
    gt_r = path_r(t_vo)
    steps = np.diff(gt_r, axis=0) + (rng.normal(0.0, sigma, (len(t_vo) - 1, 3)) if sigma else 0)
    vo = np.vstack([gt_r[:1], gt_r[:1] + np.cumsum(steps, axis=0)])
    points = np.column_stack([np.interp(ray_t, t_vo, vo[:, k]) for k in range(3)])
    return t_vo, vo, points


def make_robot(
    rng: np.random.Generator,
    session: Session,
    ray_t: NDArray[np.float64],
    phase0: float,
    sigma: float,
) -> Robot:
    """The drone's odometry for the segment: 30 Hz VO random walk, interpolated at ray times."""
    yaw, trans = random_frame(rng)
    t_vo, vo, points = odometry(
        rng, lambda tt: (trajectory(session, tt, phase0) - trans) @ _rz(yaw), ray_t, sigma
    )
    return Robot(points, yaw, trans, t_vo, vo)


#: Runtime-pattern cases: the operator stands as in the sessions (1.2-4 m from the followed
#: drone, which hovers 1.0-1.5 m up) at any bearing; windows start anywhere in the patterns'
#: first loc_window_s; pattern size and period are the engine's defaults.
PATTERN_DISTANCE = (1.2, 4.0)
PATTERN_ALTITUDE = (1.0, 1.5)
_ENGINE = InteractionConfig()
PATTERN_WINDOW_START = _ENGINE.loc_window_s
PATTERN_RADIUS = _ENGINE.pattern_radius
PATTERN_PERIOD = _ENGINE.pattern_period_s


@dataclass
class PatternCase:
    """One localization session as the daemon flies it: every robot flies its session pattern
    (pointd.core.interaction.pattern_offset) from its hover pose, all started together at t = 0, and
    the operator follows robot `followed` over the window `t`."""

    t: NDArray[np.float64]
    origins: NDArray[np.float64]
    directions: NDArray[np.float64]
    followed: int
    frames: list[tuple[float, NDArray[np.float64]]]  # per robot: T_hr (yaw, translation)
    starts_r: list[NDArray[np.float64]]  # per robot: hover pose in {R}
    patterns: list[tuple[str, float]]  # per robot: (shape, vertical phase)

    def path_r(self, k: int, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Robot k's true positions in its own frame at times t (hovering before t = 0)."""
        shape, phase = self.patterns[k]
        off = [
            pattern_offset(shape, max(float(x), 0.0), PATTERN_RADIUS, PATTERN_PERIOD, phase)
            for x in t
        ]
        return self.starts_r[k] + np.array(off)

    def robot(self, rng: np.random.Generator, k: int, sigma: float) -> Robot:
        """Robot k's odometry over the window, with VO noise sigma."""
        yaw, trans = self.frames[k]
        t_vo, vo, points = odometry(rng, lambda tt: self.path_r(k, tt), self.t, sigma)
        return Robot(points, yaw, trans, t_vo, vo)


def make_pattern_case(
    rng: np.random.Generator, n_robots: int, duration: float, person: Person | None = None
) -> PatternCase:
    """A session of n_robots flying the daemon's patterns; the operator follows a random one."""
    patterns = session_patterns(n_robots)
    followed = int(rng.integers(n_robots))
    frames, starts = [], []
    for _ in range(n_robots):
        yaw, trans = random_frame(rng)
        dist = float(rng.uniform(*PATTERN_DISTANCE))
        bearing = float(rng.uniform(-math.pi, math.pi))
        hover_h = np.array(
            [dist * math.cos(bearing), dist * math.sin(bearing), rng.uniform(*PATTERN_ALTITUDE)]
        )
        frames.append((yaw, trans))
        starts.append((hover_h - trans) @ _rz(yaw))
    t = ray_times(duration, float(rng.uniform(0.0, PATTERN_WINDOW_START)))
    case = PatternCase(t, np.empty((0, 3)), np.empty((0, 3)), followed, frames, starts, patterns)
    yaw, trans = frames[followed]
    origins, dirs = follow(
        rng, lambda tt: case.path_r(followed, tt) @ _rz(yaw).T + trans, t, person
    )
    return dataclasses.replace(case, origins=origins, directions=dirs)


def head_error(transform_head: NDArray[np.float64]) -> float:
    """4.4.4 metric: horizontal distance of the transformed true head to (0, 0, head height)."""
    return float(math.hypot(transform_head[0], transform_head[1]))


@dataclass
class ThesisEstimate:
    """Result of the thesis solver, shaped like pointd.core.localization.Estimate where it matters."""

    yaw: float
    translation: NDArray[np.float64]
    residual: float

    def transform(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Robot-frame points -> user frame."""
        return np.asarray(p) @ _rz(self.yaw).T + self.translation


def thesis_localize(
    origins: NDArray[np.float64], directions: NDArray[np.float64], points: NDArray[np.float64]
) -> ThesisEstimate:
    """The thesis method (4.4.2): scipy BFGS, default options, numeric gradient, rho_0 = 0."""
    d = directions / np.linalg.norm(directions, axis=1)[:, None]

    def objective(rho: NDArray[np.float64]) -> float:
        return mean_angle(origins, d, points @ _rz(rho[3]).T + rho[:3])

    res = minimize(objective, np.zeros(4), method="BFGS")
    return ThesisEstimate(float(res.x[3]), np.asarray(res.x[:3]), float(res.fun))


def timed(fn, *args):
    """(result, seconds) of fn(*args), in CPU time of the calling thread.

    Thread CPU time rather than wall time: this machine is shared, and being descheduled would
    otherwise add noise to both methods alike."""
    t0 = time.thread_time()
    out = fn(*args)
    return out, time.thread_time() - t0


def other_session(rng: np.random.Generator, session: Session) -> Session:
    """A random session of the other shape (5.2: the ignored robot flies differently)."""
    others = [s for s in SESSIONS if s.shape != session.shape]
    return others[int(rng.integers(len(others)))]
