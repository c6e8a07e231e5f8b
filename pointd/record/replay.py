"""Replay a recording: devices that play recorded inputs back, and an exact engine replay.

`ReplayImu` / `ReplayRobot` implement pointd.runtime.devices.ImuSource / Robot: `run(sink)` emits the
user's recorded samples, buttons, link and battery (or the robot's poses, flight states, link
and battery) at their recorded timing divided by `speed`, re-stamped on the runtime clock, so
the Supervisor and the engine see the same inputs as during the session. Output commands
(setpoints, LEDs, vibrations...) are accepted and kept in `commands`; they move nothing.
After the last message a device idles (it does not restart the replay) and sets `finished`.

`replay_engine(recording, engine)` is the deterministic path: it feeds the recorded inputs,
commands and ticks to an Engine in file order with their recorded timestamps, so the engine
reproduces the recorded rays and targets bit for bit (what the tests check).
`replay_session(path, speed=...)` runs a whole recording through the Supervisor
(`pointd replay FILE`).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pointd.core.engine import Engine, EngineConfig
from pointd.core.types import (
    Battery,
    ButtonEvent,
    FlightState,
    Haptic,
    Led,
    LinkState,
    LinkStatus,
    Pose,
    Sample,
    Setpoint,
)
from pointd.record.recorder import Message, Recording, read_recording

log = logging.getLogger(__name__)


def _link(d: dict) -> LinkStatus:
    return LinkStatus(
        LinkState(d["state"]), d.get("quality"), d.get("latency_ms"), d.get("detail", "")
    )


def _battery(d: dict) -> Battery:
    return Battery(d.get("fraction"), d.get("volts"))


def _tuple(v: Sequence[float] | None) -> tuple[float, ...] | None:
    return None if v is None else tuple(float(c) for c in v)


def decode_input(kind: str, data: dict, t: float | None = None) -> object:
    """The device value recorded as `data` on an input topic of `kind`; `t` re-stamps it."""
    if kind == "sample":
        return Sample(
            data["t"] if t is None else t,
            _tuple(data["q"]),
            _tuple(data.get("accel")),
            _tuple(data.get("gyro")),
        )
    if kind == "button":
        return ButtonEvent(
            data["t"] if t is None else t, bool(data["pressed"]), int(data.get("button", 0))
        )
    if kind == "pose":
        return Pose(
            data["t"] if t is None else t, _tuple(data["position"]), float(data.get("yaw", 0.0))
        )
    if kind == "flight_state":
        return FlightState(data["state"])
    if kind == "link":
        return _link(data)
    if kind == "battery":
        return _battery(data)
    raise ValueError(f"unknown input kind {kind!r}")


#: Sink method per recorded topic suffix.
_SINK = {
    "sample": "on_sample",
    "button": "on_button",
    "pose": "on_pose",
    "flight_state": "on_flight_state",
    "link": "on_link",
    "battery": "on_battery",
}
#: Engine input method per (device family, topic suffix).
_ENGINE = {
    ("imu", "sample"): "on_sample",
    ("imu", "button"): "on_button",
    ("imu", "link"): "on_imu_link",
    ("imu", "battery"): "on_imu_battery",
    ("robot", "pose"): "on_pose",
    ("robot", "flight_state"): "on_flight_state",
    ("robot", "link"): "on_robot_link",
    ("robot", "battery"): "on_robot_battery",
}


def _split(topic: str) -> tuple[str, str, str] | None:
    """'/imu/alice/sample' -> ('imu', 'alice', 'sample'), None for other topics."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] in ("imu", "robot") and parts[3] in _SINK:
        if (parts[1], parts[3]) in _ENGINE:
            return parts[1], parts[2], parts[3]
    return None


def _rx(m: Message) -> float:
    """When the daemon received a recorded input (its timing for the replay)."""
    d = m.data
    return float(d.get("rx_t", d["t"]))


@dataclass
class _Player:
    """Shared core of the replay devices: the message list and the pacing."""

    name: str
    family: str
    messages: list[Message]
    speed: float = 1.0
    clock: Callable[[], float] = time.monotonic
    commands: list[tuple[float, str, object]] = field(default_factory=list)
    finished: asyncio.Event = field(default_factory=asyncio.Event)
    emitted: int = 0

    async def play(self, sink: Any) -> None:
        if self.speed <= 0:
            raise ValueError(f"speed: must be positive, got {self.speed!r}")
        loop = asyncio.get_running_loop()
        if self.messages:
            t0 = _rx(self.messages[0])
            start = loop.time()
            for m in self.messages:
                kind = _split(m.topic)[2]
                due = start + (_rx(m) - t0) / self.speed
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                getattr(sink, _SINK[kind])(decode_input(kind, m.data, self.clock()))
                self.emitted += 1
        self.finished.set()
        log.info("replay of %s %s finished (%d messages)", self.family, self.name, self.emitted)
        await asyncio.Event().wait()  # idle until cancelled: never restart the replay

    def command(self, what: str, arg: object = None) -> None:
        self.commands.append((self.clock(), what, arg))


def _messages(recording: Recording, family: str, name: str) -> list[Message]:
    out = [m for m in recording.iter(prefix=f"/{family}/{name}/") if _split(m.topic)]
    out.sort(key=_rx)  # stable: keeps file order for equal times
    return out


class _ReplayDevice:
    """What both replay devices share: the recorded messages of one name, played back."""

    family = ""

    def __init__(
        self,
        recording: Recording,
        name: str,
        *,
        speed: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.name = name
        self.player = _Player(
            name, self.family, _messages(recording, self.family, name), speed, clock
        )

    @property
    def finished(self) -> asyncio.Event:
        """Set once every recorded message has been emitted."""
        return self.player.finished

    @property
    def commands(self) -> list[tuple[float, str, object]]:
        """What the runtime asked of this device: (time, verb, argument)."""
        return self.player.commands

    async def run(self, sink: Any) -> None:
        """Emit the recorded inputs at their timing / speed, then idle until cancelled."""
        await self.player.play(sink)


class ReplayImu(_ReplayDevice):
    """A recorded wearable: plays one user's inputs back (an ImuSource)."""

    family = "imu"

    async def set_led(self, led: Led) -> None:
        """Recorded, no effect."""
        self.player.command("led", led)

    async def vibrate(self, haptic: Haptic) -> None:
        """Recorded, no effect."""
        self.player.command("vibrate", haptic)


class ReplayRobot(_ReplayDevice):
    """A recorded robot: plays its telemetry back (a Robot); commands move nothing."""

    family = "robot"

    async def takeoff(self, height: float) -> None:
        """Recorded, no effect."""
        self.player.command("takeoff", height)

    async def land(self) -> None:
        """Recorded, no effect."""
        self.player.command("land")

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Recorded, no effect."""
        self.player.command("setpoint", setpoint)

    async def hover(self) -> None:
        """Recorded, no effect."""
        self.player.command("hover")

    async def jump(self) -> None:
        """Recorded, no effect."""
        self.player.command("jump")

    async def set_led(self, led: Led) -> None:
        """Recorded, no effect."""
        self.player.command("led", led)

    async def emergency_stop(self) -> None:
        """Recorded, no effect."""
        self.player.command("estop")


# ----------------------------------------------------------------------------- exact replay


@dataclass
class TickResult:
    """The replayed engine at one recorded tick: per user ray origin/direction and target."""

    t: float
    users: dict[str, dict]


def replay_engine(
    recording: Recording,
    engine: Engine | None = None,
    *,
    on_tick: Callable[[float, Engine], None] | None = None,
) -> list[TickResult]:
    """Feed the recording to `engine` (default: one built from its recorded config) exactly.

    Inputs, commands and ticks are applied in file order with their recorded timestamps;
    returns, per tick, what the replayed engine's snapshot says about each user.
    """
    if engine is None:
        config = recording.engine_config()
        if config is None:
            raise ValueError(f"{recording.path}: no engine_config in /meta/session")
        engine = Engine(config)
    out: list[TickResult] = []
    # Without a /commands tap (the daemon), commands come from their "command" events, which
    # are logged after the tick that ran them: apply each before the first tick at or after it.
    pending = []
    if recording.first("/commands") is None:
        pending = [m.data for m in recording.iter(["/events"]) if m.data.get("kind") == "command"]
        pending = [{"t": e["t"], **e["data"]} for e in pending]
        pending.sort(key=lambda c: c["t"])
    for m in recording.messages:
        if pending and m.topic == "/tick":
            while pending and pending[0]["t"] <= m.data["t"]:
                _command(engine, pending.pop(0))
        split = _split(m.topic)
        if split is not None:
            family, name, kind = split
            getattr(engine, _ENGINE[(family, kind)])(name, decode_input(kind, m.data))
        elif m.topic == "/commands":
            _command(engine, m.data)
        elif m.topic == "/tick":
            t = m.data["t"]
            engine.tick(t)
            engine.drain_events()
            snap = engine.snapshot(t)
            users = {
                n: {
                    "ray": u["ray"],
                    "target": u["target"],
                    "workspace": u["workspace"],
                    "state": u["state"],
                }
                for n, u in snap["users"].items()
            }
            out.append(TickResult(t, users))
            if on_tick is not None:
                on_tick(t, engine)
    return out


def _command(engine: Engine, c: dict) -> None:
    try:
        engine.command(c["name"], c.get("args") or {}, c["t"])
    except ValueError as exc:  # refused then, refused now
        log.debug("replayed command %s refused: %s", c["name"], exc)


def recorded_rays(recording: Recording) -> dict[str, list[dict]]:
    """Per user, the recorded /user/<name>/ray messages (data dicts) in order."""
    return {
        u: [m.data for m in recording.iter([f"/user/{u}/ray"])]
        for u in recording.names("/user/", "/ray")
    }


def compare(recording: Recording, ticks: Sequence[TickResult]) -> dict[str, float]:
    """Largest differences between recorded and replayed rays/targets (m and unit-vector)."""
    rec = recorded_rays(recording)
    worst = {"origin": 0.0, "direction": 0.0, "target": 0.0, "mismatched": 0.0, "compared": 0.0}
    for user, msgs in rec.items():
        for want, got in zip(msgs, (tk.users.get(user) for tk in ticks), strict=False):
            if got is None:
                worst["mismatched"] += 1
                continue
            worst["compared"] += 1
            ray = got["ray"] or {}
            for key, a, b in (
                ("origin", want["origin"], ray.get("origin")),
                ("direction", want["direction"], ray.get("direction")),
                ("target", want["target"], got["target"]),
            ):
                if (a is None) != (b is None):
                    worst["mismatched"] += 1
                elif a is not None:
                    worst[key] = max(worst[key], max(abs(x - y) for x, y in zip(a, b, strict=True)))
    return worst


# ----------------------------------------------------------------------------- the command


def replay_config(recording: Recording, engine_config: EngineConfig | None = None) -> Any:
    """A daemon Config for replaying `recording`: its users/robots, no bus, no recording."""
    from pointd.runtime.config import BusConfig, Config, DeviceConfig, RecordingConfig

    ec = engine_config or recording.engine_config()
    if ec is None:
        raise ValueError(f"{recording.path}: no engine_config in /meta/session; pass --config")
    return Config(
        node="replay",
        tick_hz=ec.tick_hz,
        on_stop=ec.on_stop,
        tick_phase="free",
        bus=BusConfig(enabled=False),
        recording=RecordingConfig(enabled=False),
        engine=ec,
        imus=tuple(DeviceConfig(u.name, "replay", {}) for u in ec.users),
        robots=tuple(DeviceConfig(r.name, "replay", {}) for r in ec.robots),
        source=recording.path,
    )


def replay_devices(
    recording: Recording, config: Any, speed: float = 1.0
) -> tuple[dict[str, ReplayImu], dict[str, ReplayRobot]]:
    """One replay device per configured user and robot."""
    imus = {u: ReplayImu(recording, u, speed=speed) for u in config.user_names}
    robots = {r: ReplayRobot(recording, r, speed=speed) for r in config.robot_names}
    return imus, robots


async def replay_session(
    path: str,
    *,
    speed: float = 1.0,
    engine_config: EngineConfig | None = None,
    observers: Iterable[object] = (),
    progress: Callable[[float], None] | None = None,
) -> int:
    """Run a recording through the Supervisor until every device has played; returns 0.

    `engine_config` overrides the recorded one. No Zenoh bus: a replay never collides with a
    running daemon.
    """
    recording = read_recording(path, progress=progress)
    cfg = replay_config(recording, engine_config)
    return await _replay_loaded(recording, cfg, speed, list(observers))


def run_cli(
    path: str,
    speed: float = 1.0,
    config_path: str | None = None,
    live: bool = False,
    port: int | None = None,
    record: str | None = None,
    check: bool = False,
) -> int:
    """Entry point of `pointd replay`; returns the exit code (2: unusable input).

    `--check` replays exactly (no devices, no clock) and prints the largest ray/target
    differences to the recording (exit 1 if any). Otherwise the recording plays through the
    Supervisor at `speed`, optionally served live and/or recorded again.
    """
    import json
    import sys

    from pointd.runtime.config import ConfigError, load_config

    def progress(fraction: float) -> None:
        if sys.stderr.isatty():
            print(f"\rreading {fraction:4.0%}", end="", file=sys.stderr, flush=True)

    if speed != 1.0 and not check:
        # The Supervisor's engine runs on the wall clock (hold times, countdowns, timeouts):
        # inputs played faster or slower would make a different session, not this one.
        print(
            f"pointd replay: --speed {speed:g} would not replay the same session (the engine's "
            "hold times and countdowns run on the wall clock); use --speed 1, or --check for "
            "an exact replay as fast as possible",
            file=sys.stderr,
        )
        return 2
    try:
        config = load_config(config_path) if config_path else None
        recording = read_recording(path, progress=progress)
        if sys.stderr.isatty():
            print("", file=sys.stderr)
        if not recording.messages:
            raise ValueError(f"{path}: no messages (not an MCAP recording?)")
        if check:
            engine = Engine(config.engine) if config is not None else None
            worst = compare(recording, replay_engine(recording, engine))
            for key in ("mismatched", "compared"):
                worst[key] = int(worst[key])
            print(json.dumps(worst, indent=2))
            same = (
                worst["mismatched"] == 0
                and max(worst["origin"], worst["direction"], worst["target"]) < 1e-9
            )
            print(
                f"replay check {'passed' if same else 'FAILED'}: {worst['compared']} ticks compared, "
                f"{worst['mismatched']} mismatched, largest difference "
                f"{max(worst['origin'], worst['direction'], worst['target']):.3g}",
                file=sys.stderr,
            )
            return 0 if same else 1
        cfg = replay_config(recording, None if config is None else config.engine)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"pointd replay: {exc}", file=sys.stderr)
        return 2
    observers: list[object] = []
    rec = None
    if record is not None:
        from pointd.record.recorder import Recorder

        rec = Recorder(
            record, engine_config=cfg.engine, metadata={"kind": "replay", "source": path}
        )
        observers.append(rec)
    if live:
        from pointd.record.live import LiveView, LiveViewError

        try:
            view = LiveView(
                telemetry=rec, engine_config=cfg.engine, port=8765 if port is None else port
            )
        except LiveViewError as exc:
            print(f"pointd replay: live view: {exc}", file=sys.stderr)
            if rec is not None:
                rec.close()
            return 1
        observers.append(view)
        print(f"live view: {view.url} (connect Foxglove or Lichtblick)", file=sys.stderr)
    return asyncio.run(_replay_loaded(recording, cfg, speed, observers))


async def _replay_loaded(recording: Recording, cfg: Any, speed: float, observers: list) -> int:
    from pointd.runtime.daemon import Supervisor

    imus, robots = replay_devices(recording, cfg, speed)
    sup = Supervisor(cfg, imus=imus, robots=robots, observers=observers)
    stop = asyncio.Event()

    async def watch() -> None:
        await asyncio.gather(*(d.finished.wait() for d in [*imus.values(), *robots.values()]))
        await asyncio.sleep(0.2)  # let the last inputs tick through
        stop.set()

    watcher = asyncio.create_task(watch())
    try:
        return await sup.run(stop)
    finally:
        watcher.cancel()
