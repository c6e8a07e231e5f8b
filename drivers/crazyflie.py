"""Crazyflie driver (cflib) implementing `pointd.runtime.devices.Robot`.

cflib is threaded and its radio send can block for seconds, so every cflib call
runs on one worker thread (`_Worker`), which also streams the low-level position
setpoints at the loop rate; cflib callbacks come back to the event loop with
`loop.call_soon_threadsafe`. The asyncio side never calls cflib directly.
Land before cancelling `run()`: closing the link makes cflib send a zero-thrust
setpoint, which stops the motors of a vehicle still in the air.

Control follows the firmware's rules: takeoff, land, hover and go_to use the
high-level commander; continuous following uses `send_position_setpoint`. The
supervisor levels the vehicle out after 500 ms without low-level setpoints and
cuts the motors after 2 s, so while following the worker resends the latest
setpoint every period and never leaves a gap; before handing back to the
high-level commander it sends notify-setpoint-stop (otherwise the firmware
ignores high-level commands, because low-level setpoints have priority).

Telemetry: pose from the log block stateEstimate.{x,y,z,yaw} (+ supervisor.info
when the firmware has it) at `pose_rate_hz`, battery from pm.vbat / pm.state at
2 Hz, latency from cflib's link-statistics ping, link quality from cflib's radio
link quality (radio links) or else from the fraction of expected log packets that
arrived. cflib's UDP link never reports a lost peer, so silence is detected here:
no packet for `stale_after_s` -> STALE, for `lost_after_s` -> DISCONNECTED, the
setpoint stream stops and `run()` reconnects with exponential backoff.

Supervisor (crazyflie-firmware src/modules/src/supervisor.c): the is-flying bit stays set for
IS_FLYING_HYSTERESIS_THRESHOLD (2 s) after the motors drop to idle, so `land()` keeps the
LANDING phase until the firmware itself says landed (take-off and setpoints stay refused
meanwhile) and only then returns. Boards built with CONFIG_MOTORS_REQUIRE_ARMING (Crazyflie 2.1
Brushless, Bolt) do not arm themselves: take-off sends an arming request when supervisor.info
says "can be armed" and not "auto-arm", then waits for "can fly"; `land()` disarms such a board
(the firmware would 3 s after landing, idling the motors until then). When "can fly" is not
set, take-off says why (locked, crashed, tumbled, deck fault) and sends nothing.

cflib: needs >= 0.1.32 (`Crazyflie.supervisor`, `Supervisor.send_arming_request`,
`send_emergency_stop`; `link_statistics` came in 0.1.28); an older one is refused at import
with one line. An unreachable Crazyflie is one DISCONNECTED state ("link down: ...") with one
log line, however often the retries fail; cflib's tracebacks are cut down to their message.

The Crazyflie's world frame is already {R} (x, y, z up, yaw about z, CCW); the
firmware reports yaw in degrees, converted to radians here.

External pose (`[robots.pose]`, pointd.runtime.poses): `send_external_pose` hands each
motion-capture pose to the firmware's localization service (CRTP port 6,
crazyflie-firmware src/modules/src/crtp_localization_service.c), which feeds the Kalman
estimator (stabilizer.estimator = 2) with the std-devs locSrv.extPosStdDev (0.01 m) and
locSrv.extQuatStdDev (4.5e-3); at the first pose of a connection the driver selects that
estimator if another one runs (the complementary estimator, the firmware's default without a
positioning deck, drops these measurements: estimator_complementary.c) and, on the ground,
resets it (kalman.resetEstimation) so it starts at the mocap position. A pose with the full attitude goes as cflib's
`Localization.send_extpose` (generic channel 1, type EXT_POSE = 8, x y z qx qy qz qw as
float32); a pose with only a yaw goes as `send_extpos` (channel 0 EXT_POSITION, x y z):
a quaternion made from the yaw alone would tell the estimator, with a 4.5e-3 std-dev, that
the vehicle is level while it tilts. Both are in {R} (the mocap frame), as the pose log is.
The sends run on the worker thread between setpoints, at most `external_pose_rate_hz`
(cflib's mocap examples send ~100 Hz; the estimator takes each as it comes, with no time
stamp), and a pose older than `external_pose_stale_s` when its turn comes is dropped, as is
one a newer pose replaced before the worker got to it. `stats` counts them
(external_poses_in / sent / stale / rate_limited / superseded / no_link / nonfinite /
dropped).

`[[robots]]` keys (kind = "crazyflie"):
    name, kind, uri            required; uri is a cflib URI (radio://0/80/2M/E7E7E7E7E7, udp://...)
    frame                      the runtime's user-robot transform (read by pointd.runtime.config, not here)
    takeoff_height = 0.5       m, used by callers that do not pass a height
    max_height = 2.5           m, takeoff / setpoint ceiling
    takeoff_speed = 0.5        m/s, sets the high-level takeoff/land durations
    max_speed = 1.0            m/s, the streamed setpoint moves toward the target at most this fast
    setpoint_rate_hz = 50      low-level setpoint stream rate while following
    pose_rate_hz = 50          pose log block rate
    bounds = [[x,y,z],[x,y,z]] optional box the setpoints are clamped into (no geofence in firmware)
    jump_height = 0.05         m, the ch. 6.4 feedback hop
    stale_after_s = 0.3        silence before the link is STALE
    lost_after_s = 1.5         silence before the link is DISCONNECTED
    connect_timeout_s = 5.0    TOC download + parameter read at connect
    command_timeout_s = 1.0    wait for a supervisor / parameter answer
    backoff_initial_s = 0.5, backoff_max_s = 5.0
    toc_cache = ""             directory for cflib's TOC cache (empty: no cache)
    external_pose_rate_hz = 100  most external (mocap) poses sent per second
    external_pose_stale_s = 0.05 an external pose older than this (s) is not sent
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import queue
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from pointd.core.extpose import ExternalPoseGate
from pointd.core.types import (
    Battery,
    FlightState,
    Led,
    LedMode,
    LinkState,
    LinkStatus,
    Pose,
    Setpoint,
)
from pointd.runtime import versions
from pointd.runtime.devices import DeviceError, DeviceTimeout, RobotSink, honour_cancellation

logger = logging.getLogger(__name__)

#: cflib's floor, from pointd's requirements (pyproject.toml: Crazyflie.supervisor for arming and
#: the emergency stop; link_statistics came in 0.1.28).
CFLIB_MIN = tuple(versions.floors()["cflib"].release)


def cflib_version_problem(version: str | None) -> str | None:
    """Why this installed cflib version cannot drive a Crazyflie (one line), or None if it can."""
    return versions.version_problem(
        "cflib", version, needed_by="the Crazyflie driver",
        why="Crazyflie.supervisor for arming and the emergency stop",
    )  # fmt: skip


_CFLIB_PROBLEM = cflib_version_problem(versions.installed("cflib"))
if _CFLIB_PROBLEM is not None:
    raise ImportError(_CFLIB_PROBLEM)


def _quiet_cflib() -> None:
    """cflib logs every connection step at INFO, warns about a missing TOC cache on each
    connect and logs each link error with its traceback; keep that out of the daemon's log
    unless someone set cflib's level (the driver reports the link state itself)."""
    cflib_log = logging.getLogger("cflib")
    if cflib_log.level == logging.NOTSET:
        cflib_log.setLevel(logging.WARNING)
    logging.getLogger("cflib.crazyflie.toccache").addFilter(
        lambda record: "no writable directory" not in record.getMessage()
    )
    logging.getLogger("cflib.crazyflie").addFilter(
        lambda record: not str(record.msg).startswith("Got link error callback")
    )


_quiet_cflib()


def one_line(message: str, limit: int = 200) -> str:
    """A cflib error message (often with a traceback appended) as one short line."""
    lines = []
    for raw in str(message).splitlines():
        line = raw.strip()
        if line.startswith("Traceback"):
            break
        if line:
            lines.append(line.removeprefix("Exception:").strip())
    text = ": ".join(lines) or "unknown error"
    return text if len(text) <= limit else text[: limit - 3] + "..."


PORT_PARAM, PORT_MEM, PORT_LOG, PORT_SUPERVISOR, PORT_LINK = 0x2, 0x4, 0x5, 0x9, 0xF
KNOWN_PORTS = frozenset({0x0, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7, 0x8, 0x9, 0xD, 0xF})
SUPERVISOR_GET_STATE, SUPERVISOR_ARM = 0x0C, 0x01
# supervisor.info bits (crazyflie-firmware supervisor.c updateLogData)
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_AUTO_ARMED, BIT_CAN_FLY = 0, 1, 2, 3
BIT_IS_FLYING, BIT_IS_TUMBLED, BIT_IS_LOCKED, BIT_IS_CRASHED = 4, 5, 6, 7
BIT_DECK_FAULT = 11
INFO_NAMES = (
    "can be armed",
    "armed",
    "auto-arm",
    "can fly",
    "flying",
    "tumbled",
    "locked",
    "crashed",
    "high-level active",
    "high-level finished",
    "high-level disabled",
    "deck fault",
)
IS_FLYING_HYSTERESIS_S = 2.0  # supervisor.c IS_FLYING_HYSTERESIS_THRESHOLD
ARMING_SPINUP_S = 2.0  # platform_defaults.h ARMING_SPINUP_TIMEOUT_MS
LANDED_MARGIN_S = 2.0  # on top of the hysteresis, for a late log packet on a busy link
PM_LOW_POWER, PM_SHUTDOWN = 3, 4
RING_SOLID_EFFECT = 7
POSE_VARS = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw")
BATTERY_VARS = ("pm.vbat", "pm.state")
JUMP_UP_S, JUMP_DOWN_S = 0.15, 0.5
AIRBORNE = frozenset({FlightState.FLYING, FlightState.TAKING_OFF})
RUNTIME_KEYS = frozenset({"name", "kind", "uri", "frame"})  # validated by pointd.runtime.config


@dataclass(frozen=True, slots=True)
class CrazyflieOptions:
    """Per-kind options of a `[[robots]]` table (see the module docstring)."""

    takeoff_height: float = 0.5
    max_height: float = 2.5
    takeoff_speed: float = 0.5
    max_speed: float = 1.0
    setpoint_rate_hz: float = 50.0
    pose_rate_hz: float = 50.0
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    jump_height: float = 0.05
    stale_after_s: float = 0.3
    lost_after_s: float = 1.5
    connect_timeout_s: float = 5.0
    command_timeout_s: float = 1.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 5.0
    toc_cache: str = ""
    external_pose_rate_hz: float = 100.0
    external_pose_stale_s: float = 0.05


# ---------------------------------------------------------------------- pure helpers
def jump_offset(
    elapsed: float, height: float, up_s: float = JUMP_UP_S, down_s: float = JUMP_DOWN_S
) -> float:
    """Extra z of the feedback jump `elapsed` s after it started: up fast, down slowly."""
    if elapsed <= 0 or elapsed >= up_s + down_s:
        return 0.0
    if elapsed < up_s:
        return height * elapsed / up_s
    return height * (1.0 - (elapsed - up_s) / down_s)


def step_toward(
    current: tuple[float, float, float], target: tuple[float, float, float], max_step: float
) -> tuple[float, float, float]:
    """Move `current` toward `target` by at most `max_step` metres (the speed limit)."""
    d = [t - c for c, t in zip(current, target, strict=True)]
    n = math.sqrt(sum(v * v for v in d))
    if n <= max_step or n == 0.0:
        return target
    k = max_step / n
    return (current[0] + d[0] * k, current[1] + d[1] * k, current[2] + d[2] * k)


def clamp_box(
    p: tuple[float, float, float],
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None,
) -> tuple[float, float, float]:
    """Clamp a point into an axis-aligned box (no-op without bounds)."""
    if bounds is None:
        return p
    lo, hi = bounds
    return (
        min(max(p[0], lo[0]), hi[0]),
        min(max(p[1], lo[1]), hi[1]),
        min(max(p[2], lo[2]), hi[2]),
    )


def battery_fraction(volts: float, empty: float = 3.0, full: float = 4.2) -> float:
    """Rough 1S LiPo charge from voltage, clamped to [0, 1]."""
    return min(max((volts - empty) / (full - empty), 0.0), 1.0)


def describe_info(bits: int) -> str:
    """The supervisor.info bits that are set, by name (for messages)."""
    names = [n for i, n in enumerate(INFO_NAMES) if bits >> i & 1]
    return f"0x{bits:04x}: " + (", ".join(names) if names else "none set")


def why_cannot_fly(bits: int) -> str | None:
    """What keeps the supervisor from flying that waiting or arming will not clear, or None."""
    if bits >> BIT_IS_LOCKED & 1:
        return "supervisor is locked (motors were cut); restart the Crazyflie"
    if bits >> BIT_IS_CRASHED & 1:
        return "supervisor reports a crash; restart the Crazyflie (or send a crash recovery)"
    if bits >> BIT_IS_TUMBLED & 1:
        return "supervisor reports it tumbled (tilted or upside down); set it level on the ground"
    if bits >> BIT_DECK_FAULT & 1:
        return "a deck reports a hardware fault; check the decks and restart"
    return None


def derive_flight_state(phase: FlightState | None, info: int | None, z: float) -> FlightState:
    """Flight state from the driver's commanded phase and the supervisor bits (if logged)."""
    if info is not None and info & (1 << BIT_IS_LOCKED | 1 << BIT_IS_CRASHED | 1 << BIT_IS_TUMBLED):
        return FlightState.EMERGENCY
    if phase is not None:
        return phase
    if info is not None:
        return FlightState.FLYING if info & (1 << BIT_IS_FLYING) else FlightState.LANDED
    return FlightState.FLYING if z > 0.05 else FlightState.LANDED


def classify_packet(port: int, channel: int, data: bytes, log_sizes: dict[int, int]) -> str | None:
    """Why an incoming CRTP packet is malformed, or None if it looks right.

    `log_sizes` maps our log block ids to their payload size, so a truncated or
    foreign log-data packet is caught before it reaches the pose.
    """
    if port not in KNOWN_PORTS:
        return f"unknown port {port}"
    if port == PORT_LOG and channel == 2:
        if len(data) < 4:
            return "short log data"
        size = log_sizes.get(data[0])
        if size is None:
            return f"unknown log block {data[0]}"
        if len(data) != 4 + size:
            return f"log block {data[0]}: {len(data) - 4} bytes, expected {size}"
        return None
    if port == PORT_LINK and channel == 0 and len(data) != 9:
        return "bad echo length"
    if port in (PORT_PARAM, PORT_MEM, PORT_LOG, PORT_SUPERVISOR, 0xD) and not data:
        return "empty payload"
    return None


class _ClockMap:
    """Maps the 24-bit millisecond log timestamps onto time.monotonic().

    The offset is the smallest (receive - device) seen, i.e. the least delayed
    packet; wrap-around of the 24-bit counter is unwrapped.
    """

    def __init__(self) -> None:
        self.offset: float | None = None
        self._last_ms = 0
        self._wraps = 0

    def map(self, device_ms: int, received: float) -> float:
        if device_ms < self._last_ms - (1 << 23):
            self._wraps += 1
        self._last_ms = device_ms
        dev = (device_ms + (self._wraps << 24)) / 1000.0
        if self.offset is None or received - dev < self.offset:
            self.offset = received - dev
        return dev + self.offset


# ---------------------------------------------------------------------- worker thread
class _Worker(threading.Thread):
    """Owns all cflib calls; streams low-level position setpoints while following."""

    def __init__(self, robot: CrazyflieRobot) -> None:
        super().__init__(name=f"cf-worker-{robot.name}", daemon=True)
        self._robot = robot
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self.period = 1.0 / robot.options.setpoint_rate_hz
        self.streaming = False
        self.target: Setpoint | None = None
        self.commanded: tuple[float, float, float] | None = None
        self.yaw_deg = 0.0
        self.jump_start: float | None = None
        self.sent = 0
        self.max_gap_s = 0.0
        self._last_send: float | None = None

    def call(self, fn: Callable[[], Any]) -> asyncio.Future:
        """Run fn on this thread; the returned future resolves on the event loop."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()

        def job() -> None:
            try:
                result = fn()
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting caller
                _to_loop(loop, _set_exception, fut, exc)
            else:
                _to_loop(loop, _set_result, fut, result)

        self._jobs.put(job)
        return fut

    def post(self, fn: Callable[[], None]) -> None:
        """Queue fn without waiting (never blocks)."""
        self._jobs.put(fn)

    def shutdown(self) -> None:
        self._jobs.put(None)

    def run(self) -> None:
        next_due = time.monotonic()
        while True:
            timeout = max(0.0, next_due - time.monotonic()) if self.streaming else 0.5
            try:
                job = self._jobs.get(timeout=timeout)
            except queue.Empty:
                job = False
            if job is None:
                return
            if job:
                try:
                    job()
                except Exception:  # a failing posted job must not kill the stream
                    logger.exception("crazyflie worker job failed")
            now = time.monotonic()
            if self.streaming and now >= next_due:
                self._send_setpoint(now)
                next_due = max(next_due + self.period, now)
            elif not self.streaming:
                next_due = now

    def start_stream(self, start: tuple[float, float, float], yaw_deg: float) -> None:
        """Switch to low-level following from `start` (runs on this thread)."""
        if not self.streaming:
            self.commanded = start
            self.yaw_deg = yaw_deg
            self._last_send = None
            self.streaming = True

    def stop_stream(self, notify: bool) -> None:
        """Leave low-level mode; with notify, tell the firmware (hand-over to high level)."""
        was = self.streaming
        self.streaming = False
        cf = self._robot._cf
        if was and notify and cf is not None:
            cf.commander.send_notify_setpoint_stop(remain_valid_milliseconds=100)

    def _send_setpoint(self, now: float) -> None:
        cf = self._robot._cf
        sp = self.target
        if cf is None or sp is None or self.commanded is None:
            return
        opts = self._robot.options
        goal = clamp_box(sp.position, opts.bounds)
        goal = (goal[0], goal[1], min(goal[2], opts.max_height))
        self.commanded = step_toward(self.commanded, goal, opts.max_speed * self.period)
        if sp.yaw is not None:
            self.yaw_deg = math.degrees(sp.yaw)
        z = self.commanded[2]
        if self.jump_start is not None:
            z += jump_offset(now - self.jump_start, opts.jump_height)
        cf.commander.send_position_setpoint(self.commanded[0], self.commanded[1], z, self.yaw_deg)
        if self._last_send is not None:
            self.max_gap_s = max(self.max_gap_s, now - self._last_send)
        self._last_send = now
        self.sent += 1


def _to_loop(loop: asyncio.AbstractEventLoop, fn: Callable[..., None], *args: Any) -> None:
    """Hand a cflib-thread event to the loop; dropped once the loop is closed (cflib's
    threads can report a link error after the driver has stopped)."""
    with contextlib.suppress(RuntimeError):
        loop.call_soon_threadsafe(fn, *args)


def _set_result(fut: asyncio.Future, value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


def _set_exception(fut: asyncio.Future, exc: BaseException) -> None:
    if not fut.done():
        fut.set_exception(exc)


# ---------------------------------------------------------------------- the robot
class CrazyflieRobot:
    """A Crazyflie driven through cflib, following `pointd.runtime.devices.Robot`."""

    def __init__(self, name: str, uri: str, options: CrazyflieOptions | None = None) -> None:
        self.name = name
        self.uri = uri
        self.options = options or CrazyflieOptions()
        self._cf: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sink: RobotSink | None = None
        self._worker: _Worker | None = None
        self._link = LinkState.DISCONNECTED
        self._connected = False
        self._last_rx = 0.0
        self._connected_at = 0.0
        self._lost_reason = ""
        self._pose: Pose | None = None
        self._info: int | None = None
        self._phase: FlightState | None = None
        self._flight = FlightState.UNKNOWN
        self._battery_state: int | None = None
        self._latency_ms: float | None = None
        self._radio_quality: float | None = None
        self._log_sizes: dict[int, int] = {}
        self._log_arrivals: deque[float] = deque(maxlen=512)
        self._clock = _ClockMap()
        self._has_led: bool | None = None
        self._led_warned = False
        self._sp_warned = False
        self._param_seq: dict[str, int] = {}
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future]] = []
        self._supervisor_waiters: list[asyncio.Future] = []
        self._arm_waiters: list[asyncio.Future] = []
        self._down_reason: str | None = None  # why the link is down (None: up or never tried)
        self._protocol = -1
        self._stats: dict[str, int] = dict.fromkeys(
            (
                "malformed_frames",
                "poses",
                "connect_attempts",
                "connects",
                "link_losses",
                "setpoints_ignored",
                "setpoints_in",
                "estimator_switched",
                "kalman_resets",
            ),
            0,
        )
        self.malformed_reasons: dict[str, int] = {}
        self._ext_gate = ExternalPoseGate(
            self.options.external_pose_rate_hz, self.options.external_pose_stale_s
        )
        self._ext_lock = threading.Lock()  # the pending pose and the gate's counters
        self._ext_pending: Pose | None = None
        self._ext_prepared = False  # this connection's estimator is set up for external poses
        self._estimator_warned = False

    # ------------------------------------------------------------ public state
    @property
    def stats(self) -> dict[str, float]:
        """Counters: malformed frames dropped, setpoints sent, reconnects, clock offset, ..."""
        out: dict[str, float] = dict(self._stats)
        w = self._worker
        out["setpoints_sent"] = w.sent if w else 0
        out["max_setpoint_gap_ms"] = (w.max_gap_s * 1000.0) if w else 0.0
        out["latency_ms"] = self._latency_ms if self._latency_ms is not None else math.nan
        out["clock_offset_s"] = self._clock.offset if self._clock.offset is not None else math.nan
        with self._ext_lock:
            out.update(self._ext_gate.stats())
        return out

    @property
    def flight_state(self) -> FlightState:
        return self._flight

    @property
    def link_state(self) -> LinkState:
        return self._link

    @property
    def pose(self) -> Pose | None:
        return self._pose

    # ------------------------------------------------------------ run / connection
    async def run(self, sink: RobotSink) -> None:
        """Connect, stream telemetry and reconnect with backoff until cancelled."""
        import cflib.crtp  # lazily: importing cflib pulls in its USB and radio drivers

        if not cflib.crtp.CLASSES:
            cflib.crtp.init_drivers()
        self._loop = asyncio.get_running_loop()
        self._sink = sink
        self._worker = _Worker(self)
        self._worker.start()
        backoff = self.options.backoff_initial_s
        try:
            while True:
                honour_cancellation()
                if self._down_reason is None:  # while down, retries stay DISCONNECTED
                    self._set_link(LinkState.CONNECTING, f"connecting to {self.uri}")
                self._stats["connect_attempts"] += 1
                reason = await self._connect_once()
                if reason is None:
                    backoff = self.options.backoff_initial_s
                    self._stats["connects"] += 1
                    reason = await self._supervise()
                    self._stats["link_losses"] += 1
                self._connected = False
                self._link_down(reason)
                await self._teardown()
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, self.options.backoff_max_s)
        finally:
            with contextlib.suppress(Exception):
                await asyncio.shield(self._teardown())
            self._worker.shutdown()
            self._link = LinkState.DISCONNECTED

    def _link_down(self, reason: str) -> None:
        """Report the link down: one state change and one log line per new reason, so a
        Crazyflie that stays unreachable does not fill the log; retries log at debug."""
        reason = one_line(reason)
        if reason == self._down_reason:
            logger.debug("%s: still down: %s", self.name, reason)
            return
        level = logging.WARNING if self._down_reason is None else logging.INFO
        self._down_reason = reason
        self._set_link(LinkState.DISCONNECTED, f"link down: {reason}; retrying")
        logger.log(
            level,
            "%s: link down: %s; retrying every %.1f s at most",
            self.name,
            reason,
            self.options.backoff_max_s,
        )

    async def _connect_once(self) -> str | None:
        """Open the link and wait for the TOCs and parameters; None on success, else why not."""
        assert self._worker is not None and self._loop is not None
        loop = self._loop
        ready: asyncio.Future = loop.create_future()
        self._connected = False
        self._log_sizes = {}
        self._clock = _ClockMap()
        self._ext_prepared = False
        self._info = None
        self._pose = None
        self._flight = FlightState.UNKNOWN

        def open_link() -> None:
            from cflib.crazyflie import Crazyflie

            cf = Crazyflie(rw_cache=self.options.toc_cache or None)
            cf.fully_connected.add_callback(lambda uri: _to_loop(loop, _set_result, ready, None))
            cf.connection_failed.add_callback(
                lambda uri, msg: _to_loop(
                    loop, _set_exception, ready, DeviceError(f"connection failed: {one_line(msg)}")
                )
            )
            cf.connection_lost.add_callback(
                lambda uri, msg: self._on_lost(f"link error: {one_line(msg)}")
            )
            cf.packet_received.add_callback(self._on_packet)
            cf.link_statistics.latency_updated.add_callback(self._on_latency)
            cf.link_statistics.link_quality_updated.add_callback(self._on_radio_quality)
            cf.add_port_callback(PORT_SUPERVISOR, self._on_supervisor_packet)
            cf.param.add_update_callback(group="ring", cb=self._on_param_update)
            self._cf = cf
            cf.open_link(self.uri)

        try:
            await self._worker.call(open_link)
            await asyncio.wait_for(ready, self.options.connect_timeout_s)
            await self._worker.call(self._setup_logging)
        except TimeoutError:
            return f"no answer from {self.uri} within {self.options.connect_timeout_s:.1f} s"
        except DeviceError as exc:
            return str(exc)
        except Exception as exc:  # cflib raises what its transports raise (USB, radio, OS)
            return f"connection failed: {type(exc).__name__}: {one_line(str(exc))}"
        self._protocol = self._cf.platform.get_protocol_version()
        self._connected = True
        self._last_rx = self._connected_at = time.monotonic()
        self._lost_reason = ""
        if self._down_reason is not None:
            logger.info("%s: link up again (protocol %d)", self.name, self._protocol)
        self._down_reason = None
        self._set_link(LinkState.CONNECTED, f"protocol {self._protocol}")
        return None

    def _setup_logging(self) -> None:
        """Create and start the pose and battery log blocks (worker thread)."""
        from cflib.crazyflie.log import LogConfig

        cf = self._cf
        pose_vars = list(POSE_VARS)
        if cf.log.toc.get_element_by_complete_name("supervisor.info") is not None:
            pose_vars.append("supervisor.info")
        for name, period_ms, variables, handler in (
            ("pose", 1000.0 / self.options.pose_rate_hz, pose_vars, self._on_pose_data),
            ("battery", 500.0, list(BATTERY_VARS), self._on_battery_data),
        ):
            conf = LogConfig(name=name, period_in_ms=period_ms)
            for v in variables:
                conf.add_variable(v)
            cf.log.add_config(conf)
            conf.data_received_cb.add_callback(handler)
            size = sum(
                struct.calcsize(cf.log.toc.get_element_by_complete_name(v).pytype)
                for v in variables
            )
            self._log_sizes[conf.id] = size
            conf.start()
        led = cf.param.toc.get_element_by_complete_name("deck.bcLedRing")
        self._has_led = led is not None and cf.param.get_value("deck.bcLedRing") not in ("0", None)
        if cf.param.toc.get_element_by_complete_name("ring.effect") is None:
            self._has_led = False

    async def _supervise(self) -> str:
        """Watch the link until it is lost; report quality and latency once a second."""
        last_report = time.monotonic()  # _connect_once just reported CONNECTED
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            if self._lost_reason:
                return self._lost_reason
            silence = now - self._last_rx
            if silence > self.options.lost_after_s:
                return f"no packets for {silence:.1f} s"
            if silence > self.options.stale_after_s:
                if self._link is not LinkState.STALE:
                    self._set_link(LinkState.STALE, f"no packets for {silence * 1000:.0f} ms")
                continue
            if self._link is not LinkState.CONNECTED or now - last_report >= 1.0:
                last_report = now
                self._set_link(LinkState.CONNECTED)

    async def _teardown(self) -> None:
        """Stop streaming and close the link (worker thread)."""
        self._connected = False
        self._phase = None
        w = self._worker
        cf = self._cf
        if w is None or cf is None:
            return
        w.streaming = False
        self._cf = None
        self._fail_waiters(DeviceError("link closed"))

        def close() -> None:
            try:
                cf.close_link()
            except Exception as exc:  # cflib may raise on a half-open link
                logger.debug("close_link: %s", exc)

        try:
            await asyncio.wait_for(w.call(close), 3.0)
        except TimeoutError:
            logger.warning("%s: close_link did not return", self.name)

    def _set_link(self, state: LinkState, detail: str = "") -> None:
        self._link = state
        if state is LinkState.CONNECTED:
            quality = self._link_quality()
            status = LinkStatus(state, quality=quality, latency_ms=self._latency_ms, detail=detail)
        else:
            status = LinkStatus(state, detail=detail)
        if (
            state is not LinkState.CONNECTED
            and self._worker is not None
            and state is not LinkState.STALE
        ):
            self._worker.streaming = False  # never stream into a dead link
        if self._sink is not None:
            self._sink.on_link(status)

    def _link_quality(self) -> float | None:
        if self._radio_quality is not None:
            return self._radio_quality
        now = time.monotonic()
        window = min(1.0, now - self._connected_at)
        if window < 0.2:
            return None
        n = sum(1 for t in self._log_arrivals if now - t <= window)
        expected = (self.options.pose_rate_hz + 2.0) * window
        return min(n / expected, 1.0)

    # ------------------------------------------------------------ cflib callbacks (cflib threads)
    def _on_lost(self, reason: str) -> None:
        self._lost_reason = reason

    def _on_packet(self, pk: Any) -> None:
        now = time.monotonic()
        self._last_rx = now
        data = bytes(pk.data)
        if pk.port == PORT_LOG and pk.channel == 2 and not self._log_sizes:
            return  # a previous session's blocks, still running until cflib's log reset lands
        why = classify_packet(pk.port, pk.channel, data, self._log_sizes)
        if why is not None:
            self._count_malformed(why)
        elif pk.port == PORT_LOG and pk.channel == 2:
            self._log_arrivals.append(now)

    def _count_malformed(self, why: str) -> None:
        self._stats["malformed_frames"] += 1
        self.malformed_reasons[why] = self.malformed_reasons.get(why, 0) + 1
        logger.debug("%s: dropped malformed frame: %s", self.name, why)

    def _on_latency(self, latency_ms: float) -> None:
        self._latency_ms = float(latency_ms)

    def _on_radio_quality(self, quality: float) -> None:
        self._radio_quality = min(max(float(quality) / 100.0, 0.0), 1.0)

    def _on_supervisor_packet(self, pk: Any) -> None:
        data = bytes(pk.data)
        if len(data) < 3 or self._loop is None:
            return
        if data[0] == SUPERVISOR_GET_STATE | 0x80:
            bits = int.from_bytes(data[1:3], "little")
            _to_loop(self._loop, self._resolve_supervisor, bits)
        elif data[0] == SUPERVISOR_ARM | 0x80:  # [success, is armed] (crtp_supervisor.c)
            _to_loop(self._loop, self._resolve_arming, bool(data[1]), bool(data[2]))

    def _on_param_update(self, name: str, value: str) -> None:
        if self._loop is not None:
            _to_loop(self._loop, self._bump_param, name)

    def _on_pose_data(self, timestamp: int, data: dict, conf: Any) -> None:
        values = [data[v] for v in POSE_VARS]
        if not all(math.isfinite(v) for v in values):
            self._count_malformed("non-finite pose")
            return
        t = self._clock.map(int(timestamp), time.monotonic())
        pose = Pose(t=t, position=(values[0], values[1], values[2]), yaw=math.radians(values[3]))
        info = data.get("supervisor.info")
        if self._loop is not None:
            _to_loop(self._loop, self._deliver_pose, pose, info)

    def _on_battery_data(self, timestamp: int, data: dict, conf: Any) -> None:
        volts, state = float(data["pm.vbat"]), int(data["pm.state"])
        if not math.isfinite(volts):
            self._count_malformed("non-finite battery")
            return
        if self._loop is not None:
            _to_loop(self._loop, self._deliver_battery, volts, state)

    # ------------------------------------------------------------ event-loop side
    def _deliver_pose(self, pose: Pose, info: int | None) -> None:
        if not self._connected:
            return
        self._pose = pose
        self._info = info
        self._stats["poses"] += 1
        if self._sink is not None:
            self._sink.on_pose(pose)
        self._update_flight()
        self._check_waiters()

    def _deliver_battery(self, volts: float, state: int) -> None:
        self._battery_state = state
        if self._sink is not None and self._connected:
            self._sink.on_battery(Battery(fraction=battery_fraction(volts), volts=volts))

    def _update_flight(self) -> None:
        z = self._pose.position[2] if self._pose else 0.0
        state = derive_flight_state(self._phase, self._info, z)
        if state is not self._flight:
            self._flight = state
            if self._sink is not None:
                self._sink.on_flight_state(state)

    def _set_phase(self, phase: FlightState | None) -> None:
        self._phase = phase
        self._update_flight()

    def _resolve_supervisor(self, bits: int) -> None:
        waiters, self._supervisor_waiters = self._supervisor_waiters, []
        for fut in waiters:
            _set_result(fut, bits)

    def _resolve_arming(self, success: bool, armed: bool) -> None:
        waiters, self._arm_waiters = self._arm_waiters, []
        for fut in waiters:
            _set_result(fut, (success, armed))

    def _bump_param(self, name: str) -> None:
        self._param_seq[name] = self._param_seq.get(name, 0) + 1
        self._check_waiters()

    def _check_waiters(self) -> None:
        keep = []
        for cond, fut in self._waiters:
            if fut.done():
                continue
            if cond():
                fut.set_result(None)
            else:
                keep.append((cond, fut))
        self._waiters = keep

    def _fail_waiters(self, exc: Exception) -> None:
        for _, fut in self._waiters:
            _set_exception(fut, exc)
        for fut in self._supervisor_waiters + self._arm_waiters:
            _set_exception(fut, exc)
        self._waiters, self._supervisor_waiters, self._arm_waiters = [], [], []

    async def _wait_until(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait for a telemetry condition; DeviceTimeout if it does not happen in time."""
        if cond():
            return
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._waiters.append((cond, fut))
        try:
            await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            raise DeviceTimeout(f"{self.name}: {what} within {timeout:.1f} s") from None

    # ------------------------------------------------------------ commands
    def _require_link(self, allow_stale: bool = False) -> tuple[Any, _Worker]:
        """The live cflib object and worker, or DeviceError; land/hover still go out when stale."""
        if not self._connected or self._cf is None or self._worker is None:
            raise DeviceError(f"{self.name}: not connected ({self._link.value})")
        if self._link is LinkState.STALE and not allow_stale:
            raise DeviceError(f"{self.name}: link is stale, refusing a new command")
        return self._cf, self._worker

    async def supervisor_state(self) -> int | None:
        """The firmware supervisor bitfield (None on firmware older than protocol 12)."""
        cf, worker = self._require_link()
        if self._protocol < 12:
            return None
        from cflib.crtp.crtpstack import CRTPPacket

        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._supervisor_waiters.append(fut)

        def ask() -> None:
            pk = CRTPPacket()
            pk.set_header(PORT_SUPERVISOR, 0)
            pk.data = bytes([SUPERVISOR_GET_STATE])
            cf.send_packet(pk)

        worker.post(ask)
        try:
            return await asyncio.wait_for(fut, self.options.command_timeout_s)
        except TimeoutError:
            raise DeviceTimeout(f"{self.name}: supervisor did not answer") from None

    async def _supervisor_bits(self) -> int | None:
        """supervisor.info now: asked on the supervisor port (protocol >= 12), else the latest
        logged value; None when the firmware offers neither."""
        if self._protocol >= 12:
            return await self.supervisor_state()
        return self._info

    async def _request_arming(self, arm: bool) -> bool:
        """Send an arming (or disarming) request; whether the supervisor accepted it.

        Firmware before protocol 12 takes it on the platform port (cflib falls back by
        itself) and its answer is not read here: True means "sent".
        """
        cf, worker = self._require_link()
        if self._protocol < 12:
            await worker.call(lambda: cf.supervisor.send_arming_request(arm))
            return True
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._arm_waiters.append(fut)
        await worker.call(lambda: cf.supervisor.send_arming_request(arm))
        try:
            success, _armed = await asyncio.wait_for(fut, self.options.command_timeout_s)
        except TimeoutError:
            raise DeviceTimeout(
                f"{self.name}: supervisor did not answer the {'arming' if arm else 'disarm'} request"
            ) from None
        return success

    async def _ready_to_fly(self, bits: int) -> None:
        """Arm if the board needs it, then wait for "can fly" and "armed"; DeviceError saying
        why not. (Just after a disarm the bits still say "can fly" for a supervisor tick.)"""
        timeout = ARMING_SPINUP_S + self.options.command_timeout_s
        deadline = time.monotonic() + timeout
        asked = False
        while not (bits >> BIT_CAN_FLY & 1 and bits >> BIT_IS_ARMED & 1):
            why = why_cannot_fly(bits)
            if why is not None:
                raise DeviceError(f"{self.name}: takeoff refused: {why}")
            if not asked and bits >> BIT_CAN_BE_ARMED & 1 and not bits >> BIT_AUTO_ARMED & 1:
                asked = True
                logger.info("%s: arming (this Crazyflie does not arm itself)", self.name)
                if not await self._request_arming(True):
                    raise DeviceError(
                        f"{self.name}: takeoff refused: the supervisor refused to arm "
                        f"({describe_info(bits)})"
                    )
            if time.monotonic() > deadline:
                raise DeviceTimeout(
                    f"{self.name}: takeoff refused: the supervisor is not ready to fly after "
                    f"{timeout:.1f} s (pre-flight checks not passed or not armed; "
                    f"{describe_info(bits)})"
                )
            await asyncio.sleep(0.02)
            latest = await self._supervisor_bits()
            if latest is None:
                return
            bits = latest

    async def takeoff(self, height: float | None = None) -> None:
        """High-level takeoff to `height` m; returns once there.

        Refused, with the reason, if the battery is low or the supervisor cannot fly (locked,
        crashed, tumbled, deck fault); a board that needs arming is armed first.
        """
        height = self.options.takeoff_height if height is None else float(height)
        if not 0.0 < height <= self.options.max_height:
            raise DeviceError(
                f"{self.name}: takeoff height {height} m outside (0, {self.options.max_height}]"
            )
        cf, worker = self._require_link()
        if self._flight in (FlightState.FLYING, FlightState.TAKING_OFF, FlightState.LANDING):
            raise DeviceError(f"{self.name}: takeoff refused, already {self._flight.value}")
        if self._battery_state in (PM_LOW_POWER, PM_SHUTDOWN):
            raise DeviceError(f"{self.name}: battery low (pm.state={self._battery_state})")
        bits = await self._supervisor_bits()
        if bits is not None:
            why = why_cannot_fly(bits)
            if why is not None:
                raise DeviceError(f"{self.name}: takeoff refused: {why}")
            await self._ready_to_fly(bits)
        duration = max(1.0, height / self.options.takeoff_speed)

        def go() -> None:
            worker.stop_stream(notify=True)
            cf.high_level_commander.takeoff(height, duration, yaw=None)

        await worker.call(go)
        self._set_phase(FlightState.TAKING_OFF)
        try:
            await self._wait_until(
                lambda: self._pose is not None and self._pose.position[2] >= height - 0.05,
                duration + 2.0,
                f"did not reach {height:.2f} m",
            )
        finally:
            if self._phase is FlightState.TAKING_OFF:
                self._set_phase(None)

    def _supervisor_says_flying(self) -> bool:
        return self._info is not None and bool(self._info >> BIT_IS_FLYING & 1)

    async def land(self) -> None:
        """Hand over to the high-level commander, land, stop the motors, and return once the
        firmware says landed.

        The supervisor keeps its is-flying bit 2 s after the motors stop; until it clears, the
        phase stays LANDING (no take-off, no setpoints). A board that does not arm itself is
        then disarmed, so its motors stop idling.
        """
        cf, worker = self._require_link(allow_stale=True)
        z = self._pose.position[2] if self._pose else 0.0
        duration = max(1.0, z / self.options.takeoff_speed)

        def go() -> None:
            worker.stop_stream(notify=True)
            cf.high_level_commander.land(0.0, duration, yaw=None)

        await worker.call(go)
        self._set_phase(FlightState.LANDING)
        try:
            await self._wait_until(
                lambda: self._pose is not None and self._pose.position[2] < 0.05,
                duration + 2.0,
                "did not land",
            )
            await worker.call(cf.high_level_commander.stop)
            await self._wait_until(
                lambda: not self._supervisor_says_flying(),
                IS_FLYING_HYSTERESIS_S + LANDED_MARGIN_S,
                "supervisor still reports flying after touchdown (motors above idle?)",
            )
            info = self._info
            if info is not None and info >> BIT_IS_ARMED & 1 and not info >> BIT_AUTO_ARMED & 1:
                await self._disarm_after_landing()
            self._set_phase(None)
            await self._wait_until(
                lambda: self._flight is FlightState.LANDED,
                self.options.command_timeout_s,
                "not reported landed after land",
            )
        finally:
            if self._phase is FlightState.LANDING:
                self._set_phase(None)

    async def _disarm_after_landing(self) -> None:
        """Disarm after a landing; a failure is logged, not raised (the vehicle is down, and
        the firmware disarms by itself 3 s after landing)."""
        try:
            ok = await self._request_arming(False)
        except DeviceError as exc:
            ok, why = False, str(exc)
        else:
            why = "refused"
        if not ok:
            logger.warning(
                "%s: landed, but the disarm request failed (%s); the firmware disarms 3 s "
                "after landing",
                self.name,
                why,
            )

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Latest target wins; the worker streams it at setpoint_rate_hz. Never blocks.

        Ignored (and counted) unless connected and flying (after takeoff has finished),
        or if not finite: a position setpoint sent to a landed Crazyflie would spin up
        the motors.
        """
        self._stats["setpoints_in"] += 1
        w = self._worker
        if (
            not self._connected
            or w is None
            or self._flight is not FlightState.FLYING
            or self._link not in (LinkState.CONNECTED, LinkState.STALE)
            or not all(math.isfinite(v) for v in setpoint.position)
        ):
            self._stats["setpoints_ignored"] += 1
            if not self._sp_warned:
                self._sp_warned = True
                logger.warning(
                    "%s: setpoint ignored (%s, %s)", self.name, self._link.value, self._flight.value
                )
            return
        self._sp_warned = False
        w.target = setpoint
        if not w.streaming:
            pose = self._pose
            start = pose.position if pose else setpoint.position
            yaw = math.degrees(pose.yaw) if pose else 0.0
            w.post(lambda: w.start_stream(start, yaw))

    def send_external_pose(self, pose: Pose) -> None:
        """Queue one motion-capture pose for the firmware's estimator; never blocks.

        Latest wins: the worker thread sends it (EXT_POSE with the pose's quaternion, or
        EXT_POSITION when it has only a yaw; see the module docstring) unless it is stale by
        then, rate-limited, or the link is down; each case is counted in `stats`.
        """
        now = time.monotonic()
        w = self._worker
        with self._ext_lock:
            gate = self._ext_gate
            if (
                not self._connected
                or w is None
                or self._link not in (LinkState.CONNECTED, LinkState.STALE)
            ):
                gate.counts["in"] += 1
                gate.counts["no_link"] += 1
                return
            if not all(math.isfinite(v) for v in (*pose.position, pose.t)):
                gate.counts["in"] += 1
                gate.counts["nonfinite"] += 1
                return
            if not gate.admit(pose.t, now):
                return
            queued = self._ext_pending is not None
            if queued:
                gate.counts["superseded"] += 1
            self._ext_pending = pose
            prepare = not self._ext_prepared
            self._ext_prepared = True
        if prepare:
            w.post(self._prepare_estimator)
        if not queued:
            w.post(self._send_external_pending)

    def _prepare_estimator(self) -> None:
        """Worker thread, at the first external pose of a connection: the Kalman estimator
        (stabilizer.estimator = 2; the complementary one, the firmware's default without a
        positioning deck, drops position and pose measurements), then, on the ground, a
        Kalman reset (kalman.resetEstimation 1 -> 0, as cflib's mocap examples do) so it
        starts from the mocap position instead of the origin. Never in the air."""
        cf = self._cf
        if cf is None:
            return
        toc = cf.param.toc
        try:
            if toc.get_element_by_complete_name("stabilizer.estimator") is None:
                if not self._estimator_warned:
                    self._estimator_warned = True
                    logger.warning(
                        "%s: no stabilizer.estimator parameter; external poses are used only "
                        "if the firmware runs the Kalman estimator",
                        self.name,
                    )
            elif str(cf.param.get_value("stabilizer.estimator")) != "2":
                logger.info("%s: switching to the Kalman estimator for external poses", self.name)
                cf.param.set_value("stabilizer.estimator", 2)
                self._stats["estimator_switched"] += 1
            if self._flight is FlightState.UNKNOWN:  # no pose yet: flying or not? ask again
                with self._ext_lock:
                    self._ext_prepared = False
                return
            landed = self._flight is FlightState.LANDED
            if landed and toc.get_element_by_complete_name("kalman.resetEstimation") is not None:
                cf.param.set_value("kalman.resetEstimation", 1)
                time.sleep(0.1)
                cf.param.set_value("kalman.resetEstimation", 0)
                self._stats["kalman_resets"] += 1
        except Exception as exc:  # a link closing under the writes; the link state reports it
            logger.warning("%s: estimator not set up for external poses: %s", self.name, exc)

    def _send_external_pending(self) -> None:
        """Worker thread: send the latest queued external pose, if still fresh."""
        with self._ext_lock:
            pose, self._ext_pending = self._ext_pending, None
            cf = self._cf
            if pose is None:
                return
            if cf is None or not self._connected:
                self._ext_gate.counts["no_link"] += 1
                return
            if self._ext_gate.is_stale(pose.t, time.monotonic()):
                self._ext_gate.counts["stale"] += 1
                return
        q = getattr(pose, "orientation", None)
        try:
            if q is not None:
                w, x, y, z = q
                cf.loc.send_extpose(list(pose.position), [x, y, z, w])  # cflib: qx, qy, qz, qw
            else:
                cf.loc.send_extpos(list(pose.position))
        except Exception as exc:  # a link closing under the send; the link state reports it
            logger.debug("%s: external pose not sent: %s", self.name, exc)
            sent = "no_link"
        else:
            sent = "sent"
        with self._ext_lock:
            self._ext_gate.counts[sent] += 1

    @property
    def following(self) -> bool:
        """True while the low-level setpoint stream is running."""
        return bool(self._worker and self._worker.streaming)

    async def hover(self) -> None:
        """Stop following and hold the current position with the high-level commander."""
        cf, worker = self._require_link(allow_stale=True)
        pose = self._pose
        if pose is None or self._flight not in AIRBORNE:
            return

        def go() -> None:
            worker.stop_stream(notify=True)
            x, y, z = pose.position
            cf.high_level_commander.go_to(x, y, z, pose.yaw, 0.5)

        await worker.call(go)

    async def jump(self) -> None:
        """The ch. 6.4 feedback: up `jump_height` in 0.15 s, back down in 0.5 s.

        Following: a z offset on the streamed setpoints. Hovering: two high-level
        go_to. Which one is decided on the worker thread, after any setpoint stream
        start queued before it (the engine often starts following in the same tick),
        since the firmware ignores high-level commands while low-level setpoints flow.
        """
        cf, worker = self._require_link()
        pose = self._pose
        if self._flight is not FlightState.FLYING or pose is None:
            raise DeviceError(f"{self.name}: jump needs the vehicle flying ({self._flight.value})")
        hl = cf.high_level_commander
        x, y, z = pose.position
        h = self.options.jump_height

        def up() -> bool:
            if worker.streaming:
                worker.jump_start = time.monotonic()
                return False
            hl.go_to(x, y, z + h, pose.yaw, JUMP_UP_S)
            return True

        def down() -> None:
            if worker.streaming:
                return  # following took over mid-jump: the stream brings it back down
            hl.go_to(x, y, z, pose.yaw, JUMP_DOWN_S)

        high_level = await worker.call(up)
        await asyncio.sleep(JUMP_UP_S)
        if high_level:
            await worker.call(down)
        await asyncio.sleep(JUMP_DOWN_S)
        if not high_level:
            worker.post(lambda: setattr(worker, "jump_start", None))

    async def set_led(self, led: Led) -> None:
        """LED-ring colour via ring.effect = 7 and ring.solid{Red,Green,Blue}; waits for the echo."""
        cf, worker = self._require_link()
        if not self._has_led:
            if not self._led_warned:
                self._led_warned = True
                logger.info("%s: no LED ring deck; set_led is a no-op", self.name)
            return
        if led.mode in (LedMode.BLINK, LedMode.PULSE) and not self._led_warned:
            self._led_warned = True
            logger.info("%s: LED mode %s shown as solid colour", self.name, led.mode.value)
        rgb = (
            (0, 0, 0)
            if led.mode is LedMode.OFF
            else tuple(min(max(int(c), 0), 255) for c in led.rgb)
        )
        writes = {
            "ring.effect": RING_SOLID_EFFECT,
            "ring.solidRed": rgb[0],
            "ring.solidGreen": rgb[1],
            "ring.solidBlue": rgb[2],
        }
        before = {n: self._param_seq.get(n, 0) for n in writes}

        def go() -> None:
            for n, v in writes.items():
                cf.param.set_value(n, v)

        try:
            await worker.call(go)
        except (KeyError, AttributeError) as exc:
            raise DeviceError(f"{self.name}: LED parameter refused: {exc}") from exc
        await self._wait_until(
            lambda: all(self._param_seq.get(n, 0) > before[n] for n in writes),
            self.options.command_timeout_s,
            "LED parameters not confirmed",
        )

    async def emergency_stop(self) -> None:
        """Motors off now: a stop setpoint, then the supervisor's emergency stop (which locks).

        The stop setpoint goes first because every cflib and firmware takes it; whatever
        fails after it is reported once the stop is on its way. DeviceError if the vehicle
        could not be locked (motors stopped, but a new setpoint would start them) or nothing
        could be sent.
        """
        cf = self._cf
        worker = self._worker
        if not self._connected or cf is None or worker is None:
            raise DeviceError(f"{self.name}: not connected, cannot stop the motors")
        worker.streaming = False

        def stop() -> dict[str, str]:
            failed = {}
            for what, send in (
                ("stop setpoint", cf.commander.send_stop_setpoint),
                ("supervisor emergency stop", lambda: cf.supervisor.send_emergency_stop()),
            ):
                try:
                    send()
                except Exception as exc:  # noqa: BLE001 - the next stop must still go out
                    failed[what] = f"{type(exc).__name__}: {one_line(str(exc))}"
            return failed

        # Not through the worker queue: a blocked radio send must not delay the stop.
        failed = await asyncio.get_running_loop().run_in_executor(None, stop)
        # ... and once more through it, after any position setpoint the worker was sending.
        worker.post(cf.commander.send_stop_setpoint)
        self._set_phase(FlightState.EMERGENCY)
        lock = failed.get("supervisor emergency stop")
        if "stop setpoint" in failed and lock:
            raise DeviceError(
                f"{self.name}: emergency stop could not be sent (stop setpoint: "
                f"{failed['stop setpoint']}; supervisor: {lock}); cut the power"
            )
        if lock:
            raise DeviceError(
                f"{self.name}: motors stopped by a stop setpoint, but the supervisor emergency "
                f"stop failed ({lock}): the Crazyflie is not locked"
            )
        if failed:
            logger.warning(
                "%s: stop setpoint failed (%s); the supervisor emergency stop was sent",
                self.name,
                failed["stop setpoint"],
            )

    async def reset_emergency(self) -> None:
        """Ask the supervisor to recover (cflib `supervisor.send_crash_recovery_request`) and
        drop our emergency phase. In crazyflie-firmware the supervisor's locked state, which
        an emergency stop enters, has no transition out (transitionsLocked): while the
        logged supervisor bits say locked, the flight state stays EMERGENCY until a restart."""
        cf = self._cf
        if not self._connected or cf is None:
            raise DeviceError(f"{self.name}: not connected, cannot reset the emergency stop")
        await asyncio.get_running_loop().run_in_executor(
            None, cf.supervisor.send_crash_recovery_request
        )
        self._set_phase(None)


def _parse_options(cfg: dict) -> CrazyflieOptions:
    allowed = {f.name: f for f in fields(CrazyflieOptions)}
    kwargs: dict[str, Any] = {}
    for key, value in cfg.items():
        if key in RUNTIME_KEYS:
            continue
        if key not in allowed:
            raise ValueError(f"crazyflie robot: unknown key {key!r}")
        if key == "bounds":
            try:
                lo, hi = (tuple(float(v) for v in corner) for corner in value)
                if len(lo) != 3 or len(hi) != 3 or any(a > b for a, b in zip(lo, hi, strict=True)):
                    raise ValueError
            except (TypeError, ValueError):
                raise ValueError(
                    "crazyflie robot: key 'bounds' must be [[xmin,ymin,zmin],[xmax,ymax,zmax]]"
                ) from None
            kwargs[key] = (lo, hi)
        elif key == "toc_cache":
            if not isinstance(value, str):
                raise ValueError("crazyflie robot: key 'toc_cache' must be a string")
            kwargs[key] = value
        else:
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
                or value <= 0
            ):
                raise ValueError(f"crazyflie robot: key {key!r} must be a positive number")
            kwargs[key] = float(value)
    return CrazyflieOptions(**kwargs)


def create_robot(cfg: dict, **kw: Any) -> CrazyflieRobot:
    """Build a CrazyflieRobot from a `[[robots]]` table; bad keys raise ValueError naming the key."""
    for key in ("name", "uri"):
        if not isinstance(cfg.get(key), str) or not cfg[key]:
            raise ValueError(f"crazyflie robot: key {key!r} is required (a non-empty string)")
    if cfg.get("kind", "crazyflie") != "crazyflie":
        raise ValueError(
            f"crazyflie robot: key 'kind' is {cfg.get('kind')!r}, expected 'crazyflie'"
        )
    uri = cfg["uri"]
    if not uri.startswith(("radio://", "udp://", "usb://", "tcp://", "serial://")):
        raise ValueError(f"crazyflie robot: key 'uri' is not a cflib URI: {uri!r}")
    if kw:
        logger.debug("crazyflie robot: ignoring extra arguments %s", sorted(kw))
    return CrazyflieRobot(cfg["name"], uri, _parse_options(cfg))
