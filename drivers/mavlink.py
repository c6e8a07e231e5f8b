"""MAVLink robot driver (ArduPilot and PX4) on pymavlink, MAVLink 2.

The driver speaks MAVLink 2 as a ground station: it sends a GCS heartbeat at
1 Hz, asks the vehicle for LOCAL_POSITION_NED and ATTITUDE at the loop rate and
for battery (SYS_STATUS, BATTERY_STATUS) and EXTENDED_SYS_STATE more slowly with
SET_MESSAGE_INTERVAL (MAV_CMD 511), checks every COMMAND_ACK, and streams
SET_POSITION_TARGET_LOCAL_NED (position-only mask; the jump adds a velocity
feed-forward) while it controls the vehicle. A command the vehicle refuses
raises DeviceError naming the MAV_CMD and MAV_RESULT; one it never acknowledges
(after retransmissions) raises DeviceTimeout. Link loss (no heartbeat) is a
link state, and the stream stops; after a reconnect `takeoff()` takes control
back (the autopilot holds or runs its own failsafe meanwhile).

Flavours:
- ArduPilot: GUIDED mode, arm, MAV_CMD_NAV_TAKEOFF, position targets, LAND mode.
  ArduPilot numbers its modes per vehicle (Copter GUIDED 4 / LAND 9, Plane 4 is
  ACRO, Rover 4 is HOLD), so mode numbers come from the table pymavlink keeps
  for the heartbeat's MAV_TYPE (mavutil.mode_mapping_bynumber).
- PX4: setpoints stream first (PX4 refuses OFFBOARD without them), then
  OFFBOARD, arm, the climb is a setpoint; landing is AUTO.LAND. Setpoints keep
  streaming until the vehicle confirms AUTO.LAND (COMMAND_ACK, or the
  heartbeat's custom_mode when acks are lost): PX4 leaves OFFBOARD for its
  offboard-loss action COM_OF_LOSS_T (1 s by default) after the last setpoint,
  and a lost LAND command must not hand the vehicle to that failsafe.
- ``autopilot = "auto"`` picks one from the vehicle heartbeat's autopilot field.
- Airframes: multirotors and helicopters (the MAV_TYPEs pymavlink maps to
  Copter's table). Flying any other type (QuadPlane, plane, rover, boat, sub)
  is refused with one line naming the type; its telemetry is still read.

Link budget (bandwidth from the MAVLink 2 frame sizes: 10-byte header, the
payload, 2-byte CRC, 13 more when signed; `frame_bytes`): at 50 Hz the
setpoints need about 3.3 kB/s up and pose plus attitude about 4.4 kB/s down.
A SiK telemetry radio at its default AIR_SPEED of 64 kbit/s carries about
3.2 kB/s each way while both directions are busy (its TDM windows, see
`sik_bytes_per_s`), so the rates are planned to the link, with 20% headroom:
- a serial URI's baud bounds each direction to baud/10 bytes/s (8N1);
- RADIO_STATUS from a SiK radio (system 51, component 68, ArduPilot/SiK's
  mavlink.c) bounds it to the radio's air rate (`radio_air_kbps`);
- the radio's ``txbuf`` (free space of its 1850-byte serial buffer, i.e. of
  what we sent that is not on air yet) throttles the setpoint stream further,
  once per RADIO_STATUS. PX4's mavlink_main.cpp (x0.8 below 25%, x0.975 below
  35%, x1.025 above 50%) and ArduPilot's handle_radio_status (slower below 20%
  and 50%, faster above 90% and 95%) step their streams on it; a queued
  setpoint is a late one, though (25% of the buffer is ~0.3 s at 64 kbit/s),
  so here a backlog (over 25%, and over 17% at the report before) is measured
  instead: bytes sent since the last report less the backlog's growth is what
  the radio got on air, and the rate
  is cut to 80% of that less what drains the backlog in ~4 s; as the two
  directions share the radio's turns, the pose rate is planned for the same
  measured budget (and the log says to set radio_air_kbps). Otherwise below
  50% x0.8, above 90% x1.05 (back up to the best measurement); never above the
  plan, at least 5 Hz. A TDM half-round of backlog (~17% at the plan) is normal
  and left alone.
Each reduction is logged with the rates chosen. RADIO_STATUS rssi/noise are
in the radio's own units; SiK's are converted with dBm = raw / 1.9 - 127 (the
SiK documentation's formula, from the Si1000 RSSI curve). Link quality is then
the smaller fade margin (signal over noise, local and remote) over 20 dB,
capped at 1, and never more than the share of frames received.

Threads: none for UDP/TCP. pymavlink's blocking parts are mavutil's
recv/select loops; its ``MAVLink`` class is only a codec (pack and parse are
microseconds of pure CPU), so an asyncio datagram (or stream) protocol feeds
received bytes straight into the parser on the event loop. That keeps every
callback on the loop with no thread hops or locks and a latency of one loop
iteration. Only serial links use a reader thread, since pyserial's read blocks.

Frames: the pose and setpoints are in the robot frame {R} (x east, y north,
z up, yaw counter-clockwise from x); MAVLink's local frame is NED. The one
conversion is `ned_to_enu` / `enu_to_ned` (and the yaw pair) below.

External pose (`[robots.pose]`, pointd.runtime.poses): `send_external_pose` sends each
motion-capture pose as VISION_POSITION_ESTIMATE (#102), the message both autopilots take
for external navigation: ArduPilot's GCS_Common.cpp handle_vision_position_estimate ->
AP_VisualOdom (VISO_TYPE = 1 MAVLink; EKF3 fuses it with EK3_SRC1_POSXY / POSZ / YAW = 6
ExternalNav), PX4's mavlink_receiver.cpp handle_message_vision_position_estimate ->
vehicle_visual_odometry (EKF2 fuses it per EKF2_EV_CTRL). (Both also take ATT_POS_MOCAP,
which has no reset counter.) Position NED (`enu_to_ned`), attitude as NED/FRD Euler
angles (`attitude_enu_to_ned`: from the pose's quaternion when the source gave one, else
level, roll = pitch = 0, at the pose's yaw),
usec = the pose's arrival on the host's monotonic clock (time since its boot; ArduPilot
corrects the offset with its jitter filter; PX4's Timesync maps it once synced on our
answers to its TIMESYNC requests, which the driver gives, and stamps arrival until then), covariance[0] = NaN (unknown, as the message definition says: the autopilot uses
its own noise parameters), reset_counter 0. At most `external_pose_rate_hz` (the message is
about 50 bytes on the wire after MAVLink 2's trailing-zero truncation; a mocap system's
100-200 Hz would cost the link more than the setpoints) and none older than
`external_pose_stale_s`; `stats` counts external_poses_in / sent / stale / rate_limited /
no_link / nonfinite / dropped. From the first pose on, the link plan counts the message in
the up direction (`plan_link`): on a budgeted link it gets at most half of what the setpoints
could have had, and the setpoints the rest.

Config (a ``[[robots]]`` table; unknown keys raise ValueError naming the key):
  frame                          the runtime's T_hr (read by pointd.runtime.config, ignored here)
  name, kind ("mavlink"), uri    pymavlink-style: ``udpout:HOST:PORT`` (send to
                                 the vehicle), ``udpin:HOST:PORT`` / ``udp:``
                                 (listen; reply to the sender), ``tcp:HOST:PORT``,
                                 or a serial device ``/dev/ttyACM0:57600``.
  autopilot = "auto"             "ardupilot" | "px4" | "auto".
  signing_key_file               file with the 32-byte MAVLink 2 signing key
                                 (raw 32 bytes or 64 hex characters); when set,
                                 outgoing messages are signed and unsigned
                                 incoming ones are dropped (counted).
  signing_link_id = 0            link id used in signatures.
  loop_rate_hz = 50              setpoint stream and pose request rate (the
                                 most; the link budget may plan less).
  battery_rate_hz = 2            battery/landed-state request rate; battery
                                 changes slowly and a 57600 radio is scarce.
  takeoff_height = 1.0           default height (m above the local origin) used
                                 by `takeoff_default()`.
  max_speed = 1.5                m/s limit on how fast the streamed target moves.
  jump_height = 0.08, jump_up_s = 0.15, jump_down_s = 0.5   the ch. 6.4 hop.
  heartbeat_timeout = 3.0        no vehicle heartbeat for this long: link lost.
  stale_timeout = 0.5            no pose for this long: link reported STALE.
  connect_timeout = 5.0          wait for the first vehicle heartbeat.
  ack_timeout = 0.5, command_retries = 3    COMMAND_LONG retransmission.
  takeoff_timeout = 20.0, land_timeout = 30.0
  offboard_prestream_s = 0.5     PX4: setpoints streamed before OFFBOARD.
  source_system = 255, source_component = 190, target_system = 0 (0: first seen)
  reconnect_max_s = 5.0          reconnect backoff ceiling.
  radio_air_kbps = 64            a SiK radio's AIR_SPEED (SiK's default); used once
                                 RADIO_STATUS shows a SiK radio. Halve it with ECC on.
  external_pose_rate_hz = 30     most VISION_POSITION_ESTIMATE per second ([robots.pose]).
  external_pose_stale_s = 0.1    an external pose older than this (s) is not sent.
The vehicle has no LED: `set_led` is a no-op that logs once.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from pointd.core.extpose import ExternalPoseGate
from pointd.core.types import (
    Battery,
    FlightState,
    Led,
    LinkState,
    LinkStatus,
    Pose,
    Setpoint,
    Vec3,
)
from pointd.runtime.devices import DeviceError, DeviceTimeout, RobotSink, honour_cancellation

log = logging.getLogger(__name__)

# SET_POSITION_TARGET_LOCAL_NED type masks: ignore velocity, acceleration and
# yaw rate; 3576 also ignores yaw, 2552 keeps it.
MASK_POSITION_ONLY = 3576
MASK_POSITION_YAW = 2552
MASK_VELOCITY_BITS = 0b111000  # cleared during the jump: velocity feed-forward
FORCE_DISARM_MAGIC = 21196
SIGNING_EPOCH = 1420070400  # MAVLink 2 signing timestamps count from 2015-01-01
RUNTIME_KEYS = frozenset({"frame"})  # read by pointd.runtime.config, not by the driver
# Airframes the flight flow is for: what pymavlink maps to ArduCopter's mode table
# (multirotors, helicopters, coaxial). The same MAV_TYPEs are the PX4 multicopters.
COPTER_TYPES = frozenset(
    t for t, table in mavutil.AP_MAV_TYPE_MODE_MAP.items() if table is mavutil.mode_mapping_acm
)
SIK_SYSID, SIK_COMPID = 51, 68  # SiK's RADIO_SOURCE_SYSTEM '3', RADIO_SOURCE_COMPONENT 'D'
MAVLINK2_OVERHEAD = 12  # 10-byte header and 2-byte CRC around the payload
# VISION_POSITION_ESTIMATE as sent: usec, x..yaw and covariance[0] = NaN; MAVLink 2 drops the
# trailing zeros (covariance[1:], reset_counter), so 36 of its 117 payload bytes go out.
VISION_PAYLOAD_BYTES = 8 + 4 * 7
SIGNATURE_BYTES = 13
LINK_HEADROOM = 0.8  # plan streams to at most this share of the link
MIN_STREAM_HZ = 5.0  # PX4 needs > 2 Hz of setpoints to stay in OFFBOARD
FADE_MARGIN_FULL_DB = 20.0  # radio fade margin reported as quality 1
SIK_SERIAL_BUFFER = 1850  # SiK serial.c RX_BUFF_MAX (1024 on Si1030 boards): what txbuf is of

_LANDED_STATES = {
    mav2.MAV_LANDED_STATE_ON_GROUND: FlightState.LANDED,
    mav2.MAV_LANDED_STATE_IN_AIR: FlightState.FLYING,
    mav2.MAV_LANDED_STATE_TAKEOFF: FlightState.TAKING_OFF,
    mav2.MAV_LANDED_STATE_LANDING: FlightState.LANDING,
}


def ned_to_enu(v: Vec3) -> Vec3:
    """Convert a NED vector into ENU (x east, y north, z up); its own inverse."""
    return (v[1], v[0], -v[2])


enu_to_ned = ned_to_enu


def yaw_ned_to_enu(yaw: float) -> float:
    """Convert a heading (clockwise from north) to yaw about z up from east; self-inverse."""
    return math.remainder(math.pi / 2 - yaw, 2 * math.pi)


yaw_enu_to_ned = yaw_ned_to_enu


def attitude_enu_to_ned(
    q: tuple[float, float, float, float] | None, yaw: float
) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of the body in NED, body FRD, from a unit quaternion (w, x, y, z) of
    the body (x forward, y left, z up) in {R}; without one, a level body at `yaw` about z up.

    R_ned = T R_enu B with T swapping x/y and negating z (ENU -> NED) and B = diag(1, -1, -1)
    (FRD -> FLU); then the ZYX Euler angles MAVLink uses."""
    if q is None:
        return (0.0, 0.0, yaw_enu_to_ned(yaw))
    w, x, y, z = q
    r = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    t = (r[1], r[0], tuple(-v for v in r[2]))  # T @ R: rows swapped, z row negated
    n = tuple((row[0], -row[1], -row[2]) for row in t)  # @ B: columns 1 and 2 negated
    roll = math.atan2(n[2][1], n[2][2])
    pitch = math.asin(max(-1.0, min(1.0, -n[2][0])))
    return (roll, pitch, math.atan2(n[1][0], n[0][0]))


def type_name(mav_type: int | None) -> str:
    """The MAV_TYPE enum name of a heartbeat's type."""
    entry = mav2.enums["MAV_TYPE"].get(mav_type) if mav_type is not None else None
    return entry.name if entry else f"MAV_TYPE_{mav_type}"


def sik_dbm(raw: int) -> float | None:
    """A SiK RSSI/noise reading in dBm (raw / 1.9 - 127); None for 255, MAVLink's unknown."""
    return None if raw == 255 else raw / 1.9 - 127.0


def frame_bytes(msg_id: int, signed: bool = False) -> int:
    """Bytes of one MAVLink 2 frame of this message on the wire, payload untruncated."""
    payload = mav2.mavlink_map[msg_id].unpacker.size
    return MAVLINK2_OVERHEAD + payload + (SIGNATURE_BYTES if signed else 0)


def sik_bytes_per_s(air_kbps: float) -> float:
    """Bytes/s one way over a SiK radio pair while both directions have data to send.

    After ArduPilot/SiK's tdm.c: a byte takes ``(8 + 8e6/air_rate)/16 + 1`` ticks of 16 us,
    each radio sends in its own window (room for three 250-byte packets, each costing 13
    bytes' worth of latency, at most MAX_WINDOW = 131 ms) and a silence of two packet
    latencies follows each window: at 64 kbit/s one direction gets 45% of the air's rate.
    """
    ticks = (8 + 8_000_000 // int(air_kbps * 1000)) // 16 + 1
    latency = 13 * ticks + 13
    window = min(3 * (latency + 250 * ticks), 131 * 62)
    per_window = window / ticks * (250 * ticks / (latency + 250 * ticks))
    return per_window / (2 * (window + 2 * latency) * 16e-6)


@dataclass(frozen=True)
class LinkPlan:
    """Stream rates planned for a link, the per-direction budget and why."""

    setpoint_hz: float
    pose_hz: float
    up_bytes_s: float
    down_bytes_s: float
    budget_bytes_s: float | None
    source: str
    vision_hz: float = 0.0


def plan_link(
    loop_rate_hz: float,
    battery_rate_hz: float,
    budget_bytes_s: float | None,
    *,
    signed: bool = False,
    source: str = "",
    vision_hz: float = 0.0,
) -> LinkPlan:
    """The setpoint, pose and external-pose rates (at most `loop_rate_hz` and `vision_hz`)
    that fit a per-direction budget.

    Up: setpoints plus the GCS HEARTBEAT and TIMESYNC at 1 Hz, plus VISION_POSITION_ESTIMATE
    at `vision_hz` while a `[robots.pose]` source feeds the vehicle (given at most half of what
    the setpoints could have, never below `MIN_STREAM_HZ`: the estimator needs it, and the
    setpoints keep the rest). Down: LOCAL_POSITION_NED and ATTITUDE at the pose rate,
    SYS_STATUS and BATTERY_STATUS at the battery rate, EXTENDED_SYS_STATE at least 5 Hz,
    HEARTBEAT and TIMESYNC at 1 Hz. Each direction gets `LINK_HEADROOM` of the budget;
    neither stream rate goes below `MIN_STREAM_HZ`.
    """
    ids = mav2

    def size(msg_id: int) -> int:
        return frame_bytes(msg_id, signed)

    beat = size(ids.MAVLINK_MSG_ID_HEARTBEAT) + size(ids.MAVLINK_MSG_ID_TIMESYNC)
    up_fixed = float(beat)
    up_per_hz = size(ids.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
    down_fixed = (
        beat
        + battery_rate_hz
        * (size(ids.MAVLINK_MSG_ID_SYS_STATUS) + size(ids.MAVLINK_MSG_ID_BATTERY_STATUS))
        + max(battery_rate_hz, 5.0) * size(ids.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
    )
    down_per_hz = size(ids.MAVLINK_MSG_ID_LOCAL_POSITION_NED) + size(ids.MAVLINK_MSG_ID_ATTITUDE)
    vision_bytes = MAVLINK2_OVERHEAD + VISION_PAYLOAD_BYTES + (SIGNATURE_BYTES if signed else 0)
    setpoint_hz = pose_hz = loop_rate_hz
    if budget_bytes_s is not None:
        room = LINK_HEADROOM * budget_bytes_s
        if vision_hz > 0:
            share = max(MIN_STREAM_HZ, 0.5 * (room - up_fixed) / vision_bytes)
            vision_hz = float(math.floor(min(vision_hz, share)))
        up_room = room - up_fixed - vision_hz * vision_bytes
        setpoint_hz = min(loop_rate_hz, max(MIN_STREAM_HZ, up_room / up_per_hz))
        pose_hz = min(loop_rate_hz, max(MIN_STREAM_HZ, (room - down_fixed) / down_per_hz))
        setpoint_hz, pose_hz = math.floor(setpoint_hz), math.floor(pose_hz)
    return LinkPlan(
        float(setpoint_hz),
        float(pose_hz),
        up_fixed + up_per_hz * setpoint_hz + vision_bytes * vision_hz,
        down_fixed + down_per_hz * pose_hz,
        budget_bytes_s,
        source,
        float(vision_hz),
    )


def result_name(result: int) -> str:
    """The MAV_RESULT enum name of a COMMAND_ACK result."""
    entry = mav2.enums["MAV_RESULT"].get(result)
    return entry.name if entry else f"MAV_RESULT_{result}"


def command_name(cmd: int) -> str:
    """The MAV_CMD enum name of a command id."""
    entry = mav2.enums["MAV_CMD"].get(cmd)
    return entry.name if entry else f"MAV_CMD_{cmd}"


def load_signing_key(path: str) -> bytes:
    """Read a 32-byte signing key: raw bytes or 64 hex characters."""
    with open(path, "rb") as f:
        data = f.read()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    raise ValueError(f"signing_key_file: {path} must hold 32 raw bytes or 64 hex characters")


@dataclass
class MavlinkOptions:
    """Validated per-robot options (see the module docstring)."""

    name: str
    uri: str
    autopilot: str = "auto"
    signing_key_file: str | None = None
    signing_link_id: int = 0
    loop_rate_hz: float = 50.0
    battery_rate_hz: float = 2.0
    takeoff_height: float = 1.0
    max_speed: float = 1.5
    jump_height: float = 0.08
    jump_up_s: float = 0.15
    jump_down_s: float = 0.5
    heartbeat_timeout: float = 3.0
    stale_timeout: float = 0.5
    connect_timeout: float = 5.0
    ack_timeout: float = 0.5
    command_retries: int = 3
    takeoff_timeout: float = 20.0
    land_timeout: float = 30.0
    offboard_prestream_s: float = 0.5
    source_system: int = 255
    source_component: int = 190
    target_system: int = 0
    reconnect_max_s: float = 5.0
    radio_air_kbps: int = 64
    external_pose_rate_hz: float = 30.0
    external_pose_stale_s: float = 0.1

    @classmethod
    def from_config(cls, cfg: dict) -> MavlinkOptions:
        """Validate a ``[[robots]]`` table; a bad key or value raises ValueError naming it."""
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in cfg.items():
            if key == "kind":
                if value != "mavlink":
                    raise ValueError(f"kind: expected 'mavlink', got {value!r}")
                continue
            if key in RUNTIME_KEYS:
                continue
            if key not in known:
                raise ValueError(f"{key}: unknown key for a mavlink robot")
            default = known[key].default
            if isinstance(default, bool) or (isinstance(default, str) or default is None):
                if value is not None and not isinstance(value, str):
                    raise ValueError(f"{key}: expected a string, got {value!r}")
            elif isinstance(default, int):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{key}: expected an integer, got {value!r}")
            elif isinstance(default, float):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ValueError(f"{key}: expected a number, got {value!r}")
                value = float(value)
                if value <= 0:
                    raise ValueError(f"{key}: must be > 0, got {value!r}")
            kwargs[key] = value
        for key in ("name", "uri"):
            if not kwargs.get(key):
                raise ValueError(f"{key}: required for a mavlink robot")
        if kwargs.get("autopilot", "auto") not in ("auto", "ardupilot", "px4"):
            raise ValueError(
                f"autopilot: expected 'auto', 'ardupilot' or 'px4', got {kwargs['autopilot']!r}"
            )
        if not 0 < kwargs.get("radio_air_kbps", 64) <= 1000:
            raise ValueError(
                f"radio_air_kbps: a SiK AIR_SPEED in kbit/s (2 to 250), got {kwargs['radio_air_kbps']}"
            )
        opts = cls(**kwargs)
        _parse_uri(opts.uri)  # raises ValueError("uri: ...")
        return opts


def _parse_uri(uri: str) -> tuple[str, str, int]:
    """Split a pymavlink-style connection string into (scheme, host-or-device, port-or-baud)."""
    scheme, sep, rest = uri.partition(":")
    if sep and scheme in ("udpout", "udpin", "udp", "tcp"):
        host, sep2, port = rest.rpartition(":")
        if not sep2 or not port.isdigit():
            raise ValueError(f"uri: {uri!r} needs HOST:PORT")
        return scheme, host or "127.0.0.1", int(port)
    device, sep, baud = uri.rpartition(":")
    if sep and baud.isdigit() and device:
        return "serial", device, int(baud)
    if uri.startswith(("/dev/", "COM")):
        return "serial", uri, 57600
    raise ValueError(f"uri: {uri!r} is not udpout:/udpin:/udp:/tcp:HOST:PORT or DEVICE:BAUD")


class _Transport:
    """A byte pipe to the vehicle; `datagrams` says whether reads are whole frames."""

    datagrams = True

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class _UdpTransport(_Transport, asyncio.DatagramProtocol):
    """UDP: udpout sends to a fixed address; udpin replies to the last sender."""

    def __init__(self, on_bytes: Callable[[bytes], None], remote: tuple[str, int] | None) -> None:
        self._on_bytes = on_bytes
        self._remote = remote
        self._t: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:  # noqa: D102
        self._t = transport  # type: ignore[assignment]

    _listening = False

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:  # noqa: D102
        if self._remote is None or self._listening:
            self._remote = addr
        self._on_bytes(data)

    def error_received(self, exc: Exception) -> None:  # noqa: D102
        log.debug("udp error: %s", exc)  # ICMP port unreachable while the vehicle is down

    def send(self, data: bytes) -> None:
        if self._t is not None and self._remote is not None:
            self._t.sendto(data, self._remote)

    def close(self) -> None:
        if self._t is not None:
            self._t.close()


class _TcpTransport(_Transport, asyncio.Protocol):
    """TCP client: a byte stream, parsed across reads."""

    datagrams = False

    def __init__(self, on_bytes: Callable[[bytes], None]) -> None:
        self._on_bytes = on_bytes
        self._t: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:  # noqa: D102
        self._t = transport  # type: ignore[assignment]

    def data_received(self, data: bytes) -> None:  # noqa: D102
        self._on_bytes(data)

    def send(self, data: bytes) -> None:
        if self._t is not None and not self._t.is_closing():
            self._t.write(data)

    def close(self) -> None:
        if self._t is not None:
            self._t.close()


class _SerialTransport(_Transport):
    """Serial: pyserial reads block, so a reader thread hands bytes to the loop."""

    datagrams = False

    def __init__(self, on_bytes: Callable[[bytes], None], device: str, baud: int) -> None:
        import serial  # only needed for serial links

        self._port = serial.Serial(device, baud, timeout=0.1)
        self._loop = asyncio.get_running_loop()
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._reader, args=(on_bytes,), name=f"mavlink-serial-{device}", daemon=True
        )
        self._thread.start()

    def _reader(self, on_bytes: Callable[[bytes], None]) -> None:
        while not self._stop.is_set():
            try:
                data = self._port.read(max(1, self._port.in_waiting))
            except Exception as exc:  # noqa: BLE001 - the port went away; the heartbeat timeout reports it
                if not self._stop.is_set():
                    log.warning("serial read failed: %s", exc)
                return
            if data:
                self._loop.call_soon_threadsafe(on_bytes, data)

    def send(self, data: bytes) -> None:
        self._port.write(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=0.5)  # its reads time out after 0.1 s
        self._port.close()


class _Writer:
    """The file-like object pymavlink's encoder writes packed frames to."""

    def __init__(self) -> None:
        self.transport: _Transport | None = None
        self.bytes_sent = 0  # what went to the link, for the radio's flow control

    def write(self, buf: bytes) -> None:
        if self.transport is not None:
            self.transport.send(bytes(buf))
            self.bytes_sent += len(buf)


class ClockMap:
    """Maps a device clock (s) onto time.monotonic() with a min-delay filter.

    offset = min(rx - device) tracks the smallest transit seen; it may grow by
    `drift` s/s so clock drift is followed, and resets if the device clock jumps
    back (a reboot). Mapped times are never later than the receive time.
    """

    def __init__(self, drift: float = 1e-3) -> None:
        self._drift = drift
        self._offset: float | None = None
        self._last_rx = 0.0
        self._last_dev = 0.0

    def map(self, device_t: float, rx: float) -> float:
        """Return the monotonic time of a device timestamp received at `rx`."""
        sample = rx - device_t
        if self._offset is None or device_t < self._last_dev - 1.0:
            self._offset = sample
        else:
            self._offset = min(sample, self._offset + self._drift * (rx - self._last_rx))
        self._last_rx, self._last_dev = rx, device_t
        return device_t + self._offset


class _MAVLink(mav2.MAVLink):
    """pymavlink's codec with a signature check that authenticates a frame before its timestamp
    counts. pymavlink records the stream timestamp first, so one forged frame with a future
    timestamp would make every later genuine frame look replayed."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        """Accept a signed frame: valid HMAC first, then a timestamp newer than the stream's."""
        sig = self.signing
        if sig.secret_key is None:
            return False
        digest = hashlib.sha256(bytes(sig.secret_key) + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            return False
        stamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = sig.stream_timestamps.get(stream)
        if last is not None and stamp <= last:
            return False  # replayed or reordered
        if last is None and stamp + 6_000_000 < sig.timestamp:
            return False  # a new stream more than a minute behind our clock (10 us units)
        sig.stream_timestamps[stream] = stamp
        sig.timestamp = max(sig.timestamp, stamp)
        return True


class MavlinkRobot:
    """A MAVLink vehicle (ArduPilot or PX4) as a pointd Robot."""

    def __init__(
        self, options: MavlinkOptions, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.name = options.name
        self.options = options
        self._clock = clock
        self._writer = _Writer()
        self._mav = _MAVLink(self._writer, options.source_system, options.source_component)
        self._mav.robust_parsing = True
        self._ext_gate = ExternalPoseGate(
            options.external_pose_rate_hz, options.external_pose_stale_s
        )
        self._ext_active = False  # external poses flow: the link plan makes room for them
        if options.signing_key_file:
            key = load_signing_key(options.signing_key_file)
            sig = self._mav.signing
            sig.secret_key = key
            sig.sign_outgoing = True
            sig.link_id = options.signing_link_id
            sig.allow_unsigned_callback = lambda _mav, msg_id: (
                msg_id == mav2.MAVLINK_MSG_ID_RADIO_STATUS
            )
        self._stats: dict[str, int] = {
            "rx_messages": 0,
            "malformed_frames": 0,
            "bad_signature": 0,
            "nonfinite": 0,
            "setpoints_sent": 0,
            "setpoints_ignored": 0,
            "seq_lost": 0,
            "reconnects": 0,
        }
        self._sink: RobotSink | None = None
        self._connected = asyncio.Event()
        self._link_state = LinkState.DISCONNECTED
        self._reset_vehicle_state()
        self._target: Vec3 | None = None
        self._target_yaw: float | None = None
        self._cmd_pos: Vec3 | None = None
        self._jump_dz = 0.0
        self._jump_vz = 0.0
        self._jump_ff_until = -math.inf  # the clock time the hop's feed-forward ends
        self._streaming = False
        self._emergency = False
        self._pending: dict[int, asyncio.Future[int]] = {}
        self._cmd_lock = asyncio.Lock()
        self._led_logged = False
        self._pose_event = asyncio.Event()
        self._landing = False  # a land is being confirmed: the hold keeps streaming
        self._stats["radio_status"] = 0
        self._requested_pose_hz: float | None = None
        self._session_tasks: list[asyncio.Task[None]] = []

    # ----------------------------------------------------------------- state
    def _reset_vehicle_state(self) -> None:
        self._sysid = self.options.target_system
        self._compid = 0
        self._autopilot = self.options.autopilot if self.options.autopilot != "auto" else None
        self._armed = False
        self._custom_mode = -1
        self._landed_state: int | None = None
        self._last_hb = -math.inf
        self._last_pose_rx = -math.inf
        self._pose: Pose | None = None
        self._yaw = 0.0
        self._flight: FlightState | None = None
        self._clockmap = ClockMap()
        self._last_seq: int | None = None
        self._win_rx = 0
        self._win_lost = 0
        self._latency_ms: float | None = None
        self._radio_quality: float | None = None
        self._radio: dict[str, float | int | None] | None = None
        self._mav_type: int | None = None
        self._type_warned = False
        self._txbuf_mult = 1.0
        self._txbuf_logged = 0.0
        self._txbuf_prev: tuple[float, int, float] | None = None  # (time, bytes sent, queued)
        self._air_measured: float | None = None  # bytes/s the radio sent for us while backlogged
        self._air_best = 0.0  # the most it was measured to send: creeping back stops there
        self._plan = self._make_plan()

    @property
    def stats(self) -> dict[str, int]:
        """Counters: received, malformed and badly signed frames, setpoints sent, ..."""
        return {**self._stats, **self._ext_gate.stats()}

    @property
    def autopilot(self) -> str | None:
        """'ardupilot' or 'px4' once known (configured or read from the heartbeat)."""
        return self._autopilot

    @property
    def mode(self) -> str:
        """The vehicle's current flight mode name, as pymavlink spells it."""
        if self._custom_mode < 0:
            return "UNKNOWN"
        if self._autopilot == "px4":
            return mavutil.interpret_px4_mode(
                mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self._custom_mode
            )
        table = mavutil.mode_mapping_bynumber(self._mav_type) or {}
        return table.get(self._custom_mode, f"Mode({self._custom_mode})")

    @property
    def vehicle_type(self) -> str | None:
        """The heartbeat's MAV_TYPE name once a vehicle heartbeat arrived."""
        return type_name(self._mav_type) if self._mav_type is not None else None

    @property
    def radio_status(self) -> dict[str, float | int | None] | None:
        """The local SiK radio's last RADIO_STATUS: dBm (rssi, remrssi, noise, remnoise),
        txbuf %, rxerrors, fixed; None until one arrived."""
        return dict(self._radio) if self._radio is not None else None

    @property
    def link_plan(self) -> LinkPlan:
        """The stream rates planned for this link (see the module docstring)."""
        return self._plan

    @property
    def setpoint_rate_hz(self) -> float:
        """The setpoint stream rate now: the plan, throttled by the radio's txbuf."""
        return max(MIN_STREAM_HZ, self._plan.setpoint_hz * self._txbuf_mult)

    def _make_plan(self) -> LinkPlan:
        """Plan rates from what is known of the link: the serial baud, a SiK radio seen."""
        budgets: list[tuple[float, str]] = []
        scheme, _, baud = _parse_uri(self.options.uri)
        if scheme == "serial":
            budgets.append((baud / 10.0, f"serial {baud} baud"))
        if self._radio is not None:
            kbps = self.options.radio_air_kbps
            budgets.append((sik_bytes_per_s(kbps), f"SiK radio, AIR_SPEED {kbps}"))
        if self._air_measured is not None:
            budgets.append((self._air_measured, "measured on the radio"))
        budget, source = min(budgets) if budgets else (None, "unlimited")
        return plan_link(
            self.options.loop_rate_hz,
            self.options.battery_rate_hz,
            budget,
            signed=self.options.signing_key_file is not None,
            source=source,
            vision_hz=self.options.external_pose_rate_hz if self._ext_active else 0.0,
        )

    def _replan(self) -> None:
        plan, old = self._make_plan(), self._plan
        if plan == old:
            return
        self._plan = plan
        if plan.setpoint_hz < old.setpoint_hz or plan.pose_hz < old.pose_hz:
            self._log_reduced(plan)
        else:
            log.debug(
                "%s: rates up to setpoints %.0f Hz, pose %.0f Hz (%s)",
                self.name,
                plan.setpoint_hz,
                plan.pose_hz,
                plan.source,
            )
        if self._connected.is_set() and plan.pose_hz != self._requested_pose_hz:
            self._session_tasks.append(asyncio.create_task(self._request_streams()))

    def _log_reduced(self, plan: LinkPlan) -> None:
        hint = (
            f"; set radio_air_kbps to the radio's AIR_SPEED (now {self.options.radio_air_kbps})"
            if self._air_measured is not None
            else ""
        )
        log.warning(
            "%s: rates reduced to fit the link (%s, %.0f B/s each way, %.0f%% used): "
            "setpoints %.0f Hz, pose %.0f Hz instead of %.0f Hz%s%s",
            self.name,
            plan.source,
            plan.budget_bytes_s or 0.0,
            100 * LINK_HEADROOM,
            plan.setpoint_hz,
            plan.pose_hz,
            self.options.loop_rate_hz,
            f"; external pose {plan.vision_hz:.0f} Hz" if plan.vision_hz else "",
            hint,
        )

    def _check_airframe(self) -> None:
        """Refuse to fly a vehicle type the flight flow is not for, in one line."""
        if self._mav_type is not None and self._mav_type not in COPTER_TYPES:
            raise DeviceError(
                f"{self.name}: {self._autopilot} vehicle type {type_name(self._mav_type)} is not "
                "supported: pointd flies multicopters and helicopters (GUIDED/OFFBOARD position "
                "targets, copter take-off and LAND); fly this vehicle with its own ground station"
            )

    @property
    def pose(self) -> Pose | None:
        """The latest pose in {R}."""
        return self._pose

    @property
    def flight_state(self) -> FlightState:
        """The latest flight state."""
        return self._flight or FlightState.UNKNOWN

    @property
    def link_state(self) -> LinkState:
        """The latest link state."""
        return self._link_state

    def _emit_link(self, state: LinkState, detail: str = "") -> None:
        self._link_state = state
        if self._sink is not None:
            quality = self._quality() if state in (LinkState.CONNECTED, LinkState.STALE) else None
            latency = self._latency_ms if state in (LinkState.CONNECTED, LinkState.STALE) else None
            self._sink.on_link(LinkStatus(state, quality, latency, detail))

    def _quality(self) -> float | None:
        total = self._win_rx + self._win_lost
        frames = self._win_rx / total if total else None
        if self._radio_quality is None:
            return frames
        return self._radio_quality if frames is None else min(frames, self._radio_quality)

    def _update_flight(self) -> None:
        if self._emergency:
            state = FlightState.EMERGENCY
        elif self._landed_state in _LANDED_STATES:
            state = _LANDED_STATES[self._landed_state]
        else:
            state = FlightState.FLYING if self._armed else FlightState.LANDED
        if state == FlightState.FLYING and self.mode in ("LAND", "AUTO.LAND"):
            state = FlightState.LANDING
        if state != self._flight:
            self._flight = state
            if self._sink is not None:
                self._sink.on_flight_state(state)

    # -------------------------------------------------------------- receiving
    def _on_bytes(self, data: bytes) -> None:
        """Parse bytes from the vehicle; bad frames are dropped and counted, never raised."""
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception as exc:  # noqa: BLE001 - robust_parsing should prevent this; never raise into the loop
            log.debug("parser error: %s", exc)
            msgs = []
            self._stats["malformed_frames"] += 1
            self._reset_parser()
        if self._transport_is_datagram and self._mav.buf_len() > 0:
            self._stats["malformed_frames"] += 1  # a truncated frame at the end of a datagram
            self._reset_parser()
        now = self._clock()
        for msg in msgs:
            try:
                self._handle(msg, now)
            except Exception:  # noqa: BLE001 - one odd message must not stop the stream
                log.exception("error handling %s", msg.get_type())

    _transport_is_datagram = True

    def _reset_parser(self) -> None:
        self._mav.buf = bytearray()
        self._mav.buf_index = 0
        self._mav.expected_length = mav2.HEADER_LEN_V1 + 2

    def _handle(self, msg: Any, now: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")):
                self._stats["bad_signature"] += 1
            else:
                self._stats["malformed_frames"] += 1
            return
        if mtype == "RADIO_STATUS" and (msg.get_srcSystem(), msg.get_srcComponent()) == (
            SIK_SYSID,
            SIK_COMPID,
        ):  # our own SiK radio speaks for itself, not for the vehicle
            self._on_radio_status(msg, now)
            return
        if self._sysid and msg.get_srcSystem() != self._sysid:
            return
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg, now)
            return
        if not self._sysid:
            return
        self._stats["rx_messages"] += 1
        if msg.get_srcComponent() == self._compid:
            self._count_seq(msg.get_seq())
        handler = self._handlers.get(mtype)
        if handler is not None:
            handler(self, msg, now)

    def _count_seq(self, seq: int) -> None:
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) % 256
            if gap < 128:
                self._win_lost += gap
                self._stats["seq_lost"] += gap
        self._last_seq = seq
        self._win_rx += 1

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        if msg.type == mav2.MAV_TYPE_GCS or msg.autopilot == mav2.MAV_AUTOPILOT_INVALID:
            return
        if not self._sysid:
            self._sysid = msg.get_srcSystem()
        if not self._compid:
            self._compid = msg.get_srcComponent()
        if msg.get_srcComponent() != self._compid:
            return
        self._stats["rx_messages"] += 1
        self._count_seq(msg.get_seq())
        if self._autopilot is None:
            self._autopilot = "px4" if msg.autopilot == mav2.MAV_AUTOPILOT_PX4 else "ardupilot"
            log.info("%s: autopilot detected: %s", self.name, self._autopilot)
        elif msg.autopilot == mav2.MAV_AUTOPILOT_PX4 and self._autopilot != "px4":
            log.warning("%s: configured ardupilot but the heartbeat says PX4", self.name)
        self._mav_type = msg.type
        if msg.type not in COPTER_TYPES and not self._type_warned:
            self._type_warned = True
            log.warning(
                "%s: vehicle type %s: telemetry only, flying it is refused",
                self.name,
                type_name(msg.type),
            )
        self._armed = bool(msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)
        if msg.custom_mode != self._custom_mode:
            self._custom_mode = msg.custom_mode
            log.info("%s: mode %s", self.name, self.mode)
        self._last_hb = now
        self._connected.set()
        self._update_flight()

    def _finite(self, *values: float) -> bool:
        """True if all are finite; otherwise count the message as carrying garbage."""
        if all(math.isfinite(v) for v in values):
            return True
        self._stats["nonfinite"] += 1
        return False

    def _on_local_position(self, msg: Any, now: float) -> None:
        if not self._finite(msg.x, msg.y, msg.z):
            return
        t = self._clockmap.map(msg.time_boot_ms / 1000.0, now)
        pose = Pose(t, ned_to_enu((msg.x, msg.y, msg.z)), self._yaw)
        self._pose = pose
        self._last_pose_rx = now
        self._pose_event.set()
        if self._link_state == LinkState.STALE:
            self._emit_link(LinkState.CONNECTED, "pose stream resumed")
        if self._sink is not None:
            self._sink.on_pose(pose)

    def _on_attitude(self, msg: Any, now: float) -> None:
        if not self._finite(msg.yaw):
            return
        self._yaw = yaw_ned_to_enu(msg.yaw)

    def _on_sys_status(self, msg: Any, now: float) -> None:
        volts = msg.voltage_battery / 1000.0 if msg.voltage_battery != 0xFFFF else None
        frac = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 else None
        if self._sink is not None and (volts is not None or frac is not None):
            self._sink.on_battery(Battery(frac, volts))

    def _on_battery_status(self, msg: Any, now: float) -> None:
        cells = [v for v in msg.voltages if v != 0xFFFF]
        volts = sum(cells) / 1000.0 if cells else None
        frac = msg.battery_remaining / 100.0 if msg.battery_remaining >= 0 else None
        if self._sink is not None and (volts is not None or frac is not None):
            self._sink.on_battery(Battery(frac, volts))

    def _on_extended_sys_state(self, msg: Any, now: float) -> None:
        self._landed_state = msg.landed_state if msg.landed_state in _LANDED_STATES else None
        self._update_flight()

    def _on_command_ack(self, msg: Any, now: float) -> None:
        if msg.result == mav2.MAV_RESULT_IN_PROGRESS:
            return
        fut = self._pending.get(msg.command)
        if fut is not None and not fut.done():
            fut.set_result(msg.result)

    def _on_timesync(self, msg: Any, now: float) -> None:
        """A vehicle's request is answered with our monotonic clock (the clock of the
        VISION_POSITION_ESTIMATE usec: PX4's Timesync maps those stamps only once it has
        synced on such answers); a reply to ours measures the latency."""
        if msg.tc1 == 0:
            self._mav.timesync_send(time.monotonic_ns(), msg.ts1)
            return
        if msg.ts1 > 0:
            rtt_ns = time.monotonic_ns() - msg.ts1
            if 0 <= rtt_ns < 10_000_000_000:
                self._latency_ms = rtt_ns / 2e6

    def _on_radio_status(self, msg: Any, now: float) -> None:
        """The local SiK radio's report: link quality from its fade margins, and txbuf
        (its free serial buffer, i.e. our bytes not yet on air) throttling the setpoints."""
        self._stats["radio_status"] += 1
        first = self._radio is None
        self._radio = {
            "rssi_dbm": sik_dbm(msg.rssi),
            "remrssi_dbm": sik_dbm(msg.remrssi),
            "noise_dbm": sik_dbm(msg.noise),
            "remnoise_dbm": sik_dbm(msg.remnoise),
            "txbuf": msg.txbuf,
            "rxerrors": msg.rxerrors,
            "fixed": msg.fixed,
        }
        margins = [
            s - n
            for s, n in (
                (self._radio["rssi_dbm"], self._radio["noise_dbm"]),
                (self._radio["remrssi_dbm"], self._radio["remnoise_dbm"]),
            )
            if s is not None and n is not None
        ]
        self._radio_quality = (
            max(0.0, min(1.0, min(margins) / FADE_MARGIN_FULL_DB)) if margins else None
        )
        if first:
            log.info("%s: SiK radio on the link: %s", self.name, self._radio_detail())
            self._replan()
        before = self.setpoint_rate_hz
        self._throttle_on_txbuf(msg.txbuf, now)
        rate = self.setpoint_rate_hz
        if rate < before and (now - self._txbuf_logged > 5.0 or msg.txbuf < 50):
            self._txbuf_logged = now
            log.warning(
                "%s: radio buffer %d%% free: setpoints reduced to %.0f Hz (plan %.0f Hz)",
                self.name,
                msg.txbuf,
                rate,
                self._plan.setpoint_hz,
            )

    def _throttle_on_txbuf(self, txbuf: int, now: float) -> None:
        """Fit the setpoints to what the radio gets on air (see the module docstring)."""
        queued = (100 - txbuf) / 100 * SIK_SERIAL_BUFFER
        sent = self._writer.bytes_sent
        prev, self._txbuf_prev = self._txbuf_prev, (now, sent, queued)
        backlog = 0.17 * SIK_SERIAL_BUFFER  # a TDM half-round's worth at the plan is normal
        if (
            queued > 0.25 * SIK_SERIAL_BUFFER
            and prev is not None
            and prev[2] > backlog
            and now - prev[0] > 0.2
        ):
            # backlogged all along: what left the buffer is what the radio could send for us, the
            # other direction, sharing its turns, can count on no more: plan both for it
            aired = max(0.0, (sent - prev[1]) - (queued - prev[2])) / (now - prev[0])
            budget = self._plan.budget_bytes_s
            if budget is None or aired < 0.9 * budget:
                self._air_measured = aired
                self._air_best = max(self._air_best, aired)
                self._replan()
            plan = self._plan
            per_hz = frame_bytes(
                mav2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                self.options.signing_key_file is not None,
            )
            room = plan.up_bytes_s - (queued - backlog) / 4.0  # the excess gone in ~4 s
            fixed = plan.up_bytes_s - per_hz * plan.setpoint_hz
            self._txbuf_mult = min(1.0, (room - fixed) / per_hz / plan.setpoint_hz)
        elif txbuf < 50:
            self._txbuf_mult *= 0.8
        elif txbuf > 90:  # room to spare: creep back up, the measured budget too
            if self._txbuf_mult >= 1.0 and self._air_measured is not None:
                self._air_measured = min(1.05 * self._air_measured, self._air_best)
                self._replan()
            self._txbuf_mult *= 1.05
        floor = MIN_STREAM_HZ / max(self._plan.setpoint_hz, MIN_STREAM_HZ)
        self._txbuf_mult = max(floor, min(1.0, self._txbuf_mult))

    def _radio_detail(self) -> str:
        r = self._radio
        if r is None:
            return ""

        def dbm(v: float | int | None) -> str:
            return "?" if v is None else f"{v:.0f}"

        return (
            f"SiK rssi {dbm(r['rssi_dbm'])}/{dbm(r['remrssi_dbm'])} dBm, "
            f"noise {dbm(r['noise_dbm'])}/{dbm(r['remnoise_dbm'])} dBm (local/remote), "
            f"txbuf {r['txbuf']}%"
        )

    def _on_statustext(self, msg: Any, now: float) -> None:
        log.info("%s: vehicle says: %s", self.name, msg.text)

    _handlers: dict[str, Callable[[MavlinkRobot, Any, float], None]] = {
        "LOCAL_POSITION_NED": _on_local_position,
        "ATTITUDE": _on_attitude,
        "SYS_STATUS": _on_sys_status,
        "BATTERY_STATUS": _on_battery_status,
        "EXTENDED_SYS_STATE": _on_extended_sys_state,
        "COMMAND_ACK": _on_command_ack,
        "TIMESYNC": _on_timesync,
        "STATUSTEXT": _on_statustext,
    }

    # ------------------------------------------------------------- connection
    async def _open(self) -> _Transport:
        scheme, host, port = _parse_uri(self.options.uri)
        loop = asyncio.get_running_loop()
        if scheme == "udpout":
            _, proto = await loop.create_datagram_endpoint(
                lambda: _UdpTransport(self._on_bytes, (host, port)),
                remote_addr=None,
                local_addr=("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0),
            )
            return proto
        if scheme in ("udpin", "udp"):
            _, proto = await loop.create_datagram_endpoint(
                lambda: _UdpTransport(self._on_bytes, None), local_addr=(host, port)
            )
            proto._listening = True
            return proto
        if scheme == "tcp":
            _, proto = await loop.create_connection(
                lambda: _TcpTransport(self._on_bytes), host, port
            )
            return proto
        return _SerialTransport(self._on_bytes, host, port)

    async def run(self, sink: RobotSink) -> None:
        """Connect, stream telemetry, reconnect with backoff; returns only when cancelled."""
        self._sink = sink
        backoff = 0.25
        while True:
            honour_cancellation()
            self._emit_link(LinkState.CONNECTING, self.options.uri)
            detail = "closed"
            try:
                await self._session()
                backoff = 0.25
                detail = "heartbeat timeout"
            except (OSError, DeviceError, ValueError) as exc:
                detail = str(exc) or type(exc).__name__
                log.warning("%s: link failed: %s", self.name, detail)
            self._emit_link(LinkState.DISCONNECTED, detail)
            self._stats["reconnects"] += 1
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.options.reconnect_max_s)

    async def _session(self) -> None:
        """One connection: returns when the heartbeat times out."""
        self._reset_vehicle_state()
        self._connected.clear()
        transport = await self._open()
        self._transport_is_datagram = transport.datagrams
        self._writer.transport = transport
        self._update_signing_time()
        tasks: list[asyncio.Task[None]] = []
        self._session_tasks = tasks  # the session's tasks, cancelled when it ends
        if self._plan.setpoint_hz < self.options.loop_rate_hz:  # a serial baud; a radio tells more
            self._log_reduced(self._plan)
        try:
            tasks.append(asyncio.create_task(self._heartbeat_loop()))
            try:
                await asyncio.wait_for(self._connected.wait(), self.options.connect_timeout)
            except TimeoutError:
                bad = self._stats["bad_signature"]
                hint = f" ({bad} frames with a bad or missing signature)" if bad else ""
                raise DeviceTimeout(f"no heartbeat from {self.options.uri}{hint}") from None
            log.info("%s: connected to system %d (%s)", self.name, self._sysid, self._autopilot)
            self._emit_link(LinkState.CONNECTED, f"system {self._sysid} {self._autopilot}")
            tasks.append(asyncio.create_task(self._request_streams()))
            await self._stream_loop()
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            self._connected.clear()
            self._streaming = self._landing = False
            self._target = None
            self._cmd_pos = None
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(DeviceError("link lost"))
            self._writer.transport = None
            transport.close()

    def _update_signing_time(self) -> None:
        sig = self._mav.signing
        if sig.secret_key is not None:
            now = int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)
            sig.timestamp = max(sig.timestamp, now)

    async def _heartbeat_loop(self) -> None:
        """GCS heartbeat and TIMESYNC at 1 Hz; link quality window per second."""
        while True:
            self._mav.heartbeat_send(
                mav2.MAV_TYPE_GCS, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE
            )
            self._mav.timesync_send(0, time.monotonic_ns())
            if self._link_state == LinkState.CONNECTED:
                self._emit_link(LinkState.CONNECTED, self._radio_detail())
            self._win_rx = self._win_lost = 0
            await asyncio.sleep(1.0)

    async def _request_streams(self) -> None:
        rate = self._plan.pose_hz
        self._requested_pose_hz = rate
        slow = self.options.battery_rate_hz
        wanted = [
            (mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate),
            (mav2.MAVLINK_MSG_ID_ATTITUDE, rate),
            (mav2.MAVLINK_MSG_ID_SYS_STATUS, slow),
            (mav2.MAVLINK_MSG_ID_BATTERY_STATUS, slow),
            (mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, max(slow, 5.0)),
        ]
        for msg_id, hz in wanted:
            try:
                await self._command(mav2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            except DeviceError as exc:
                log.warning("%s: stream request for message %d: %s", self.name, msg_id, exc)

    async def _stream_loop(self) -> None:
        """Stream setpoints at the planned rate and watch link health until the heartbeat stops."""
        next_t = self._clock()
        while True:
            dt = 1.0 / self.setpoint_rate_hz
            now = self._clock()
            if now - self._last_hb > self.options.heartbeat_timeout:
                log.warning("%s: no heartbeat for %.1f s", self.name, now - self._last_hb)
                return
            if (
                self._link_state == LinkState.CONNECTED
                and self._pose is not None
                and now - self._last_pose_rx > self.options.stale_timeout
            ):
                self._emit_link(LinkState.STALE, "pose stream stopped")
            if self._streaming:
                self._send_target(dt)
            next_t += dt
            delay = next_t - self._clock()
            if delay < -dt:  # fell behind: do not burst
                next_t = self._clock()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    def _send_target(self, dt: float) -> None:
        if self._target is None:
            return
        if self._cmd_pos is None:
            self._cmd_pos = self._pose.position if self._pose is not None else self._target
        step = self.options.max_speed * dt
        delta = [t - c for t, c in zip(self._target, self._cmd_pos, strict=True)]
        dist = math.sqrt(sum(d * d for d in delta))
        if dist > step:
            self._cmd_pos = tuple(
                c + d * step / dist for c, d in zip(self._cmd_pos, delta, strict=True)
            )  # type: ignore[assignment]
        else:
            self._cmd_pos = self._target
        x, y, z = self._cmd_pos
        n, e, d = enu_to_ned((x, y, z + self._jump_dz))
        if self._target_yaw is None:
            mask, yaw = MASK_POSITION_ONLY, 0.0
        else:
            mask, yaw = MASK_POSITION_YAW, yaw_enu_to_ned(self._target_yaw)
        # NED down velocity, only within the phase's time: a late wake-up of jump() (a busy
        # loop) then holds the hop's height instead of climbing on at the feed-forward speed
        vd = -self._jump_vz if self._clock() < self._jump_ff_until else 0.0
        if vd:
            mask &= ~MASK_VELOCITY_BITS
        self._mav.set_position_target_local_ned_send(
            int(self._clock() * 1000) & 0xFFFFFFFF,
            self._sysid,
            self._compid,
            mav2.MAV_FRAME_LOCAL_NED,
            mask,
            n,
            e,
            d,
            0,
            0,
            vd,
            0,
            0,
            0,
            yaw,
            0,
        )
        self._stats["setpoints_sent"] += 1

    # --------------------------------------------------------------- commands
    def _require_link(self) -> None:
        if not self._connected.is_set() or self._writer.transport is None:
            raise DeviceError(f"{self.name}: not connected")

    async def _command(self, cmd: int, *params: float) -> None:
        """Send COMMAND_LONG, retransmitting until acknowledged; a refusal raises DeviceError."""
        self._require_link()
        p = list(params) + [0.0] * (7 - len(params))
        async with self._cmd_lock:
            fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
            self._pending[cmd] = fut
            try:
                for attempt in range(self.options.command_retries + 1):
                    self._require_link()
                    self._mav.command_long_send(self._sysid, self._compid, cmd, attempt, *p)
                    try:
                        result = await asyncio.wait_for(
                            asyncio.shield(fut), self.options.ack_timeout
                        )
                        break
                    except TimeoutError:
                        log.debug(
                            "%s: no ack for %s (attempt %d)", self.name, command_name(cmd), attempt
                        )
                else:
                    raise DeviceTimeout(f"{self.name}: no COMMAND_ACK for {command_name(cmd)}")
            finally:
                self._pending.pop(cmd, None)
        if result != mav2.MAV_RESULT_ACCEPTED:
            raise DeviceError(f"{self.name}: {command_name(cmd)} refused: {result_name(result)}")

    async def set_mode(self, mode: str) -> None:
        """Switch flight mode with MAV_CMD_DO_SET_MODE, by pymavlink's mode name.

        ArduPilot names from the table for the heartbeat's vehicle type
        (mavutil.mode_mapping_byname: Copter "GUIDED", "LAND", ...; Plane "QLAND", ...),
        PX4 names as in mavutil.px4_map ("OFFBOARD", "LAND", "LOITER", ...).
        """
        if self._autopilot == "px4":
            if mode not in mavutil.px4_map:
                raise DeviceError(f"{self.name}: PX4 has no mode {mode!r}")
            base, main, sub = mavutil.px4_map[mode]
            await self._command(mav2.MAV_CMD_DO_SET_MODE, base, main, sub)
            return
        table = mavutil.mode_mapping_byname(self._mav_type) if self._mav_type is not None else None
        if table is None:
            raise DeviceError(
                f"{self.name}: no ArduPilot mode table for vehicle type {type_name(self._mav_type)}"
            )
        if mode not in table:
            raise DeviceError(
                f"{self.name}: ArduPilot {type_name(self._mav_type)} has no mode {mode!r}"
            )
        await self._command(
            mav2.MAV_CMD_DO_SET_MODE, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, table[mode]
        )

    async def _confirm_mode(self, mode: str, timeout: float) -> None:
        """Switch to `mode` until the vehicle confirms it by COMMAND_ACK or by its heartbeat.

        A lost command is sent again (set_mode's retries, then again until `timeout`); a lost
        ack is made up for by the heartbeat's custom_mode. A refusal raises at once.
        """
        deadline = self._clock() + timeout
        while True:
            attempt = asyncio.ensure_future(self.set_mode(mode))
            try:
                while not attempt.done():
                    if self.mode == mode:
                        return
                    await asyncio.sleep(0.02)
                try:
                    attempt.result()
                    return
                except DeviceTimeout:
                    if self.mode == mode:
                        return
                    if self._clock() > deadline:
                        raise DeviceTimeout(
                            f"{self.name}: {mode} not confirmed in {timeout:.0f} s "
                            "(no COMMAND_ACK, heartbeat still says "
                            f"{self.mode}); try again or take over by RC"
                        ) from None
                    log.warning("%s: %s not acknowledged; sending it again", self.name, mode)
            finally:
                if not attempt.done():
                    attempt.cancel()
                    with contextlib.suppress(asyncio.CancelledError, DeviceError):
                        await attempt

    async def _arm(self) -> None:
        await self._command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    async def _wait_pose(self, timeout: float = 2.0) -> Pose:
        if self._pose is None:
            self._pose_event.clear()
            try:
                await asyncio.wait_for(self._pose_event.wait(), timeout)
            except TimeoutError:
                raise DeviceTimeout(f"{self.name}: no LOCAL_POSITION_NED") from None
        assert self._pose is not None
        return self._pose

    async def _wait_until(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = self._clock() + timeout
        while not cond():
            self._require_link()
            if self._clock() > deadline:
                raise DeviceTimeout(f"{self.name}: {what} not reached in {timeout:.0f} s")
            await asyncio.sleep(0.02)

    async def takeoff_default(self) -> None:
        """Take off to the configured `takeoff_height`."""
        await self.takeoff(self.options.takeoff_height)

    async def takeoff(self, height: float) -> None:
        """Take off to `height` m above the local origin and hold there under setpoint control.

        Also the way to take control back of a vehicle already flying (after a link loss the
        driver stops streaming and the autopilot holds or runs its failsafe).
        """
        if not self._connected.is_set():  # a takeoff asked for at start-up waits for the link
            try:
                await asyncio.wait_for(self._connected.wait(), self.options.connect_timeout)
            except TimeoutError:
                raise DeviceError(f"{self.name}: not connected") from None
        self._require_link()
        self._check_airframe()
        pose = await self._wait_pose()
        x, y, _ = pose.position
        self._jump_dz = 0.0
        self._landing = False
        try:
            if self._autopilot == "px4":
                self._target, self._target_yaw, self._cmd_pos = (x, y, height), None, None
                self._streaming = True
                await asyncio.sleep(self.options.offboard_prestream_s)
                await self.set_mode("OFFBOARD")
                await self._arm()
            else:
                await self.set_mode("GUIDED")
                if self._landed_state == mav2.MAV_LANDED_STATE_IN_AIR:  # already up: take control
                    self._target, self._target_yaw, self._cmd_pos = (x, y, height), None, None
                    self._streaming = True
                else:
                    await self._arm()
                    await self._command(mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, height)
            self._emergency = False
            await self._wait_until(
                lambda: self._pose is not None and self._pose.position[2] >= 0.9 * height,
                self.options.takeoff_timeout,
                "takeoff height",
            )
        except BaseException:
            self._streaming = False
            raise
        self._target, self._target_yaw, self._cmd_pos = (x, y, height), None, None
        self._streaming = True

    async def land(self) -> None:
        """Switch to the autopilot's land mode, holding position until it is confirmed, and
        wait until landed.

        While the mode change is unconfirmed the setpoint stream goes on holding the current
        position: on PX4 a stream that stops for COM_OF_LOSS_T hands the vehicle to the
        offboard-loss failsafe instead of the landing. If the land is never confirmed the hold
        goes on (the vehicle is still under control) and DeviceTimeout says so.
        """
        self._require_link()
        self._check_airframe()
        if self._streaming:
            self._landing = True  # send_setpoint is ignored from now on
            hold = self._pose.position if self._pose is not None else self._cmd_pos
            self._target, self._cmd_pos = hold, hold
        try:
            await self._confirm_mode("LAND", self.options.land_timeout)
        except BaseException:
            self._landing = False
            raise
        self._streaming = self._landing = False
        await self._wait_until(
            lambda: not self._armed or self._landed_state == mav2.MAV_LANDED_STATE_ON_GROUND,
            self.options.land_timeout,
            "landing",
        )

    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Latest target wins; the stream loop sends it at the planned rate while flying."""
        if not self._streaming or self._landing:
            self._stats["setpoints_ignored"] += 1
            return
        self._target = tuple(float(v) for v in setpoint.position)  # type: ignore[assignment]
        self._target_yaw = setpoint.yaw

    def send_external_pose(self, pose: Pose) -> None:
        """Send one motion-capture pose as VISION_POSITION_ESTIMATE (see the module
        docstring); never blocks. Dropped, and counted in `stats`, when the link is down, the
        pose is stale or non-finite, or the rate budget has no room."""
        gate = self._ext_gate
        if not self._ext_active:  # plan the link for them from now on, connected or not
            self._ext_active = True
            self._replan()
        if not self._connected.is_set() or self._writer.transport is None:
            gate.counts["in"] += 1
            gate.counts["no_link"] += 1
            return
        q = getattr(pose, "orientation", None)
        if not all(math.isfinite(v) for v in (*pose.position, pose.yaw, pose.t, *(q or ()))):
            gate.counts["in"] += 1
            gate.counts["nonfinite"] += 1
            return
        if self._plan.vision_hz > 0:  # the link's share, at most external_pose_rate_hz
            gate.period = 1.0 / self._plan.vision_hz
        if not gate.admit(pose.t, self._clock()):
            return
        n, e, d = enu_to_ned(pose.position)
        roll, pitch, yaw = attitude_enu_to_ned(q, pose.yaw)
        covariance = [math.nan] + [0.0] * 20  # unknown: the autopilot's own noise parameters
        self._mav.vision_position_estimate_send(
            max(0, int(pose.t * 1e6)), n, e, d, roll, pitch, yaw, covariance, 0
        )
        gate.counts["sent"] += 1

    async def hover(self) -> None:
        """Hold the current position (a new send_setpoint moves on again).

        A vehicle already in the air that this driver does not control yet (a restarted
        daemon, a link that came back) is taken over at its current position.
        """
        # pointd faults (issue 6): adopt an airborne vehicle in hover, never a takeoff climb.
        if not self._streaming and self.flight_state == FlightState.FLYING:
            await self._take_over((await self._wait_pose()).position)
            return
        if not self._streaming or self._pose is None:
            raise DeviceError(f"{self.name}: cannot hover, not flying under driver control")
        self._target = self._pose.position
        self._cmd_pos = self._target

    async def _take_over(self, position: Vec3) -> None:
        """Hold `position` under setpoint control: stream it, then GUIDED / OFFBOARD (no arming)."""
        self._check_airframe()
        self._landing = False
        self._target, self._target_yaw, self._cmd_pos = tuple(position), None, None
        self._streaming = True
        try:
            if self._autopilot == "px4":
                await asyncio.sleep(self.options.offboard_prestream_s)  # PX4 wants a stream first
                await self.set_mode("OFFBOARD")
            elif self.mode != "GUIDED":
                await self.set_mode("GUIDED")
        except BaseException:
            self._streaming = False
            raise

    async def jump(self) -> None:
        """Hop `jump_height` up within `jump_up_s`, then back down over `jump_down_s`.

        Position targets carry a velocity feed-forward (height / phase time) during the hop:
        with a position step alone an autopilot's position controller would barely move in
        0.15 s. Afterwards the stream is position-only again.
        """
        if not self._streaming:
            raise DeviceError(f"{self.name}: cannot jump, not flying under driver control")
        h, up, down = self.options.jump_height, self.options.jump_up_s, self.options.jump_down_s
        try:
            self._jump_ff_until = self._clock() + up
            self._jump_dz, self._jump_vz = h, h / up
            await asyncio.sleep(up)
            self._jump_ff_until = self._clock() + down
            self._jump_dz, self._jump_vz = 0.0, -h / down
            await asyncio.sleep(down)
        finally:
            self._jump_dz = self._jump_vz = 0.0

    async def set_led(self, led: Led) -> None:
        """MAVLink vehicles here have no LED: a no-op, logged once."""
        if not self._led_logged:
            log.info("%s: MAVLink vehicle has no LED; set_led is a no-op", self.name)
            self._led_logged = True

    async def emergency_stop(self) -> None:
        """Force-disarm (motors off, even in the air); if refused, land now."""
        self._require_link()
        self._streaming = False
        try:
            await self._command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM_MAGIC)
        except DeviceError as exc:
            log.error("%s: force disarm failed (%s); landing", self.name, exc)
            await self.set_mode("LAND")
            return
        self._emergency = True
        self._update_flight()

    async def reset_emergency(self) -> None:
        """Forget our emergency stop: the force-disarmed vehicle reports its own landed state
        again, and the next take-off arms it (MAV_CMD_COMPONENT_ARM_DISARM)."""
        self._emergency = False
        self._update_flight()


def create_robot(cfg: dict, **kw: Any) -> MavlinkRobot:
    """Build a MAVLink robot from its ``[[robots]]`` table (see the module docstring)."""
    return MavlinkRobot(MavlinkOptions.from_config(cfg), **kw)


__all__ = [
    "MavlinkOptions",
    "MavlinkRobot",
    "ClockMap",
    "create_robot",
    "attitude_enu_to_ned",
    "enu_to_ned",
    "ned_to_enu",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "load_signing_key",
]
