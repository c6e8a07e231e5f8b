"""External pose sources: a robot's pose from motion capture instead of its own odometry.

The thesis flew the Bebop on motion capture (ch. 4.4.4, 6.4). Any robot may take its pose from
`[robots.pose]` instead of its odometry:

    [robots.pose]
    source = "zenoh:mocap/cf1"       # a pose published by any mocap bridge (message below)
    # source = "mocap:optitrack"     # or a mocap system spoken directly through `motioncapture`
    # host = "192.168.1.10"          #   (vicon, optitrack, qualisys, vrpn), rigid body `body`
    # body = "cf1"                   #   (default: the robot's name)
    stale_s = 0.25                   # a pose older than this is not used (s)

The Zenoh message is one JSON object a sample:
    {"position": [x, y, z], "yaw": rad}                   or
    {"position": [x, y, z], "orientation": [w, x, y, z]}  (yaw is taken from the quaternion)
with an optional "t" (the bridge's clock; ignored: the daemon stamps arrival with its own
monotonic clock, as it does for odometry) and "frame_id" (ignored). Metres, z up. Anything else
is counted (`bad`) and dropped, never raised.

An "orientation" is kept (`ExternalPose.orientation`, as is a mocap rigid body's) for the
drivers that forward it; the engine gets a plain Pose.

Frames are handled like odometry: the source's frame is the robot's frame {R}; localization
(or a configured `frame`) finds T_hr for it. The vehicle must fly in that frame too: a driver
that closes the position loop itself takes the feed as its feedback (the Bebop's
`pose_source`), one whose autopilot estimates its own position receives every pose
(`send_external_pose`, rate-limited and stale poses dropped by the driver: the Crazyflie's
CRTP EXT_POSE with the orientation, or EXT_POSITION without one; MAVLink's
VISION_POSITION_ESTIMATE, NED). A driver that can do neither is refused at start. Staleness: when the source stops, no pose reaches the
engine, so the robot goes stale and then LOST exactly as when odometry stops
(`robot_stale_timeout_s`), and the feed stops giving a pose to the driver after `stale_s`.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from pointd.core.types import Battery, FlightState, LinkStatus, Pose, Setpoint
from pointd.runtime import versions
from pointd.runtime.devices import Robot, RobotSink
from pointd.runtime.wire import MAX_POSE_MESSAGE_BYTES, limit_intake, zenoh_config

log = logging.getLogger(__name__)

MOCAP_SYSTEMS = ("vicon", "optitrack", "qualisys", "vrpn")
POSE_KEYS = {"source", "host", "body", "stale_s", "connect"}


@dataclass(frozen=True, slots=True)
class ExternalPose(Pose):
    """A Pose from an external source that also had the full attitude: `orientation` is the
    unit quaternion (w, x, y, z) of the body in {R} (body x forward, y left, z up). Drivers
    whose autopilot fuses attitude use it (send_external_pose); the engine gets the plain Pose."""

    orientation: tuple[float, float, float, float] | None = None

    def plain(self) -> Pose:
        """The Pose without the orientation (what the engine and recorder see)."""
        return Pose(self.t, self.position, self.yaw)


class PoseMessageError(ValueError):
    """A pose message that is not one (the reason says why)."""


class PoseSourceError(ValueError):
    """A `[robots.pose]` source that cannot be used here (the reason says why and what to do)."""


def _finite3(value: object, what: str) -> tuple[float, float, float]:
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise PoseMessageError(f"{what}: must be 3 numbers")
    out = tuple(float(v) for v in value if isinstance(v, int | float) and not isinstance(v, bool))
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise PoseMessageError(f"{what}: must be 3 finite numbers")
    return out  # type: ignore[return-value]


def yaw_of(w: float, x: float, y: float, z: float) -> float:
    """Heading (rotation about z, radians) of a unit quaternion (w, x, y, z)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def parse_pose_message(payload: bytes, t: float) -> Pose:
    """Decode one external pose (the JSON message in the module docstring), stamped `t`."""
    if len(payload) > 4096:
        raise PoseMessageError("message larger than 4 KiB")
    try:
        msg = json.loads(payload)
    except (ValueError, RecursionError) as exc:
        raise PoseMessageError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise PoseMessageError("not a JSON object")
    position = _finite3(msg.get("position"), "position")
    if "yaw" in msg:
        yaw = msg["yaw"]
        if not isinstance(yaw, int | float) or isinstance(yaw, bool) or not math.isfinite(yaw):
            raise PoseMessageError("yaw: must be a finite number")
        return Pose(t, position, float(yaw))
    q = msg.get("orientation")
    if not isinstance(q, list | tuple) or len(q) != 4:
        raise PoseMessageError("needs yaw or orientation [w, x, y, z]")
    try:
        w, x, y, z = (float(v) for v in q)
    except (TypeError, ValueError):
        raise PoseMessageError("orientation: must be 4 numbers") from None
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(norm) or abs(norm - 1.0) > 0.1:
        raise PoseMessageError("orientation: not a unit quaternion")
    q = (w / norm, x / norm, y / norm, z / norm)
    return ExternalPose(t, position, yaw_of(*q), q)


class PoseFeed:
    """The latest external pose, and who wants each new one.

    Called as `feed(t)` it returns the latest pose if it is at most `stale_s` old at `t` (the
    Bebop driver's `pose_source` signature), else None. `listeners` get every new pose (on the
    event loop)."""

    def __init__(self, stale_s: float = 0.25) -> None:
        if not stale_s > 0:
            raise ValueError(f"stale_s: must be > 0, got {stale_s!r}")
        self.stale_s = stale_s
        self.latest: Pose | None = None
        self.count = 0
        self.bad = 0
        self.listeners: list[Callable[[Pose], None]] = []

    def __call__(self, t: float) -> Pose | None:
        p = self.latest
        if p is None or t - p.t > self.stale_s:
            return None
        return p

    def push(self, pose: Pose) -> None:
        """A new pose arrived."""
        self.latest = pose
        self.count += 1
        for fn in self.listeners:
            try:
                fn(pose)
            except Exception:
                log.exception("external pose listener failed")


@dataclass(frozen=True)
class PoseSourceConfig:
    """A robot's `[robots.pose]` table, validated."""

    source: str
    host: str = ""
    body: str = ""
    stale_s: float = 0.25
    connect: tuple[str, ...] = ()

    @property
    def scheme(self) -> str:
        return self.source.partition(":")[0]

    @property
    def target(self) -> str:
        return self.source.partition(":")[2]

    @classmethod
    def from_table(cls, table: Mapping[str, Any], robot: str) -> PoseSourceConfig:
        """Validate; ValueError starts with the key it is about."""
        unknown = sorted(set(table) - POSE_KEYS)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown key (allowed: {', '.join(sorted(POSE_KEYS))})")
        source = table.get("source")
        if not isinstance(source, str) or ":" not in source:
            raise ValueError(
                f"source: must be 'zenoh:KEY' or 'mocap:SYSTEM' ({', '.join(MOCAP_SYSTEMS)}), got {source!r}"
            )
        scheme, _, target = source.partition(":")
        if scheme == "zenoh":
            try:
                zenoh.KeyExpr(target)
            except Exception:
                raise ValueError(f"source: {target!r} is not a Zenoh key expression") from None
        elif scheme == "mocap":
            if target not in MOCAP_SYSTEMS:
                raise ValueError(f"source: mocap system must be one of {', '.join(MOCAP_SYSTEMS)}, got {target!r}")
            if not isinstance(table.get("host"), str) or not table.get("host"):
                raise ValueError("host: the mocap server's address is needed for a mocap source")
        else:
            raise ValueError(f"source: unknown scheme {scheme!r} (zenoh or mocap)")
        stale = table.get("stale_s", 0.25)
        if not isinstance(stale, int | float) or isinstance(stale, bool) or not 0 < stale <= 5:
            raise ValueError(f"stale_s: must be a number in (0, 5] s, got {stale!r}")
        connect = table.get("connect", [])
        if not isinstance(connect, list) or not all(isinstance(c, str) for c in connect):
            raise ValueError("connect: must be a list of Zenoh endpoints")
        body = table.get("body", robot)
        if not isinstance(body, str) or not body:
            raise ValueError(f"body: must be a rigid body name, got {body!r}")
        return cls(source, str(table.get("host", "")), body, float(stale), tuple(connect))


async def run_zenoh_source(
    cfg: PoseSourceConfig, feed: PoseFeed, clock: Callable[[], float] = time.monotonic
) -> None:
    """Subscribe to `cfg.target` and push every valid pose into `feed` until cancelled.

    The session is a Zenoh peer connecting to `cfg.connect` (default: scouting on the local
    network is off, as everywhere in pointd, so a bridge must be reachable through those
    endpoints or listen on one the daemon connects to)."""
    loop = asyncio.get_running_loop()
    zcfg = limit_intake(zenoh_config("peer", connect=cfg.connect), MAX_POSE_MESSAGE_BYTES)
    session = await asyncio.to_thread(zenoh.open, zcfg)

    def on_sample(sample: zenoh.Sample) -> None:  # a Zenoh thread
        payload = bytes(sample.payload.to_bytes())
        loop.call_soon_threadsafe(_deliver, payload)

    def _deliver(payload: bytes) -> None:
        try:
            feed.push(parse_pose_message(payload, clock()))
        except PoseMessageError as exc:
            feed.bad += 1
            if feed.bad in (1, 10, 100) or feed.bad % 1000 == 0:
                log.warning("external pose on %s dropped (%d so far): %s", cfg.target, feed.bad, exc)

    sub = session.declare_subscriber(cfg.target, on_sample)
    try:
        await asyncio.Event().wait()
    finally:
        with contextlib.suppress(Exception):
            sub.undeclare()
        await asyncio.to_thread(session.close)


def _load_motioncapture() -> Any:
    try:
        import motioncapture
    except ImportError:
        raise PoseSourceError(
            "a mocap pose source needs the optional package motioncapture: pip install 'pointd[mocap]'"
        ) from None
    if problem := versions.problem("motioncapture", needed_by="a mocap pose source"):
        raise PoseSourceError(problem)
    return motioncapture


async def run_mocap_source(
    cfg: PoseSourceConfig,
    feed: PoseFeed,
    clock: Callable[[], float] = time.monotonic,
    connect: Callable[[str, dict], Any] | None = None,
) -> None:
    """Read rigid body `cfg.body` from a mocap system through `motioncapture` until cancelled.

    `motioncapture.connect(system, {"hostname": host})` blocks on every frame, so it runs in a
    thread of its own; each pose is handed to the event loop. `connect` replaces the package's
    own connect (tests: the package has no simulated system)."""
    connect = connect or _load_motioncapture().connect
    loop = asyncio.get_running_loop()
    stop = threading.Event()

    def reader() -> None:
        mc = connect(cfg.target, {"hostname": cfg.host})
        while not stop.is_set():
            mc.waitForNextFrame()
            body = mc.rigidBodies.get(cfg.body)
            if body is None:
                continue
            r = body.rotation
            p = tuple(float(v) for v in body.position)
            q = (float(r.w), float(r.x), float(r.y), float(r.z))
            norm = math.sqrt(sum(v * v for v in q))
            if len(p) == 3 and all(math.isfinite(v) for v in p) and math.isfinite(norm) and norm > 0.5:
                q = tuple(v / norm for v in q)
                loop.call_soon_threadsafe(
                    lambda p=p, q=q: feed.push(ExternalPose(clock(), p, yaw_of(*q), q))
                )

    thread = asyncio.ensure_future(asyncio.to_thread(reader))
    try:
        await asyncio.shield(thread)
    finally:
        stop.set()


class _ExternalPoseSink:
    """The inner driver's sink minus its own poses: everything else passes through."""

    __slots__ = ("_sink",)

    def __init__(self, sink: RobotSink) -> None:
        self._sink = sink

    def on_pose(self, pose: Pose) -> None:
        return None  # odometry is replaced by the external source

    def on_flight_state(self, state: FlightState) -> None:
        self._sink.on_flight_state(state)

    def on_link(self, status: LinkStatus) -> None:
        self._sink.on_link(status)

    def on_battery(self, battery: Battery) -> None:
        self._sink.on_battery(battery)


class ExternalPoseRobot:
    """A Robot whose poses come from an external source; commands go to the wrapped driver."""

    def __init__(
        self,
        inner: Robot,
        cfg: PoseSourceConfig,
        feed: PoseFeed,
        runner: Callable[[PoseSourceConfig, PoseFeed], Any] | None = None,
    ) -> None:
        self.inner = inner
        self.name = inner.name
        self.cfg = cfg
        self.feed = feed
        self._runner = runner or (run_zenoh_source if cfg.scheme == "zenoh" else run_mocap_source)
        forward = getattr(inner, "send_external_pose", None)
        if callable(forward):
            feed.listeners.append(forward)

    def __getattr__(self, name: str) -> Any:  # optional driver extras (reset, stats, ...)
        return getattr(self.inner, name)

    async def run(self, sink: RobotSink) -> None:
        """Run the driver and the pose source together; either failing restarts both."""

        def to_engine(pose: Pose) -> None:
            sink.on_pose(pose.plain() if isinstance(pose, ExternalPose) else pose)

        self.feed.listeners.append(to_engine)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self.inner.run(_ExternalPoseSink(sink)))
                tg.create_task(self._runner(self.cfg, self.feed))
        except* Exception as group:
            raise group.exceptions[0] from None
        finally:
            self.feed.listeners.remove(to_engine)

    async def takeoff(self, height: float) -> None:
        await self.inner.takeoff(height)

    async def land(self) -> None:
        await self.inner.land()

    def send_setpoint(self, setpoint: Setpoint) -> None:
        self.inner.send_setpoint(setpoint)

    async def hover(self) -> None:
        await self.inner.hover()

    async def jump(self) -> None:
        await self.inner.jump()


def wrap_robot(factory: Callable[..., Robot], table: dict, pose: Mapping[str, Any], robot: str) -> Robot:
    """Build a robot whose pose comes from `pose` (a `[robots.pose]` table).

    A factory that takes `pose_source` (the driver closes the loop itself) gets the feed; a
    driver with `send_external_pose` gets every pose; any other driver is refused
    (ValueError), since its setpoints would be in a frame the poses are not in."""
    cfg = PoseSourceConfig.from_table(pose, robot)
    if cfg.scheme == "mocap":
        _load_motioncapture()  # refuse at start, with the extra's name, not at the first frame
    feed = PoseFeed(cfg.stale_s)
    takes_feed = "pose_source" in inspect.signature(factory).parameters
    inner = factory(table, pose_source=feed) if takes_feed else factory(table)
    if not takes_feed and not callable(getattr(inner, "send_external_pose", None)):
        raise PoseSourceError(
            f"the {type(inner).__module__} driver can neither fly on an external pose nor pass it"
            " to the vehicle; remove [robots.pose] or use a driver that can"
        )
    return ExternalPoseRobot(inner, cfg, feed)
