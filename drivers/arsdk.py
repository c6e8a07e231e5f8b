"""Parrot ARSDK3 wire protocol: ARNetworkAL framing, command codec and a reliable UDP link.

Pure protocol code shared by the Bebop driver (`drivers.bebop`): no policy, no knowledge of
the daemon. Three layers:

* Framing (libARNetworkAL): ``<u8 type><u8 buffer><u8 seq><u32 LE size incl. 7-byte header>``
  + payload. Several frames may share one UDP datagram. An ACK goes on ``buffer + 128`` and
  carries the acknowledged sequence number as its one-byte payload.
* Commands (arsdk-xml): ``<u8 project><u8 class><u16 LE command>`` + little-endian arguments,
  enums as i32, strings NUL-terminated. Encoding and decoding are driven by `COMMANDS`, a compact
  table whose ids and argument types are copied as data from Parrot-Developers/arsdk-xml
  (xml/ardrone3.xml, project 1, and xml/common.xml, project 0). Unknown commands decode to None.
* `ArsdkLink`: an asyncio DatagramProtocol with per-buffer sequence numbers, acknowledged sends
  with timeout and retries, automatic ACKs and duplicate suppression for incoming acknowledged
  data, ping/pong with round-trip time, and counters for everything dropped.
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pointd.runtime.devices import DeviceError, DeviceTimeout

log = logging.getLogger(__name__)

# --- ARNetworkAL frame types and buffer ids (libARNetworkAL ARNETWORKAL_Frame.h, arsdk-ng) ---
FRAME_ACK = 1
FRAME_DATA = 2
FRAME_LOW_LATENCY = 3
FRAME_DATA_WITH_ACK = 4
FRAME_TYPES = (FRAME_ACK, FRAME_DATA, FRAME_LOW_LATENCY, FRAME_DATA_WITH_ACK)
HEADER = struct.Struct("<BBBI")
HEADER_SIZE = HEADER.size  # 7
MAX_FRAME_SIZE = 65_507

BUF_PING = 0
BUF_PONG = 1
BUF_C2D_NONACK = 10
BUF_C2D_ACK = 11
BUF_C2D_EMERGENCY = 12
BUF_D2C_ACK = 126
BUF_D2C_NONACK = 127
ACK_OFFSET = 128

DISCOVERY_PORT = 44444


class FrameError(ValueError):
    """A datagram that is not a valid ARNetworkAL frame sequence."""


class CommandError(ValueError):
    """A command payload that does not match its definition (truncated, bad args)."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One ARNetworkAL frame."""

    type: int
    buffer: int
    seq: int
    payload: bytes = b""


def encode_frame(frame: Frame) -> bytes:
    """Serialise a frame: the size field counts the 7-byte header."""
    return (
        HEADER.pack(frame.type, frame.buffer, frame.seq & 0xFF, HEADER_SIZE + len(frame.payload))
        + frame.payload
    )


def decode_frames(data: bytes) -> list[Frame]:
    """Split one datagram into frames; raise FrameError if any header is inconsistent."""
    frames: list[Frame] = []
    off = 0
    while off < len(data):
        if len(data) - off < HEADER_SIZE:
            raise FrameError(f"truncated header at offset {off}")
        ftype, buf, seq, size = HEADER.unpack_from(data, off)
        if ftype not in FRAME_TYPES:
            raise FrameError(f"unknown frame type {ftype}")
        if size < HEADER_SIZE or off + size > len(data):
            raise FrameError(f"bad frame size {size} at offset {off} of {len(data)}")
        frames.append(Frame(ftype, buf, seq, bytes(data[off + HEADER_SIZE : off + size])))
        off += size
    return frames


# --- Command definitions, copied as data from Parrot-Developers/arsdk-xml ---------------------
# (name, project id, class id, command id, ((arg name, arg type), ...))
# Project 0 = xml/common.xml, project 1 = xml/ardrone3.xml. "enum" is an i32 on the wire.
_TABLE: tuple[tuple[str, int, int, int, tuple[tuple[str, str], ...]], ...] = (
    # common.xml
    ("Common.AllStates", 0, 4, 0, ()),
    ("Settings.AllSettings", 0, 2, 0, ()),
    ("CommonState.AllStatesChanged", 0, 5, 0, ()),
    ("SettingsState.AllSettingsChanged", 0, 3, 0, ()),
    ("CommonState.BatteryStateChanged", 0, 5, 1, (("percent", "u8"),)),
    ("CommonState.WifiSignalChanged", 0, 5, 7, (("rssi", "i16"),)),
    ("NetworkEvent.Disconnection", 0, 1, 0, (("cause", "enum"),)),
    # ardrone3.xml, class Piloting (0)
    ("Piloting.TakeOff", 1, 0, 1, ()),
    (
        "Piloting.PCMD",
        1,
        0,
        2,
        (
            ("flag", "u8"),
            ("roll", "i8"),
            ("pitch", "i8"),
            ("yaw", "i8"),
            ("gaz", "i8"),
            ("timestampAndSeqNum", "u32"),
        ),
    ),
    ("Piloting.Landing", 1, 0, 3, ()),
    ("Piloting.Emergency", 1, 0, 4, ()),
    (
        "Piloting.moveBy",
        1,
        0,
        7,
        (("dX", "float"), ("dY", "float"), ("dZ", "float"), ("dPsi", "float")),
    ),
    # class PilotingEvent (34)
    (
        "PilotingEvent.moveByEnd",
        1,
        34,
        0,
        (("dX", "float"), ("dY", "float"), ("dZ", "float"), ("dPsi", "float"), ("error", "enum")),
    ),
    # class PilotingState (4)
    ("PilotingState.FlyingStateChanged", 1, 4, 1, (("state", "enum"),)),
    ("PilotingState.AlertStateChanged", 1, 4, 2, (("state", "enum"),)),
    (
        "PilotingState.PositionChanged",
        1,
        4,
        4,
        (("latitude", "double"), ("longitude", "double"), ("altitude", "double")),
    ),
    (
        "PilotingState.SpeedChanged",
        1,
        4,
        5,
        (("speedX", "float"), ("speedY", "float"), ("speedZ", "float")),
    ),
    (
        "PilotingState.AttitudeChanged",
        1,
        4,
        6,
        (("roll", "float"), ("pitch", "float"), ("yaw", "float")),
    ),
    ("PilotingState.AltitudeChanged", 1, 4, 8, (("altitude", "double"),)),
    # class PilotingSettings (2) and PilotingSettingsState (6)
    ("PilotingSettings.MaxAltitude", 1, 2, 0, (("current", "float"),)),
    ("PilotingSettings.MaxTilt", 1, 2, 1, (("current", "float"),)),
    ("PilotingSettings.MaxDistance", 1, 2, 3, (("value", "float"),)),
    ("PilotingSettings.NoFlyOverMaxDistance", 1, 2, 4, (("shouldNotFlyOver", "u8"),)),
    (
        "PilotingSettingsState.MaxAltitudeChanged",
        1,
        6,
        0,
        (("current", "float"), ("min", "float"), ("max", "float")),
    ),
    (
        "PilotingSettingsState.MaxTiltChanged",
        1,
        6,
        1,
        (("current", "float"), ("min", "float"), ("max", "float")),
    ),
    (
        "PilotingSettingsState.MaxDistanceChanged",
        1,
        6,
        3,
        (("current", "float"), ("min", "float"), ("max", "float")),
    ),
    ("PilotingSettingsState.NoFlyOverMaxDistanceChanged", 1, 6, 4, (("shouldNotFlyOver", "u8"),)),
    # class SpeedSettings (11) and SpeedSettingsState (12)
    ("SpeedSettings.MaxVerticalSpeed", 1, 11, 0, (("current", "float"),)),
    ("SpeedSettings.MaxRotationSpeed", 1, 11, 1, (("current", "float"),)),
    (
        "SpeedSettingsState.MaxVerticalSpeedChanged",
        1,
        12,
        0,
        (("current", "float"), ("min", "float"), ("max", "float")),
    ),
    (
        "SpeedSettingsState.MaxRotationSpeedChanged",
        1,
        12,
        1,
        (("current", "float"), ("min", "float"), ("max", "float")),
    ),
    # class GPSSettings (23) and GPSSettingsState (24)
    ("GPSSettings.ReturnHomeDelay", 1, 23, 4, (("delay", "u16"),)),
    ("GPSSettingsState.ReturnHomeDelayChanged", 1, 24, 5, (("delay", "u16"),)),
)

# Enum values in declaration order (arsdk-xml numbers enums from 0).
FLYING_STATES = (
    "landed",
    "takingoff",
    "hovering",
    "flying",
    "landing",
    "emergency",
    "usertakeoff",
    "motor_ramping",
    "emergency_landing",
)  # 1-4-1 state
ALERT_STATES = (
    "none",
    "user",
    "cut_out",
    "critical_battery",
    "low_battery",
    "too_much_angle",
    "almost_empty_battery",
    "magneto_pertubation",
    "magneto_low_earth_field",
)  # 1-4-2
MOVE_BY_ERRORS = ("ok", "unknown", "busy", "notAvailable", "interrupted")  # 1-34-0 error

_SCALARS = {
    "u8": struct.Struct("<B"),
    "i8": struct.Struct("<b"),
    "u16": struct.Struct("<H"),
    "i16": struct.Struct("<h"),
    "u32": struct.Struct("<I"),
    "i32": struct.Struct("<i"),
    "u64": struct.Struct("<Q"),
    "i64": struct.Struct("<q"),
    "float": struct.Struct("<f"),
    "double": struct.Struct("<d"),
    "enum": struct.Struct("<i"),
}
CMD_HEADER = struct.Struct("<BBH")


@dataclass(frozen=True, slots=True)
class CommandDef:
    """One command of the table: its ids and typed arguments."""

    name: str
    project: int
    cls: int
    cmd: int
    args: tuple[tuple[str, str], ...]

    @property
    def key(self) -> tuple[int, int, int]:
        """The (project, class, command) triple identifying it on the wire."""
        return (self.project, self.cls, self.cmd)


@dataclass(frozen=True, slots=True)
class Command:
    """A decoded command: its definition name and argument values."""

    name: str
    args: dict[str, Any] = field(default_factory=dict)


COMMANDS: dict[str, CommandDef] = {row[0]: CommandDef(*row) for row in _TABLE}
BY_KEY: dict[tuple[int, int, int], CommandDef] = {c.key: c for c in COMMANDS.values()}


def encode_command(name: str, **args: Any) -> bytes:
    """Encode a command by table name; every declared argument must be given."""
    try:
        cdef = COMMANDS[name]
    except KeyError:
        raise CommandError(f"unknown command {name!r}") from None
    missing = [a for a, _ in cdef.args if a not in args]
    extra = set(args) - {a for a, _ in cdef.args}
    if missing or extra:
        raise CommandError(f"{name}: missing {missing} / unexpected {sorted(extra)}")
    out = bytearray(CMD_HEADER.pack(cdef.project, cdef.cls, cdef.cmd))
    for aname, atype in cdef.args:
        value = args[aname]
        if atype == "string":
            out += str(value).encode() + b"\x00"
            continue
        try:
            out += _SCALARS[atype].pack(value)
        except struct.error as exc:
            raise CommandError(f"{name}.{aname}={value!r}: {exc}") from None
    return bytes(out)


def command_key(payload: bytes) -> tuple[int, int, int]:
    """The (project, class, command) of a payload; CommandError if shorter than the header."""
    if len(payload) < CMD_HEADER.size:
        raise CommandError(f"payload of {len(payload)} bytes has no command header")
    return CMD_HEADER.unpack_from(payload)


def decode_command(payload: bytes) -> Command | None:
    """Decode a payload; None for a command not in the table, CommandError if malformed."""
    cdef = BY_KEY.get(command_key(payload))
    if cdef is None:
        return None
    off = CMD_HEADER.size
    values: dict[str, Any] = {}
    for aname, atype in cdef.args:
        if atype == "string":
            end = payload.find(b"\x00", off)
            if end < 0:
                raise CommandError(f"{cdef.name}.{aname}: unterminated string")
            values[aname] = payload[off:end].decode(errors="replace")
            off = end + 1
            continue
        st = _SCALARS[atype]
        if off + st.size > len(payload):
            raise CommandError(f"{cdef.name}.{aname}: truncated ({len(payload)} bytes)")
        values[aname] = st.unpack_from(payload, off)[0]
        off += st.size
    if off != len(payload):
        raise CommandError(f"{cdef.name}: {len(payload) - off} trailing bytes")
    return Command(cdef.name, values)


# --- Reliable link -----------------------------------------------------------------------------
PING_FORMAT = struct.Struct("<qq")  # struct timespec as libARNetwork sends it: seconds, nanoseconds


@dataclass(slots=True)
class LinkStats:
    """Counters of one link; everything dropped is counted here, never raised."""

    rx_frames: int = 0
    tx_frames: int = 0
    malformed: int = 0
    unknown_commands: int = 0
    duplicates: int = 0
    retries: int = 0
    ack_timeouts: int = 0
    pings_sent: int = 0
    pongs_received: int = 0

    def as_dict(self) -> dict[str, int]:
        """A plain copy for reporting."""
        return {k: getattr(self, k) for k in self.__slots__}


CommandHandler = Callable[[Command, int, float], None]


class ArsdkLink(asyncio.DatagramProtocol):
    """One end of an ARNetwork link over UDP (controller or device: the buffers say which).

    `on_command(command, buffer, t_rx)` is called on the event loop for each decoded command.
    Acknowledged sends are serialised per buffer (one frame in flight, as libARNetwork does) and
    retried every `ack_timeout` seconds up to `retries` times before raising DeviceTimeout.
    """

    def __init__(
        self,
        on_command: CommandHandler,
        *,
        ack_timeout: float = 0.15,
        retries: int = 5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._on_command = on_command
        self.ack_timeout = ack_timeout
        self.retries = retries
        self._clock = clock
        self.stats = LinkStats()
        self.transport: asyncio.DatagramTransport | None = None
        self.remote: tuple[str, int] | None = None
        self.last_rx: float | None = None
        self.rtt: float | None = None
        self._seq: dict[int, int] = {}
        self._last_acked_rx: dict[int, int] = {}
        self._pending: dict[int, tuple[int, asyncio.Future[None]]] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self._ping_sent: dict[bytes, float] = {}
        self.closed = asyncio.Event()

    # transport plumbing
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        """Keep the datagram transport."""
        self.transport = transport  # type: ignore[assignment]  # a datagram transport

    def connection_lost(self, exc: Exception | None) -> None:
        """Fail every pending acknowledged send."""
        self.transport = None
        for _seq, fut in self._pending.values():
            if not fut.done():
                fut.set_exception(DeviceError("link closed"))
        self._pending.clear()
        self.closed.set()

    def error_received(self, exc: Exception) -> None:
        """ICMP errors (peer port closed) are link noise, not failures."""
        log.debug("udp error: %s", exc)

    def close(self) -> None:
        """Close the socket."""
        if self.transport is not None:
            self.transport.close()

    def transmit(self, data: bytes) -> None:
        """Send raw bytes to the remote end (a hook the test peer overrides for faults)."""
        if self.transport is not None and self.remote is not None:
            self.transport.sendto(data, self.remote)

    def _next_seq(self, buffer: int) -> int:
        seq = (self._seq.get(buffer, -1) + 1) & 0xFF
        self._seq[buffer] = seq
        return seq

    def send_frame(self, ftype: int, buffer: int, payload: bytes, seq: int | None = None) -> int:
        """Send one frame with the buffer's next sequence number (or `seq`); return the seq."""
        if seq is None:
            seq = self._next_seq(buffer)
        self.transmit(encode_frame(Frame(ftype, buffer, seq, payload)))
        self.stats.tx_frames += 1
        return seq

    def send_nonack(self, buffer: int, payload: bytes) -> None:
        """Fire and forget on a non-acknowledged buffer."""
        self.send_frame(FRAME_DATA, buffer, payload)

    async def send_ack(
        self,
        buffer: int,
        payload: bytes,
        *,
        ack_timeout: float | None = None,
        retries: int | None = None,
        on_retry: Callable[[int], None] | None = None,
    ) -> None:
        """Send on an acknowledged buffer and wait for the ACK, retrying; DeviceTimeout if none.

        `ack_timeout` and `retries` override the link's policy for this send; `retries=-1`
        repeats until acknowledged or the link closes (DeviceError), as libARNetwork's
        ARNETWORK_IOBUFFERPARAM_INFINITE_NUMBER does for the emergency buffer.
        `on_retry(attempt)` is called before each repeat (attempt 1 is the first repeat).
        """
        timeout = self.ack_timeout if ack_timeout is None else ack_timeout
        limit = self.retries if retries is None else retries
        lock = self._locks.setdefault(buffer, asyncio.Lock())
        async with lock:
            seq = self._next_seq(buffer)
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._pending[buffer] = (seq, fut)
            try:
                attempt = 0
                while limit < 0 or attempt <= limit:
                    if self.transport is None:
                        raise DeviceError("link closed")
                    if attempt:
                        self.stats.retries += 1
                        if on_retry is not None:
                            on_retry(attempt)
                    self.send_frame(FRAME_DATA_WITH_ACK, buffer, payload, seq=seq)
                    try:
                        await asyncio.wait_for(asyncio.shield(fut), timeout)
                        return
                    except TimeoutError:
                        attempt += 1
                self.stats.ack_timeouts += 1
                raise DeviceTimeout(f"no ACK on buffer {buffer} after {limit + 1} tries")
            finally:
                self._pending.pop(buffer, None)

    def send_ping(self) -> None:
        """Send a ping carrying the current time; the pong gives the round-trip time."""
        now = self._clock()
        payload = PING_FORMAT.pack(int(now), int((now % 1.0) * 1e9))
        if len(self._ping_sent) > 32:
            self._ping_sent.clear()
        self._ping_sent[payload] = now
        self.stats.pings_sent += 1
        self.send_frame(FRAME_DATA, BUF_PING, payload)

    # receive path
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        """Decode every frame of a datagram; malformed ones are counted and dropped."""
        try:
            frames = decode_frames(data)
        except FrameError as exc:
            self.stats.malformed += 1
            log.debug("dropped malformed datagram from %s: %s", addr, exc)
            return
        now = self._clock()
        self.last_rx = now
        for frame in frames:
            self.stats.rx_frames += 1
            self._handle_frame(frame, now)

    def _handle_frame(self, frame: Frame, now: float) -> None:
        if frame.type == FRAME_ACK:
            self._handle_ack(frame)
            return
        if frame.buffer == BUF_PING:
            self.send_frame(FRAME_DATA, BUF_PONG, frame.payload)
            return
        if frame.buffer == BUF_PONG:
            sent = self._ping_sent.pop(frame.payload, None)
            if sent is not None:
                self.stats.pongs_received += 1
                self.rtt = now - sent
            return
        if frame.type == FRAME_DATA_WITH_ACK:
            if frame.buffer >= ACK_OFFSET:  # its ACK would need buffer + 128 > 255: not ARSDK
                self.stats.malformed += 1
                log.debug("dropped DATA_WITH_ACK frame on ack-range buffer %d", frame.buffer)
                return
            self.send_frame(FRAME_ACK, frame.buffer + ACK_OFFSET, bytes([frame.seq]))
            if self._last_acked_rx.get(frame.buffer) == frame.seq:
                self.stats.duplicates += 1
                return
            self._last_acked_rx[frame.buffer] = frame.seq
        self._deliver(frame, now)

    def _handle_ack(self, frame: Frame) -> None:
        if len(frame.payload) != 1 or frame.buffer < ACK_OFFSET:
            self.stats.malformed += 1
            return
        pending = self._pending.get(frame.buffer - ACK_OFFSET)
        if pending is not None and pending[0] == frame.payload[0] and not pending[1].done():
            pending[1].set_result(None)

    def _deliver(self, frame: Frame, now: float) -> None:
        try:
            cmd = decode_command(frame.payload)
        except CommandError as exc:
            self.stats.malformed += 1
            log.debug("dropped malformed command on buffer %d: %s", frame.buffer, exc)
            return
        if cmd is None:
            self.stats.unknown_commands += 1
            return
        self._on_command(cmd, frame.buffer, now)


# --- Discovery handshake (libARDiscovery ARDISCOVERY_Connection) --------------------------------
async def discovery_handshake(
    host: str,
    port: int,
    d2c_port: int,
    *,
    controller_name: str = "pointd",
    controller_type: str = "computer",
    timeout: float = 3.0,
) -> dict[str, Any]:
    """TCP JSON handshake: announce our UDP receive port, return the device's reply.

    The reply is JSON terminated by a NUL byte; a non-zero `status` is a refusal (DeviceError).
    """

    async def exchange() -> dict[str, Any]:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            request = {
                "d2c_port": d2c_port,
                "controller_type": controller_type,
                "controller_name": controller_name,
            }
            writer.write(json.dumps(request).encode() + b"\x00")
            await writer.drain()
            raw = await reader.readuntil(b"\x00")
        finally:
            writer.close()
        try:
            reply = json.loads(raw.rstrip(b"\x00").decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DeviceError(f"discovery: bad reply {raw[:60]!r}") from exc
        if not isinstance(reply, dict) or reply.get("status", -1) != 0 or "c2d_port" not in reply:
            raise DeviceError(f"discovery refused: {reply!r}")
        return reply

    try:
        return await asyncio.wait_for(exchange(), timeout)
    except TimeoutError:
        raise DeviceTimeout(f"discovery on {host}:{port}: no reply in {timeout} s") from None
    except (OSError, asyncio.IncompleteReadError) as exc:
        raise DeviceError(f"discovery on {host}:{port}: {exc}") from exc
