"""The asyncio supervisor: devices as tasks, the fixed-rate tick, actions out, clean stop.

`Supervisor.run()` starts each device's `run(sink)` as a supervised task (a crash is logged,
reported to the engine as a disconnected link and restarted with backoff; it never takes the
daemon down), then ticks the engine at `tick_hz` on absolute deadlines (no drift: tick k is due
at start + k / tick_hz, late ticks are skipped rather than bunched). Each tick feeds the engine's
actions to the devices without blocking (setpoints are synchronous "latest wins" hand-overs;
everything else is a fire-and-forget task whose failure becomes an event; a following user's
setpoint goes out as soon as its IMU sample arrives, via `Engine.step_user`), pings the systemd
watchdog (only from the tick, so a stalled loop stops the pings), and hands the tick to the
observers (Zenoh bus, recorder). On stop (SIGTERM/SIGINT or the `stop` event) the engine's
shutdown actions (hover or land) are executed and awaited with a timeout, devices are
cancelled, observers closed, and `run()` returns 0; the log says which robots were in the
air and what was left of them (hovering, or a landing that did not finish).

Operator commands from the bus go through `serve()`: it runs the engine command, carries out
the actions it queued at once and waits for the device layer (within the command's deadline),
so the reply is true of the devices: `ok` only when the drivers accepted, otherwise the reason
(`connecting`, `not connected`, `refused: ...`); an estop lists the robots it could not stop.
`serve()` also answers the daemon's own commands: `logs` (its recent log, for a daemon not
under systemd) and `stop`.
"""

from __future__ import annotations

import asyncio
import collections
import gc
import inspect
import logging
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Iterable, Sequence
from typing import Any, Protocol, runtime_checkable

from pointd.core.actions import (
    Action,
    EmergencyStop,
    Hover,
    Jump,
    Land,
    ResetEmergency,
    RobotLed,
    SendSetpoint,
    Takeoff,
    UserLed,
    Vibrate,
)
from pointd.core.engine import CommandError, Engine, Event, RobotSpec
from pointd.core.interaction import AIRBORNE, RobotMode
from pointd.core.types import Battery, ButtonEvent, FlightState, LinkState, LinkStatus, Pose, Sample
from pointd.runtime.config import Config, build_imus, build_robots
from pointd.runtime.devices import DeviceError, ImuSource, Robot
from pointd.runtime.sdnotify import Notifier
from pointd.runtime.wire import REQUEST

log = logging.getLogger(__name__)

SHUTDOWN_TIMEOUT_S = 5.0
BACKOFF_INITIAL_S = 0.5
BACKOFF_MAX_S = 10.0
BACKOFF_RESET_AFTER_S = 30.0
ACCEPT_S = 0.5
"""How long a command reply waits for the device layer to accept (or refuse) an action; an
action still running then (a take-off climbing) is reported `in progress`. An estop waits for
the whole deadline: it must say whether the motors are off."""
LOG_LINES = 1000
SWITCH_INTERVAL_S = 0.0005
"""The longest a driver thread holding the GIL can keep the loop (and its tick) waiting."""
_FLIGHT_ACTIONS = (Takeoff, Land, Hover, EmergencyStop)


class PartialFailure(CommandError):
    """A command that the device layer refused in part; `result` says what happened to each."""

    def __init__(self, message: str, result: dict) -> None:
        super().__init__(message)
        self.result = result


class LogRing(logging.Handler):
    """The daemon's last `LOG_LINES` log lines, numbered, for `pointctl logs` without systemd."""

    def __init__(self, size: int = LOG_LINES) -> None:
        super().__init__(logging.INFO)
        self.lines: collections.deque[tuple[int, str]] = collections.deque(maxlen=size)
        self.seq = 0
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
        except Exception:  # noqa: BLE001 - a bad log call must not break the daemon
            return
        self.seq += 1
        self.lines.append((self.seq, text))

    def since(self, after: int, lines: int) -> dict:
        """Lines numbered after `after`, at most the last `lines` of them."""
        out = [text for seq, text in self.lines if seq > after][-lines:] if lines > 0 else []
        return {"lines": out, "last": self.seq}


@runtime_checkable
class Observer(Protocol):
    """Something that watches the running daemon (Zenoh bus, MCAP recorder).

    Called on the event loop; must return quickly. `snapshot` builds the engine snapshot on
    demand (call it at most at your publish rate). An observer may also define
    `start(supervisor)` (plain or async), called before the devices start (to capture the loop,
    open sessions, or use `supervisor.command`), and `on_command(t, name, args)`, called for
    every operator command except status.
    """

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """A raw input: kind in {sample, button, imu_link, imu_battery, pose, flight_state,
        robot_link, robot_battery}; `name` is the user or robot."""
        ...

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: Sequence[Action]) -> None:
        """One engine tick happened at `t` and produced `actions`."""
        ...

    def on_events(self, events: Sequence[Event]) -> None:
        """Engine and daemon events since the last tick."""
        ...

    def close(self) -> None:
        """Flush and release resources (called once, at stop)."""
        ...


class PhaseLock:
    """Slews the tick phase so each tick falls `margin` seconds after the lead IMU's sample.

    Why: IMU and tick are both periodic but unsynchronised, so without this a sample waits up to
    a whole tick period before it is used. The lock keeps the tick rate and its absolute
    deadlines; it only shifts their phase by at most `max_step` per tick (a 0.2 ms period
    change), so jitter stays far below a millisecond. Pure: times are arguments.
    """

    def __init__(self, period: float, margin: float = 0.0015, max_step: float = 0.0002) -> None:
        self.period = period
        self.margin = margin
        self.max_step = max_step
        self.last_arrival: float | None = None
        self.interval: float | None = None

    def on_arrival(self, t: float) -> None:
        """A lead-IMU sample arrived at loop time `t`; tracks its interval (EMA)."""
        last, self.last_arrival = self.last_arrival, t
        if last is None:
            return
        dt = t - last
        if 0.0 < dt < 4 * self.period:
            self.interval = dt if self.interval is None else 0.9 * self.interval + 0.1 * dt

    def correction(self, deadline: float) -> float:
        """Signed shift (s) for the next deadline; 0 when the stream is unknown or stale."""
        if self.last_arrival is None or self.interval is None:
            return 0.0
        age = deadline - self.last_arrival
        if not 0.0 <= age <= 4 * self.period:
            return 0.0
        wrap = min(self.interval, self.period)
        err = (age - self.margin) % wrap  # how far past (projected sample + margin) we are
        if err > wrap / 2:
            err -= wrap  # just before it: tick a little later instead
        return max(-self.max_step, min(self.max_step, -0.5 * err))


class _ImuSink:
    """Forwards one wearable's deliveries to the engine under the user's name."""

    __slots__ = ("_sup", "_name")

    def __init__(self, sup: Supervisor, name: str) -> None:
        self._sup = sup
        self._name = name

    def on_sample(self, sample: Sample) -> None:
        self._sup._input("sample", self._name, sample, self._sup.engine.on_sample)

    def on_button(self, event: ButtonEvent) -> None:
        self._sup._input("button", self._name, event, self._sup.engine.on_button)

    def on_link(self, status: LinkStatus) -> None:
        self._sup._input("imu_link", self._name, status, self._sup.engine.on_imu_link)

    def on_battery(self, battery: Battery) -> None:
        self._sup._input("imu_battery", self._name, battery, self._sup.engine.on_imu_battery)


def skip_missed(deadline: float, now: float, period: float) -> tuple[int, float]:
    """(slots missed, next deadline) for a tick loop that is due at `deadline` at `now`.

    Why: a late tick skips the slots it missed instead of bunching catch-up ticks, and the
    next deadline stays on the grid (deadline + whole periods), so the schedule never drifts.
    """
    if now <= deadline:
        return 0, deadline
    missed = int((now - deadline) / period) + 1
    return missed, deadline + missed * period


class _RobotSink:
    """Forwards one robot's telemetry to the engine under the robot's name."""

    __slots__ = ("_sup", "_name")

    def __init__(self, sup: Supervisor, name: str) -> None:
        self._sup = sup
        self._name = name

    def _feed(self, kind: str, obj: object, feed: Callable[[str, Any], None]) -> None:
        # A robot removed while running (it left the fleet) says no more: its device task's
        # last words (the link going down as it is cancelled) would be an unknown robot.
        if self._name in self._sup.robots:
            self._sup._input(kind, self._name, obj, feed)

    def on_pose(self, pose: Pose) -> None:
        self._feed("pose", pose, self._sup.engine.on_pose)

    def on_flight_state(self, state: FlightState) -> None:
        self._feed("flight_state", state, self._sup.engine.on_flight_state)

    def on_link(self, status: LinkStatus) -> None:
        self._feed("robot_link", status, self._sup.engine.on_robot_link)

    def on_battery(self, battery: Battery) -> None:
        self._feed("robot_battery", battery, self._sup.engine.on_robot_battery)


class Supervisor:
    """Runs one configured pointd: devices, engine tick, observers, systemd notify.

    `imus` / `robots` replace the configured devices (keys are user / robot names); None builds
    them from the config. `clock` stamps what the engine sees (inputs, ticks, commands); the
    tick is paced by the event loop's own monotonic clock. `engine` and `notifier` default to
    `Engine(config.engine)` and a `Notifier` reading NOTIFY_SOCKET / WATCHDOG_USEC.
    """

    def __init__(
        self,
        config: Config,
        *,
        imus: dict[str, ImuSource] | None = None,
        robots: dict[str, Robot] | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_tick: Callable[[float, Engine], None] | None = None,
        observers: Iterable[Observer] = (),
        notifier: Notifier | None = None,
        engine: Engine | None = None,
    ) -> None:
        self.config = config
        self.imus = build_imus(config) if imus is None else dict(imus)
        self.robots = build_robots(config) if robots is None else dict(robots)
        for kind, given, known in (
            ("imu", self.imus, config.user_names),
            ("robot", self.robots, config.robot_names),
        ):
            unknown = sorted(set(given) - set(known))
            if unknown:
                raise ValueError(f"{kind} devices {unknown} are not in the config ({known})")
        self.engine = engine if engine is not None else Engine(config.engine)
        self.clock = clock
        self.on_tick = on_tick
        self.observers: list[Observer] = list(observers)
        self.notifier = notifier if notifier is not None else Notifier()
        self.period = 1.0 / config.tick_hz
        self.ticks = 0
        self.overruns = 0
        self.tick_errors = 0
        self.started_at: float | None = None
        self.running = False
        self._events: list[Event] = []
        # Per-sample setpoints (see `_fast_setpoint`); False leaves setpoints to the tick.
        self.fast_path = True
        self._fast_actions: list[Action] = []
        self._tasks: set[asyncio.Task] = set()
        # Carriers of actions beyond the robots' and wearables' (drivers.modalities registers
        # e.g. ThingSet -> the MQTT lights): type -> callable returning an awaitable or None.
        self.extra_actions: dict[type, Callable[[Any], Awaitable[None] | None]] = {}
        self._device_tasks: list[asyncio.Task] = []
        self._stop: asyncio.Event | None = None
        self._status_at = -1e9
        self.log_ring = LogRing()
        # Ticks follow the first user's IMU stream (a few ms after each sample) unless "free".
        self._lead = config.user_names[0] if config.user_names else None
        self.phase_lock: PhaseLock | None = (
            PhaseLock(self.period) if config.tick_phase == "input" and self._lead else None
        )

    # -- inputs ---------------------------------------------------------------------------

    def _input(self, kind: str, name: str, obj: object, feed: Callable[[str, Any], None]) -> None:
        if name == self._lead and kind == "sample" and self.phase_lock is not None:
            self.phase_lock.on_arrival(time.monotonic())
        t = self.clock() if self.observers or kind == "sample" else 0.0
        try:
            feed(name, obj)
            if kind == "sample" and self.fast_path:
                self._fast_setpoint(name, t)
        except Exception:
            log.exception("engine rejected %s from %s", kind, name)
        if self.observers:
            for obs in self.observers:
                try:
                    obs.on_input(t, kind, name, obj)
                except Exception:
                    log.exception("observer %r failed on input", obs)

    def _fast_setpoint(self, user: str, t: float) -> None:
        """Hand `user`'s setpoint for the sample just fed to its robot now (Engine.step_user).

        Why: wearables stream at their own phases, so waiting for the tick would cost each
        sample up to a tick period. Observers see these actions with the next tick's.
        """
        for action in self.engine.step_user(user, t):
            self.dispatch(action)
            self._fast_actions.append(action)

    def add_observer(self, observer: Observer) -> None:
        """Attach an observer (before `run()`)."""
        self.observers.append(observer)

    def event(self, kind: str, /, **data: object) -> None:
        """Queue a daemon event; observers get it with the next tick's events."""
        self._events.append(Event(self.clock(), kind, dict(data)))

    # -- commands -------------------------------------------------------------------------

    def command(self, name: str, args: dict) -> dict:
        """Run an operator command on the engine (call on the loop); raises CommandError."""
        if not isinstance(args, dict):
            raise CommandError(f"arguments must be a JSON object, got {type(args).__name__}")
        t = self.clock()
        for obs in self.observers:
            tap = getattr(obs, "on_command", None)
            if tap is not None and name != "status":
                try:
                    tap(t, name, args)
                except Exception:
                    log.exception("observer %r failed on command", obs)
        if name != "status":
            return self.engine.command(name, args, self.clock())
        try:  # the daemon answers status even if the engine has nothing to add
            reply = dict(self.engine.command(name, args, self.clock()))
        except CommandError as exc:
            reply = {"engine_error": str(exc)}
        reply["daemon"] = self.daemon_status()
        return reply

    async def serve(self, name: str, args: dict) -> dict:
        """An operator command from the bus, answered with what the device layer did.

        Raises CommandError (PartialFailure with per-robot results) when refused.
        """
        if name == "logs":
            return self._logs(args)
        if name == "stop":
            return self._stop_command()
        request = REQUEST.get()
        deadline = request.deadline if request is not None else time.monotonic() + 1.0
        if name == "takeoff":
            self._require_link(args)
        reply = self.command(name, args)
        started: dict[str, tuple[Action, asyncio.Task | None, BaseException | None]] = {}
        for action in self.engine.take_actions():
            task, error = self._launch(action)
            self._fast_actions.append(action)  # observers see it with the next tick
            robot = getattr(action, "robot", None)
            if isinstance(action, _FLIGHT_ACTIONS) and robot is not None:
                started[robot] = (action, task, error)
        if not started:
            return reply
        wait = deadline - time.monotonic()
        if name != "estop":
            wait = min(wait, ACCEPT_S)
        pending = [t for _, t, _ in started.values() if t is not None and not t.done()]
        if pending and wait > 0:
            await asyncio.wait(pending, timeout=wait)
        devices = {robot: self._verdict(robot, *entry) for robot, entry in started.items()}
        reply = {**reply, "devices": devices}
        failed = {r: v for r, v in devices.items() if v not in ("done", "in progress")}
        if name == "estop":
            stopped = sorted(r for r, v in devices.items() if v == "done")
            log.warning(
                "EMERGENCY STOP: stopped %s%s",
                ", ".join(stopped) or "none",
                "".join(f"; NOT stopped {r} ({v})" for r, v in sorted(failed.items())),
            )
            if failed:
                why = ", ".join(f"{r} ({v})" for r, v in sorted(failed.items()))
                raise PartialFailure(f"estop could not stop {why}", reply)
        elif failed:
            why = "; ".join(f"{r}: {v}" for r, v in sorted(failed.items()))
            raise PartialFailure(f"{name}: {why}", reply)
        return reply

    def _require_link(self, args: dict) -> None:
        """Refuse a take-off the device layer cannot carry out now: `connecting`, `not connected`."""
        robots = self.engine.core.robots
        name = args.get("robot")
        if name is None and len(robots) == 1:
            name = next(iter(robots))
        track = robots.get(name) if isinstance(name, str) else None
        if track is None:
            return  # the engine names the problem
        link = track.link
        if link is None:
            raise CommandError(f"robot {name}: not connected (no link report yet)")
        if link.state == LinkState.CONNECTING:
            raise CommandError(f"robot {name}: connecting")
        if link.state != LinkState.CONNECTED:
            detail = f": {link.detail}" if link.detail else ""
            raise CommandError(f"robot {name}: not connected (link {link.state}{detail})")

    def _verdict(
        self, robot: str, action: Action, task: asyncio.Task | None, error: BaseException | None
    ) -> str:
        """What the device layer did with one action: done, in progress, or why not."""
        if task is not None and task.done() and not task.cancelled():
            error = task.exception()
        elif task is not None and not task.done():
            return "in progress" if not isinstance(action, EmergencyStop) else "no answer in time"
        if error is None:
            return "done"
        if isinstance(error, KeyError):
            return "no such device"
        track = self.engine.core.robots.get(robot)
        link = None if track is None else track.link
        if link is None or link.state != LinkState.CONNECTED:
            state = "no link report" if link is None else f"link {link.state}"
            return f"not connected ({state}): {error}"
        return f"refused: {error}"

    def _logs(self, args: dict) -> dict:
        lines, after = args.get("lines", 100), args.get("after", 0)
        if not isinstance(lines, int) or not isinstance(after, int) or isinstance(lines, bool):
            raise CommandError("logs: 'lines' and 'after' must be integers")
        return self.log_ring.since(after, min(max(lines, 0), LOG_LINES))

    def _stop_command(self) -> dict:
        airborne = self.airborne()
        log.warning(
            "stop requested over the bus; robots in the air: %s (on_stop %s)",
            ", ".join(airborne) or "none",
            self.config.on_stop,
        )
        asyncio.get_running_loop().call_soon(self.request_stop)
        return {"stopping": True, "airborne": airborne, "on_stop": self.config.on_stop}

    def airborne(self) -> list[str]:
        """Robots the engine believes are in the air (or taking off)."""
        return sorted(
            r.name
            for r in self.engine.core.robots.values()
            if r.mode in AIRBORNE or r.mode == RobotMode.TAKING_OFF
        )

    def _recording_status(self) -> dict | None:
        for obs in self.observers:
            if hasattr(obs, "errors") and hasattr(obs, "path") and hasattr(obs, "active"):
                return {
                    "path": None if obs.path is None else str(obs.path),
                    "active": bool(obs.active),
                    "errors": list(obs.errors),
                }
        return None

    def daemon_status(self) -> dict:
        """A JSON-able summary of the runtime itself (not the engine)."""
        now = self.clock()
        return {
            "systemd": bool(os.environ.get("INVOCATION_ID") and os.environ.get("NOTIFY_SOCKET")),
            "recording": self._recording_status(),
            "node": self.config.node,
            "pid": os.getpid(),
            "running": self.running,
            "uptime_s": 0.0 if self.started_at is None else now - self.started_at,
            "tick_hz": self.config.tick_hz,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "tick_errors": self.tick_errors,
            "users": list(self.config.user_names),
            "robots": list(self.robots),
        }

    # -- device tasks ---------------------------------------------------------------------

    async def _supervise(self, kind: str, name: str, device: Any, sink: Any) -> None:
        """Run `device.run(sink)` forever; crashes become link states and restart with backoff."""
        loop = asyncio.get_running_loop()
        backoff = BACKOFF_INITIAL_S
        while True:
            started = loop.time()
            try:
                await device.run(sink)
                detail = "run() returned"
                log.warning("%s %s: run() returned; restarting", kind, name)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                detail = f"{type(exc).__name__}: {exc}"
                log.exception("%s %s crashed; restarting in %.1f s", kind, name, backoff)
            self.event("device_crashed", device=name, kind=kind, error=detail)
            sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail=detail))
            if loop.time() - started > BACKOFF_RESET_AFTER_S:
                backoff = BACKOFF_INITIAL_S
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, BACKOFF_MAX_S)

    def _start_devices(self) -> None:
        for name, imu in self.imus.items():
            task = asyncio.create_task(
                self._supervise("imu", name, imu, _ImuSink(self, name)), name=f"imu:{name}"
            )
            self._device_tasks.append(task)
        for name, robot in self.robots.items():
            task = asyncio.create_task(
                self._supervise("robot", name, robot, _RobotSink(self, name)),
                name=f"robot:{name}",
            )
            self._device_tasks.append(task)

    def add_robot(self, spec: RobotSpec, robot: Robot) -> None:
        """Start driving a robot that joined while running (fleet discovery): the engine
        tracks it from now on and its device runs under the same supervision as the others."""
        self.engine.add_robot(spec)
        self.robots[spec.name] = robot
        task = asyncio.create_task(
            self._supervise("robot", spec.name, robot, _RobotSink(self, spec.name)), name=f"robot:{spec.name}"
        )
        self._device_tasks.append(task)

    def remove_robot(self, name: str) -> None:
        """Stop driving a robot that left (nobody engaged with it: ValueError otherwise)."""
        self.engine.remove_robot(name)
        self.robots.pop(name, None)
        for task in [t for t in self._device_tasks if t.get_name() == f"robot:{name}"]:
            task.cancel()
            self._device_tasks.remove(task)

    # -- actions --------------------------------------------------------------------------

    def _call(self, action: Action) -> Awaitable[None] | None:
        """Start carrying out one action; returns the awaitable, or None if already done."""
        match action:
            case SendSetpoint(robot=r, setpoint=sp):
                self.robots[r].send_setpoint(sp)
                return None
            case Takeoff(robot=r, height=h):
                return self.robots[r].takeoff(h)
            case Land(robot=r):
                return self.robots[r].land()
            case Hover(robot=r):
                return self.robots[r].hover()
            case Jump(robot=r):
                return self.robots[r].jump()
            case RobotLed(robot=r, led=led):
                return self.robots[r].set_led(led)
            case EmergencyStop(robot=r):
                return self.robots[r].emergency_stop()
            case ResetEmergency(robot=r):  # a driver without the hook has nothing to clear
                reset = getattr(self.robots[r], "reset_emergency", None)
                return None if reset is None else reset()
            case Vibrate(user=u, haptic=h):
                return self.imus[u].vibrate(h)
            case UserLed(user=u, led=led):
                return self.imus[u].set_led(led)
        if type(action) in self.extra_actions:
            return self.extra_actions[type(action)](action)
        raise TypeError(f"unknown action {action!r}")

    def dispatch(self, action: Action) -> asyncio.Task | None:
        """Carry out an action without blocking; failures become `action_failed` events."""
        return self._launch(action)[0]

    def _launch(self, action: Action) -> tuple[asyncio.Task | None, BaseException | None]:
        """dispatch(), also returning the error of an action that failed at once."""
        try:
            aw = self._call(action)
        except KeyError as exc:
            log.debug("no device %s for %r", exc, action)
            return None, exc
        except Exception as exc:
            self._action_failed(action, exc)
            return None, exc
        if aw is None:
            return None, None
        task = asyncio.ensure_future(aw)
        self._tasks.add(task)
        task.add_done_callback(lambda t, a=action: self._action_done(t, a))
        return task, None

    def _action_done(self, task: asyncio.Task, action: Action) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self._action_failed(action, task.exception())

    def _action_failed(self, action: Action, exc: BaseException) -> None:
        if isinstance(exc, DeviceError):
            log.warning("%s failed: %s", type(action).__name__, exc)
        else:
            log.error("%s failed", type(action).__name__, exc_info=exc)
        target = getattr(action, "robot", None) or getattr(action, "user", None)
        self.event(
            "action_failed",
            action=type(action).__name__,
            device=target,
            error=f"{type(exc).__name__}: {exc}",
        )

    # -- tick -----------------------------------------------------------------------------

    def tick(self, t: float) -> list[Action]:
        """One tick: engine step, dispatch, observers, watchdog, on_tick hook."""
        try:
            actions = self.engine.tick(t)
        except Exception:
            self._fast_actions.clear()
            self.tick_errors += 1
            if self.tick_errors <= 10 or self.tick_errors % 500 == 0:
                log.exception("engine tick failed (%d so far)", self.tick_errors)
            return []
        self.ticks += 1
        for action in actions:
            self.dispatch(action)
        events = self.engine.drain_events()
        if self._events:
            events = self._events + events
            self._events = []
        seen = actions
        if self._fast_actions:
            seen, self._fast_actions = self._fast_actions + actions, []
        if self.observers:
            snap = _lazy_snapshot(self.engine, t)
            for obs in self.observers:
                try:
                    obs.on_tick(t, snap, seen)
                    if events:
                        obs.on_events(events)
                except Exception:
                    log.exception("observer %r failed on tick", obs)
        self.notifier.tick(t)
        if t - self._status_at >= 1.0:
            self._status_at = t
            self.notifier.status(self.status_line())
        if self.on_tick is not None:
            self.on_tick(t, self.engine)
        return actions

    def status_line(self) -> str:
        """One-line summary for systemd STATUS=: users, robots, engaged pairs."""
        engaged = []
        try:
            users = self.engine.snapshot(self.clock()).get("users", {})
            engaged = [
                f"{u}->{v['engaged_robot']}" for u, v in users.items() if v.get("engaged_robot")
            ]
        except Exception:
            log.debug("snapshot for status failed", exc_info=True)
        return (
            f"{len(self.imus)} users, {len(self.robots)} robots, "
            f"engaged: {', '.join(engaged) or 'none'}, ticks {self.ticks}"
        )

    async def _tick_loop(self, stop: asyncio.Event) -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        offset = 0.0  # phase shift from the phase lock, slewed a fraction of a ms per tick
        k = 0
        collector = _TickCollector()
        try:
            while not stop.is_set():
                self.tick(self.clock())
                k += 1
                deadline = start + offset + k * self.period
                if self.phase_lock is not None:
                    shift = self.phase_lock.correction(deadline)
                    offset += shift
                    deadline += shift
                collector.after_tick(deadline - loop.time())
                missed, deadline = skip_missed(deadline, loop.time(), self.period)
                self.overruns += missed
                k += missed
                await asyncio.sleep(max(0.0, deadline - loop.time()))
        finally:
            collector.close()

    # -- lifecycle ------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Ask a running `run()` to stop (thread-unsafe; call on the loop)."""
        if self._stop is not None:
            self._stop.set()

    async def run(self, stop: asyncio.Event | None = None) -> int:
        """Run until `stop` is set or SIGTERM/SIGINT arrives; returns the exit code (0)."""
        loop = asyncio.get_running_loop()
        self._stop = stop = stop if stop is not None else asyncio.Event()
        installed = _install_signals(loop, stop)
        root = logging.getLogger()
        root.addHandler(self.log_ring)
        switch: float | None = None
        try:
            for obs in self.observers:
                start = getattr(obs, "start", None)
                if start is not None:
                    result = start(self)
                    if inspect.isawaitable(result):
                        await result
            self.started_at = self.clock()
            self._start_devices()
            # Everything loaded so far (numpy, scipy, numba, the drivers' libraries) lives as
            # long as the daemon: out of the collector's sight, a full collection scans only
            # what the run makes (a full one over it all stopped the loop for ~40 ms).
            gc.freeze()
            # Drivers run threads of their own (cflib: four per Crazyflie); one that holds the
            # GIL keeps the loop from its tick for up to the switch interval, 5 ms by default.
            switch = sys.getswitchinterval()
            sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
            self.running = True
            self.notifier.ready(self.status_line())
            log.info(
                "pointd %s running: %d users, %d robots at %.0f Hz",
                self.config.node,
                len(self.imus),
                len(self.robots),
                self.config.tick_hz,
            )
            await self._tick_loop(stop)
        finally:
            if switch is not None:
                sys.setswitchinterval(switch)
            gc.unfreeze()  # a process that runs several (the tests) gets them back
            self.running = False
            self.notifier.stopping("stopping: " + self.config.on_stop)
            await self._shutdown()
            root.removeHandler(self.log_ring)
            for sig in installed:
                loop.remove_signal_handler(sig)
        return 0

    async def _shutdown(self) -> None:
        t = self.clock()
        airborne = self.airborne()
        if airborne:
            log.warning(
                "stopping with robots in the air: %s; on_stop = %s",
                ", ".join(airborne),
                self.config.on_stop,
            )
        try:
            actions = self.engine.shutdown(t)
        except Exception:
            log.exception("engine shutdown failed; hovering every robot")
            actions = [Hover(name) for name in self.robots]
        launched = [(action, self.dispatch(action)) for action in actions]
        pending = [task for _, task in launched if task is not None]
        not_done: set[asyncio.Task] = set()
        if pending:
            _, not_done = await asyncio.wait(pending, timeout=SHUTDOWN_TIMEOUT_S)
            for task in not_done:
                log.warning("shutdown action %s did not finish in time", task.get_name())
                task.cancel()
        if airborne:
            unfinished = []
            for action, task in launched:
                what = f"{getattr(action, 'robot', '?')} ({type(action).__name__}"
                if task in not_done:
                    unfinished.append(f"{what} did not finish)")
                elif task is not None and not task.cancelled() and task.exception() is not None:
                    unfinished.append(f"{what} failed: {task.exception()})")
            hovering = airborne if self.config.on_stop == "hover" else []
            log.warning(
                "left in the air: %s%s",
                ", ".join(hovering) or ("none" if not unfinished else "unknown"),
                "".join(f"; {u}" for u in unfinished),
            )
        events = self._events + self.engine.drain_events()
        self._events = []
        leftovers = [*self._device_tasks, *self._tasks]
        for task in leftovers:
            task.cancel()
        if leftovers:
            _, stuck = await asyncio.wait(leftovers, timeout=SHUTDOWN_TIMEOUT_S)
            for task in stuck:
                log.warning("%s ignored cancellation; abandoning it", task.get_name())
        self._device_tasks.clear()
        for obs in self.observers:
            try:
                if events:
                    obs.on_events(events)
                obs.close()
            except Exception:
                log.exception("observer %r failed to close", obs)
        self.notifier.close()
        log.info("pointd %s stopped after %d ticks", self.config.node, self.ticks)


class _TickCollector:
    """Runs the cyclic garbage collector in the slack after a tick instead of whenever an
    allocation trips it.

    Why: an automatic collection runs inside whatever allocates, a datagram callback or the
    tick itself, and a pass took up to ~5 ms there: a late tick. After a tick the loop has
    most of a period to spare. The youngest generation is collected after every tick, the
    middle one every `MIDDLE` ticks and all of them every `FULL` ticks, each only when the
    time left before the next tick exceeds its `NEEDS_S` (else it waits for a later tick).
    Objects loaded at start are frozen out of the full pass (see `Supervisor.run`).
    Automatic collection is restored when the tick loop ends.
    """

    MIDDLE = 10
    FULL = 3000  # once a minute at 50 Hz
    NEEDS_S = (0.0, 0.004, 0.012)  # slack each generation's pass needs (a full one ~5 ms)

    def __init__(self) -> None:
        self._was_enabled = gc.isenabled()
        self._ticks = 0
        self._due = 0  # the oldest generation owed a pass
        gc.disable()

    def after_tick(self, slack: float) -> None:
        """Collect what is due and fits in `slack` seconds (time left before the next tick)."""
        self._ticks += 1
        if self._ticks % self.FULL == 0:
            self._due = 2
        elif self._ticks % self.MIDDLE == 0:
            self._due = max(self._due, 1)
        gen = self._due
        while gen > 0 and slack < self.NEEDS_S[gen]:
            gen -= 1
        gc.collect(gen)
        if gen == self._due:
            self._due = 0

    def close(self) -> None:
        if self._was_enabled:
            gc.enable()


def _lazy_snapshot(engine: Engine, t: float) -> Callable[[], dict]:
    """A snapshot builder that computes the engine snapshot once, only if asked."""
    cache: list[dict] = []

    def snapshot() -> dict:
        if not cache:
            cache.append(engine.snapshot(t))
        return cache[0]

    return snapshot


def _install_signals(loop: asyncio.AbstractEventLoop, stop: asyncio.Event) -> list[int]:
    installed = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError, ValueError):
            continue  # not the main thread, or no signal support
        installed.append(sig)
    return installed
