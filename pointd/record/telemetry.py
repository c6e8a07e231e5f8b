"""What the daemon and the simulator saw and did, as MCAP-shaped messages, sink-agnostic.

`Telemetry` turns inputs, ticks, commands and events into the topics listed in
`pointd.record.recorder`; its sinks are the MCAP file (`Recorder`) and the live view
(`pointd.record.live.LiveView`), which can share one Telemetry so messages are built once.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import logging
import math
import reprlib
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import msgspec

from pointd.core.actions import Action, SendSetpoint
from pointd.core.engine import (
    EngineConfig,
    Event,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.pointing import BodyModel
from pointd.record.scene import SceneBuilder, to_scene_update
from pointd.record.schemas import schema_for
from pointd.runtime.config import DEFAULT_SCENE_HZ

log = logging.getLogger(__name__)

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


#: JSON for every message: msgspec's encoder is ten times json.dumps on these small dicts of
#: floats (the recorder writes thousands a second); NaN and inf become null, numpy values and
#: anything else it does not know go through `_jsonable`.
def _plain(obj: object) -> Any:
    """msgspec's hook for what it does not encode itself (numpy scalars and arrays, ...)."""
    for kind in (float, int, str):  # subclasses (numpy.float64) as the plain type
        if isinstance(obj, kind):
            return kind(obj)
    return _jsonable(obj)


_ENCODE = msgspec.json.Encoder(enc_hook=_plain).encode

_BRIEF = reprlib.Repr()  # (keyword arguments only from Python 3.12)
_BRIEF.maxlevel, _BRIEF.maxstring, _BRIEF.maxother = 3, 120, 120
_BRIEF.maxdict = _BRIEF.maxlist = _BRIEF.maxtuple = _BRIEF.maxset = 8
_BRIEF_CHARS = 240


def _brief(value: object) -> str:
    """A value as a log line shows it, cut short: the whole of a wide command's arguments is in
    /events; formatting 7,500 numbers into each of /log's lines cost the tick 0.5 ms apiece."""
    text = value if isinstance(value, str) else _BRIEF.repr(value)
    return text if len(text) <= _BRIEF_CHARS else text[: _BRIEF_CHARS - 1] + "\u2026"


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

    Sinks decide where messages go: `Recorder` adds an MCAP file, `pointd.record.live.LiveView` a
    WebSocket server; both can share one Telemetry (one context), so messages are built once.
    `engine_config` lets the scene draw the body model, geofence and keep-out zone.
    `scene_process`: build the scene in a worker process when started by a daemon's
    Supervisor (off the event loop; see pointd.record.scene_worker), else on the caller.
    """

    def __init__(
        self,
        *,
        engine_config: EngineConfig | None = None,
        metadata: Mapping[str, object] | None = None,
        scene_hz: float = DEFAULT_SCENE_HZ,
        state_hz: float = DEFAULT_STATE_HZ,
        context: object | None = None,
        scene_process: bool = False,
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
        self._state_due: float | None = None  # set on the first tick
        self._scene_due = math.inf
        self._states: dict[str, str] = {}
        self._closed = False
        self._last_t = 0.0
        # Build /scene in a worker process (pointd.record.scene_worker) once started on a loop.
        self.scene_process = scene_process
        self._scene_worker: Any = None

    # -- channels ------------------------------------------------------------------------

    def channel(self, topic: str) -> Any:
        """The JSON channel for `topic` on this context (created on first use)."""
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            meta = {"rate_hz": f"{rate:g}"} if (rate := self.rate_hz(topic)) else None
            name, schema = schema_for(topic)
            ch = foxglove.Channel(
                topic,
                message_encoding="json",
                schema=foxglove.Schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode()
                ),
                context=self.context,
                metadata=meta,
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
        ch.log(_ENCODE(msg), log_time=ns)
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
        if self.scene_process and self._scene_worker is None and math.isfinite(self.scene_period):
            from pointd.record.scene_worker import SceneProcess

            worker = SceneProcess(self._log_scene_bytes)
            try:
                worker.start(self.scene)
            except (OSError, RuntimeError) as exc:  # no loop, or no process to be had
                log.warning("scene worker not started (%s); building the scene on the loop", exc)
            else:
                self._scene_worker = worker

    @property
    def scene_worker_pid(self) -> int | None:
        """The scene worker's process id while it runs (its CPU is the daemon's too)."""
        return None if self._scene_worker is None else self._scene_worker.pid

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
        if self._state_due is None:
            # /state a quarter of its period after the first tick and the scene half a period
            # after /state, both on fixed grids: the heaviest messages of a tick never share
            # one, however the ticks' phase moves (a long tick delays the next one's inputs);
            # nor do they share one with the bus's state (pointd.runtime.bus: 20 Hz from the
            # first tick), for a state period of 100 ms
            quarter = self.state_period / 4 if math.isfinite(self.state_period) else 0.0
            self._state_due = t + quarter
            self._scene_due = t + 3 * quarter
        if t >= self._state_due - 1e-9:
            self._state_due = next_due(self._state_due, self.state_period, t)
            self.log("/state", t, snap)
        if t >= self._scene_due - 1e-9:
            self._scene_due = next_due(self._scene_due, self.scene_period, t)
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
            try:  # msgspec encodes the data as it is, 100 times faster than copying it first
                self.log("/events", e.t, {"t": e.t, "kind": e.kind, "data": e.data})
            except (TypeError, ValueError, msgspec.EncodeError):
                self.log("/events", e.t, {"t": e.t, "kind": e.kind, "data": _jsonable(e.data)})
            detail = ", ".join(f"{k}={_brief(v)}" for k, v in e.data.items())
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

    def _scene_channel(self) -> Any:
        import foxglove
        from foxglove.messages import SceneUpdate

        return self._special(
            "/scene",
            lambda: foxglove.Channel(
                "/scene",
                message_encoding="protobuf",
                schema=SceneUpdate.get_schema(),
                context=self.context,
                metadata={"rate_hz": f"{self.rate_hz('/scene'):g}"},
            ),
        )

    def log_scene(self, t: float, snap: Mapping) -> None:
        """Build and log the 3D scene for `snap` on /scene (in the worker, if one runs)."""
        ns = self._ns(t)
        if not self._scene_channel().has_sinks():
            return
        worker = self._scene_worker
        if worker is not None and worker.submit(
            t, ns, snap, self._setpoints, self.scene.truth, self.scene.markers
        ):
            return
        entities = self.scene.update(t, snap, self._setpoints)
        self._log_scene_bytes(ns, to_scene_update(entities, ns / 1e9).encode())

    def _log_scene_bytes(self, ns: int, data: bytes) -> None:
        """Log one encoded foxglove.SceneUpdate at log time `ns` (the worker's, or our own)."""
        self._scene_channel().log(data, log_time=ns)
        self.messages += 1

    def _stop_scene_worker(self) -> None:
        """Log the scenes the worker still has, then end it (before the sinks close)."""
        worker, self._scene_worker = self._scene_worker, None
        if worker is not None:
            worker.close()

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
        self._stop_scene_worker()
        self._closed = True


def next_due(due: float, period: float, t: float) -> float:
    """The first time on the grid `due + k * period` (k >= 1) after `t`.

    Why: a schedule kept on its grid runs at exactly 1/period on average and keeps its phase
    to other schedules on the same clock (the scene stays half a state period after /state);
    restarting it from the tick that logged drifts by a tick whenever a tick comes a hair
    early, and after a stall it skips the missed slots instead of bursting.
    """
    nxt = due + period
    if nxt > t:
        return nxt
    return due + (math.floor((t - due) / period) + 1) * period


def _to_h(frame: Sequence[float], p_r: Sequence[float]) -> tuple[float, float, float]:
    x, y, z, yaw = frame
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * p_r[0] - s * p_r[1] + x, s * p_r[0] + c * p_r[1] + y, p_r[2] + z)
