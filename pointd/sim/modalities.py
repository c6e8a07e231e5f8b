"""Simulated sessions of the thesis's other ways in (issue: speech, things, laser).

Scenarios
---------
* ``speech`` (ch. 5.1.1): three co-localized robots hover; the participant points at one and
  says "You and another 1!" (it and its nearest neighbour are selected), points at a floor
  spot and says "Go there!" (the pair flies there keeping its formation), then "Land!". An
  unknown phrase first is refused with what was understood. Reports the utterance-to-action
  latency (simulated: the engine's part only) and where the group arrived.
* ``things`` (ch. 7.2): two smart lights, a ceiling lamp (a point) and a desk lamp (a box).
  The participant points at the lamp and holds still (it previews at 30%, then latches on),
  glances at the desk lamp and away (preview, then back off), switches the desk lamp on and
  the ceiling lamp off again. Simulated lights report their state back as a Zigbee2MQTT
  device does on its state topic.
* ``laser`` (ch. 6.2): a pan-tilt laser turret on the ceiling draws the pointed floor spot.
  The participant points at four floor spots in turn, up at the sky, and at the floor again;
  reports how far the dot lands from where they really point (the pointing model's bias,
  which the dot lets them correct), and checks the beam went off (never up) for the sky.

* ``heading`` (ch. 4.3): one robot placed in front of the participant facing away from them
  (10 deg off, as a hurried placement would be); after take-off a press, one pointing gesture
  held still fixes the frame and engages it; the participant steers it to a point.
* ``global`` (ch. 4.1): the robot's odometry is the world frame and the participant's pose in
  it is known (a tracker 5 cm / 2 deg off): no localization step; point, hold, steer.

* ``walking`` (ch. 4.5): two robots of unknown frame fly their patterns while the participant,
  following one with the arm, walks 5 m (0.5 m/s, turning 30 deg); their pose comes from a
  tracker (2 cm / 1 deg noise). Localization from motion must still pick the right robot and
  its frame; the participant then steers it to a point fixed in the room while walking on.

* ``markers`` (ch. 4.2, 5.2.1): two robots of unknown frame carry ArUco cubes; the participant
  looks at the second with a wrist camera (narrow lens, 30 deg): seeing its marker for three
  frames in a row identifies it, fixes its frame and engages it at once. The simulated camera
  sees what the true arm points it at, with 1 deg / 1 % pose noise; the engine computes the
  camera pose from its body model, so the model's bias is in the frame as it would be.

The heading and global scenarios report the frame's error where it matters (the participant's head, 4.4.4's metric, and
the steering goal) and the time from the press to an engaged robot.

`register()` adds these to `pointd.sim.scenarios`'s tables; the runner calls it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from pointd.core.actions import Action
from pointd.core.engine import CommandError, EngineConfig, InteractionConfig, SafetyConfig
from pointd.core.feedback import PURPLE
from pointd.core.frames import compose, frame_from_world, invert
from pointd.core.interaction import to_h, to_r
from pointd.core.laser import LaserAim, TurretSpec
from pointd.core.markers import FACES, Arm, MarkerSpec, detection_from_truth, visible_face
from pointd.core.metrics import HEAD
from pointd.core.things import ThingsConfig, ThingSet, ThingSpec
from pointd.sim import scenarios
from pointd.sim.scenarios import (
    MODEL_BODY,
    PERSON,
    TRUE_BODY,
    Participant,
    RobotSetup,
    Scenario,
    World,
)

KNOWN = (0.0, 0.0, 0.0, 0.0)  # co-localized: T_hr known (motion capture in the thesis)


def speech() -> Scenario:
    """Spoken selection and motion commands with pointing (see module docstring)."""
    return Scenario(
        name="speech",
        description="speech (ch. 5.1.1): 'You and another 1!', 'Go there!', 'Land!' with pointing",
        robots=(
            RobotSetup("cf1", (2.0, 1.4, 0.0), KNOWN),
            RobotSetup("cf2", (2.6, -0.2, 0.0), KNOWN),
            RobotSetup("cf3", (2.2, -1.3, 0.0), KNOWN),
        ),
        targets=(scenarios.Target("spot", (3.0, 1.0, 0.0)),),
        order=(),
        interaction=InteractionConfig(land_by_pointing=False),
        safety=SafetyConfig(geofence_min=(-3.5, -3.5, 0.0), geofence_max=(3.5, 3.5, 2.5)),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=90.0,
    )


class SpeechParticipant(Participant):
    """Ch. 5.1.1: select two robots by voice and pointing, send them to a spot, land them."""

    AIM_S = 1.5  # the arm settles on a target before the participant speaks

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.latencies: list[float] = []
        self.refusal: str | None = None
        self.selected: list[str] = []
        self.arrived: dict[str, float] = {}
        self.said_t = 0.0
        self.start_h: dict[str, np.ndarray] = {}
        self.goals: dict[str, list[float]] = {}
        self.go_t = 0.0
        self.travel_s: float | None = None

    def _say(self, text: str) -> dict | None:
        w = self.w
        self.said_t = w.t
        try:
            reply = w.engine.command("say", {"text": text}, w.t)
        except CommandError as exc:
            w.say(f"said {text!r}: {exc}")
            return None
        w.say(f"said {text!r}: {reply.get('verb')}")
        return reply

    def _acted(self, robots: list[str]) -> None:
        """Latency: from the utterance to the first tick carrying its actions (LED, move, land)."""
        self.latencies.append(self.w.t - self.said_t)

    def update(self) -> None:
        w, sc = self.w, self.w.scenario
        if self.phase == "start":
            self.press_to_take_off("cf2", "press: all three robots take off")
        elif self.phase == "taking_off":
            if all(w.state(n) == "autonomous" for n in w.robots) and self.since() > 1.0:
                w.person.point_at(w.robot_h("cf2"))
                w.watch = None
                self.goto("mumble")
        elif self.phase == "mumble" and self.since() > self.AIM_S:
            if self._say("You and another banana!") is None:
                self.refusal = "refused"
            self.goto("select")
        elif self.phase == "select" and self.since() > 0.5:
            reply = self._say("You and another 1!")
            if reply is None:
                self.failed = "selection refused"
                self.done = True
                return
            self.selected = list(reply["selected"])
            self.goto("selected")
        elif self.phase == "selected":
            if all(w.robots[n].led is not None and w.robots[n].led.rgb == PURPLE for n in self.selected):
                self._acted(self.selected)  # the robots show they are selected
                spot = sc.target("spot").p
                w.person.point_at(spot)
                w.say(f"pointing at the floor spot ({spot[0]:.1f}, {spot[1]:.1f})")
                self.goto("aim_spot")
        elif self.phase == "aim_spot" and self.since() > self.AIM_S:
            self.start_h = {n: w.robot_h(n).copy() for n in self.selected}
            reply = self._say("Go there!")
            if reply is None:
                self.failed = "go there refused"
                self.done = True
                return
            self.goals = reply["goals"]
            self.go_t = w.t
            self.goto("going")
        elif self.phase == "going":
            if len(self.latencies) == 1 and any(
                float(np.linalg.norm(w.robot_h(n) - self.start_h[n])) > 1e-6 for n in self.selected
            ):
                self._acted(self.selected)
            for e in w.new_events:
                if e.kind == "arrived":
                    self.arrived[e.data["robot"]] = e.data["error_m"]
            if set(self.arrived) >= set(self.selected):
                self.travel_s = w.t - self.go_t
                w.say(f"arrived after {self.travel_s:.1f} s; saying 'Land!'")
                self._say("Land!")
                self.goto("landing")
        elif self.phase == "landing":
            if len(self.latencies) == 2 and any(w.state(n) == "landing" for n in self.selected):
                self._acted(self.selected)
            if all(w.state(n) == "landed" for n in self.selected):
                w.say("both landed")
                self.done = True

    def result(self) -> dict:
        w, sc = self.w, self.w.scenario
        out: dict = {
            "selected": self.selected,
            "unknown_phrase_refused": self.refusal is not None,
            "utterance_to_action_s": [round(x, 3) for x in self.latencies],
        }
        if self.goals:
            spot = sc.target("spot").p
            pts = np.array([w.robot_h(n) for n in self.selected])
            centre = pts[:, :2].mean(axis=0)
            out["group_centre_error_m"] = float(math.hypot(*(centre - spot[:2])))
            out["travel_s"] = self.travel_s
            out["others_hovering"] = all(
                w.state(n) == "autonomous" for n in w.robots if n not in self.selected
            )
        return out


THINGS = (
    ThingSpec("ceiling", position=(2.5, 1.0, 2.4)),
    ThingSpec("desk", box=((1.6, -2.0, 0.7), (2.2, -1.4, 1.0))),
)


class ThingsScenario(Scenario):
    """A scenario with things to point at."""

    def engine_config(self) -> EngineConfig:
        return replace(super().engine_config(), things=THINGS, things_config=ThingsConfig())


def things() -> Scenario:
    """Pointing at smart lights (see module docstring)."""
    return ThingsScenario(
        name="things",
        description="things (ch. 7.2): point at a light and hold still to switch it",
        robots=(),
        targets=(),
        order=(),
        interaction=InteractionConfig(),
        safety=SafetyConfig(),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=60.0,
    )


class ThingsWorld(World):
    """The world plus simulated lights that report their state, as a Zigbee2MQTT bulb does."""

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)
        self.lights: dict[str, tuple[bool, float]] = {s.name: (False, 1.0) for s in THINGS}
        self.light_log: list[tuple[float, str, bool, float]] = []

    def dispatch(self, actions: list[Action]) -> None:
        rest = []
        for a in actions:
            if isinstance(a, ThingSet):
                self.lights[a.thing] = (a.on, a.brightness if a.on else 0.0)
                self.light_log.append((self.t, a.thing, a.on, a.brightness))
                self.engine.on_thing_state(a.thing, a.on, a.brightness, self.t)
            else:
                rest.append(a)
        super().dispatch(rest)


class ThingsParticipant(Participant):
    """Ch. 7.2: switch lights by pointing and holding still; a glance only previews."""

    PLAN = (  # (what to point at, how long, what the participant expects after it)
        ("ceiling", 3.5, {"ceiling": "on", "desk": "off"}),
        ("desk-glance", 0.8, {"ceiling": "on", "desk": "preview"}),
        ("away", 1.0, {"ceiling": "on", "desk": "off"}),
        ("desk", 3.5, {"ceiling": "on", "desk": "on"}),
        ("away", 1.0, {"ceiling": "on", "desk": "on"}),
        ("ceiling", 3.5, {"ceiling": "off", "desk": "on"}),
    )
    AIM = {
        "ceiling": (2.5, 1.0, 2.4),
        "desk": (1.9, -1.7, 0.85),
        "desk-glance": (1.9, -1.7, 0.85),
        "away": (3.0, -0.2, 0.0),
    }

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.k = -1
        self.latch_s: list[float] = []
        self.mismatches: list[str] = []
        self.previews = 0

    def update(self) -> None:
        w = self.w
        for e in w.new_events:
            if e.kind == "thing":
                self.latch_s.append(e.t - self.phase_t)
                w.say(f"{e.data['thing']} switched {'on' if e.data['on'] else 'off'} ({e.data['how']})")
            elif e.kind == "thing_preview":
                self.previews += 1
        if self.k >= 0 and self.since() < self.PLAN[self.k][1]:
            return
        if self.k >= 0:
            want = self.PLAN[self.k][2]
            have = self._lights()
            if have != want:
                self.mismatches.append(f"after {self.PLAN[self.k][0]}: {have}, expected {want}")
        self.k += 1
        if self.k >= len(self.PLAN):
            self.done = True
            if self.mismatches:
                self.failed = "; ".join(self.mismatches)
            return
        what = self.PLAN[self.k][0]
        w.person.point_at(np.asarray(self.AIM[what], dtype=float))
        w.say(f"points at {what}")
        self.goto(what)

    def _lights(self) -> dict[str, str]:
        return {
            n: "off" if not on else ("on" if b >= 1.0 else "preview")
            for n, (on, b) in self.w.lights.items()
        }

    def result(self) -> dict:
        return {
            "lights": self._lights(),
            "switches": len(self.latch_s),
            "time_to_switch_s": [round(x, 2) for x in self.latch_s],
            "previews": self.previews,
            "mismatches": self.mismatches,
        }


TURRET = TurretSpec("turret", position=(0.3, 0.3, 2.2))


class LaserScenario(Scenario):
    """A scenario with a laser turret."""

    def engine_config(self) -> EngineConfig:
        return replace(super().engine_config(), turrets=(TURRET,))


def laser() -> Scenario:
    """Laser-dot feedback (see module docstring)."""
    return LaserScenario(
        name="laser",
        description="laser dot (ch. 6.2): a ceiling turret shows the pointed floor spot",
        robots=(),
        targets=(
            scenarios.Target("A", (2.5, 1.0, 0.0)),
            scenarios.Target("B", (3.5, -1.5, 0.0)),
            scenarios.Target("C", (1.2, -2.0, 0.0)),
            scenarios.Target("D", (-1.5, 2.0, 0.0)),
            scenarios.Target("sky", (3.0, 0.0, 3.5)),
            scenarios.Target("E", (2.0, 0.0, 0.0)),
        ),
        order=("A", "B", "C", "D", "sky", "E"),
        interaction=InteractionConfig(),
        safety=SafetyConfig(),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=60.0,
    )


class LaserWorld(World):
    """The world plus a simulated turret: where its dot falls on the floor, or off."""

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)
        self.aims: list[LaserAim] = []
        self.dot: np.ndarray | None = None

    def dispatch(self, actions: list[Action]) -> None:
        rest = []
        for a in actions:
            if isinstance(a, LaserAim):
                self.aims.append(a)
                self.dot = _dot(TURRET, a) if a.on else None
            else:
                rest.append(a)
        super().dispatch(rest)


def _dot(spec: TurretSpec, aim: LaserAim) -> np.ndarray | None:
    """Where a beam at (pan, tilt) from the turret meets the floor, in {H}."""
    pan, tilt = math.radians(aim.pan_deg) + spec.yaw, math.radians(aim.tilt_deg)
    if tilt >= 0:
        return None
    z = spec.position[2]
    horiz = z / math.tan(-tilt)
    return np.array([spec.position[0] + horiz * math.cos(pan), spec.position[1] + horiz * math.sin(pan), 0.0])


class LaserParticipant(Participant):
    """Ch. 6.2: point at floor spots (and once at the sky); the dot shows the system's guess."""

    HOLD_S = 2.5
    SETTLE_S = 1.2

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.k = -1
        self.errors: dict[str, list[float]] = {}
        self.sky_dot_ticks = 0
        self.sky_ticks = 0

    def update(self) -> None:
        w, sc = self.w, self.w.scenario
        if self.k >= 0:
            name = sc.order[self.k]
            if self.since() >= self.SETTLE_S:
                if name == "sky":
                    self.sky_ticks += 1
                    self.sky_dot_ticks += w.dot is not None
                elif w.dot is not None:
                    err = float(np.linalg.norm(w.dot[:2] - sc.target(name).p[:2]))
                    self.errors.setdefault(name, []).append(err)
            if self.since() < self.HOLD_S:
                return
            errs = self.errors.get(name)
            if name == "sky":
                w.say(f"sky: the laser was {'ON' if self.sky_dot_ticks else 'off'}")
            elif errs:
                w.say(f"{name}: dot {np.median(errs):.2f} m from the spot pointed at")
            else:
                w.say(f"{name}: no dot")
        self.k += 1
        if self.k >= len(sc.order):
            self.done = True
            missing = [n for n in sc.order if n != "sky" and n not in self.errors]
            if missing or self.sky_dot_ticks:
                self.failed = f"no dot for {missing}" if missing else "the laser stayed on for the sky"
            return
        w.person.point_at(sc.target(sc.order[self.k]).p)
        self.goto(sc.order[self.k])

    def result(self) -> dict:
        med = {n: float(np.median(e)) for n, e in self.errors.items()}
        on = [a for a in self.w.aims if a.on]
        return {
            "dot_error_m": {n: round(v, 3) for n, v in med.items()},
            "dot_error_median_m": float(np.median(list(med.values()))) if med else None,
            "dot_error_worst_m": max(med.values()) if med else None,
            "laser_on_at_sky_ticks": self.sky_dot_ticks,
            "max_tilt_deg": max(a.tilt_deg for a in on) if on else None,
            "aims_sent": len(self.w.aims),
        }


HEADING_START = (2.5, 0.8, 0.0)
#: The robot's true heading in {H}: facing away from the user, 10 deg off.
HEADING_YAW = math.atan2(HEADING_START[1], HEADING_START[0]) + math.radians(10.0)
USER_W = (1.0, -0.5, 0.0, math.radians(40.0))  # the participant's true pose in {W}
USER_W_MEASURED = (1.05, -0.48, 0.0, math.radians(42.0))  # what the tracker says


class FrameScenario(Scenario):
    """A scenario whose robot is localized by `method` ("heading" or "global")."""

    method: str = "heading"

    def engine_config(self) -> EngineConfig:
        cfg = super().engine_config()
        robots = tuple(replace(r, localization=self.method) for r in cfg.robots)
        users = cfg.users
        if self.method == "global":
            users = tuple(replace(u, world_pose=USER_W_MEASURED) for u in users)
        return replace(cfg, robots=robots, users=users)


class HeadingScenario(FrameScenario):
    method = "heading"


class GlobalScenario(FrameScenario):
    method = "global"


def heading() -> Scenario:
    """Predefined heading (see module docstring)."""
    return HeadingScenario(
        name="heading",
        description="predefined heading (ch. 4.3): the robot faces away; one pointing fixes the frame",
        robots=(RobotSetup("cf1", HEADING_START, (0.0, 0.0, 0.0, HEADING_YAW), known=False),),
        targets=(scenarios.Target("goal", (2.0, -1.2, 1.3)),),
        order=("goal",),
        interaction=InteractionConfig(land_by_pointing=False),
        safety=SafetyConfig(geofence_min=(-3.5, -3.5, 0.0), geofence_max=(3.5, 3.5, 2.5)),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=60.0,
    )


def _global_frame() -> tuple[float, float, float, float]:
    """The true T_hr of a robot whose odometry is {W}: from the participant's true pose."""
    return frame_from_world(USER_W)


def global_() -> Scenario:
    """Global reference frame (see module docstring)."""
    return GlobalScenario(
        name="global",
        description="global frame (ch. 4.1): robot and user tracked in one world frame",
        robots=(RobotSetup("cf1", HEADING_START, _global_frame(), known=False),),
        targets=(scenarios.Target("goal", (2.0, -1.2, 1.3)),),
        order=("goal",),
        interaction=InteractionConfig(land_by_pointing=False),
        safety=SafetyConfig(geofence_min=(-3.5, -3.5, 0.0), geofence_max=(3.5, 3.5, 2.5)),
        true_body=TRUE_BODY,
        model_body=MODEL_BODY,
        person=dict(PERSON),
        time_limit_s=60.0,
    )


class FrameParticipant(Participant):
    """Take off, press, point at the robot and hold still, then steer it to the goal."""

    STEER_S = 8.0

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.robot = world.scenario.robots[0].name
        self.press_t: float | None = None
        self.engaged_t: float | None = None
        self.frame: tuple | None = None

    def update(self) -> None:
        w, sc = self.w, self.w.scenario
        if self.phase == "start":
            self.press_to_take_off(self.robot, "press: the robot takes off")
        elif self.phase == "taking_off":
            if w.state(self.robot) == "autonomous" and self.since() > 1.0:
                w.person.press(w.t + 0.2)
                self.press_t = w.t + 0.2
                w.say("second press; pointing at the robot and holding still")
                self.goto("pointing")
        elif self.phase == "pointing":
            for e in w.new_events:
                if e.kind == "refused":
                    self.failed = str(e.data.get("reason"))
                    self.done = True
                elif e.kind == "engaged":
                    self.engaged_t = e.t
                    self.frame = w.engine.core.robots[self.robot].frames[w.user]
                    w.say(f"engaged {e.t - self.press_t:.1f} s after the press ({e.data['how']})")
                    w.person.point_at(sc.target("goal").p)
                    self.goto("steering")
            if self.since() > 20.0:
                self.failed = "never engaged"
                self.done = True
        elif self.phase == "steering" and self.since() >= self.STEER_S:
            err = float(np.linalg.norm(w.robot_h(self.robot) - sc.target("goal").p))
            w.say(f"steering error after {self.STEER_S:.0f} s: {err:.2f} m")
            self.done = True

    def result(self) -> dict:
        w, sc = self.w, self.w.scenario
        out: dict = {"method": getattr(sc, "method", None)}
        if self.frame is not None:
            true = sc.robots[0].frame
            head_est = to_h(self.frame, to_r(true, HEAD))
            robot_r = w.robots[self.robot].true_position
            out.update(
                time_to_engage_s=round(self.engaged_t - self.press_t, 3),
                head_error_m=float(math.hypot(*(head_est[:2] - HEAD[:2]))),
                robot_error_m=float(np.linalg.norm(to_h(self.frame, robot_r) - to_h(true, robot_r))),
                yaw_error_deg=float(math.degrees((self.frame[3] - true[3] + math.pi) % (2 * math.pi) - math.pi)),
                steering_error_m=float(np.linalg.norm(w.robot_h(self.robot) - sc.target("goal").p)),
            )
        return out


def walking() -> Scenario:
    """A walking user localizing and steering (see module docstring)."""
    base = scenarios.identify()
    return replace(
        base,
        name="walking",
        description="walking user (ch. 4.5): localization from motion while walking 5 m",
        time_limit_s=120.0,
    )


class WalkingWorld(World):
    """The identify world with a participant who walks; a tracker reports their pose."""

    SPEED = 0.5  # m/s
    DISTANCE = 5.0
    TURN = math.radians(30.0)
    TRACKER = (0.02, math.radians(1.0))

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)
        self.walk_t0: float | None = None
        self._rng = np.random.default_rng(7)

    def user_pose(self, t: float | None = None) -> tuple[float, float, float, float]:
        """The participant's true pose in the room ({W} = their frame at the start)."""
        t = self.t if t is None else t
        if self.walk_t0 is None:
            return (0.0, 0.0, 0.0, 0.0)
        s = min(max(t - self.walk_t0, 0.0) * self.SPEED, self.DISTANCE)
        f = s / self.DISTANCE
        return (-0.6 * s, 0.8 * s, 0.0, self.TURN * f)  # sideways and back, turning

    def robot_h(self, name: str) -> np.ndarray:
        """Where the participant sees the robot now, in their current frame."""
        return to_h(invert(self.user_pose()), self.robots[name].true_position_h)

    def step(self) -> None:
        x, y, z, yaw = self.user_pose()
        sp, sa = self.TRACKER
        measured = (x + self._rng.normal(0, sp), y + self._rng.normal(0, sp), z,
                    yaw + self._rng.normal(0, sa))  # fmt: skip
        self.engine.on_user_pose(self.user, measured, self.t)
        super().step()


class WalkingParticipant(scenarios.IdentifyParticipant):
    """Identify while walking, then steer to a point fixed in the room."""

    GOAL_W = np.array([0.5, 2.5, 1.3])
    STEER_S = 20.0

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.steering: scenarios.Steering | None = None

    def update(self) -> None:
        w = self.w
        if self.phase == "localizing" and w.walk_t0 is None and any(e.kind == "localizing" for e in w.new_events):
            w.walk_t0 = w.t
            w.say("starts walking 5 m while following with the arm")
        if self.phase == "steering":
            if self.steering is None:  # both workspaces: the radius changes as they walk
                self.steering = scenarios.Steering(self, w.scenario.interaction.unsafe_band_deg)
                w.say(f"steers {self.followed} to the room point {self.GOAL_W.tolist()}")
            self.goal = to_h(invert(w.user_pose()), self.GOAL_W)
            self.steering.update(self.followed, self.goal)
            if self.since() >= self.STEER_S:
                err = float(np.linalg.norm(w.robots[self.followed].true_position_h - self.GOAL_W))
                w.say(f"steering error in the room after {self.STEER_S:.0f} s: {err:.2f} m")
                self.done = True
            return
        super().update()

    def result(self) -> dict:
        w, sc = self.w, self.w.scenario
        out = super().result()
        if self.identified is not None:
            name = self.identified["robot"]
            setup = next(r for r in sc.robots if r.name == name)
            true_now = compose(invert(w.user_pose(self.identified["t"])), setup.frame)
            est = tuple(self.identified["frame"])
            head_r = to_r(true_now, HEAD)
            out["head_error_m"] = float(math.hypot(*(to_h(est, head_r)[:2] - HEAD[:2])))
            p = w.user_pose(self.identified["t"])
            out["walked_at_identify_m"] = float(math.hypot(p[0], p[1]))
        end = w.user_pose()
        out["walked_m"] = float(math.hypot(end[0], end[1]))
        out["walked_tracked_m"] = w.engine.snapshot(w.t)["frames"]["walked_m"].get(w.user, 0.0)
        if self.phase == "steering":
            out["steering_error_m"] = float(
                np.linalg.norm(w.robots[self.followed].true_position_h - self.GOAL_W)
            )
        return out


MARKERS = (MarkerSpec("cf1", 10), MarkerSpec("cf2", 20))


class MarkersScenario(Scenario):
    """The identify robots with marker cubes."""

    def engine_config(self) -> EngineConfig:
        return replace(super().engine_config(), markers=MARKERS)


def markers() -> Scenario:
    """Fiducial markers (see module docstring)."""
    base = scenarios.identify()
    return MarkersScenario(**{
        **base.__dict__, "name": "markers", "time_limit_s": 40.0,
        "description": "fiducial markers (ch. 4.2): a wrist camera sees a robot's marker; instant selection",
    })  # fmt: skip


class MarkersWorld(World):
    """The world plus a wrist camera on the true arm: marker detections at 15 Hz."""

    FOV_DEG = 30.0
    RANGE_M = 6.0
    NOISE = (math.radians(1.0), 0.01)  # rotation (rad), translation (fraction of distance)
    PERIOD = 1.0 / 15.0

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)
        self._rng = np.random.default_rng(11)
        self._next = 0.0
        self.detections = 0

    def step(self) -> None:
        super().step()
        if self.t < self._next or self.person.arm_direction is None:
            return
        self._next = self.t + self.PERIOD
        body = self.scenario.true_body
        arm = Arm(body.shoulder, body.shoulder + body.arm_length * self.person.arm_direction)
        for spec in MARKERS:
            setup = next(r for r in self.scenario.robots if r.name == spec.robot)
            track = self.engine.core.robots[spec.robot]
            if track.pose is None:
                continue
            pos_r = self.robots[spec.robot].true_position
            for face in range(FACES):
                r_cm, t_cm = detection_from_truth(arm, spec, face, setup.frame, pos_r, track.pose.yaw)
                dist = float(np.linalg.norm(t_cm))
                off_axis = math.degrees(math.acos(min(1.0, t_cm[2] / dist)))
                if not visible_face(r_cm, t_cm) or off_axis > self.FOV_DEG / 2 or dist > self.RANGE_M:
                    continue
                w = self._rng.normal(0, self.NOISE[0], 3)
                k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
                r_noisy = (np.eye(3) + k) @ r_cm  # a small rotation (first order)
                t_noisy = t_cm * (1 + self._rng.normal(0, self.NOISE[1]))
                self.detections += 1
                self.engine.on_marker(self.user, spec.base_id + face, r_noisy, t_noisy, self.t)


class MarkersParticipant(Participant):
    """Ch. 4.2: take off both robots, look at the second one: it is selected by its marker."""

    def __init__(self, world: World) -> None:
        super().__init__(world)
        self.followed = world.scenario.follow or world.scenario.robots[1].name
        self.look_t: float | None = None
        self.engaged: dict | None = None

    def update(self) -> None:
        w = self.w
        if self.phase == "start":
            self.press_to_take_off(self.followed, "press: both robots take off")
        elif self.phase == "taking_off":
            if all(w.state(n) == "autonomous" for n in w.robots) and self.since() > 1.0:
                self.look_t = w.t
                w.watch = None
                w.person.point_at(self._aim_arm_at(w.robot_h(self.followed)))
                w.say(f"aims the wrist camera at {self.followed}")
                self.goto("looking")
        elif self.phase == "looking":
            for e in w.new_events:
                if e.kind == "engaged":
                    self.engaged = dict(e.data, t=e.t)
                    w.say(f"engaged {e.data['robot']} by its marker {e.t - self.look_t:.2f} s later")
                    self.goto("done")
            if self.since() > 15.0:
                self.failed = "no marker selection"
                self.done = True
        elif self.phase == "done" and self.since() > 1.0:
            self.done = True

    def _aim_arm_at(self, p: np.ndarray) -> np.ndarray:
        """Where to point (eye-finger) so that the arm itself, and the camera, aim at `p`."""
        body = self.w.scenario.true_body
        s, e = body.shoulder, body.eyes
        finger = s + body.arm_length * (p - s) / np.linalg.norm(p - s)
        return e + (finger - e) / np.linalg.norm(finger - e) * float(np.linalg.norm(p - e))

    def result(self) -> dict:
        w, sc = self.w, self.w.scenario
        out: dict = {"followed": self.followed, "detections": w.detections}
        if self.engaged is not None:
            name = self.engaged["robot"]
            setup = next(r for r in sc.robots if r.name == name)
            est = w.engine.core.robots[name].frames[w.user]
            robot_r = w.robots[name].true_position
            out.update(
                selected=name,
                correct=name == self.followed,
                how=self.engaged["how"],
                time_to_select_s=round(self.engaged["t"] - self.look_t, 3),
                head_error_m=float(math.hypot(*(to_h(est, to_r(setup.frame, HEAD))[:2] - HEAD[:2]))),
                robot_error_m=float(np.linalg.norm(to_h(est, robot_r) - to_h(setup.frame, robot_r))),
            )
        return out


SCENARIOS = {"speech": speech, "things": things, "laser": laser, "heading": heading, "global": global_,
             "walking": walking, "markers": markers}  # fmt: skip
PARTICIPANTS = {
    "speech": SpeechParticipant,
    "things": ThingsParticipant,
    "laser": LaserParticipant,
    "heading": FrameParticipant,
    "global": FrameParticipant,
    "walking": WalkingParticipant,
    "markers": MarkersParticipant,
}
WORLDS: dict[str, type[World]] = {"things": ThingsWorld, "laser": LaserWorld, "walking": WalkingWorld,
                                  "markers": MarkersWorld}


def register() -> None:
    """Add these scenarios to pointd.sim.scenarios' tables (idempotent)."""
    scenarios.SCENARIOS.update(SCENARIOS)
    scenarios.PARTICIPANTS.update(PARTICIPANTS)
    scenarios.WORLDS.update(WORLDS)
