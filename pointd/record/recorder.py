"""MCAP recording of every run (foxglove-sdk), and reading recordings back.

`Recorder` is a daemon `Observer` (see pointd.runtime.daemon): it writes what the engine saw and did
into one MCAP file through its own foxglove `Context`, so several recorders (or a recorder
and a live view, see pointd.record.live) never mix. Chunks are flushed at least every `flush_s`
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
  /scene                    foxglove.SceneUpdate (protobuf) at `scene_hz`, see pointd.record.scene
                            (the daemon builds it in a worker process: pointd.record.scene_worker)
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

A daemon killed with SIGKILL leaves a file without summary or footer whose last chunk is still
open (the writer streams into it and fills in its length when it is finished), which the
standard `mcap` readers and Foxglove refuse. `recover(path)` (`pointd recover FILE`) rewrites
every message of the complete chunks, at most `flush_s` short of the kill, into a valid file;
at start-up the daemon's recorder names any unfinished recording in its folder and says so.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import struct
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from pointd.core.engine import EngineConfig
from pointd.record.telemetry import (  # noqa: F401  (re-exported: the recorder's public names)
    DEFAULT_SCENE_HZ,
    DEFAULT_STATE_HZ,
    Telemetry,
    _jsonable,
    _vec,
    engine_config_from_dict,
    engine_config_to_dict,
    input_message,
)

log = logging.getLogger(__name__)


class Recorder(Telemetry):
    """A Telemetry with an MCAP file sink: the daemon's and the simulator's recorder.

    `target` is a path (must not exist yet; parent folders are created) or a writable,
    seekable binary file object. `flush_s`: flush chunks at least this often (wall time).
    `hold_open`: `close()` (the Supervisor's) only flushes; `finish()` ends the file, so a
    caller can add the session's result after the Supervisor stopped. `scene_process`: see
    Telemetry (the daemon's recorder builds the scene off its loop).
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
        scene_process: bool = False,
    ) -> None:
        super().__init__(
            engine_config=engine_config, metadata=metadata, scene_hz=scene_hz, state_hz=state_hz,
            scene_process=scene_process,
        )  # fmt: skip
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
            from foxglove.mcap import MCAPCompression, MCAPWriteOptions

            # LZ4, not the default Zstd: a chunk is compressed inside the log call that fills
            # it, on the daemon's loop; Zstd took up to 6 ms there (a late tick), LZ4 < 2 ms.
            opts = MCAPWriteOptions(compression=MCAPCompression.Lz4)
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._writer = foxglove.open_mcap(
                    self.path, context=self.context, writer_options=opts
                )
            else:
                self._writer = foxglove.open_mcap(target, context=self.context, writer_options=opts)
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
        for old in unfinished_recordings(folder, f"pointd-{config.node}-*.mcap"):
            log.warning(
                "recording %s was left unfinished (the daemon was killed?): MCAP readers and"
                " Foxglove cannot open it until `pointd recover %s` rewrites it",
                old,
                old,
            )
        return cls(path, flush_s=rec.flush_s, engine_config=config.engine, metadata=meta,
                   scene_process=True)  # fmt: skip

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

    def _log_scene_bytes(self, ns: int, data: bytes) -> None:
        """See Telemetry._log_scene_bytes; errors stop the recording."""
        if not self._logging():
            return
        try:
            super()._log_scene_bytes(ns, data)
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
        self._stop_scene_worker()  # its last scenes go into the file first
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


MCAP_MAGIC = b"\x89MCAP0\r\n"


def is_finished(path: str | Path) -> bool:
    """True when the file ends with the MCAP footer magic (closed by its writer)."""
    try:
        with Path(path).open("rb") as fh:
            fh.seek(0, 2)
            if fh.tell() < 2 * len(MCAP_MAGIC):
                return False
            fh.seek(-len(MCAP_MAGIC), 2)
            return fh.read() == MCAP_MAGIC
    except OSError:
        return False


def unfinished_recordings(folder: str | Path, pattern: str = "*.mcap") -> list[Path]:
    """Recordings in `folder` that were never finished (a kill), oldest first."""
    try:
        found = sorted(Path(folder).glob(pattern))
    except OSError:
        return []
    return [p for p in found if not p.name.endswith(".recovered.mcap") and not is_finished(p)]


@dataclass(frozen=True)
class Recovered:
    """What `recover` wrote: the new file, how many messages, and whether the source ended early."""

    path: Path
    messages: int
    truncated: bool


def recover(src: str | Path, dst: str | Path | None = None) -> Recovered:
    """Rewrite a recording cut short by a kill as a valid MCAP file, message for message.

    Schemas, channels (with their metadata), messages (log/publish time, sequence) and
    metadata records of every complete chunk are copied; the open chunk at the end is lost
    (at most `flush_s` of data). `dst` defaults to `<src stem>.recovered.mcap`; it must not
    exist. Raises ValueError when `src` is not an MCAP file at all.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Metadata, Schema
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    src = Path(src)
    out = Path(dst) if dst is not None else src.with_name(src.stem + ".recovered.mcap")
    if out.exists():
        raise FileExistsError(f"{out} exists already")
    with src.open("rb") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ValueError(f"{src} is not an MCAP file")
        fh.seek(0)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        count, truncated = 0, False
        tmp = out.with_name(out.name + ".part")
        with tmp.open("wb") as dest:
            writer = Writer(dest)
            writer.start(profile="", library="pointd recover")
            try:
                for r in StreamReader(fh, skip_magic=False).records:
                    if isinstance(r, Schema) and r.id not in schemas:
                        schemas[r.id] = writer.register_schema(r.name, r.encoding, r.data)
                    elif isinstance(r, Channel) and r.id not in channels:
                        channels[r.id] = writer.register_channel(
                            r.topic, r.message_encoding, schemas.get(r.schema_id, 0), r.metadata
                        )
                    elif isinstance(r, McapMessage) and r.channel_id in channels:
                        writer.add_message(
                            channels[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence
                        )
                        count += 1
                    elif isinstance(r, Metadata):
                        writer.add_metadata(r.name, dict(r.metadata))
            except (McapError, EOFError, ValueError, struct.error):
                truncated = True
            writer.finish()
        tmp.rename(out)
    log.info("recovered %d messages from %s into %s", count, src, out)
    return Recovered(out, count, truncated)
