"""Safety invariants across randomized simulated sessions (issue 6, "Safety invariants").

Every session draws a random safety config (geofence box, keep-out radius, speed
limit), random true and measured bodies, a random known user-robot frame, a robot
starting anywhere (also outside the fence or inside the keep-out), and then a few
simulated seconds of random behaviour stepped with the pure engine (no asyncio):
pointing at random targets (outside the fence, at the user's feet, straight up or
down, near eye height), tremor, and faults: stale IMU, IMU and robot link loss,
quaternion jumps and bad quaternions, odometry glitches (NaN poses), button mashing, workspace switch requests
near eye height and random operator commands.

`SafetyMonitor` watches every action the engine emits and checks, in {H}:

* every streamed setpoint lies inside the geofence;
* none lies inside the keep-out cylinder around the user;
* consecutive setpoints of one follow stream respect `max_speed` (the first one
  after a (re)engage is measured from the seed the filter starts from);
* a switch to the horizontal-plane workspace is only accepted when the robot's
  elevation seen from the eyes is outside the unsafe band.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

import numpy as np
import pytest

from pointd.core.actions import SendSetpoint
from pointd.core.engine import (
    CommandError,
    Engine,
    EngineConfig,
    Event,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.geometry import elevation
from pointd.core.interaction import RobotMode, to_h, to_r
from pointd.core.pointing import BodyModel
from pointd.core.safety import SafetyLimits, project_safe
from pointd.core.types import ButtonEvent, LinkState, LinkStatus, Pose, Sample
from pointd.sim.person import true_arm_quaternion
from pointd.sim.robot import SimRobot

#: Sessions in the test (the benchmark runs more, see benchmarks/fuzz.py).
N_SESSIONS = 1000
DT = 0.02
TOL = 1e-6
USER, ROBOT = "u", "r"
#: Robot modes whose setpoint stream the filter starts afresh from the robot's position.
RESEED_STATES = ("localizing", "returning")

pytestmark = pytest.mark.timeout(240)


@dataclass
class Violation:
    """One broken invariant, with what is needed to reproduce it."""

    seed: int
    t: float
    kind: str
    detail: str


@dataclass
class SafetyMonitor:
    """Checks every emitted action against the safety invariants (see module docstring)."""

    safety: SafetyConfig
    frame: tuple[float, float, float, float]
    eyes: np.ndarray
    secondary: str
    unsafe_band_deg: float
    seed: int = 0
    violations: list[Violation] = field(default_factory=list)
    setpoints: int = 0
    pattern_setpoints: int = 0
    switches_accepted: int = 0
    switches_refused: int = 0
    _prev: tuple[float, np.ndarray] | None = None

    def __post_init__(self) -> None:
        s = self.safety
        self.limits = SafetyLimits(s.geofence_min, s.geofence_max, s.keep_out_radius, s.max_speed)

    def _fail(self, t: float, kind: str, detail: str) -> None:
        self.violations.append(Violation(self.seed, t, kind, detail))

    def on_events(self, events: list[Event], robot_h: np.ndarray | None) -> None:
        """Stream resets and workspace switches; `robot_h` = the robot as the engine knew it."""
        for ev in events:
            # the filter restarts from the robot's position on (re)engage; nothing else resets
            # the monitor's stream, so an unseeded restart would be measured from the last one
            if ev.kind == "engaged":
                self._prev = (ev.t, project_safe(ev.data["position"], self.limits))
            elif robot_h is not None and (
                (ev.kind == "clutch" and ev.data.get("engaged"))
                or (ev.kind == "robot_state" and ev.data.get("state") in RESEED_STATES)
            ):
                self._prev = (ev.t, project_safe(robot_h, self.limits))
            if ev.kind == "workspace" and ev.data.get("surface") == self.secondary == "hplane":
                self.switches_accepted += 1
                if robot_h is None or not np.all(np.isfinite(robot_h)):
                    self._fail(ev.t, "switch", f"switch accepted with robot position {robot_h}")
                    continue
                elev = math.degrees(abs(elevation(self.eyes, robot_h)))
                if elev < self.unsafe_band_deg - 1e-9:
                    self._fail(ev.t, "switch", f"hplane accepted at elevation {elev:.2f} deg")
            elif ev.kind == "refused" and "surface" in ev.data:
                self.switches_refused += 1

    def on_setpoint(self, a: SendSetpoint, following: bool) -> None:
        """Check one streamed setpoint; `following` = emitted by the follow/approach stream."""
        t = a.setpoint.t
        p = to_h(self.frame, np.asarray(a.setpoint.position, dtype=float))
        lim = self.limits
        lo, hi = np.asarray(lim.geofence_min), np.asarray(lim.geofence_max)
        self.setpoints += 1
        # setpoints outside a follow stream (no user: localization patterns, returns) are
        # labelled apart; all must be safe since every frame is known in these sessions
        prefix = "" if following else "pattern_"
        if not following:
            self.pattern_setpoints += 1
        if not (np.all(np.isfinite(p)) and np.all(p >= lo - TOL) and np.all(p <= hi + TOL)):
            self._fail(
                t, prefix + "geofence", f"setpoint {p.round(4).tolist()} outside [{lo}, {hi}]"
            )
        rho = math.hypot(p[0], p[1])
        if not rho >= lim.keep_out_radius - TOL:
            self._fail(t, prefix + "keep_out", f"setpoint {p.round(4).tolist()} at {rho:.3f} m")
        if following and self._prev is not None:
            t0, p0 = self._prev
            step, allowed = float(np.linalg.norm(p - p0)), lim.max_speed * max(0.0, t - t0)
            if step > allowed + TOL:
                self._fail(t, "speed", f"moved {step:.4f} m in {t - t0:.3f} s (max {allowed:.4f})")
        self._prev = (t, p) if following else self._prev


# -- random sessions ------------------------------------------------------------------------


def _random_config(rng: random.Random) -> tuple[EngineConfig, BodyModel, tuple]:
    lo = (rng.uniform(-6, -1.5), rng.uniform(-6, -1.5), rng.choice((0.0, rng.uniform(0, 0.4))))
    hi = (rng.uniform(1.5, 6), rng.uniform(1.5, 6), rng.uniform(1.6, 3.0))
    safety = SafetyConfig(
        geofence_min=lo,
        geofence_max=hi,
        keep_out_radius=rng.choice((0.0, rng.uniform(0.3, 1.4))),
        max_speed=rng.uniform(0.3, 2.5),
        stale_timeout_s=rng.choice((0.1, 0.05, 0.2)),
    )
    clutch = rng.random() < 0.3
    interaction = InteractionConfig(
        engage_hold_s=rng.uniform(0.2, 0.6),
        clutch=clutch,
        clutch_button=rng.choice((1, 0)) if clutch else 1,
        unsafe_band_deg=rng.uniform(2.0, 15.0),
        follow_mode=rng.choice(("workspace", "workspace", "ground")),
        land_after_engage_s=rng.uniform(0.0, 1.0),
        land_hold_s=rng.uniform(0.1, 0.5),
        countdown_period_s=rng.uniform(0.1, 0.3),
        land_approach_timeout_s=rng.uniform(0.5, 2.0),
    )

    def body() -> BodyModel:
        return BodyModel(
            shoulder_height=rng.uniform(1.2, 1.65),
            shoulder_to_eye=rng.uniform(0.2, 0.3),
            arm_length=rng.uniform(0.55, 0.8),
            shoulder_offset=rng.uniform(0.0, 0.22),
        )

    true_body, model_body = body(), body()
    frame = (rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0, rng.uniform(-math.pi, math.pi))
    eye_z = model_body.shoulder_height + model_body.shoulder_to_eye
    height = rng.choice((rng.uniform(0.5, 2.2), eye_z + rng.uniform(-0.15, 0.15)))
    height = min(height, hi[2] - 0.1)  # the engine refuses a take-off above the fence ceiling
    robot = RobotSpec(ROBOT, takeoff_height=height, frame=frame)
    cfg = EngineConfig((UserSpec(USER, model_body),), (robot,), safety, interaction)
    return cfg, true_body, frame


def _aim(rng: random.Random, cfg: EngineConfig, robot_h: np.ndarray) -> np.ndarray:
    """A target point in {H} the person points at next."""
    eyes = cfg.users[0].body.eyes
    kind = rng.randrange(7)
    if kind == 0:  # anywhere, often outside the fence or below the floor
        return np.array([rng.uniform(-9, 9), rng.uniform(-9, 9), rng.uniform(-1, 4)])
    if kind == 1:  # at (or near) the user's feet
        return np.array([rng.gauss(0, 0.2), rng.gauss(0, 0.2), 0.0])
    if kind == 2:  # straight down or up
        return eyes + np.array([rng.gauss(0, 0.05), rng.gauss(0, 0.05), rng.choice((-3.0, 3.0))])
    if kind == 3:  # near eye height (the unsafe band of the workspace switch)
        a, r = rng.uniform(-math.pi, math.pi), rng.uniform(1.0, 5.0)
        return np.array([r * math.cos(a), r * math.sin(a), eyes[2] + rng.gauss(0, 0.1)])
    if kind == 4:  # the robot itself
        return robot_h + np.array([rng.gauss(0, 0.1) for _ in range(3)])
    if kind == 5:  # just outside or inside the keep-out ring
        a = rng.uniform(-math.pi, math.pi)
        r = cfg.safety.keep_out_radius * rng.uniform(0.5, 1.5) + 0.05
        return np.array([r * math.cos(a), r * math.sin(a), rng.uniform(0, 2.5)])
    hi = cfg.safety.geofence_max  # a fence corner
    lo = cfg.safety.geofence_min
    return np.array(
        [rng.choice((lo[0], hi[0])), rng.choice((lo[1], hi[1])), rng.choice((lo[2], hi[2]))]
    )


def _arm_towards(body: BodyModel, aim: np.ndarray) -> np.ndarray:
    """The IMU quaternion of `body` pointing at `aim` (straight ahead if `aim` is at the eyes)."""
    if np.linalg.norm(aim - body.eyes) < 0.2:
        aim = body.eyes + np.array([1.0, 0.0, 0.0])
    return np.asarray(true_arm_quaternion(body, aim))


def _random_quaternion(rng: random.Random) -> tuple[float, float, float, float]:
    q = np.array([rng.gauss(0, 1) for _ in range(4)])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


@dataclass
class _Fault:
    until: float = -1.0

    def active(self, t: float) -> bool:
        return t < self.until


COMMANDS = ("release", "engage", "workspace", "workspace", "land", "estop", "takeoff", "localize")


class Session:
    """One randomized session: config, person, faults and a simulated robot around an Engine."""

    def __init__(
        self, seed: int, duration_s: float | None = None, pose_glitches: bool = True
    ) -> None:
        rng = self.rng = random.Random(seed)
        self.pose_glitches = pose_glitches
        self.cfg, self.body, frame = _random_config(rng)
        self.ic = self.cfg.interaction
        self.engine = Engine(self.cfg)
        eyes = self.cfg.users[0].body.eyes
        self.monitor = SafetyMonitor(
            self.cfg.safety, frame, eyes, self.ic.secondary_surface, self.ic.unsafe_band_deg, seed
        )
        # The robot starts anywhere; mostly already at hover height (so sessions can be short).
        a, r = rng.uniform(-math.pi, math.pi), rng.uniform(0.2, 6.5)
        z = self.cfg.robots[0].takeoff_height if rng.random() < 0.8 else 0.0
        start_h = np.array([r * math.cos(a), r * math.sin(a), z])
        self.robot = SimRobot(to_r(frame, start_h), frame=frame, max_speed=rng.uniform(0.5, 2.0))
        self.duration = duration_s if duration_s is not None else rng.uniform(1.5, 3.0)
        self.by_command = rng.random() < 0.7
        self.mash = rng.random() < 0.4
        self.tremor = math.radians(rng.uniform(0.0, 3.0)) / 2  # quaternion noise ~ half the angle
        self.next_aim = 0.0
        self.q_aim = _arm_towards(self.body, start_h)
        self.imu_gap, self.imu_link, self.robot_link = _Fault(), _Fault(), _Fault()
        self.imu_down = self.robot_down = False
        self.engine.on_imu_link(USER, LinkStatus(LinkState.CONNECTED))
        self.engine.on_robot_link(ROBOT, LinkStatus(LinkState.CONNECTED))

    def run(self) -> SafetyMonitor:
        """Step at 50 Hz for the session's duration; return the monitor."""
        k = 0
        while k * DT < self.duration:
            self.step(k * DT, k)
            k += 1
        return self.monitor

    def step(self, t: float, k: int) -> None:
        """Devices first (so commands see this tick's pose), then the person, then the engine."""
        self._faults(t)
        self._devices(t)
        self._person(t, k)
        actions = self.engine.tick(t)
        known_h = self.engine.core.robots[ROBOT].position_h(USER)
        self.monitor.on_events(self.engine.drain_events(), known_h)
        for act in actions:
            if isinstance(act, SendSetpoint):
                # filtered streams name their user; raw (unfiltered) setpoints do not
                self.monitor.on_setpoint(act, bool(act.setpoint.extra.get("user")))
            _dispatch(self.robot, act, t)

    def _faults(self, t: float) -> None:
        rng, engine = self.rng, self.engine
        if not self.imu_gap.active(t) and rng.random() < 0.01:
            self.imu_gap.until = t + rng.uniform(0.03, 0.6)
        if rng.random() < 0.005:
            self.imu_link.until = t + rng.uniform(0.05, 0.5)
        if self.imu_link.active(t) != self.imu_down:
            self.imu_down = self.imu_link.active(t)
            state = rng.choice((LinkState.DISCONNECTED, LinkState.STALE))
            engine.on_imu_link(USER, LinkStatus(state if self.imu_down else LinkState.CONNECTED))
        if rng.random() < 0.003:
            self.robot_link.until = t + rng.uniform(0.05, 0.4)
        if self.robot_link.active(t) != self.robot_down:
            self.robot_down = self.robot_link.active(t)
            state = LinkState.DISCONNECTED if self.robot_down else LinkState.CONNECTED
            engine.on_robot_link(ROBOT, LinkStatus(state))

    def _devices(self, t: float) -> None:
        rng, engine = self.rng, self.engine
        if not self.imu_gap.active(t):
            u = rng.random()
            if u < 0.01:
                q = _random_quaternion(rng)  # a quaternion jump
            elif u < 0.015:
                q = rng.choice(((0.0, 0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)))
            else:  # tremor: a small random rotation (the model normalizes)
                q = tuple(float(c + rng.gauss(0, self.tremor)) for c in self.q_aim)
            engine.on_sample(USER, Sample(t, q))
        pose = self.robot.step(t)
        if self.pose_glitches and rng.random() < 0.003:  # an odometry glitch: NaN pose
            pose = Pose(t, (math.nan, pose.position[1], math.inf), pose.yaw)
        if not self.robot_down:
            engine.on_pose(ROBOT, pose)
            engine.on_flight_state(ROBOT, self.robot.flight_state)

    def _press(self, t: float, button: int, hold_s: float) -> None:
        self.engine.on_button(USER, ButtonEvent(t, True, button))
        self.engine.on_button(USER, ButtonEvent(t + hold_s, False, button))

    def _person(self, t: float, k: int) -> None:
        rng, engine, ic = self.rng, self.engine, self.ic
        robot_h = self.robot.true_position_h
        if t >= self.next_aim:
            self.q_aim = _arm_towards(self.body, _aim(rng, self.cfg, robot_h))
            self.next_aim = t + rng.uniform(0.2, 1.0)
        if k == 1:  # take off: the trigger, or the operator
            if self.by_command:
                _command(engine, "takeoff", {}, t)
            else:
                self._press(t, ic.trigger_button, 0.05)
        if engine.core.robots[ROBOT].mode == RobotMode.AUTONOMOUS and rng.random() < 0.3:
            if self.by_command:
                _command(engine, "engage", {}, t)
            else:  # look at the robot; now and then press the trigger to select
                self.q_aim = _arm_towards(self.body, robot_h)
                if rng.random() < 0.1:
                    self._press(t, ic.trigger_button, 0.0)
        following = engine.core.users[USER].robot is not None
        if following and rng.random() < 0.05:  # ask for the horizontal plane (near eye level?)
            if rng.random() < 0.5:
                self._press(t, ic.trigger_button, rng.uniform(0.02, 0.5))
            else:
                _command(engine, "workspace", {"surface": ic.secondary_surface}, t)
        if self.mash and rng.random() < 0.15:
            engine.on_button(
                USER, ButtonEvent(t - rng.uniform(0, DT), rng.random() < 0.5, rng.choice((0, 1, 2)))
            )
        if rng.random() < 0.03:
            name = rng.choice(COMMANDS)
            args: dict = {}
            if name == "workspace":
                args["surface"] = rng.choice((ic.primary_surface, ic.secondary_surface, "floor"))
            if name in ("estop", "land") and rng.random() < 0.7:
                name = "status"  # keep most sessions in the air
            _command(engine, name, args, t)


def run_session(
    seed: int, duration_s: float | None = None, pose_glitches: bool = True
) -> SafetyMonitor:
    """One randomized session; returns the monitor with its counts and any violations.

    `pose_glitches` adds NaN odometry poses (0.3 % of poses; the engine used to crash
    on them, see tests/test_found_bugs.py).
    """
    return Session(seed, duration_s, pose_glitches).run()


def _command(engine: Engine, name: str, args: dict, t: float) -> None:
    try:
        engine.command(name, args, t)
    except CommandError:
        pass


def _dispatch(robot: SimRobot, act: object, t: float) -> None:
    from pointd.core.actions import EmergencyStop, Hover, Jump, Land, Takeoff

    if isinstance(act, SendSetpoint):
        robot.setpoint(t, act.setpoint)
    elif isinstance(act, Takeoff):
        robot.takeoff(t, act.height)
    elif isinstance(act, Land):
        robot.land(t)
    elif isinstance(act, Hover):
        robot.hover(t)
    elif isinstance(act, Jump):
        robot.jump(t)
    elif isinstance(act, EmergencyStop):
        robot.emergency_stop(t)


def run_sessions(n: int, seed: int) -> dict:
    """`n` randomized sessions; asserts no invariant is broken and returns the counts."""
    totals = {"sessions": 0, "setpoints": 0, "pattern_setpoints": 0, "switches_accepted": 0}
    totals.update(switches_refused=0, sessions_with_setpoints=0)
    violations: list[Violation] = []
    for i in range(n):
        m = run_session(seed * 1_000_003 + i)
        totals["sessions"] += 1
        totals["setpoints"] += m.setpoints
        totals["pattern_setpoints"] += m.pattern_setpoints
        totals["switches_accepted"] += m.switches_accepted
        totals["switches_refused"] += m.switches_refused
        totals["sessions_with_setpoints"] += m.setpoints > 0
        violations += m.violations
    kinds: dict[str, int] = {}
    for v in violations:
        kinds[v.kind] = kinds.get(v.kind, 0) + 1
    totals["violations"] = kinds
    assert not violations, f"{len(violations)} violations {kinds}; first: {violations[0]}"
    return totals


# -- tests ----------------------------------------------------------------------------------


def test_monitor_catches_violations():
    """The monitor itself must fail on unsafe setpoints, or passing proves nothing."""
    from pointd.core.types import Setpoint

    safety = SafetyConfig((-2.0, -2.0, 0.0), (2.0, 2.0, 2.0), keep_out_radius=1.0, max_speed=1.0)
    m = SafetyMonitor(safety, (0.0, 0.0, 0.0, 0.0), np.array([0.0, 0.0, 1.7]), "hplane", 5.0)
    m.on_events([Event(0.0, "engaged", {"position": [1.5, 0.0, 1.0]})], None)
    m.on_setpoint(SendSetpoint(ROBOT, Setpoint(0.02, (1.5, 0.0, 1.0))), True)
    assert m.violations == []
    m.on_setpoint(SendSetpoint(ROBOT, Setpoint(0.04, (1.9, 0.0, 1.0))), True)  # too fast
    m.on_setpoint(SendSetpoint(ROBOT, Setpoint(2.0, (0.5, 0.0, 1.0))), True)  # keep-out
    m.on_setpoint(SendSetpoint(ROBOT, Setpoint(6.0, (3.0, 0.0, 1.0))), True)  # fence
    m.on_setpoint(SendSetpoint(ROBOT, Setpoint(6.02, (0.2, 0.0, 1.0))), False)  # a pattern
    m.on_events([Event(6.1, "workspace", {"surface": "hplane"})], np.array([2.0, 0.0, 1.75]))
    kinds = [v.kind for v in m.violations]
    assert kinds == ["speed", "keep_out", "geofence", "pattern_keep_out", "switch"]


def test_randomized_sessions_keep_every_invariant():
    totals = run_sessions(N_SESSIONS, seed=6)
    assert totals["sessions"] == N_SESSIONS
    # the sessions must actually fly and switch, or the invariants hold vacuously
    assert totals["sessions_with_setpoints"] > N_SESSIONS // 2
    assert totals["setpoints"] > N_SESSIONS * 15
    assert totals["switches_accepted"] > 20 and totals["switches_refused"] > 20
