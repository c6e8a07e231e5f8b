"""The interaction engine: one pure, deterministic object the runtime feeds.

The runtime (or the simulator) calls the `on_*` inputs whenever a device
delivers, `tick(t)` at the loop rate, and `command()` for operator requests;
the daemon also calls `step_user(user, t)` right after each `on_sample`, so a
following user's setpoint leaves on the sample's arrival, not at the next tick.
The engine returns `Action`s for devices and records `Event`s; it never does
I/O and never reads a clock, so a session replays bit for bit. The flows
themselves live in `pointd.core.interaction`, the filters in `pointd.core.safety`, the
LED and haptic mapping in `pointd.core.feedback`.

Event kinds (data is JSON-able): user_state, robot_state, imu_stale, imu_fresh,
imu_jump, reconnected, robot_lost, link_restored, returned, takeoff_failed,
takeoff_refused, battery_low, battery_critical, emergency_reset,
localization_progress, localization_failed,
airborne, selecting, localizing, identified, engaged, jumped, workspace,
refused, clutch, landing_countdown, landing_tick, landing_cancelled, landing,
land_above, landed, released, hold, cancelled, emergency_stop, calibrated,
calibrating, calibration_point_skipped, body_calibrated, command, shutdown.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from pointd.core.actions import Action, Hover
from pointd.core.interaction import (
    AIRBORNE,
    SELECTABLE,
    Effects,
    Interaction,
    RobotMode,
    RobotTrack,
    UserPhase,
    UserTrack,
)
from pointd.core.modalities import Modalities
from pointd.core.safety import SafetyLimits
from pointd.core.settings import (  # noqa: F401  (re-exported: the engine's config types)
    LINK_LOSS_POLICIES,
    BatteryLimits,
    EngineConfig,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.types import Battery, ButtonEvent, FlightState, LinkStatus, Pose, Sample

log = logging.getLogger(__name__)


class CommandError(ValueError):
    """An operator command was refused or malformed; the message says why."""


@dataclass(frozen=True)
class Event:
    """Something that happened (engaged, refused, landed...); `data` is JSON-able."""

    t: float
    kind: str
    data: dict


def _num(value: float | None) -> float | None:
    """A JSON-safe float (None for missing or non-finite)."""
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def _vec(p: np.ndarray | tuple | None) -> list[float] | None:
    return None if p is None else [float(v) for v in p]


def _link(status: LinkStatus | None) -> dict | None:
    if status is None:
        return None
    return {"state": str(status.state), "quality": _num(status.quality), "detail": status.detail}


def _battery(b: Battery | None) -> dict | None:
    return None if b is None else {"fraction": _num(b.fraction), "volts": _num(b.volts)}


class Engine:
    """Per user x robot interaction state machines behind one facade.

    Inputs may arrive at any time between ticks; `tick(t)` runs the flows,
    the safety filters and the feedback mapping and returns the actions due.
    Unknown user or robot names in inputs are logged and ignored (a device the
    config does not know cannot steer anything).
    """

    def __init__(self, config: EngineConfig) -> None:
        if config.on_stop not in ("hover", "land"):
            raise ValueError(f"on_stop: must be 'hover' or 'land', got {config.on_stop!r}")
        names = [u.name for u in config.users] + [r.name for r in config.robots]
        if len(set(names)) != len(names):
            raise ValueError("user and robot names must be unique")
        self.config = config
        self.core = Interaction(config)
        self.extras = Modalities(config)  # speech, things, laser (pointd.core.modalities)
        self._pending: list[Action] = []
        self._events: list[Event] = []
        self._last_t = 0.0

    def add_robot(self, spec: RobotSpec) -> None:
        """A robot that joined after start (a fleet robot found by discovery); its `frame`, if
        known, is every user's T_hr. ValueError if the name is taken."""
        if spec.name in self.core.robots or spec.name in self.core.users:
            raise ValueError(f"robot {spec.name!r}: the name is taken")
        s = self.config.safety
        track = RobotTrack(spec, SafetyLimits(s.geofence_min, s.geofence_max, s.keep_out_radius, s.max_speed))
        if spec.frame is not None:
            for u in self.core.users:
                track.frames[u] = tuple(float(v) for v in spec.frame)
        self.core.robots[spec.name] = track

    def remove_robot(self, name: str) -> None:
        """Forget a robot nobody is engaged with (one that left the fleet); ValueError if owned."""
        track = self.core.robots.get(name)
        if track is None:
            return
        for u in self.core.users.values():
            if track.owner is not None or u.robot == name or (u.localizer is not None and name in u.localizer.names):
                raise ValueError(f"robot {name!r} is engaged or being localized: release it first")
        del self.core.robots[name]

    # ------------------------------------------------------------------ inputs

    def _user(self, name: str) -> UserTrack | None:
        u = self.core.users.get(name)
        if u is None:
            log.warning("input for unknown user %r ignored", name)
        return u

    def _robot(self, name: str) -> RobotTrack | None:
        r = self.core.robots.get(name)
        if r is None:
            log.warning("input for unknown robot %r ignored", name)
        return r

    def on_sample(self, user: str, sample: Sample) -> None:
        """Latest orientation of `user`'s wearable."""
        if self._user(user) is not None:
            self.core.on_sample(user, sample)

    def on_button(self, user: str, event: ButtonEvent) -> None:
        """A button press or release on `user`'s wearable."""
        if self._user(user) is not None and not self.extras.on_button(
            self.core, user, event.pressed, event.button, event.t
        ):
            self.core.on_button(user, event.pressed, event.button, event.t)

    def on_imu_link(self, user: str, status: LinkStatus) -> None:
        """Link health of `user`'s wearable."""
        u = self._user(user)
        if u is not None:
            u.link = status

    def on_imu_battery(self, user: str, battery: Battery) -> None:
        """Battery of `user`'s wearable."""
        u = self._user(user)
        if u is not None:
            u.battery = battery

    def on_pose(self, robot: str, pose: Pose) -> None:
        """Odometry pose of `robot` in its own frame; also feeds any localizer."""
        r = self._robot(robot)
        if r is None:
            return
        if not all(math.isfinite(v) for v in (pose.t, *pose.position, pose.yaw)):
            log.debug("non-finite pose of %s dropped: %s", robot, pose)  # the last good one ages
            return
        r.pose = pose
        if r.owner is not None:
            u = self.core.users[r.owner]
            if u.localizer is not None and robot in u.localizer.names:
                u.loc_poses.setdefault(robot, deque()).append((pose.t, pose.position))

    def on_flight_state(self, robot: str, state: FlightState) -> None:
        """What `robot` says about its flight."""
        r = self._robot(robot)
        if r is not None:
            r.flight = state
            if r.first_flight is None:
                r.first_flight = state

    def on_robot_link(self, robot: str, status: LinkStatus) -> None:
        """Link health of `robot`."""
        r = self._robot(robot)
        if r is not None:
            r.link = status

    def on_robot_battery(self, robot: str, battery: Battery) -> None:
        """Battery of `robot`."""
        r = self._robot(robot)
        if r is not None:
            r.battery = battery

    def on_user_pose(self, user: str, pose: tuple[float, float, float, float], t: float) -> None:
        """`user`'s pose T_wh (x, y, z, yaw) in the world frame: global-frame robots (4.1)."""
        if self._user(user) is not None:
            self.extras.on_user_pose(user, pose, t)

    def on_marker(self, user: str, marker_id: int, r_cm: object, t_cm: object, t: float) -> None:
        """`user`'s wrist camera saw ArUco `marker_id` at rotation r_cm (3x3), translation t_cm."""
        if self._user(user) is not None:
            self.extras.on_marker(user, marker_id, r_cm, t_cm, t)

    def on_thing_state(self, thing: str, on: bool, brightness: float | None, t: float) -> None:
        """What a thing's device (a smart light) says it is: on/off, brightness in [0, 1]."""
        self.extras.on_thing_state(thing, on, brightness, t)

    # ------------------------------------------------------------------ tick

    def _absorb(self, fx: Effects) -> list[Action]:
        for t, kind, data in fx.events:
            self._events.append(Event(t, kind, data))
        out, self._pending = self._pending + fx.actions, []
        return out

    def tick(self, t: float) -> list[Action]:
        """Run one step at time `t`; return what devices must do now."""
        self._last_t = t
        fx = self.core.step(t)
        self.extras.step(self.core, fx, t)
        return self._absorb(fx)

    def step_user(self, user: str, t: float) -> list[Action]:
        """Turn `user`'s newest sample into its robot's setpoint at once (the fast path).

        Call right after `on_sample` so a sample need not wait up to a tick period: returns
        at most one `SendSetpoint` (none unless the user follows its own robot with a fresh
        sample not yet used); the next `tick` then sends none for that sample. Everything
        else, and actions queued by commands, stay with `tick`. Pure: `t` is the time now.
        """
        if self._user(user) is None:
            return []
        fx = Effects()
        self.core.step_user(fx, user, t)
        for te, kind, data in fx.events:
            self._events.append(Event(te, kind, data))
        return fx.actions

    # ------------------------------------------------------------------ commands

    def _arg_user(self, args: dict, required: bool = True) -> UserTrack | None:
        name = args.get("user")
        if name is None:
            if len(self.core.users) == 1:
                return next(iter(self.core.users.values()))
            if required:
                raise CommandError("argument 'user' is required (more than one user)")
            return None
        if not isinstance(name, str) or name not in self.core.users:  # JSON lists are unhashable
            raise CommandError(f"unknown user {name!r} (known: {', '.join(self.core.users)})")
        return self.core.users[name]

    def _arg_robot(self, args: dict, required: bool = True) -> RobotTrack | None:
        name = args.get("robot")
        if name is None:
            if len(self.core.robots) == 1:
                return next(iter(self.core.robots.values()))
            if required:
                raise CommandError("argument 'robot' is required (more than one robot)")
            return None
        if not isinstance(name, str) or name not in self.core.robots:
            raise CommandError(f"unknown robot {name!r} (known: {', '.join(self.core.robots)})")
        return self.core.robots[name]

    def command(self, name: str, args: dict, t: float) -> dict:
        """Handle an operator command; raises CommandError if refused or malformed.

        Actions it causes are returned by the next `tick()`.
        """
        if not isinstance(args, dict):
            raise CommandError("arguments must be a JSON object")
        handler = getattr(self, f"_cmd_{name}", None)
        if name not in COMMANDS or handler is None:
            raise CommandError(f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
        fx = Effects()
        reply = handler(fx, args, t)
        self._pending.extend(fx.actions)
        for te, kind, data in fx.events:
            self._events.append(Event(te, kind, data))
        self._events.append(Event(t, "command", {"name": name, "args": _jsonable(args)}))
        return {"ok": True, **reply}

    def take_actions(self) -> list[Action]:
        """The actions queued by commands, now instead of at the next tick.

        The daemon calls this right after `command()` so it can carry them out at once and
        tell the operator what the device layer said (a reply that is true of the device).
        """
        out, self._pending = self._pending, []
        return out

    def _cmd_status(self, fx: Effects, args: dict, t: float) -> dict:
        return {"snapshot": self.snapshot(t)}

    def _cmd_takeoff(self, fx: Effects, args: dict, t: float) -> dict:
        r = self._arg_robot(args)
        if r.mode != RobotMode.LANDED:
            raise CommandError(f"robot {r.name} is {r.mode}, not landed")
        if not r.link_ok():
            raise CommandError(f"robot {r.name} link is down")
        why = self.core.takeoff_refusal(r)
        if why is not None:
            raise CommandError(f"robot {r.name}: {why}")
        self.core.takeoff(fx, r, t)
        return {"robot": r.name, "height": r.spec.takeoff_height}

    def _cmd_land(self, fx: Effects, args: dict, t: float) -> dict:
        r = self._arg_robot(args)
        if r.mode in (RobotMode.LANDED, RobotMode.LANDING, RobotMode.EMERGENCY):
            raise CommandError(f"robot {r.name} is {r.mode}; nothing to land")
        self.core.land_robot(fx, r, t)
        return {"robot": r.name}

    def _cmd_engage(self, fx: Effects, args: dict, t: float) -> dict:
        u = self._arg_user(args)
        r = self._arg_robot(args)
        if r.owner not in (None, u.name):
            raise CommandError(f"robot {r.name} is held by user {r.owner}")
        if r.mode not in SELECTABLE:
            raise CommandError(f"robot {r.name} is {r.mode}; it must be hovering on its own")
        if u.name not in r.frames:
            raise CommandError(f"robot {r.name} has no known frame for {u.name}: localize first")
        if self.core.is_stale(u, t):
            raise CommandError(f"user {u.name} has no fresh IMU data")
        if u.robot is not None:
            self.core.release(fx, u, t, reason="engaging another robot")
        if not self.core.engage(fx, u, r, t, how="command"):
            raise CommandError(f"robot {r.name}: no workspace surface passes through it")
        return {"user": u.name, "robot": r.name}

    def _cmd_release(self, fx: Effects, args: dict, t: float) -> dict:
        u = self._arg_user(args, required=False)
        if u is None:
            r = self._arg_robot(args)
            if r.owner is None:
                raise CommandError(f"robot {r.name} is not engaged")
            u = self.core.users[r.owner]
        if u.robot is None and u.phase not in (UserPhase.SELECTING, UserPhase.LOCALIZING):
            raise CommandError(f"user {u.name} is not engaged")
        robot = u.robot
        self.core.release(fx, u, t, reason="command")
        return {"user": u.name, "robot": robot}

    def _cmd_workspace(self, fx: Effects, args: dict, t: float) -> dict:
        u = self._arg_user(args)
        surface = args.get("surface")
        if not isinstance(surface, str):
            raise CommandError("argument 'surface' (string) is required")
        try:
            return self.core.set_workspace(fx, u, surface, t)
        except ValueError as exc:
            raise CommandError(str(exc)) from None

    def _cmd_calibrate(self, fx: Effects, args: dict, t: float) -> dict:
        u = self._arg_user(args)
        if self.core.is_stale(u, t):
            raise CommandError(f"user {u.name} has no fresh IMU data to calibrate with")
        if args.get("body"):
            return self._calibrate_body(fx, u, args, t)
        try:
            u.model = u.model.calibrated(u.sample.q)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        u.ray = u.model.ray(u.sample.q)
        fx.event(t, "calibrated", user=u.name, yaw_offset=u.model.yaw_offset)
        return {"user": u.name, "yaw_offset_deg": math.degrees(u.model.yaw_offset)}

    def _calibrate_body(self, fx: Effects, u: UserTrack, args: dict, t: float) -> dict:
        """Body calibration (pointd.core.interaction.calibrating): the robot flies itself to
        `points` positions; the result comes as a `body_calibrated` (or `refused`) event and in
        the snapshot's users[...]["calibration"]."""
        if u.phase not in (UserPhase.IDLE, UserPhase.READY):
            raise CommandError(f"user {u.name} is {u.phase}; release first")
        points = args.get("points", 4)
        if isinstance(points, bool) or not isinstance(points, int):
            raise CommandError("argument 'points' must be an integer (3-5)")
        r = self._arg_robot(args, required=False)
        if r is None:
            known = [
                x for x in self.core.available(u.name) if x.mode in SELECTABLE and u.name in x.frames
            ]
            if not known:
                raise CommandError(
                    f"no hovering robot with a known frame for {u.name}: take off and localize first"
                )
            r = min(known, key=lambda x: float(np.hypot(*x.position_h(u.name)[:2])))
        try:
            self.core.start_calibration(fx, u, r, t, points)
        except ValueError as exc:
            raise CommandError(str(exc)) from None
        return {"user": u.name, "robot": r.name, "points": points, "started": True}

    def _cmd_estop(self, fx: Effects, args: dict, t: float) -> dict:
        if args.get("robot") is None:
            targets = list(self.core.robots.values())
        else:
            targets = [self._arg_robot(args)]
        for r in targets:
            self.core.estop(fx, r, t)
        return {"robots": [r.name for r in targets]}

    def _cmd_reset(self, fx: Effects, args: dict, t: float) -> dict:
        """Clear one robot's emergency stop; only on the ground (flight state and pose agree)."""
        r = self._arg_robot(args)
        if r.mode != RobotMode.EMERGENCY:
            raise CommandError(f"robot {r.name} is {r.mode}; reset clears an emergency stop")
        if r.pose is None:
            raise CommandError(f"robot {r.name} has no pose: cannot tell that it is on the ground")
        z = float(r.pose.position[2])
        up = (FlightState.FLYING, FlightState.TAKING_OFF, FlightState.LANDING)
        if r.flight in up or z > RESET_MAX_HEIGHT_M:
            raise CommandError(
                f"robot {r.name} may still be in the air ({r.flight}, z {z:.2f} m); "
                "reset only once it is on the ground"
            )
        self.core.reset_emergency(fx, r, t)
        return {"robot": r.name, "state": str(RobotMode.LANDED)}

    def _cmd_localize(self, fx: Effects, args: dict, t: float) -> dict:
        u = self._arg_user(args)
        if self.core.is_stale(u, t):
            raise CommandError(f"user {u.name} has no fresh IMU data")
        if u.phase not in (UserPhase.IDLE, UserPhase.READY):
            raise CommandError(f"user {u.name} is {u.phase}; release first")
        robots = [r for r in self.core.available(u.name) if r.mode in SELECTABLE]
        if args.get("robot") is not None:
            wanted = self._arg_robot(args)
            robots = [r for r in robots if r is wanted]
        if not robots:
            raise CommandError("no available robot is hovering")
        self.core.start_localization(fx, u, robots, t)
        return {"user": u.name, "robots": [r.name for r in robots]}

    def _cmd_say(self, fx: Effects, args: dict, t: float) -> dict:
        u = self._arg_user(args)
        ago = args.get("spoken_s_ago", 0.0)
        if isinstance(ago, bool) or not isinstance(ago, int | float) or not 0 <= ago <= MAX_AGO_S:
            raise CommandError(
                f"spoken_s_ago: seconds since the words were spoken, 0 to {MAX_AGO_S:g}; "
                f"got {ago!r}"
            )
        try:
            said = self.extras.say(self.core, fx, u.name, args.get("text"), t, float(ago))
            return {"user": u.name, **said}
        except ValueError as exc:  # not understood, or refused: the message says which
            raise CommandError(str(exc)) from None

    # ------------------------------------------------------------------ lifecycle

    def shutdown(self, t: float) -> list[Action]:
        """Actions for a clean stop: hover or land (per on_stop) every robot in the air."""
        fx = Effects()
        for u in self.core.users.values():
            if u.robot is not None or u.phase == UserPhase.LOCALIZING:
                self.core.release(fx, u, t, reason="shutdown")
        for r in self.core.robots.values():
            if r.mode in AIRBORNE or r.mode == RobotMode.TAKING_OFF:
                if self.config.on_stop == "land":
                    self.core.land_robot(fx, r, t)
                else:
                    fx.act(Hover(r.name))
        fx.event(t, "shutdown", on_stop=self.config.on_stop)
        return self._absorb(fx)

    def snapshot(self, t: float) -> dict:
        """A JSON-able view of users, robots and localization."""
        users = {}
        loc: dict[str, dict] = {}
        for u in self.core.users.values():
            ray = None
            if u.ray is not None:
                ray = {"origin": _vec(u.ray.origin), "direction": _vec(u.ray.direction)}
            users[u.name] = {
                "ray": ray,
                "target": _vec(u.target_h),
                "workspace": None if u.switcher is None else u.switcher.active,
                "engaged_robot": u.robot,
                "state": str(u.phase),
                "stale": u.stale,
                "buttons": sorted(u.buttons),
                "link": _link(u.link),
                "battery": _battery(u.battery),
                "calibration": self.core.calibrated.get(u.name),
            }
            for name, rep in u.loc_report.items():
                loc[name] = {"user": u.name, **rep}
        robots = {}
        for r in self.core.robots.values():
            pose = None
            if r.pose is not None:
                pose = {"t": r.pose.t, "position": _vec(r.pose.position), "yaw": r.pose.yaw}
            frame_user = r.owner or (next(iter(r.frames)) if r.frames else None)
            frame = r.frames.get(frame_user) if frame_user else None
            robots[r.name] = {
                "pose": pose,
                "flight_state": str(r.flight),
                "state": str(r.mode),
                "owner": r.owner,
                "battery": _battery(r.battery),
                "link": _link(r.link),
                "frame": None if frame is None else {"user": frame_user, "T_hr": list(frame)},
                "pattern": r.pattern if r.mode == RobotMode.LOCALIZING else None,
            }
        for name, r in self.core.robots.items():
            if r.spec.frame is not None:  # configured, not estimated: nothing to wait for
                loc.setdefault(
                    name,
                    {"state": "configured", "residual_deg": None, "estimate": list(r.spec.frame),
                     "uncertainty": None, "good_enough": True},
                )  # fmt: skip
            loc.setdefault(
                name,
                {"state": None, "residual_deg": None, "estimate": None, "uncertainty": None,
                 "good_enough": False},
            )  # fmt: skip
        return {"t": t, "users": users, "robots": robots, "localization": loc, **self.extras.snapshot()}

    def drain_events(self) -> list[Event]:
        """Events since the last call."""
        out, self._events = self._events, []
        return out


#: How far back (s) a spoken command may say its words were spoken (`say`'s `spoken_s_ago`):
#: a recognizer's endpointing and decoding take a few hundred ms.
MAX_AGO_S = 2.0

#: A robot higher than this (m, in its own frame) counts as airborne for `reset`.
RESET_MAX_HEIGHT_M = 0.2

COMMANDS = (
    "status",
    "takeoff",
    "land",
    "engage",
    "release",
    "workspace",
    "calibrate",
    "estop",
    "localize",
    "reset",
    "say",
)


def _jsonable(value: object) -> object:
    """Best-effort JSON-able copy of command arguments for the event log.

    Arguments from the bus are plain JSON already: the C encoder and decoder copy 7,500 of
    them in 0.3 ms where the walk below takes 4 ms of the loop (a wide 15 KB command is
    within the bus's limits). The walk is for what they refuse (odd keys, deep nesting)."""
    try:
        return json.loads(json.dumps(value, default=repr))
    except (TypeError, ValueError, RecursionError):
        return _walk(value)


def _walk(value: object) -> object:
    if isinstance(value, dict):
        return {str(k): _walk(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_walk(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return repr(value)
