"""MCAP recording of every run (foxglove-sdk), and reading recordings back.

`Recorder` is a daemon `Observer` (see pointd.daemon): it writes what the engine saw and did
into one MCAP file through its own foxglove `Context`, so several recorders (or a recorder
and a live view, see pointd.live) never mix. Chunks are flushed at least every `flush_s`
seconds of wall time, so a killed daemon loses at most that much. A recording error
(unwritable folder, disk full) is logged, reported as a `recording_failed` event and stops
the recording only: never the flight.

Topics (JSON messages unless noted; every JSON message has `t`, the engine time in seconds:
`time.monotonic()` in the daemon, simulated seconds in `pointd sim`; the MCAP log time is
`t + epoch_offset` in nanoseconds, `epoch_offset` being in `/meta/session`):

Inputs (what devices delivered; the replayer feeds these back):
  /imu/<user>/sample        {t, rx_t, q: [w,x,y,z], accel|null, gyro|null}
  /imu/<user>/button        {t, rx_t, pressed, button}
  /imu/<user>/link          {t, state, quality, latency_ms, detail}     (on change)
  /imu/<user>/battery       {t, fraction, volts}                        (on change)
  /robot/<name>/pose        {t, rx_t, position: [x,y,z] in {R}, yaw}
  /robot/<name>/flight_state {t, state}                                 (on change)
  /robot/<name>/link        {t, state, quality, latency_ms, detail}     (on change)
  /robot/<name>/battery     {t, fraction, volts}                        (on change)
  /commands                 {t, name, args}   operator commands, before they run (the
                            daemon's on_command hook, the simulator's engine tap)
Engine outputs, every tick:
  /tick                     {t}
  /user/<name>/ray          {t, origin, direction (unit, {H}) | null, target ({H}) | null,
                             workspace, state, engaged_robot, stale}
  /robot/<name>/state       {t, state, flight_state, owner, position_r, position_h | null,
                             yaw, frame: {user, T_hr: [x,y,z,yaw]} | null}
  /robot/<name>/setpoint    {t, position ({R}), yaw, velocity, position_h | null}
  /actions                  {t, action, robot|user, ...}  every action but setpoints
  /events                   {t, kind, data}   engine and daemon events
  /state                    the full `Engine.snapshot` at `state_hz`
Views (Foxglove):
  /scene                    foxglove.SceneUpdate (protobuf) at `scene_hz`, see pointd.scene
  /log                      foxglove.Log (protobuf): events and state changes as log lines
Session and ground truth:
  /meta/session             once: {t, epoch_offset, wall_time, engine_config, ...metadata}
                            (metadata e.g. node, source, scenario, seed, subject, interface)
  /sim/scenario             once (sim): {name, description, targets: {name: [x,y,z]}, order,
                            landing_spot, follow, seed, robots: [{name, start_h, frame, known}]}
  /sim/truth/<robot>        every tick (sim): {t, position_h, position_r}
  /sim/progress             {t, text}  the runner's progress lines
  /sim/result               once at the end (sim): the metrics dict `pointd sim --json` prints
The same session metadata is also an MCAP metadata record named "pointd". Periodic channels
carry their nominal rate as channel metadata `rate_hz` (also advertised by the live view).
Positions are metres, {H} the user frame at the feet (z up), {R} the robot's odometry frame.

`read_recording(path, progress=None)` reads a file (also one cut short by a kill) into a
`Recording` of `Message`s in file order with per-topic access.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import math
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from pointd.actions import Action, SendSetpoint
from pointd.engine import EngineConfig, Event, InteractionConfig, RobotSpec, SafetyConfig, UserSpec
from pointd.pointing import BodyModel
from pointd.scene import SceneBuilder, to_scene_update

log = logging.getLogger(__name__)

DEFAULT_SCENE_HZ = 10.0
DEFAULT_STATE_HZ = 10.0
#: Input kinds recorded only when they change (the simulator re-sends them every tick).
_ON_CHANGE = {"imu_link", "imu_battery", "flight_state", "robot_link", "robot_battery"}
_INPUT_TOPIC = {
    "sample": "/imu/{}/sample",
    "button": "/imu/{}/button",
    "imu_link": "/imu/{}/link",
    "imu_battery": "/imu/{}/battery",
    "pose": "/robot/{}/pose",
    "flight_state": "/robot/{}/flight_state",
    "robot_link": "/robot/{}/link",
    "robot_battery": "/robot/{}/battery",
}
_LEVELS = {
    "refused": "warning",
    "imu_stale": "warning",
    "action_failed": "error",
    "device_crashed": "error",
    "recording_failed": "error",
    "emergency_stop": "error",
    "lost": "warning",
}


def _num(v: object) -> float | None:
    if v is None:
        return None
    f = float(v)  # type: ignore[arg-type]
    return f if math.isfinite(f) else None


def _vec(v: Iterable[float] | None) -> list[float] | None:
    return None if v is None else [float(c) for c in v]


def _jsonable(value: object) -> Any:
    """A JSON-safe copy: numpy scalars/arrays, tuples, enums and dataclasses become plain."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, str):
        return str(value)
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    if isinstance(value, list | tuple | set | frozenset):
        return [_jsonable(v) for v in value]
    try:
        return _jsonable(float(value))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return repr(value)


def input_message(kind: str, obj: object, rx_t: float) -> dict:
    """The JSON message recorded for one device input (see the module docstring)."""
    if kind == "sample":
        return {
            "t": obj.t,
            "rx_t": rx_t,
            "q": _vec(obj.q),
            "accel": _vec(obj.accel),
            "gyro": _vec(obj.gyro),
        }
    if kind == "button":
        return {"t": obj.t, "rx_t": rx_t, "pressed": bool(obj.pressed), "button": int(obj.button)}
    if kind == "pose":
        return {"t": obj.t, "rx_t": rx_t, "position": _vec(obj.position), "yaw": float(obj.yaw)}
    if kind == "flight_state":
        return {"t": rx_t, "state": str(obj)}
    if kind in ("imu_link", "robot_link"):
        return {
            "t": rx_t,
            "state": str(obj.state),
            "quality": _num(obj.quality),
            "latency_ms": _num(obj.latency_ms),
            "detail": obj.detail,
        }
    if kind in ("imu_battery", "robot_battery"):
        return {"t": rx_t, "fraction": _num(obj.fraction), "volts": _num(obj.volts)}
    raise ValueError(f"unknown input kind {kind!r}")


# ----------------------------------------------------------------------------- engine config


def engine_config_to_dict(config: EngineConfig) -> dict:
    """A JSON-able form of an EngineConfig (`engine_config_from_dict` inverts it)."""
    return _jsonable(config)


def _tuplify(v: object) -> object:
    return tuple(_tuplify(x) for x in v) if isinstance(v, list) else v


def engine_config_from_dict(data: Mapping) -> EngineConfig:
    """Rebuild the EngineConfig recorded in `/meta/session`; ValueError if malformed."""
    try:
        users = tuple(
            UserSpec(
                u["name"],
                BodyModel(**u["body"]),
                _tuplify(u.get("mount")),
                u.get("model", "eye-finger"),
            )
            for u in data["users"]
        )
        robots = tuple(
            RobotSpec(
                r["name"],
                r.get("kind", "sim"),
                float(r.get("takeoff_height", 1.0)),
                None if r.get("frame") is None else tuple(float(v) for v in r["frame"]),
            )
            for r in data["robots"]
        )
        safety = SafetyConfig(**{k: _tuplify(v) for k, v in data.get("safety", {}).items()})
        interaction = InteractionConfig(**data.get("interaction", {}))
        return EngineConfig(
            users,
            robots,
            safety,
            interaction,
            tick_hz=float(data.get("tick_hz", 50.0)),
            on_stop=data.get("on_stop", "hover"),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"malformed engine_config: {exc}") from None


# ----------------------------------------------------------------------------- writing


class Telemetry:
    """Turns what the daemon observes into messages on a foxglove Context's channels.

    Sinks decide where messages go: `Recorder` adds an MCAP file, `pointd.live.LiveView` a
    WebSocket server; both can share one Telemetry (one context), so messages are built once.
    `engine_config` lets the scene draw the body model, geofence and keep-out zone.
    """

    def __init__(
        self,
        *,
        engine_config: EngineConfig | None = None,
        metadata: Mapping[str, object] | None = None,
        scene_hz: float = DEFAULT_SCENE_HZ,
        state_hz: float = DEFAULT_STATE_HZ,
        context: object | None = None,
    ) -> None:
        import foxglove

        self.context = context if context is not None else foxglove.Context()
        self.engine_config = engine_config
        self.metadata = dict(metadata or {})
        self.scene_period = 1.0 / scene_hz if scene_hz > 0 else math.inf
        self.state_period = 1.0 / state_hz if state_hz > 0 else math.inf
        self.scene = (
            SceneBuilder.from_engine_config(engine_config)
            if engine_config is not None
            else SceneBuilder()
        )
        self.epoch_offset: float | None = None
        self.messages = 0
        self.supervisor: object | None = None
        self._channels: dict[str, Any] = {}
        self._last: dict[str, object] = {}
        self._setpoints: dict[str, Any] = {}
        self._frames: dict[str, list[float]] = {}
        self._scene_at = -math.inf
        self._state_at = -math.inf
        self._states: dict[str, str] = {}
        self._closed = False
        self._last_t = 0.0

    # -- channels ------------------------------------------------------------------------

    def channel(self, topic: str) -> Any:
        """The JSON channel for `topic` on this context (created on first use)."""
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            meta = {"rate_hz": f"{rate:g}"} if (rate := self.rate_hz(topic)) else None
            ch = foxglove.Channel(
                topic, message_encoding="json", context=self.context, metadata=meta
            )
            self._channels[topic] = ch
        return ch

    def rate_hz(self, topic: str) -> float | None:
        """The nominal rate of a periodic topic (advertised as channel metadata `rate_hz`)."""
        tick = self.engine_config.tick_hz if self.engine_config is not None else None
        if topic == "/scene":
            return 1.0 / self.scene_period if math.isfinite(self.scene_period) else None
        if topic == "/state":
            return 1.0 / self.state_period if math.isfinite(self.state_period) else None
        periodic = topic.startswith(("/user/", "/robot/")) and topic.endswith(("/ray", "/state"))
        if topic == "/tick" or periodic or topic.startswith("/sim/truth/"):
            return tick
        return None

    def _special(self, topic: str, make: Callable[[], Any]) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = make()
        return ch

    def _ns(self, t: float) -> int:
        if self.epoch_offset is None:
            self.epoch_offset = time.time() - t
            self._session(t)
        return max(0, int(round((t + self.epoch_offset) * 1e9)))

    def log(self, topic: str, t: float, msg: Mapping) -> None:
        """Log one JSON message on `topic` at engine time `t`."""
        if self._closed:
            return
        ns = self._ns(t)
        self._last_t = t
        ch = self.channel(topic)
        if not ch.has_sinks():  # e.g. a live view nobody watches: advertise, build nothing
            return
        data = json.dumps(msg, separators=(",", ":"), allow_nan=False, default=_jsonable)
        ch.log(data.encode(), log_time=ns)
        self.messages += 1

    def _session(self, t: float) -> None:
        info: dict[str, object] = {
            "t": t,
            "epoch_offset": self.epoch_offset,
            "wall_time": _dt.datetime.now(_dt.UTC).isoformat(),
            **_jsonable(self.metadata),
        }
        if self.engine_config is not None:
            info["engine_config"] = engine_config_to_dict(self.engine_config)
        self.log("/meta/session", t, info)
        self.on_session(info)

    def _logging(self) -> bool:
        """Whether messages are built at all (False once closed)."""
        return not self._closed

    def on_session(self, info: Mapping[str, object]) -> None:
        """Hook: the session message was just written (the recorder adds MCAP metadata)."""

    # -- observer -------------------------------------------------------------------------

    def start(self, supervisor: object) -> None:
        """Remember the supervisor (to report recording errors as events) and its config."""
        self.supervisor = supervisor
        if self.engine_config is None:
            engine = getattr(supervisor, "engine", None)
            cfg = getattr(engine, "config", None)
            if isinstance(cfg, EngineConfig):
                self.engine_config = cfg
                self.scene = SceneBuilder.from_engine_config(cfg)

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Record one raw device input."""
        topic = _INPUT_TOPIC.get(kind)
        if topic is None:
            return
        topic = topic.format(name)
        if kind in _ON_CHANGE:
            if self._last.get(topic) == obj:
                return
            self._last[topic] = obj
        msg = input_message(kind, obj, t)
        self.log(topic, msg["t"] if kind in ("sample", "button", "pose") else t, msg)

    def on_command(self, t: float, name: str, args: Mapping) -> None:
        """Record an operator command before it runs (replays issue it at the same point)."""
        self.log("/commands", t, {"t": t, "name": name, "args": _jsonable(args)})

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: Sequence[Action]) -> None:
        """Record the tick: rays, robot states, actions, and at their rates state and scene."""
        if not self._logging():
            return
        snap = snapshot()
        self.log("/tick", t, {"t": t})
        for name, u in snap.get("users", {}).items():
            ray = u.get("ray") or {}
            self.log(
                f"/user/{name}/ray",
                t,
                {
                    "t": t,
                    "origin": ray.get("origin"),
                    "direction": ray.get("direction"),
                    "target": u.get("target"),
                    "workspace": u.get("workspace"),
                    "state": u.get("state"),
                    "engaged_robot": u.get("engaged_robot"),
                    "stale": u.get("stale"),
                },
            )
            self._state_change(t, f"user {name}", str(u.get("state")))
        for name, r in snap.get("robots", {}).items():
            self._robot_state(t, name, r)
        for a in actions:
            self._action(t, a)
        if t - self._state_at >= self.state_period - 1e-9:
            self._state_at = t
            self.log("/state", t, snap)
        if t - self._scene_at >= self.scene_period - 1e-9:
            self._scene_at = t
            self.log_scene(t, snap)
        self.after_tick(t)

    def after_tick(self, t: float) -> None:
        """Hook after each tick (the recorder flushes here)."""

    def _robot_state(self, t: float, name: str, r: Mapping) -> None:
        pose = r.get("pose") or {}
        frame = r.get("frame") or None
        pos_h = None
        if frame is not None and pose.get("position") is not None:
            self._frames[name] = frame["T_hr"]
            pos_h = list(_to_h(frame["T_hr"], pose["position"]))
        else:
            self._frames.pop(name, None)
        self.log(
            f"/robot/{name}/state",
            t,
            {
                "t": t,
                "state": r.get("state"),
                "flight_state": r.get("flight_state"),
                "owner": r.get("owner"),
                "position_r": pose.get("position"),
                "position_h": pos_h,
                "yaw": pose.get("yaw"),
                "frame": frame,
            },
        )
        self._state_change(t, f"robot {name}", str(r.get("state")))

    def _action(self, t: float, a: Action) -> None:
        if isinstance(a, SendSetpoint):
            sp = a.setpoint
            self._setpoints[a.robot] = sp
            frame = self._frames.get(a.robot)
            self.log(
                f"/robot/{a.robot}/setpoint",
                t,
                {
                    "t": t,
                    "position": _vec(sp.position),
                    "yaw": _num(sp.yaw),
                    "velocity": _vec(sp.velocity),
                    "position_h": None if frame is None else list(_to_h(frame, sp.position)),
                },
            )
            return
        msg = {"t": t, "action": type(a).__name__, **_jsonable(a)}
        self.log("/actions", t, msg)

    def _state_change(self, t: float, who: str, state: str) -> None:
        if self._states.get(who) != state:
            self._states[who] = state
            self.log_line(t, "info", f"{who}: {state}")

    def on_events(self, events: Sequence[Event]) -> None:
        """Record engine/daemon events, each also as a log line."""
        for e in events:
            self.log("/events", e.t, {"t": e.t, "kind": e.kind, "data": _jsonable(e.data)})
            detail = ", ".join(f"{k}={v}" for k, v in e.data.items())
            self.log_line(
                e.t, _LEVELS.get(e.kind, "info"), f"{e.kind}: {detail}" if detail else e.kind
            )

    def log_line(self, t: float, level: str, text: str, name: str = "pointd") -> None:
        """One foxglove.Log line on /log."""
        if self._closed:
            return
        from foxglove.channels import LogChannel
        from foxglove.messages import Log, LogLevel, Timestamp

        ns = self._ns(t)
        ch = self._special("/log", lambda: LogChannel("/log", context=self.context))
        if not ch.has_sinks():
            return
        lvl = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}
        ch.log(
            Log(
                timestamp=Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
                level=lvl.get(level, LogLevel.Info),
                message=text,
                name=name,
            ),
            log_time=ns,
        )
        self.messages += 1

    def log_scene(self, t: float, snap: Mapping) -> None:
        """Build and log the 3D scene for `snap` on /scene."""
        from foxglove.channels import SceneUpdateChannel

        ns = self._ns(t)
        ch = self._special(
            "/scene",
            lambda: SceneUpdateChannel(
                "/scene", context=self.context, metadata={"rate_hz": f"{self.rate_hz('/scene'):g}"}
            ),
        )
        if not ch.has_sinks():
            return
        entities = self.scene.update(t, snap, self._setpoints)
        ch.log(to_scene_update(entities, ns / 1e9), log_time=ns)
        self.messages += 1

    # -- simulation extras ----------------------------------------------------------------

    def on_truth(
        self,
        t: float,
        robot: str,
        position_h: Iterable[float],
        position_r: Iterable[float] | None = None,
    ) -> None:
        """Ground truth of a simulated robot (drawn as a ghost in the scene too)."""
        p = _vec(position_h)
        self.log(
            f"/sim/truth/{robot}", t, {"t": t, "position_h": p, "position_r": _vec(position_r)}
        )
        self.scene.truth[robot] = tuple(p)  # type: ignore[assignment]

    def close(self) -> None:
        """Stop logging (subclasses release their sinks)."""
        self._closed = True


def _to_h(frame: Sequence[float], p_r: Sequence[float]) -> tuple[float, float, float]:
    x, y, z, yaw = frame
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * p_r[0] - s * p_r[1] + x, s * p_r[0] + c * p_r[1] + y, p_r[2] + z)


class Recorder(Telemetry):
    """A Telemetry with an MCAP file sink: the daemon's and the simulator's recorder.

    `target` is a path (must not exist yet; parent folders are created) or a writable,
    seekable binary file object. `flush_s`: flush chunks at least this often (wall time).
    `hold_open`: `close()` (the Supervisor's) only flushes; `finish()` ends the file, so a
    caller can add the session's result after the Supervisor stopped.
    Errors never propagate: they are logged, reported (`recording_failed` event through the
    supervisor, and in `errors`), and the recording stops.
    """

    def __init__(
        self,
        target: str | Path | IO[bytes],
        *,
        flush_s: float = 1.0,
        engine_config: EngineConfig | None = None,
        metadata: Mapping[str, object] | None = None,
        scene_hz: float = DEFAULT_SCENE_HZ,
        state_hz: float = DEFAULT_STATE_HZ,
        wall: Callable[[], float] = time.monotonic,
        hold_open: bool = False,
    ) -> None:
        super().__init__(
            engine_config=engine_config, metadata=metadata, scene_hz=scene_hz, state_hz=state_hz
        )
        self.hold_open = hold_open
        self.path = None if hasattr(target, "write") else Path(target)
        self.flush_s = flush_s
        self.errors: list[str] = []
        self.shared = False  # set by a LiveView serving this recorder's context
        self._wall = wall
        self._flushed_at = wall()
        self._writer: Any = None
        try:
            import foxglove

            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._writer = foxglove.open_mcap(self.path, context=self.context)
            else:
                self._writer = foxglove.open_mcap(target, context=self.context)
            log.info("recording to %s", self.path or target)
        except Exception as exc:  # noqa: BLE001 - any failure must only stop the recording
            self._fail("open", exc)

    @classmethod
    def from_config(cls, config: object, *, now: _dt.datetime | None = None) -> Recorder:
        """The recorder for a daemon `Config`: a new file in `[recording] dir`."""
        rec = config.recording
        stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
        folder = rec.path()
        path = folder / f"pointd-{config.node}-{stamp}.mcap"
        n = 1
        while path.exists():
            n += 1
            path = folder / f"pointd-{config.node}-{stamp}-{n}.mcap"
        meta = {"node": config.node, "source": config.source, "kind": "daemon"}
        return cls(path, flush_s=rec.flush_s, engine_config=config.engine, metadata=meta)

    @property
    def active(self) -> bool:
        """True while the file is being written."""
        return self._writer is not None and not self._closed

    def _logging(self) -> bool:
        """Whether to build messages: while the file is open, or while a live view shares us."""
        return not self._closed and (self._writer is not None or self.shared)

    def _fail(self, what: str, exc: BaseException) -> None:
        reason = f"{what}: {type(exc).__name__}: {exc}"
        log.error("recording failed (%s); the run goes on without it", reason)
        self.errors.append(reason)
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: BLE001
                log.debug("closing the failed writer", exc_info=True)
        event = getattr(self.supervisor, "event", None)
        if event is not None:
            event("recording_failed", path=str(self.path), error=reason)

    def start(self, supervisor: object) -> None:
        """See Telemetry.start; also reports an open failure that happened before."""
        super().start(supervisor)
        if self.errors:
            supervisor.event("recording_failed", path=str(self.path), error=self.errors[0])

    def log(self, topic: str, t: float, msg: Mapping) -> None:
        """See Telemetry.log; errors stop the recording."""
        if not self._logging():
            return
        try:
            super().log(topic, t, msg)
        except Exception as exc:  # noqa: BLE001
            self._fail(f"write {topic}", exc)

    def log_line(self, t: float, level: str, text: str, name: str = "pointd") -> None:
        """See Telemetry.log_line; errors stop the recording."""
        if not self._logging():
            return
        try:
            super().log_line(t, level, text, name)
        except Exception as exc:  # noqa: BLE001
            self._fail("write /log", exc)

    def log_scene(self, t: float, snap: Mapping) -> None:
        """See Telemetry.log_scene; errors stop the recording."""
        if not self._logging():
            return
        try:
            super().log_scene(t, snap)
        except Exception as exc:  # noqa: BLE001
            self._fail("write /scene", exc)

    def on_session(self, info: Mapping[str, object]) -> None:
        """Mirror the session info as the MCAP metadata record "pointd"."""
        if self._writer is not None:
            flat = {k: v if isinstance(v, str) else json.dumps(v) for k, v in info.items()}
            self._writer.write_metadata("pointd", flat)

    def after_tick(self, t: float) -> None:
        """Flush the chunk when `flush_s` of wall time has passed."""
        if self._writer is None or self._wall() - self._flushed_at < self.flush_s:
            return
        self.flush()

    def flush(self) -> None:
        """Finish the current chunk and flush it to disk now."""
        if self._writer is None:
            return
        self._flushed_at = self._wall()
        try:
            self._writer.flush()
        except Exception as exc:  # noqa: BLE001
            self._fail("flush", exc)

    def finish(self, result: Mapping | None = None) -> None:
        """Record the final metrics on /sim/result (if given) and end the file."""
        if result is not None:
            t = float(result.get("t", self._last_t))
            self.log("/sim/result", t, {**_jsonable(result), "t": t})
        self.hold_open = False
        self.close()

    def close(self) -> None:
        """Finish the file (summary and footer); safe to call twice."""
        if self.hold_open:
            self.flush()
            return
        writer, self._writer = self._writer, None
        self._closed = True
        if writer is None:
            return
        try:
            writer.close()
            log.info("recording closed: %s (%d messages)", self.path, self.messages)
        except Exception as exc:  # noqa: BLE001
            self.errors.append(f"close: {exc}")
            log.error("recording could not be finished: %s", exc)


# ----------------------------------------------------------------------------- the simulator


class SimSession:
    """Records and/or serves `pointd sim`'s plain loop: taps the World's engine, adds truth.

    `record` (a path) writes an MCAP file; `live_port` serves the live view (sharing the
    recorder's channels when both are on). Use: build the World with
    `progress=session.tap_progress(progress)`, then `session.attach(world)`; call
    `session.after_step()` after every `world.step()`, and `session.finish(result)` at the end.
    """

    def __init__(
        self,
        scenario: object,
        seed: int,
        *,
        record: str | Path | IO[bytes] | None = None,
        live_port: int | None = None,
        metadata: Mapping[str, object] | None = None,
    ) -> None:
        meta = {"kind": "sim", "scenario": scenario.name, "seed": seed, **(metadata or {})}
        config = scenario.engine_config()
        self.recorder = None
        if record is not None:
            self.recorder = Recorder(record, engine_config=config, metadata=meta)
            self.telemetry: Telemetry = self.recorder
        else:
            self.telemetry = Telemetry(engine_config=config, metadata=meta)
        self.live = None
        if live_port is not None:
            from pointd.live import LiveView

            self.live = LiveView(telemetry=self.telemetry, port=live_port)
        self.scenario = scenario
        self.seed = seed
        self.world: Any = None
        self.telemetry.scene.set_markers({t.name: t.position for t in scenario.targets})

    def tap_progress(self, progress: Callable[[str], None] | None) -> Callable[[str], None]:
        """A progress callback that also records each line on /sim/progress."""

        def tapped(line: str) -> None:
            t = self.world.t if self.world is not None else 0.0
            self.telemetry.log("/sim/progress", t, {"t": t, "text": line})
            if progress is not None:
                progress(line)

        return tapped

    def attach(self, world: object) -> None:
        """Route the world's engine through the telemetry and write the scenario record."""
        self.world = world
        world.engine = TappedEngine(world.engine, self.telemetry, clock=lambda: world.t)
        sc = self.scenario
        self.telemetry.log(
            "/sim/scenario",
            world.t,
            {
                "t": world.t,
                "name": sc.name,
                "description": sc.description,
                "targets": {t.name: list(t.position) for t in sc.targets},
                "order": list(sc.order),
                "landing_spot": _vec(sc.landing_spot),
                "follow": sc.follow,
                "seed": self.seed,
                "robots": [
                    {
                        "name": r.name,
                        "start_h": list(r.start_h),
                        "frame": list(r.frame),
                        "known": r.known,
                    }
                    for r in sc.robots
                ],
            },
        )

    def after_step(self) -> None:
        """Record the robots' true positions at the step just taken."""
        w = self.world
        t = w.trace_t[-1] if w.trace_t else w.t
        for name, robot in w.robots.items():
            self.telemetry.on_truth(t, name, robot.true_position_h, robot.true_position)

    def finish(self, result: Mapping) -> None:
        """Record the final metrics, close the file and stop the live server."""
        if self.recorder is not None:
            self.recorder.finish(result)
        else:
            t = self.world.t if self.world is not None else 0.0
            self.telemetry.log("/sim/result", t, {**_jsonable(result), "t": t})
        if self.live is not None:
            self.live.close()
        self.telemetry.close()


class TappedEngine:
    """An Engine stand-in that forwards everything and shows inputs, ticks, events and
    commands to an observer (for loops that drive the Engine directly, like the simulator)."""

    def __init__(self, engine: Any, observer: Telemetry, clock: Callable[[], float]) -> None:
        self._engine = engine
        self._obs = observer
        self._clock = clock

    def __getattr__(self, name: str) -> Any:
        return getattr(self._engine, name)

    def _input(self, kind: str, method: str, name: str, obj: object) -> None:
        getattr(self._engine, method)(name, obj)
        self._obs.on_input(self._clock(), kind, name, obj)

    def on_sample(self, user: str, sample: object) -> None:
        """Engine.on_sample, recorded."""
        self._input("sample", "on_sample", user, sample)

    def on_button(self, user: str, event: object) -> None:
        """Engine.on_button, recorded."""
        self._input("button", "on_button", user, event)

    def on_imu_link(self, user: str, status: object) -> None:
        """Engine.on_imu_link, recorded."""
        self._input("imu_link", "on_imu_link", user, status)

    def on_imu_battery(self, user: str, battery: object) -> None:
        """Engine.on_imu_battery, recorded."""
        self._input("imu_battery", "on_imu_battery", user, battery)

    def on_pose(self, robot: str, pose: object) -> None:
        """Engine.on_pose, recorded."""
        self._input("pose", "on_pose", robot, pose)

    def on_flight_state(self, robot: str, state: object) -> None:
        """Engine.on_flight_state, recorded."""
        self._input("flight_state", "on_flight_state", robot, state)

    def on_robot_link(self, robot: str, status: object) -> None:
        """Engine.on_robot_link, recorded."""
        self._input("robot_link", "on_robot_link", robot, status)

    def on_robot_battery(self, robot: str, battery: object) -> None:
        """Engine.on_robot_battery, recorded."""
        self._input("robot_battery", "on_robot_battery", robot, battery)

    def command(self, name: str, args: dict, t: float) -> dict:
        """Engine.command, recorded before it runs (so a replay issues it at the same point)."""
        self._obs.on_command(t, name, args)
        return self._engine.command(name, args, t)

    def tick(self, t: float) -> list:
        """Engine.tick, then the observer's on_tick."""
        actions = self._engine.tick(t)
        cache: list[dict] = []

        def snapshot() -> dict:
            if not cache:
                cache.append(self._engine.snapshot(t))
            return cache[0]

        self._obs.on_tick(t, snapshot, actions)
        return actions

    def drain_events(self) -> list:
        """Engine.drain_events, shown to the observer."""
        events = self._engine.drain_events()
        if events:
            self._obs.on_events(events)
        return events


# ----------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class Message:
    """One recorded message: topic, log time (ns), engine time `t` (JSON messages), data."""

    topic: str
    log_time: int
    t: float | None
    data: Any
    schema: str = ""
    encoding: str = "json"


@dataclass
class Recording:
    """A recording read back: messages in file order, per-topic access, session info."""

    path: str
    messages: list[Message] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False

    def topics(self) -> dict[str, int]:
        """Message count per topic."""
        out: dict[str, int] = {}
        for m in self.messages:
            out[m.topic] = out.get(m.topic, 0) + 1
        return out

    def by_topic(self, topic: str) -> list[Message]:
        """All messages on `topic`, in order."""
        return [m for m in self.messages if m.topic == topic]

    def iter(
        self, topics: Iterable[str] | None = None, prefix: str | None = None
    ) -> Iterator[Message]:
        """Messages on any of `topics` and/or starting with `prefix` (all if neither)."""
        wanted = None if topics is None else set(topics)
        for m in self.messages:
            if wanted is None and prefix is None:
                yield m
            elif (wanted is not None and m.topic in wanted) or (
                prefix is not None and m.topic.startswith(prefix)
            ):
                yield m

    def first(self, topic: str) -> Message | None:
        """The first message on `topic`, or None."""
        return next(self.iter([topic]), None)

    @property
    def session(self) -> dict:
        """The /meta/session message ({} if absent)."""
        m = self.first("/meta/session")
        return dict(m.data) if m is not None else {}

    def names(self, prefix: str, suffix: str) -> list[str]:
        """Names in topics `<prefix><name><suffix>`, e.g. names("/imu/", "/sample") = users."""
        out = []
        for topic in self.topics():
            if topic.startswith(prefix) and topic.endswith(suffix):
                name = topic[len(prefix) : len(topic) - len(suffix)]
                if name and "/" not in name and name not in out:
                    out.append(name)
        return out

    def engine_config(self) -> EngineConfig | None:
        """The EngineConfig the session ran with, if recorded."""
        data = self.session.get("engine_config")
        return None if data is None else engine_config_from_dict(data)


def read_recording(path: str | Path, progress: Callable[[float], None] | None = None) -> Recording:
    """Read an MCAP recording (also one cut short by a kill) into a `Recording`.

    JSON messages are decoded (`data` is a dict, `t` its engine time); others keep their bytes.
    `progress(fraction)` is called as the file is read (about every 1% of its size).
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Metadata, Schema
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    path = Path(path)
    size = max(1, path.stat().st_size)
    rec = Recording(str(path))
    channels: dict[int, tuple[str, str, str]] = {}
    schemas: dict[int, str] = {}
    step = max(size // 100, 1)
    next_report = step
    with path.open("rb") as fh:
        try:
            for r in StreamReader(fh, skip_magic=False).records:
                if isinstance(r, McapMessage):
                    topic, enc, schema = channels.get(r.channel_id, ("?", "", ""))
                    if enc == "json":
                        data = json.loads(r.data)
                        t = data.get("t") if isinstance(data, dict) else None
                    else:
                        data, t = bytes(r.data), None
                    rec.messages.append(Message(topic, r.log_time, t, data, schema, enc))
                elif isinstance(r, Channel):
                    channels[r.id] = (r.topic, r.message_encoding, schemas.get(r.schema_id, ""))
                elif isinstance(r, Schema):
                    schemas[r.id] = r.name
                elif isinstance(r, Metadata):
                    rec.metadata[r.name] = dict(r.metadata)
                if progress is not None and fh.tell() >= next_report:
                    progress(min(1.0, fh.tell() / size))
                    next_report = fh.tell() + step
        except (McapError, EOFError, ValueError, struct.error) as exc:  # cut short: keep it
            rec.truncated = True
            log.info(
                "%s ends early (%s); read %d messages", path, type(exc).__name__, len(rec.messages)
            )
    if progress is not None:
        progress(1.0)
    return rec
