"""The thesis's studies as simulated sessions: a scripted participant, robots, the engine.

Scenarios
---------
* ``study3d`` (ch. 3.4): three targets at different heights (so both workspace
  surfaces are needed), visited in the order T1-T2-T3-T1; a target is cleared by
  keeping the robot 2 s inside the thesis's confirmation zone: 10 cm from the
  target's centre horizontally *and* 20 cm along z (both conditions, as in 3.4
  step 6). The robot and the user are co-localized (motion capture in the
  thesis), so T_hr is known and the robot is engaged by pointing and holding
  still. Afterwards the participant brings the robot down over the landing spot
  and lands it by holding still.
* ``landing`` (ch. 6.4.1): four targets on the corners of a 3.6 m square around
  the user, visited 1-2-4-3-1; the robot starts landed on target 1, the
  supervisor takes it off (and again 5 s after each landing), the first
  engagement is by localization from motion, later ones by pointing. The robot
  hovers over the pointed floor spot ("ground" follow mode) and is landed by
  holding still (0.5 s + 3-tick countdown).
* ``identify`` (ch. 5.2): two robots with unknown frames; both fly their own
  pattern, the participant follows the second one, the engine must pick it by
  residual, then the participant steers it to a point in {H}.

`World` steps a `SimPerson`, `SimRobot`s and the `Engine` at 50 Hz in simulated
time, plain loop, deterministic for a seed. A `Participant` decides what the
person does from what a real participant perceives: the robot's position, the
LED state (the engine's user/robot states) and vibrations (events).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from pointd.core import metrics
from pointd.core.actions import (
    Action,
    EmergencyStop,
    Hover,
    Jump,
    Land,
    RobotLed,
    SendSetpoint,
    Takeoff,
    UserLed,
    Vibrate,
)
from pointd.core.engine import (
    Engine,
    EngineConfig,
    Event,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.geometry import elevation
from pointd.core.interaction import Frame, to_h, to_r
from pointd.core.metrics import CLEAR_HOLD_S, HEAD, ZONE_HORIZONTAL, ZONE_VERTICAL
from pointd.core.pointing import BodyModel
from pointd.sim.person import SimPerson
from pointd.sim.robot import SimRobot

log = logging.getLogger(__name__)

USER = "participant"
TICK_HZ = 50.0


@dataclass(frozen=True)
class Target:
    """A named target position in the user frame {H}."""

    name: str
    position: tuple[float, float, float]

    @property
    def p(self) -> np.ndarray:
        """The position as an array."""
        return np.asarray(self.position, dtype=float)


@dataclass(frozen=True)
class RobotSetup:
    """A simulated robot: where it starts (in {H}), its true T_hr, whether the engine knows it."""

    name: str
    start_h: tuple[float, float, float]
    frame: Frame
    known: bool = True
    odometry_sigma: float = 0.0
    max_speed: float = 1.0
    takeoff_height: float = 1.0


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a simulated session."""

    name: str
    description: str
    robots: tuple[RobotSetup, ...]
    targets: tuple[Target, ...]
    order: tuple[str, ...]
    interaction: InteractionConfig
    safety: SafetyConfig
    true_body: BodyModel
    model_body: BodyModel
    person: dict = field(default_factory=dict)
    time_limit_s: float = 240.0
    landing_spot: tuple[float, float, float] | None = None
    follow: str | None = None  # identify: the robot the participant follows

    def target(self, name: str) -> Target:
        """The target called `name`."""
        return next(t for t in self.targets if t.name == name)

    def engine_config(self) -> EngineConfig:
        """The engine configuration this scenario runs with."""
        robots = tuple(
            RobotSpec(
                r.name,
                kind="sim",
                takeoff_height=r.takeoff_height,
                frame=r.frame if r.known else None,
            )
            for r in self.robots
        )
        user = UserSpec(USER, self.model_body)
        return EngineConfig((user,), robots, self.safety, self.interaction, tick_hz=TICK_HZ)


# ----------------------------------------------------------------------------- the world


class WorldBase:
    """What a participant perceives and records, whatever runs the devices.

    Subclasses provide `t` (the clock the person and engine share), `engine`,
    `person`, `robots` (name -> object with `.velocity`) and `robot_h(name)`.
    """

    engine: Engine
    person: SimPerson
    robots: dict

    def __init__(
        self, scenario: Scenario, user: str, progress: Callable[[str], None] | None
    ) -> None:
        self.scenario = scenario
        self.user = user
        self.dt = 1.0 / TICK_HZ
        self.k = 0
        self.t0 = 0.0
        self.watch: str | None = None
        self.events: list[Event] = []
        self.new_events: list[Event] = []
        self.felt: list[tuple[float, Vibrate]] = []
        self.trace_t: list[float] = []
        self.trace: dict[str, list[np.ndarray]] = {}
        self.trace_times: dict[str, list[float]] = {}
        self._progress = progress

    @property
    def t(self) -> float:
        """Current time on the shared clock."""
        raise NotImplementedError

    def robot_h(self, name: str) -> np.ndarray | None:
        """Where the person sees robot `name`, in {H}."""
        raise NotImplementedError

    def elapsed(self) -> float:
        """Seconds since the session started."""
        return self.t - self.t0

    def say(self, text: str) -> None:
        """A progress line, stamped with the session time."""
        line = f"[{self.elapsed():7.2f} s] {text}"
        if self._progress is not None:
            self._progress(line)
            log.debug(line)  # printed already: the log would say it twice
        else:
            log.info(line)

    def state(self, name: str) -> str:
        """The engine's state of robot `name` (what its LED shows)."""
        return str(self.engine.core.robots[name].mode)

    def user_state(self) -> str:
        """The engine's phase of the participant (what the bracelet LED shows)."""
        return str(self.engine.core.users[self.user].phase)

    def kinds(self) -> list[str]:
        """Kinds of the events of the last step."""
        return [e.kind for e in self.new_events]

    def record(self, events: list[Event]) -> None:
        """Take one tick's events and robot positions into the session record."""
        self.new_events = events
        self.events.extend(events)
        self.trace_t.append(self.t)
        for name in self.robots:
            p = self.robot_h(name)
            if p is not None:
                self.trace_times.setdefault(name, []).append(self.t)
                self.trace.setdefault(name, []).append(np.asarray(p, dtype=float))
        self.k += 1

    def path(self, name: str, t0: float, t1: float) -> np.ndarray:
        """Recorded positions (in {H}) of robot `name` between t0 and t1."""
        tt = np.asarray(self.trace_times.get(name, []))
        pts = np.asarray(self.trace.get(name, [])).reshape(-1, 3)
        return pts[(tt >= t0) & (tt <= t1)] if len(tt) else pts


class World(WorldBase):
    """Person, robots and engine stepped together in simulated time."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        progress: Callable[[str], None] | None = None,
        engine: Engine | None = None,
    ) -> None:
        super().__init__(scenario, USER, progress)
        rng = np.random.default_rng(seed)
        self.engine = engine if engine is not None else Engine(scenario.engine_config())
        self.person = SimPerson(scenario.true_body, seed=rng, **scenario.person)
        self.robots: dict[str, SimRobot] = {}
        for r in scenario.robots:
            start_r = to_r(r.frame, np.asarray(r.start_h, dtype=float))
            self.robots[r.name] = SimRobot(
                start_r,
                frame=r.frame,
                max_speed=r.max_speed,
                odometry_sigma=r.odometry_sigma,
                seed=rng,
            )
        self.imu_alive = True
        self.refused_actions = 0

    @property
    def t(self) -> float:
        """Simulated time: tick count / 50 Hz (exact, no accumulation)."""
        return self.k * self.dt

    def robot_h(self, name: str) -> np.ndarray:
        """True position of a robot in {H} (what the person sees)."""
        return self.robots[name].true_position_h

    def dispatch(self, actions: list[Action]) -> None:
        """Carry out the engine's actions on the simulated devices."""
        t = self.t
        for a in actions:
            if isinstance(a, Vibrate | UserLed):
                if isinstance(a, Vibrate):
                    self.felt.append((t, a))
                continue
            robot = self.robots.get(a.robot)
            if robot is None:
                continue
            ok = True
            if isinstance(a, SendSetpoint):
                ok = robot.setpoint(t, a.setpoint)
            elif isinstance(a, Takeoff):
                ok = robot.takeoff(t, a.height)
            elif isinstance(a, Land):
                ok = robot.land(t)
            elif isinstance(a, Hover):
                ok = robot.hover(t)
            elif isinstance(a, Jump):
                ok = robot.jump(t)
            elif isinstance(a, RobotLed):
                robot.set_led(a.led)
            elif isinstance(a, EmergencyStop):
                robot.emergency_stop(t)
            if not ok:
                self.refused_actions += 1
                log.debug("robot %s refused %s", a.robot, type(a).__name__)

    def step(self) -> None:
        """One 50 Hz tick: buttons, IMU sample, robot telemetry, engine, actions."""
        t = self.t
        for ev in self.person.button_events(t):
            self.engine.on_button(USER, ev)
        seen = None if self.watch is None else self.robot_h(self.watch)
        sample = self.person.step(t, seen)
        if self.imu_alive:
            self.engine.on_sample(USER, sample)
        for name, robot in self.robots.items():
            pose = robot.step(t)
            self.engine.on_pose(name, pose)
            self.engine.on_flight_state(name, robot.flight_state)
        self.dispatch(self.engine.tick(t))
        events = self.engine.drain_events()
        self.record(events)


# ----------------------------------------------------------------------------- participants


class Participant:
    """Base class of scripted participants: `update` after every world step."""

    def __init__(self, world: World) -> None:
        self.w = world
        self.done = False
        self.failed: str | None = None
        self.phase = "start"
        self.phase_t = 0.0

    def goto(self, phase: str) -> None:
        """Enter a new script phase."""
        self.phase = phase
        self.phase_t = self.w.t

    def since(self) -> float:
        """Seconds in the current script phase."""
        return self.w.t - self.phase_t

    def press_to_take_off(self, watch: str, text: str) -> None:
        """Look at (and point at) `watch`, press the button shortly, wait for take-off."""
        w = self.w
        w.watch = watch
        w.person.follow()
        w.person.press(w.t + 0.5)
        w.say(text)
        self.goto("taking_off")

    def update(self) -> None:
        """Decide what to do next (subclasses)."""
        raise NotImplementedError

    def result(self) -> dict:
        """Scenario metrics (subclasses)."""
        raise NotImplementedError


class ZoneTimer:
    """The 3D study's confirmation zone: clear after `CLEAR_HOLD_S` inside it."""

    def __init__(self) -> None:
        self.entered: float | None = None

    def update(self, t: float, robot: np.ndarray, target: np.ndarray) -> bool:
        """True once the robot has stayed in the zone long enough."""
        inside = (
            math.hypot(robot[0] - target[0], robot[1] - target[1]) <= ZONE_HORIZONTAL
            and abs(robot[2] - target[2]) <= ZONE_VERTICAL
        )
        if not inside:
            self.entered = None
            return False
        if self.entered is None:
            self.entered = t
        return t - self.entered >= CLEAR_HOLD_S - 1e-9


class Steering:
    """How the participant moves an engaged robot to a point with two workspaces.

    On the cylinder only height and bearing change; the radius changes only on
    the horizontal plane (trigger held). So: if the radius is wrong, hold the
    trigger and point at the target's spot at the robot's height; if the
    switch is refused near eye level (or would be), first move the robot off
    eye level on the cylinder; finally release and point at the target itself.
    """

    RADIUS_TOL = 0.05
    BAND_MARGIN_DEG = 3.0

    def __init__(self, p: Participant, band_deg: float) -> None:
        self.p = p
        self.band = band_deg
        self.mode = "plan"
        self.hold_z = 0.0
        self.aim: np.ndarray | None = None

    def _point(self, aim: np.ndarray) -> None:
        if self.aim is None or not np.allclose(aim, self.aim):
            self.aim = aim.copy()
            self.p.w.person.point_at(aim)

    def reset(self) -> None:
        """Start planning afresh (new target)."""
        if self.mode == "radial":
            self.p.w.person.release(self.p.w.t)
        self.mode = "plan"
        self.aim = None

    def update(self, robot_name: str, target: np.ndarray) -> None:
        """Steer toward `target` one tick."""
        w = self.p.w
        r = w.robot_h(robot_name)
        eyes = w.person.body.eyes
        rho_r, rho_t = math.hypot(r[0], r[1]), math.hypot(target[0], target[1])
        if self.mode == "plan":
            if abs(rho_r - rho_t) > self.RADIUS_TOL:
                if abs(math.degrees(elevation(eyes, r))) < self.band + self.BAND_MARGIN_DEG:
                    self.mode = "escape"
                else:
                    self.mode = "radial"
                    self.hold_z = float(r[2])
                    w.person.hold(w.t, None)
            else:
                self.mode = "height"
        if self.mode == "escape":
            below = eyes[2] - math.tan(math.radians(self.band + 2 * self.BAND_MARGIN_DEG)) * rho_r
            above = eyes[2] + math.tan(math.radians(self.band + 2 * self.BAND_MARGIN_DEG)) * rho_r
            z = below if abs(target[2] - below) <= abs(target[2] - above) else above
            az = math.atan2(r[1], r[0])
            self._point(np.array([rho_r * math.cos(az), rho_r * math.sin(az), z]))
            if abs(math.degrees(elevation(eyes, r))) >= self.band + self.BAND_MARGIN_DEG:
                self.mode = "plan"
                self.aim = None
        elif self.mode == "radial":
            if "refused" in w.kinds():
                w.person.release(w.t)
                self.mode = "escape"
                return
            self._point(np.array([target[0], target[1], self.hold_z]))
            near = math.hypot(r[0] - target[0], r[1] - target[1]) < 0.04
            slow = float(np.linalg.norm(w.robots[robot_name].velocity)) < 0.1
            if near and slow:
                w.person.release(w.t)
                self.mode = "height"
                self.aim = None
        if self.mode == "height":
            self._point(target)


class Study3DParticipant(Participant):
    """Ch. 3.4: take off, engage by pointing, clear T1-T2-T3-T1, land on the spot."""

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.robot = world.scenario.robots[0].name
        self.steer = Steering(self, world.scenario.interaction.unsafe_band_deg)
        self.zone = ZoneTimer()
        self.k = 0
        self.cleared: list[tuple[str, float]] = []
        self.engaged_t: float | None = None
        self.landed_t: float | None = None
        self.localized: dict | None = None
        self.landing_spot = np.asarray(world.scenario.landing_spot, dtype=float)

    def update(self) -> None:
        w, sc = self.w, self.w.scenario
        if self.phase == "start":
            self.press_to_take_off(self.robot, "participant presses the button: take off")
        elif self.phase == "taking_off":
            if w.state(self.robot) == "autonomous" and self.since() > 1.0:
                w.person.press(w.t + 0.3)
                w.say("robot hovering; second press starts the interaction")
                self.goto("selecting")
        elif self.phase == "selecting":
            for e in w.new_events:
                if e.kind == "localizing":
                    w.say("frame unknown: the robot flies its pattern, the arm follows it")
                elif e.kind == "identified":
                    self.localized = dict(e.data, t=e.t)
                    w.say(f"localized {e.data['robot']} (residual {e.data['residual_deg']:.1f} deg)")
            if "engaged" in w.kinds():
                self.engaged_t = w.t
                how = next((e.data.get("how") for e in w.new_events if e.kind == "engaged"), "")
                by = "after localization from motion" if how == "localized" else "by pointing"
                w.say(f"engaged {self.robot} {by} (vibration, jump); workspace cylinder")
                self.goto("target")
                self.steer.reset()
                w.say(f"target {sc.order[0]} lights up")
        elif self.phase == "target":
            name = sc.order[self.k]
            tgt = sc.target(name).p
            self.steer.update(self.robot, tgt)
            for e in w.new_events:
                if e.kind == "workspace":
                    w.say(f"workspace -> {e.data['surface']}")
                elif e.kind == "refused":
                    w.say(f"switch refused (vibration): {e.data.get('reason')}")
            if self.steer.mode == "height" and self.zone.update(w.t, w.robot_h(self.robot), tgt):
                self.cleared.append((name, w.t))
                seg = ""
                if len(self.cleared) > 1:
                    seg = f" ({w.t - self.cleared[-2][1]:.1f} s since {self.cleared[-2][0]})"
                w.say(f"target {name} cleared{seg}")
                self.zone = ZoneTimer()
                self.k += 1
                self.steer.reset()
                if self.k == len(sc.order):
                    w.say("all targets cleared; flying to the landing spot")
                    self.goto("to_landing")
                else:
                    w.say(f"target {sc.order[self.k]} lights up")
        elif self.phase == "to_landing":
            self.steer.update(self.robot, self.landing_spot)
            say_countdown(w)
            if w.state(self.robot) == "landed":
                self.landed_t = w.t
                w.say(f"{self.robot} landed")
                w.person.relax()
                self.done = True
        if "imu_stale" in w.kinds() or "emergency_stop" in w.kinds():
            self.failed = "unexpected stop"

    def result(self) -> dict:
        sc, w = self.w.scenario, self.w
        segments = []
        for i in range(1, len(self.cleared)):
            (a, t0), (b, t1) = self.cleared[i - 1], self.cleared[i]
            seg = metrics.segment(
                i, (a, b), w.path(self.robot, t0, t1), sc.target(a).p, sc.target(b).p, t0, t1
            )
            segments.append(seg)
        landing = None
        if self.landed_t is not None:
            le = metrics.landing_error(w.robot_h(self.robot), self.landing_spot)
            landing = {"error": le.error, "radial": le.radial, "tangential": le.tangential}
        out = {} if self.localized is None else {
            "localized": {
                "at_s": self.localized["t"] - w.t0,
                "residual_deg": self.localized.get("residual_deg"),
            }
        }
        return out | {
            "targets_cleared": len(self.cleared),
            "targets_total": len(sc.order),
            # Seconds since the run started; a run on configured devices is on the system's
            # monotonic clock, which clock_start_s gives (to match a recording's times).
            "clock_start_s": w.t0,
            "cleared": [{"target": n, "t": t - w.t0} for n, t in self.cleared],
            "engaged_at_s": None if self.engaged_t is None else self.engaged_t - w.t0,
            "segments": [s.to_dict() for s in segments],
            "summary": metrics.summarize_segments(segments),
            "landing": landing,
            "refusals": sum(1 for e in w.events if e.kind == "refused"),
            "workspace_switches": sum(1 for e in w.events if e.kind == "workspace"),
        }


class LandingParticipant(Participant):
    """Ch. 6.4.1: land the robot on targets 1-2-4-3-1 by pointing, from the centre."""

    RETAKEOFF_S = 5.0

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.robot = world.scenario.robots[0].name
        self.height = world.scenario.robots[0].takeoff_height
        self.k = 1  # index into order of the next target
        self.landings: list[dict] = []
        self.seg_t0: float | None = None
        self.seg_start: np.ndarray | None = None
        self.land_cmd_t: float | None = None
        self.first_engage_how: str | None = None

    def _aim_above(self, name: str) -> np.ndarray:
        p = self.w.scenario.target(name).p
        return np.array([p[0], p[1], self.height])

    def update(self) -> None:
        w, sc = self.w, self.w.scenario
        if self.phase == "start":
            w.watch = self.robot
            w.person.follow()
            w.engine.command("takeoff", {"robot": self.robot}, w.t)
            w.say(f"supervisor takes off {self.robot} from target {sc.order[0]}")
            self.goto("taking_off")
        elif self.phase == "taking_off":
            if w.state(self.robot) == "autonomous" and self.since() > 1.0:
                w.person.follow()
                w.person.press(w.t + 0.2)
                self.goto("engaging")
        elif self.phase == "engaging":
            for e in w.new_events:
                if e.kind == "localizing":
                    w.say("localization from motion: the robot flies its pattern, the arm follows")
                elif e.kind == "selecting":
                    w.say("pointing at the robot to select it")
                elif e.kind == "identified":
                    w.say(
                        f"identified {e.data['robot']} (residual {e.data['residual_deg']:.1f} deg)"
                    )
                elif e.kind == "engaged":
                    self.first_engage_how = self.first_engage_how or str(e.data["how"])
                    name = sc.order[self.k]
                    w.say(f"engaged ({e.data['how']}); next target {name}")
                    self.seg_start = w.robot_h(self.robot)
                    self.seg_t0 = None
                    w.person.point_at(self._aim_above(name))
                    self.goto("flying")
                elif e.kind == "refused":
                    w.say(f"refused: {e.data.get('reason')}; trying again")
                    w.person.press(w.t + 1.0)
        elif self.phase == "flying":
            if self.seg_t0 is None and self.seg_start is not None:
                if np.linalg.norm(w.robot_h(self.robot) - self.seg_start) >= 0.2:
                    self.seg_t0 = w.t
            say_countdown(w)
            for e in w.new_events:
                if e.kind == "landing":
                    self.land_cmd_t = w.t
                    w.say("land: moving above the spot, then landing")
            if w.state(self.robot) == "landed":
                name = sc.order[self.k]
                p = w.robot_h(self.robot)
                le = metrics.landing_error(p, sc.target(name).p)
                t0 = self.seg_t0 if self.seg_t0 is not None else self.phase_t
                t1 = self.land_cmd_t if self.land_cmd_t is not None else w.t
                path = w.path(self.robot, t0, w.t)
                prev = sc.target(sc.order[self.k - 1]).p
                seg = metrics.segment(
                    self.k, (sc.order[self.k - 1], name), path, prev, sc.target(name).p, t0, t1
                )
                seg = replace(seg, landing=le)
                self.landings.append(seg)
                w.say(
                    f"landed at target {name}: error {le.error:.2f} m "
                    f"(radial {le.radial:+.2f}, tangential {le.tangential:+.2f})"
                )
                w.person.follow()
                self.land_cmd_t = None
                self.k += 1
                if self.k == len(sc.order):
                    self.done = True
                else:
                    self.goto("waiting")
        elif self.phase == "waiting":
            if self.since() >= self.RETAKEOFF_S:
                w.engine.command("takeoff", {"robot": self.robot}, w.t)
                w.say("supervisor: automatic take-off after 5 s")
                self.goto("taking_off")
        if "emergency_stop" in w.kinds():
            self.failed = "emergency stop"

    def result(self) -> dict:
        path = np.asarray(self.w.trace.get(self.robot, [])).reshape(-1, 3)
        closest = float(np.min(np.hypot(path[:, 0], path[:, 1]))) if len(path) else None
        return {
            "closest_to_user_m": closest,
            "landings": len(self.landings),
            "landings_total": len(self.w.scenario.order) - 1,
            "first_engagement": self.first_engage_how,
            "segments": [s.to_dict() for s in self.landings],
            "summary": metrics.summarize_segments(self.landings),
        }


class IdentifyParticipant(Participant):
    """Ch. 5.2: follow one of two pattern-flying robots, then steer the identified one."""

    STEER_S = 10.0

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.followed = world.scenario.follow or world.scenario.robots[1].name
        self.identified: dict | None = None
        self.loc_t0: float | None = None
        self.goal: np.ndarray | None = None

    def update(self) -> None:
        w = self.w
        if self.phase == "start":
            self.press_to_take_off(self.followed, "press: both robots take off")
        elif self.phase == "taking_off":
            if all(w.state(n) == "autonomous" for n in w.robots) and self.since() > 1.0:
                w.person.press(w.t + 0.3)
                w.say(f"second press: localization; following {self.followed} with the arm")
                self.goto("localizing")
        elif self.phase == "localizing":
            for e in w.new_events:
                if e.kind == "localizing":
                    self.loc_t0 = e.t
                    w.say(f"robots fly their patterns: {', '.join(e.data['robots'])}")
                elif e.kind == "identified":
                    self.identified = dict(e.data, t=e.t)
                    others = ", ".join(f"{n} {r:.1f} deg" for n, r in e.data["others"].items())
                    w.say(
                        f"identified {e.data['robot']}: residual {e.data['residual_deg']:.1f} deg "
                        f"(others: {others})"
                    )
                elif e.kind == "engaged":
                    r = w.robot_h(self.followed)
                    rho, az = math.hypot(r[0], r[1]), math.atan2(r[1], r[0])
                    self.goal = np.array(
                        [rho * math.cos(az + 0.35), rho * math.sin(az + 0.35), 1.4]
                    )
                    w.person.point_at(self.goal)
                    w.say(f"engaged; steering to ({self.goal[0]:.2f}, {self.goal[1]:.2f}, 1.40)")
                    self.goto("steering")
                elif e.kind == "refused":
                    self.failed = str(e.data.get("reason"))
                    self.done = True
        elif self.phase == "steering" and self.since() >= self.STEER_S:
            err = float(np.linalg.norm(w.robot_h(self.followed) - self.goal))
            w.say(f"steering error after {self.STEER_S:.0f} s: {err:.2f} m")
            self.done = True

    def result(self) -> dict:
        w, sc = self.w, self.w.scenario
        out: dict = {"followed": self.followed, "identified": None, "correct": False}
        if self.identified is not None:
            name = self.identified["robot"]
            setup = next(r for r in sc.robots if r.name == name)
            est = tuple(self.identified["frame"])
            head_r = to_r(setup.frame, HEAD)
            head_est = to_h(est, head_r)
            out.update(
                identified=name,
                correct=name == self.followed,
                time_to_identify_s=self.identified["t"] - (self.loc_t0 or 0.0),
                residual_deg=self.identified["residual_deg"],
                other_residuals_deg=self.identified["others"],
                head_error_m=float(math.hypot(*(head_est[:2] - HEAD[:2]))),
            )
        if self.goal is not None and self.phase == "steering":
            out["steering_error_m"] = float(np.linalg.norm(w.robot_h(self.followed) - self.goal))
        others = [n for n in w.robots if n != self.followed]
        out["others_hovering"] = all(w.state(n) == "autonomous" for n in others)
        return out


# ----------------------------------------------------------------------------- definitions

TRUE_BODY = BodyModel(
    shoulder_height=1.42, shoulder_to_eye=0.27, arm_length=0.70, shoulder_offset=0.18
)
#: The body as measured before the session (3.4): close to, not equal to, the truth.
MODEL_BODY = BodyModel(
    shoulder_height=1.45, shoulder_to_eye=0.25, arm_length=0.69, shoulder_offset=0.15
)
PERSON = {"lag_s": 0.3, "tremor_deg": 0.4, "drift_deg_per_min": 1.0}


def study3d() -> Scenario:
    """The 3D study of ch. 3.4 (see module docstring)."""
    return Scenario(
        name="study3d",
        description="3D study (ch. 3.4): targets at three heights, both workspaces, 2 s zone hold",
        robots=(RobotSetup("cf1", (2.5, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), known=True),),
        targets=(
            Target("T1", (2.2, 1.0, 0.7)),
            Target("T2", (3.0, -0.5, 1.3)),
            Target("T3", (2.0, -1.6, 2.0)),
        ),
        order=("T1", "T2", "T3", "T1"),
        interaction=InteractionConfig(land_max_height=0.5),
        safety=SafetyConfig(geofence_min=(-3.5, -3.5, 0.0), geofence_max=(3.5, 3.5, 2.5)),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=240.0,
        landing_spot=(2.5, 0.0, 0.35),
    )


def landing() -> Scenario:
    """The landing study of ch. 6.4.1 (see module docstring)."""
    half = 1.8
    # Numbered clockwise seen from above, 1 front-left (x forward, y left).
    targets = (
        Target("1", (half, half, 0.0)),
        Target("2", (half, -half, 0.0)),
        Target("3", (-half, -half, 0.0)),
        Target("4", (-half, half, 0.0)),
    )
    frame = (0.7, -0.4, 0.0, math.radians(35.0))  # odometry frame unknown to the engine
    return Scenario(
        name="landing",
        description="landing study (ch. 6.4.1): 3.6 m square, order 1-2-4-3-1, user at the centre",
        robots=(
            RobotSetup("bebop", targets[0].position, frame, known=False, odometry_sigma=0.001),
        ),
        targets=targets,
        order=("1", "2", "4", "3", "1"),
        interaction=InteractionConfig(follow_mode="ground", loc_max_duration_s=30.0),
        safety=SafetyConfig(geofence_min=(-3.0, -3.0, 0.0), geofence_max=(3.0, 3.0, 2.5)),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=400.0,
    )


def identify() -> Scenario:
    """Two-robot identification by localization from motion (ch. 5.2)."""
    return Scenario(
        name="identify",
        description="identification (ch. 5.2): two robots fly distinct patterns, the user follows one",
        robots=(
            RobotSetup(
                "cf1",
                (2.0, 1.3, 0.0),
                (-1.0, 2.0, 0.0, math.radians(-60.0)),
                known=False,
                odometry_sigma=0.001,
            ),
            RobotSetup(
                "cf2",
                (2.3, -1.1, 0.0),
                (1.5, 0.5, 0.0, math.radians(120.0)),
                known=False,
                odometry_sigma=0.001,
            ),
        ),
        targets=(),
        order=(),
        interaction=InteractionConfig(land_by_pointing=False),
        safety=SafetyConfig(geofence_min=(-3.5, -3.5, 0.0), geofence_max=(3.5, 3.5, 2.5)),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=120.0,
        follow="cf2",
    )


def say_countdown(w: WorldBase) -> None:
    """The landing countdown's progress lines, worded alike in every scenario."""
    total = w.scenario.interaction.countdown_ticks
    for e in w.new_events:
        if e.kind == "landing_countdown":
            w.say("holding still: landing countdown started")
        elif e.kind == "landing_tick":
            w.say(f"landing countdown {e.data['tick']}/{total} (vibration)")
        elif e.kind == "landing_cancelled":
            w.say("landing countdown cancelled (arm moved)")


SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "study3d": study3d,
    "landing": landing,
    "identify": identify,
}
PARTICIPANTS: dict[str, type[Participant]] = {
    "study3d": Study3DParticipant,
    "landing": LandingParticipant,
    "identify": IdentifyParticipant,
}
#: Scenarios whose devices need more than `World` (pointd.sim.modalities registers them).
WORLDS: dict[str, type[World]] = {}


def get(name: str) -> Scenario:
    """The scenario called `name`; ValueError lists the known ones."""
    try:
        return SCENARIOS[name]()
    except KeyError:
        raise ValueError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})") from None


def with_overrides(scenario: Scenario, **changes: object) -> Scenario:
    """A copy of `scenario` with fields replaced (tests use it for variants)."""
    return replace(scenario, **changes)
