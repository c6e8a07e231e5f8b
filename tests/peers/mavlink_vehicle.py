"""A MAVLink 2 vehicle on UDP loopback, with ArduPilot and PX4 behaviour where they differ.

It listens on 127.0.0.1 (a free port unless given) and answers whoever talks
to it, like an autopilot's UDP telemetry port (or, with ``transport="tcp"``,
accepts one TCP client like SITL's port 5760; with ``transport="pty"`` it is the
far end of a pseudo-terminal, a serial port at ``serial_baud`` to the driver). pymavlink is the codec; the
vehicle is a point mass under an autopilot-like position controller (P gain on
position to a velocity, plus the target's velocity feed-forward when given,
limited in speed and acceleration), so it lags and smooths a jittery target
like a real copter instead of copying it.

Behaviour:
- Heartbeat at 1 Hz with the flavour's autopilot id, the airframe's MAV_TYPE
  and custom_mode encoding. ArduPilot numbers its modes per vehicle, so
  ``vehicle`` picks the table: "copter" (MAV_TYPE_QUADROTOR, ArduCopter/mode.h:
  GUIDED 4, LAND 9), "quadplane" (MAV_TYPE_VTOL_QUADROTOR) and "plane"
  (MAV_TYPE_FIXED_WING, ArduPlane/mode.h: ACRO 4, GUIDED 15, QLAND 20), "rover"
  (MAV_TYPE_GROUND_ROVER, Rover/mode.h: HOLD 4, GUIDED 15). The tables below
  are transcribed from those enums in ArduPilot/ardupilot (not taken from
  pymavlink, which the driver uses, so the two are checked against each other).
  PX4 puts main/sub mode in bytes 2 and 3 (px4_custom_mode.h) for every type.
- SET_MESSAGE_INTERVAL streams LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS,
  BATTERY_STATUS and EXTENDED_SYS_STATE at the requested interval.
- Commands are acknowledged: DO_SET_MODE, ARM/DISARM (refused while the
  simulated pre-arm check fails; in-air disarm needs the force magic),
  NAV_TAKEOFF (ArduPilot: GUIDED and armed; above the fence altitude refused),
  NAV_LAND; unknown commands get MAV_RESULT_UNSUPPORTED.
- ArduPilot takes position targets only in GUIDED and rejects targets outside
  the fence; PX4 refuses OFFBOARD unless setpoints have streamed (> 2 Hz).
- PX4 offboard loss: in OFFBOARD, no setpoint for ``offboard_loss_timeout`` s
  (COM_OF_LOSS_T, default 1.0 s in PX4-Autopilot's
  src/modules/commander/commander_params.yaml) triggers the offboard-loss
  action (COM_OBL_RC_ACT default 0: Position mode, failsafe.cpp
  fromOffboardLossActParam); here Position mode without sticks holds position.
- GCS-loss failsafe: no GCS heartbeat for `gcs_timeout` s while flying -> LAND
  (ArduPilot) or RTL (PX4: back over home, then land).
- External navigation (motion capture): VISION_POSITION_ESTIMATE is decoded as both
  autopilots do (ArduPilot/ardupilot libraries/GCS_MAVLink/GCS_Common.cpp
  handle_vision_position_estimate -> handle_common_vision_position_estimate_data ->
  AP_VisualOdom; PX4-Autopilot src/modules/mavlink/mavlink_receiver.cpp
  handle_message_vision_position_estimate -> vehicle_visual_odometry): x, y, z in the local
  NED frame, roll / pitch / yaw the body's (FRD) Euler angles, usec the sender's time,
  covariance (21, upper-right triangle; NaN first: unknown) and reset_counter from the
  MAVLink 2 extension fields; `request_timesync()` and `sync_stamp_us()` map the usec to the
  autopilot's clock as PX4's Timesync does. Each is recorded as a `VisionRx` in `vision` (the vehicle's
  own estimate is not changed: a real one fuses it only when configured for it,
  EK3_SRC1_POSXY = 6 / EKF2_EV_CTRL).
- Signing: with a key, outgoing frames are signed and unsigned incoming ones
  are dropped (so unsigned commands are never acted on or acknowledged).
- Faults: `go_silent()` cuts the link both ways; `send_malformed(n)` sends junk;
  `lose_commands(cmd, n)` loses the next n COMMAND_LONGs of a kind on the way
  up, `lose_acks(cmd, n)` acts on them but loses their COMMAND_ACKs.
- ``radio=SikRadio()`` puts a pair of SiK telemetry radios between the GCS and
  the vehicle (see `SikRadio`): bandwidth shared by both directions, the
  radios' buffers, and RADIO_STATUS from system 51, component 68 to both ends.
  The vehicle throttles its streams on its radio's txbuf as its firmware does
  (ArduPilot: GCS_Common.cpp handle_radio_status, stream_slowdown_ms;
  PX4: mavlink_main.cpp update_radio_status, a rate multiplier).

Run alone: ``python -m tests.peers.mavlink_vehicle --autopilot px4 [--sik]`` prints its port.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import random
import select
import signal
import socket
import threading
import time
from collections import deque
from typing import NamedTuple

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

log = logging.getLogger(__name__)

# ArduPilot mode numbers per vehicle, transcribed from each vehicle's `enum Number` in
# ArduPilot/ardupilot: ArduCopter/mode.h, ArduPlane/mode.h (the Q modes are the QuadPlane's),
# Rover/mode.h. Names are spelt as pymavlink's tables spell them.
COPTER_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15,
    "POSHOLD": 16, "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
}  # fmt: skip
PLANE_MODES = {
    "MANUAL": 0, "CIRCLE": 1, "STABILIZE": 2, "TRAINING": 3, "ACRO": 4, "FBWA": 5, "FBWB": 6,
    "CRUISE": 7, "AUTOTUNE": 8, "AUTO": 10, "RTL": 11, "LOITER": 12, "TAKEOFF": 13,
    "AVOID_ADSB": 14, "GUIDED": 15, "INITIALISING": 16, "QSTABILIZE": 17, "QHOVER": 18,
    "QLOITER": 19, "QLAND": 20, "QRTL": 21, "QAUTOTUNE": 22, "QACRO": 23, "THERMAL": 24,
}  # fmt: skip
ROVER_MODES = {
    "MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "FOLLOW": 6, "SIMPLE": 7,
    "AUTO": 10, "RTL": 11, "SMART_RTL": 12, "GUIDED": 15, "INITIALISING": 16,
}  # fmt: skip
# vehicle -> (heartbeat MAV_TYPE, ArduPilot mode table, ArduPilot's mode at boot)
VEHICLES = {
    "copter": (mav2.MAV_TYPE_QUADROTOR, COPTER_MODES, "STABILIZE"),
    "quadplane": (mav2.MAV_TYPE_VTOL_QUADROTOR, PLANE_MODES, "MANUAL"),
    "plane": (mav2.MAV_TYPE_FIXED_WING, PLANE_MODES, "MANUAL"),
    "rover": (mav2.MAV_TYPE_GROUND_ROVER, ROVER_MODES, "MANUAL"),
}
RADIO_SYSID, RADIO_COMPID = ord("3"), ord("D")  # SiK's RADIO_SOURCE_SYSTEM/COMPONENT: 51, 68
STREAMABLE = {
    mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mav2.MAVLINK_MSG_ID_ATTITUDE,
    mav2.MAVLINK_MSG_ID_SYS_STATUS,
    mav2.MAVLINK_MSG_ID_BATTERY_STATUS,
    mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
}


def px4_custom_mode(name: str) -> int:
    """PX4's custom_mode for a pymavlink mode name: main mode in byte 2, sub mode in byte 3."""
    _, main, sub = mavutil.px4_map[name]
    return (main << 16) | (sub << 24)


class SikRadio:
    """A pair of SiK telemetry radios (GCS side and vehicle side), after ArduPilot/SiK's firmware.

    - Air time (Firmware/radio/tdm.c, tdm_init): ``ticks_per_byte = (8 + 8e6/air_rate)/16 + 1``
      ticks of 16 us, a packet costs ``packet_latency = 13*ticks_per_byte + 13`` ticks plus its
      bytes (Golay ECC doubles the byte cost, adds 4 bytes, halves the packet), each radio's
      transmit window holds 3 full packets (capped by MAX_WINDOW, 131 ms by default), and a
      silence of 2 packet latencies follows each window. The two radios take turns; a radio
      with nothing to send yields its window to the other. At the default AIR_SPEED of 64
      (parameters.c) that is 750 bytes per 114 ms window, a 237 ms round: about 3.2 kB/s each
      way while both have data, 6.3 kB/s in all.
    - Buffers (serial.c): each radio queues what its serial port receives in a 1850-byte rx
      buffer (boards other than the Si1030) until air time comes; bytes that do not fit are
      dropped (``serial_rx_overflow``). Here whole frames are dropped and counted.
    - RADIO_STATUS (mavlink.c, MAVLink_report; packet.c spots the heartbeat): once per MAVLink
      heartbeat a radio sees on its serial port, it writes RADIO_STATUS back to that port from
      system 51 ('3'), component 68 ('D'), unsigned, in the MAVLink version of the heartbeat.
      ``txbuf`` is that radio's free rx-buffer space in percent (serial_read_space), ``rssi`` and
      ``noise`` its own averaged RSSI-register readings and ``remrssi``/``remnoise`` the other
      radio's, in the radio's units: dBm = raw / 1.9 - 127 (SiK documentation; the Si1000
      datasheet's RSSI curve). ``rxerrors`` and ``fixed`` count receive errors and ECC fixes.
    """

    RX_BUFFER = 1850
    ROUND_TICK_S = 16e-6

    def __init__(
        self,
        air_speed_kbps: int = 64,
        *,
        ecc: bool = False,
        max_window_ms: int = 131,
        rssi: int = 160,
        remrssi: int = 150,
        noise: int = 50,
        remnoise: int = 55,
    ) -> None:
        tpb = (8 + 8_000_000 // (air_speed_kbps * 1000)) // 16 + 1
        latency = 13 * tpb + 13
        max_packet = 250  # MAX_PACKET_LENGTH 252 less the 2-byte trailer
        if ecc:
            max_packet = 252 // 2 - 8
            tpb *= 2
            latency += 4 * tpb
        window = min(3 * (latency + max_packet * tpb), max_window_ms * 62, 0x1FFF)
        self.window_s = window * self.ROUND_TICK_S
        self.silence_s = 2 * latency * self.ROUND_TICK_S
        self.byte_s = tpb * self.ROUND_TICK_S
        self.packet_s = latency * self.ROUND_TICK_S
        self.max_packet = max_packet
        self.rssi, self.remrssi, self.noise, self.remnoise = rssi, remrssi, noise, remnoise
        # per direction: queued frames [(frame, time queued)], bytes queued, bytes dropped
        self.up: deque[tuple[bytes, float]] = deque()
        self.down: deque[tuple[bytes, float]] = deque()
        self.queued = {"up": 0, "down": 0}
        self.dropped = {"up": 0, "down": 0}
        self.delays: dict[str, list[float]] = {"up": [], "down": []}
        self._sent_of_head = {"up": 0.0, "down": 0.0}  # bytes of the head frame already on air
        self._t0: float | None = None
        self._last: float | None = None
        self._status_to_gcs = self._status_to_vehicle = False
        self._enc_gcs = mav2.MAVLink(None, RADIO_SYSID, RADIO_COMPID)
        self._enc_vehicle = mav2.MAVLink(None, RADIO_SYSID, RADIO_COMPID)

    def per_direction_bytes_s(self) -> float:
        """Payload bytes per second one way while both radios have data to send."""
        per_window = self.window_s / self.byte_s * self._efficiency()
        return per_window / (2 * (self.window_s + self.silence_s))

    def summary(self) -> dict[str, object]:
        """Bytes dropped and queueing delay (median, 95th percentile, max, s) per direction."""
        out: dict[str, object] = {"dropped_bytes": dict(self.dropped)}
        for d, xs in self.delays.items():
            ys = sorted(xs)
            out[f"{d}_delay_s"] = (
                {
                    "median": ys[len(ys) // 2],
                    "p95": ys[int(0.95 * (len(ys) - 1))],
                    "max": ys[-1],
                    "frames": len(ys),
                }
                if ys
                else None
            )
        return out

    def txbuf(self, direction: str) -> int:
        """The free rx-buffer percentage the radio feeding `direction` reports."""
        space = self.RX_BUFFER - self.queued[direction]
        return (100 * (space // 8)) // (self.RX_BUFFER // 8)

    @staticmethod
    def _is_heartbeat(data: bytes) -> bool:
        # packet.c: a MAVLink 2 frame with message id 0 (bytes 7-9) is a heartbeat
        return len(data) >= 10 and data[0] == 0xFD and data[7:10] == b"\0\0\0"

    def _queue(self, direction: str, data: bytes, now: float) -> None:
        if self.queued[direction] + len(data) > self.RX_BUFFER:
            self.dropped[direction] += len(data)
            return
        (self.up if direction == "up" else self.down).append((data, now))
        self.queued[direction] += len(data)

    def from_gcs(self, data: bytes, now: float) -> None:
        """Bytes the GCS wrote to its radio's serial port."""
        if self._is_heartbeat(data):
            self._status_to_gcs = True
        self._queue("up", data, now)

    def from_vehicle(self, data: bytes, now: float) -> None:
        """Bytes the autopilot wrote to its radio's serial port."""
        if self._is_heartbeat(data):
            self._status_to_vehicle = True
        self._queue("down", data, now)

    def _status(self, enc: mav2.MAVLink, local: str) -> bytes:
        rssi, noise = (self.rssi, self.noise) if local == "up" else (self.remrssi, self.remnoise)
        rem, remn = (self.remrssi, self.remnoise) if local == "up" else (self.rssi, self.noise)
        msg = enc.radio_status_encode(rssi, rem, self.txbuf(local), noise, remn, 0, 0)
        return bytes(msg.pack(enc))

    def pump(self, now: float) -> tuple[list[bytes], list[bytes]]:
        """Advance air time to `now`: (bytes for the vehicle's port, bytes for the GCS's port)."""
        to_vehicle: list[bytes] = []
        to_gcs: list[bytes] = []
        if self._status_to_gcs:  # written straight back to the GCS's serial port
            self._status_to_gcs = False
            to_gcs.append(self._status(self._enc_gcs, "up"))
        if self._status_to_vehicle:
            self._status_to_vehicle = False
            to_vehicle.append(self._status(self._enc_vehicle, "down"))
        if self._t0 is None:
            self._t0 = self._last = now
            return to_vehicle, to_gcs
        assert self._last is not None
        rel, stop_at = self._last - self._t0, now - self._t0
        self._last = now
        w, q = self.window_s, self.silence_s
        round_s = 2 * (w + q)
        while rel < stop_at:  # walk the TDM round: GCS window, silence, vehicle window, silence
            base = math.floor(rel / round_s) * round_s
            slots = (("up", base, base + w), ("down", base + w + q, base + 2 * w + q))
            slot = next((sl for sl in slots if rel < sl[2]), None)
            if slot is None:  # the silence closing the round
                rel = max(base + round_s, math.nextafter(rel, math.inf))
                continue
            owner, start, stop = slot
            if rel < start:  # a silence
                rel = min(start, stop_at)
                continue
            end = min(stop, stop_at)
            other = "down" if owner == "up" else "up"
            talker = owner if self.queued[owner] else other  # an idle radio yields its window
            if self.queued[talker]:
                out = to_vehicle if talker == "up" else to_gcs
                budget = (end - rel) / self.byte_s * self._efficiency()
                self._send(talker, budget, self._t0 + end, out)
            rel = max(end, math.nextafter(rel, math.inf))
        return to_vehicle, to_gcs

    def _efficiency(self) -> float:
        return self.max_packet * self.byte_s / (self.packet_s + self.max_packet * self.byte_s)

    def _send(self, direction: str, budget: float, now: float, out: list[bytes]) -> None:
        q = self.up if direction == "up" else self.down
        while q and budget > 0:
            data, t_in = q[0]
            need = len(data) - self._sent_of_head[direction]
            if need > budget:
                self._sent_of_head[direction] += budget
                return
            budget -= need
            q.popleft()
            self._sent_of_head[direction] = 0.0
            self.queued[direction] -= len(data)
            self.delays[direction].append(now - t_in)
            out.append(data)


class _Out:
    def __init__(self, vehicle: MavlinkVehicle) -> None:
        self.vehicle = vehicle

    def write(self, buf: bytes) -> None:
        self.vehicle._tx(bytes(buf))


class VisionRx(NamedTuple):
    """One VISION_POSITION_ESTIMATE as the autopilot decodes it."""

    t: float  # time.monotonic() at arrival
    usec: int
    position_ned: tuple[float, float, float]
    rpy: tuple[float, float, float]  # roll, pitch, yaw (rad), NED / FRD
    covariance: tuple[float, ...]
    reset_counter: int


class MavlinkVehicle:
    """An emulated ArduPilot or PX4 vehicle (a multicopter unless `vehicle` says otherwise)."""

    def __init__(
        self,
        autopilot: str = "ardupilot",
        *,
        port: int = 0,
        signing_key: bytes | None = None,
        gcs_timeout: float = 5.0,
        max_speed: float = 3.0,
        pos_gain: float = 3.0,
        max_accel: float = 4.0,
        climb_rate: float = 2.0,
        land_speed: float = 2.0,
        fence_alt: float = 20.0,
        fence_radius: float = 50.0,
        system_id: int = 1,
        rate: float = 200.0,
        send_to: tuple[str, int] | None = None,
        transport: str = "udp",
        vehicle: str = "copter",
        radio: SikRadio | None = None,
        offboard_loss_timeout: float = 1.0,
        serial_baud: int = 57600,
    ) -> None:
        if autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot: {autopilot!r}")
        if vehicle not in VEHICLES:
            raise ValueError(f"vehicle: {vehicle!r}")
        self.autopilot = autopilot
        self.vehicle = vehicle
        self.mav_type, self.modes, boot_mode = VEHICLES[vehicle]
        self.radio = radio
        self.offboard_loss_timeout = offboard_loss_timeout
        self.stream_slowdown_s = 0.0  # ArduPilot: added to every stream interval
        self.rate_mult = 1.0  # PX4: multiplies every stream rate
        self._lose_commands: dict[int, int] = {}
        self._lose_acks: dict[int, int] = {}
        self.lost_commands = 0
        self.lost_acks = 0
        self.gcs_timeout = gcs_timeout
        self.max_speed = max_speed
        self.pos_gain = pos_gain
        self.max_accel = max_accel
        self.climb_rate = climb_rate
        self.land_speed = land_speed
        self.fence_alt = fence_alt
        self.fence_radius = fence_radius
        self.prearm_ok = True
        self.rate = rate
        if transport not in ("udp", "tcp", "pty"):
            raise ValueError(f"transport: {transport!r}")
        self.transport = transport
        self.serial_baud = serial_baud
        self._pty: tuple[int, int] | None = None
        if transport == "pty":
            import tty

            master, slave = os.openpty()
            tty.setraw(slave)  # no echo or line editing before the driver opens it
            os.set_blocking(master, False)  # nobody reading: drop, do not stall the vehicle
            self._pty = (master, slave)
            self.port = master
        else:
            kind = socket.SOCK_DGRAM if transport == "udp" else socket.SOCK_STREAM
            self._sock = socket.socket(socket.AF_INET, kind)
            self._sock.bind(("127.0.0.1", port))
            if transport == "tcp":
                self._sock.listen(1)
            self._sock.settimeout(1.0 / rate)
            self.port = self._sock.getsockname()[1]
        self._client: socket.socket | None = None  # the TCP connection, if any
        self.tcp_chunk = 0  # > 0: write TCP data in pieces this big
        self._mav = mav2.MAVLink(_Out(self), system_id, mav2.MAV_COMP_ID_AUTOPILOT1)
        self._mav.robust_parsing = True
        if signing_key is not None:
            sig = self._mav.signing
            sig.secret_key = signing_key
            sig.sign_outgoing = True
            sig.link_id = 1
            sig.timestamp = int((time.time() - 1420070400) * 100_000)
            sig.allow_unsigned_callback = lambda _m, msg_id: (
                msg_id == mav2.MAVLINK_MSG_ID_RADIO_STATUS
            )
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._send_to = send_to  # fixed GCS address (like SITL's --out), else the last sender
        self._gcs: tuple[str, int] | None = send_to
        self.silent = False
        self._t0 = time.monotonic()
        # vehicle state (NED, metres)
        self.position = [0.0, 0.0, 0.0]
        self.velocity = [0.0, 0.0, 0.0]
        self.accel = [0.0, 0.0, 0.0]
        self.target_vel = [0.0, 0.0, 0.0]  # velocity feed-forward of the last target
        self._noise = random.Random(port or 1)  # estimator noise: real fields are never 0
        self.yaw = 0.0
        self.target: list[float] | None = None
        self.armed = False
        self.mode = boot_mode if autopilot == "ardupilot" else "POSCTL"
        self.landed_state = mav2.MAV_LANDED_STATE_ON_GROUND
        self.battery_v = 16.8
        self.intervals: dict[int, float] = {}
        self._next_due: dict[int, float] = {}
        self._last_gcs_hb = -math.inf
        self._setpoint_times: deque[float] = deque(maxlen=100_000)
        self.commands: list[tuple[int, int]] = []  # (command, result)
        self.rejected_unsigned = 0
        self.bad_frames = 0
        self.setpoints_received = 0
        self.failsafe = ""
        self.vision: list[VisionRx] = []
        self._timesync_sent: set[int] = set()
        self.timesync_samples: list[tuple[int, int]] = []  # (round trip ns, offset ns)

    # ------------------------------------------------------------ lifecycle
    @property
    def uri(self) -> str:
        """The driver's connection string for this vehicle."""
        if self.transport == "tcp":
            return f"tcp:127.0.0.1:{self.port}"
        if self._pty is not None:
            return f"{os.ttyname(self._pty[1])}:{self.serial_baud}"
        return f"udpout:127.0.0.1:{self.port}"

    def start(self) -> MavlinkVehicle:
        """Start the vehicle thread."""
        self._thread = threading.Thread(
            target=self._loop, name=f"mavlink-vehicle-{self.port}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the vehicle thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._client is not None:
            self._client.close()
        if self._pty is not None:
            for fd in self._pty:
                os.close(fd)
        else:
            self._sock.close()

    def __enter__(self) -> MavlinkVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------- faults
    def go_silent(self, silent: bool = True) -> None:
        """Cut (or restore) the radio link in both directions."""
        self.silent = silent

    def send_malformed(self, count: int = 3) -> None:
        """Send `count` each of: junk bytes, a frame with a bad CRC, a truncated frame."""
        with self._lock:
            good = self._pack(self._mav.heartbeat_encode(2, 3, 0, 0, 3))
            for i in range(count):
                self._tx(bytes([0x55, 0xAA, i & 0xFF]) * 7)
                bad = bytearray(good)
                bad[-1] ^= 0xFF
                self._tx(bytes(bad))
                self._tx(good[: len(good) // 2])

    def lose_commands(self, command: int, count: int) -> None:
        """Lose the next `count` COMMAND_LONGs with this command id before the vehicle sees them."""
        with self._lock:
            self._lose_commands[command] = count

    def lose_acks(self, command: int, count: int) -> None:
        """Act on the next `count` commands with this id but lose their COMMAND_ACKs."""
        with self._lock:
            self._lose_acks[command] = count

    def _pack(self, msg: mav2.MAVLink_message) -> bytes:
        return bytes(msg.pack(self._mav))

    # ----------------------------------------------------------- telemetry
    def setpoint_rate(self, window: float = 1.0) -> float:
        """Setpoints received per second over the last `window` seconds."""
        now = time.monotonic()
        with self._lock:
            n = sum(1 for t in self._setpoint_times if now - t <= window)
        return n / window

    def setpoint_summary(self) -> dict[str, float]:
        """Setpoints received in total, with the mean rate between the first and the last."""
        with self._lock:
            times = list(self._setpoint_times)
        span = times[-1] - times[0] if len(times) > 1 else 0.0
        return {
            "setpoints": self.setpoints_received,
            "span_s": span,
            "rate_hz": (len(times) - 1) / span if span > 0 else 0.0,
        }

    @property
    def custom_mode(self) -> int:
        """The heartbeat's custom_mode for the current mode."""
        if self.autopilot == "ardupilot":
            return self.modes[self.mode]
        return px4_custom_mode(self.mode)

    def _tx(self, data: bytes) -> None:
        """The vehicle writes bytes toward the GCS (through the radio pair, if any)."""
        if self.silent:
            return
        if self.radio is not None:
            self.radio.from_vehicle(data, time.monotonic())
            return
        self._wire(data)

    def _wire(self, data: bytes) -> None:
        try:
            if self._pty is not None:
                os.write(self._pty[0], data)
            elif self._client is not None:
                step = self.tcp_chunk or len(data)
                for i in range(0, len(data), step):  # small writes split frames across reads
                    self._client.sendall(data[i : i + step])
            elif self._gcs is not None and self.transport == "udp":
                self._sock.sendto(data, self._gcs)
        except OSError as exc:
            log.debug("vehicle send failed: %s", exc)

    def _time_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000)

    # ------------------------------------------------------------- main loop
    def _loop(self) -> None:
        last = time.monotonic()
        next_hb = last
        while not self._stop.is_set():
            try:
                data, addr = self._recv()
            except (TimeoutError, BlockingIOError):
                data, addr = b"", None
            except OSError:
                return
            now = time.monotonic()
            with self._lock:
                if data and not self.silent:
                    self._gcs = self._send_to or addr
                    if self.radio is not None:
                        self.radio.from_gcs(data, now)
                    else:
                        self._receive(data, now)
                if self.radio is not None:
                    up, down = self.radio.pump(now)
                    for frame in up:
                        self._receive(frame, now)
                    for frame in down:
                        if not self.silent:
                            self._wire(frame)
                self._physics(now - last, now)
                last = now
                if now >= next_hb:
                    next_hb = now + 1.0
                    self._send_heartbeat()
                self._send_streams(now)

    def _recv(self) -> tuple[bytes, tuple[str, int] | None]:
        if self._pty is not None:
            ready, _, _ = select.select([self._pty[0]], [], [], 1.0 / self.rate)
            return (os.read(self._pty[0], 4096) if ready else b""), None
        if self.transport == "udp":
            return self._sock.recvfrom(4096)
        if self._client is None:
            client, addr = self._sock.accept()
            client.settimeout(1.0 / self.rate)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._client = client
            return b"", addr
        data = self._client.recv(4096)
        if not data:  # the GCS closed the connection: wait for the next one
            with self._lock:
                self._client.close()
                self._client = None
        return data, None

    def _receive(self, data: bytes, now: float) -> None:
        msgs = self._mav.parse_buffer(data) or []
        if self.transport == "udp" and self._mav.buf_len():
            self._mav.buf = bytearray()
            self._mav.buf_index = 0
            self.bad_frames += 1
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")):
                    self.rejected_unsigned += 1
                else:
                    self.bad_frames += 1
            elif mtype == "HEARTBEAT":
                if msg.type == mav2.MAV_TYPE_GCS:
                    self._last_gcs_hb = now
            elif mtype == "COMMAND_LONG":
                if self._lose_commands.get(msg.command, 0) > 0:
                    self._lose_commands[msg.command] -= 1
                    self.lost_commands += 1
                    continue
                self._command(msg, now)
            elif mtype == "RADIO_STATUS" and msg.get_srcSystem() == RADIO_SYSID:
                self._radio_status(msg.txbuf)
            elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
                self._position_target(msg, now)
            elif mtype == "VISION_POSITION_ESTIMATE":
                self.vision.append(
                    VisionRx(
                        now,
                        msg.usec,
                        (msg.x, msg.y, msg.z),
                        (msg.roll, msg.pitch, msg.yaw),
                        tuple(msg.covariance),
                        msg.reset_counter,
                    )
                )
            elif mtype == "TIMESYNC" and msg.tc1 == 0:
                self._mav.timesync_send(time.monotonic_ns(), msg.ts1)
            elif mtype == "TIMESYNC" and msg.ts1 in self._timesync_sent:
                self._timesync_reply(msg.tc1, msg.ts1)

    def boot_ns(self) -> int:
        """The autopilot's clock: nanoseconds since it booted (PX4's hrt_absolute_time)."""
        return time.monotonic_ns() - int(self._t0 * 1e9)

    def request_timesync(self) -> None:
        """Send a TIMESYNC request (tc1 = 0, ts1 = our clock), as PX4's Timesync does."""
        now = self.boot_ns()
        with self._lock:
            self._timesync_sent.add(now)
            self._mav.timesync_send(0, now)

    def _timesync_reply(self, tc1: int, ts1: int) -> None:
        """PX4 src/lib/timesync/Timesync.cpp update(): offset = (ts1 + now - 2 tc1) / 2, the
        autopilot's clock minus the sender's, and its round trip now - ts1."""
        now = self.boot_ns()
        self._timesync_sent.discard(ts1)
        self.timesync_samples.append((now - ts1, (ts1 + now - 2 * tc1) // 2))

    def sync_stamp_us(self, usec: int) -> int | None:
        """A sender's usec on the autopilot's clock, from the least delayed TIMESYNC sample
        (PX4's sync_stamp(); None before any sample, where PX4 would stamp arrival)."""
        if not self.timesync_samples:
            return None
        _, offset_ns = min(self.timesync_samples)
        return usec + offset_ns // 1000

    def _radio_status(self, txbuf: int) -> None:
        """Throttle the streams on the vehicle radio's free buffer, as each firmware does."""
        if self.autopilot == "ardupilot":  # GCS_Common.cpp, GCS_MAVLINK::handle_radio_status
            slow = self.stream_slowdown_s
            if txbuf < 20 and slow < 2.0:
                slow += 0.06
            elif txbuf < 50 and slow < 2.0:
                slow += 0.02
            elif txbuf > 95 and slow > 0.2:
                slow -= 0.04
            elif txbuf > 90 and slow != 0:
                slow = max(0.0, slow - 0.02)
            self.stream_slowdown_s = slow
        else:  # mavlink_main.cpp, Mavlink::update_radio_status
            if txbuf < 25:
                self.rate_mult *= 0.8
            elif txbuf < 35:
                self.rate_mult *= 0.975
            elif txbuf > 50:
                self.rate_mult *= 1.025
            self.rate_mult = min(1.0, max(0.01, self.rate_mult))

    # -------------------------------------------------------------- commands
    def _ack(self, msg: mav2.MAVLink_command_long_message, result: int) -> None:
        self.commands.append((msg.command, result))
        if self._lose_acks.get(msg.command, 0) > 0:
            self._lose_acks[msg.command] -= 1
            self.lost_acks += 1
            return
        self._mav.command_ack_send(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _flying(self) -> bool:
        return self.landed_state != mav2.MAV_LANDED_STATE_ON_GROUND

    def _command(self, msg: mav2.MAVLink_command_long_message, now: float) -> None:
        r = mav2
        cmd = msg.command
        if cmd == r.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), msg.param2
            if msg_id not in STREAMABLE:
                self._ack(msg, r.MAV_RESULT_DENIED)
                return
            if interval_us < 0:
                self.intervals.pop(msg_id, None)
            else:
                self.intervals[msg_id] = interval_us / 1e6 if interval_us > 0 else 1.0
                self._next_due[msg_id] = now
            self._ack(msg, r.MAV_RESULT_ACCEPTED)
        elif cmd == r.MAV_CMD_DO_SET_MODE:
            self._ack(msg, self._set_mode_cmd(msg, now))
        elif cmd == r.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(msg, self._arm_cmd(msg))
        elif cmd == r.MAV_CMD_NAV_TAKEOFF and self.autopilot == "ardupilot":
            self._ack(msg, self._takeoff_cmd(msg.param7))
        elif cmd == r.MAV_CMD_NAV_LAND:
            self._enter_mode("LAND")
            self._ack(msg, r.MAV_RESULT_ACCEPTED)
        else:
            self._ack(msg, r.MAV_RESULT_UNSUPPORTED)

    def _set_mode_cmd(self, msg: mav2.MAVLink_command_long_message, now: float) -> int:
        if self.autopilot == "ardupilot":
            names = [n for n, num in self.modes.items() if num == int(msg.param2)]
            if not names:
                return mav2.MAV_RESULT_DENIED
            name = names[0]
        else:
            main, sub = int(msg.param2), int(msg.param3)
            names = [n for n, (_, m, s) in mavutil.px4_map.items() if m == main and s == sub]
            if not names:
                return mav2.MAV_RESULT_DENIED
            name = names[0]
            if name == "OFFBOARD" and self._recent_setpoints(now) < 2:
                log.info("PX4: OFFBOARD refused, no setpoint stream")
                return mav2.MAV_RESULT_TEMPORARILY_REJECTED
        self._enter_mode(name)
        return mav2.MAV_RESULT_ACCEPTED

    def _recent_setpoints(self, now: float) -> int:
        return sum(1 for t in self._setpoint_times if now - t <= 1.0)

    def _enter_mode(self, name: str) -> None:
        if name != self.mode:
            log.info("%s: mode %s -> %s", self.autopilot, self.mode, name)
        self.mode = name
        if name in ("LAND", "RTL"):
            if self._flying():
                self.landed_state = (
                    mav2.MAV_LANDED_STATE_LANDING if name == "LAND" else self.landed_state
                )
        if name in ("LOITER", "POSCTL") or (name == "GUIDED" and self.target is None):
            self.target = list(self.position)

    def _arm_cmd(self, msg: mav2.MAVLink_command_long_message) -> int:
        if msg.param1 >= 0.5:
            if self.armed:
                return mav2.MAV_RESULT_ACCEPTED
            if not self.prearm_ok:
                self._mav.statustext_send(
                    mav2.MAV_SEVERITY_CRITICAL, b"PreArm: simulated check failed"
                )
                return (
                    mav2.MAV_RESULT_FAILED
                    if self.autopilot == "ardupilot"
                    else mav2.MAV_RESULT_DENIED
                )
            if (
                self.autopilot == "ardupilot"
                and self.vehicle == "copter"
                and self.mode not in ("GUIDED", "STABILIZE", "LOITER")
            ):
                return mav2.MAV_RESULT_FAILED
            self.armed = True
            self.target = list(self.position) if self.autopilot == "ardupilot" else self.target
            return mav2.MAV_RESULT_ACCEPTED
        if self._flying() and int(msg.param2) != 21196:
            return mav2.MAV_RESULT_FAILED
        self.armed = False
        self.target = None
        return mav2.MAV_RESULT_ACCEPTED

    def _takeoff_cmd(self, alt: float) -> int:
        if self.mode != "GUIDED" or not self.armed or self._flying():
            return mav2.MAV_RESULT_FAILED
        if alt > self.fence_alt:
            return mav2.MAV_RESULT_DENIED
        self.target = [self.position[0], self.position[1], -alt]
        self.landed_state = mav2.MAV_LANDED_STATE_TAKEOFF
        return mav2.MAV_RESULT_ACCEPTED

    def _position_target(
        self, msg: mav2.MAVLink_set_position_target_local_ned_message, now: float
    ) -> None:
        self.setpoints_received += 1
        self._setpoint_times.append(now)
        if msg.type_mask & 0b111:  # position ignored: not a position target
            return
        if msg.coordinate_frame != mav2.MAV_FRAME_LOCAL_NED:
            return
        target = [msg.x, msg.y, msg.z]
        if self.autopilot == "ardupilot":
            if (
                self.mode != "GUIDED"
                or not self.armed
                or self.landed_state == mav2.MAV_LANDED_STATE_TAKEOFF
            ):
                return
            if -msg.z > self.fence_alt or math.hypot(msg.x, msg.y) > self.fence_radius:
                return  # ArduPilot refuses guided destinations outside the fence
        elif self.mode != "OFFBOARD":
            self._px4_pending = target  # streamed before the switch; used on entering OFFBOARD
            return
        self.target = target
        ff = not msg.type_mask & 0b111000  # velocity given: a feed-forward term
        self.target_vel = [msg.vx, msg.vy, msg.vz] if ff else [0.0, 0.0, 0.0]
        if not msg.type_mask & 0x400:  # yaw not ignored
            self.yaw = msg.yaw

    _px4_pending: list[float] | None = None

    # ------------------------------------------------------------- simulation
    def _physics(self, dt: float, now: float) -> None:
        if self.autopilot == "px4" and self.mode == "OFFBOARD":
            if self.target is None and self._px4_pending is not None:
                self.target = self._px4_pending
            last = self._setpoint_times[-1] if self._setpoint_times else -math.inf
            if self.armed and now - last > self.offboard_loss_timeout:
                self.failsafe = "offboard loss"
                self._enter_mode("POSCTL")  # COM_OBL_RC_ACT 0: Position mode
        if self.armed and self._flying() and now - self._last_gcs_hb > self.gcs_timeout:
            self.failsafe = "gcs loss"
            self._enter_mode("LAND" if self.autopilot == "ardupilot" else "RTL")
        if not self.armed:
            self.velocity = [0.0, 0.0, 0.0]
            if self.position[2] < 0:  # disarmed in the air: falls
                self.position[2] = min(0.0, self.position[2] + 5.0 * dt)
            if self.position[2] >= 0:
                self.landed_state = mav2.MAV_LANDED_STATE_ON_GROUND
            return
        if self.mode == "RTL":
            self.target = [0.0, 0.0, self.position[2]]
            if math.hypot(self.position[0], self.position[1]) < 0.1:
                self._enter_mode("LAND")
        if self.mode == "LAND":  # descend at land_speed to the ground
            self.target = [self.position[0], self.position[1], 1.0]
            if self._flying():
                self.landed_state = mav2.MAV_LANDED_STATE_LANDING
        if self.target is None:
            return
        self._move(dt)
        alt = -self.position[2]
        if self.landed_state == mav2.MAV_LANDED_STATE_TAKEOFF and alt >= -self.target[2] - 0.05:
            self.landed_state = mav2.MAV_LANDED_STATE_IN_AIR
        elif self.landed_state == mav2.MAV_LANDED_STATE_ON_GROUND and alt > 0.05:
            self.landed_state = mav2.MAV_LANDED_STATE_TAKEOFF
        elif self.landed_state == mav2.MAV_LANDED_STATE_LANDING and alt <= 0.01:
            self.position[2] = 0.0
            self.landed_state = mav2.MAV_LANDED_STATE_ON_GROUND
            self.armed = False  # both autopilots disarm after landing
            self.target = None
        self.battery_v = max(13.2, self.battery_v - 0.002 * dt)

    def _move(self, dt: float) -> None:
        """A position controller like the autopilots': P on position -> velocity, limited
        in speed (horizontal max_speed, climb/descent rates) and in acceleration."""
        assert self.target is not None
        ff = self.target_vel if self.mode in ("GUIDED", "OFFBOARD") else [0.0, 0.0, 0.0]
        want = [
            self.pos_gain * (t - p) + f
            for t, p, f in zip(self.target, self.position, ff, strict=True)
        ]
        horiz = math.hypot(want[0], want[1])
        if horiz > self.max_speed:
            want[0] *= self.max_speed / horiz
            want[1] *= self.max_speed / horiz
        want[2] = max(-self.climb_rate, min(self.land_speed, want[2]))
        dv = [w - v for w, v in zip(want, self.velocity, strict=True)]
        dv_norm = math.sqrt(sum(d * d for d in dv))
        if dv_norm > self.max_accel * dt:
            dv = [d * self.max_accel * dt / dv_norm for d in dv]
        for i in range(3):
            self.velocity[i] += dv[i]
            self.position[i] += self.velocity[i] * dt
            self.accel[i] = dv[i] / dt if dt > 0 else 0.0
        if self.position[2] > 0.0:  # the ground
            self.position[2] = 0.0
            self.velocity[2] = min(self.velocity[2], 0.0)

    def _send_heartbeat(self) -> None:
        base = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav2.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mav2.MAV_MODE_FLAG_SAFETY_ARMED
        ap = (
            mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
            if self.autopilot == "ardupilot"
            else mav2.MAV_AUTOPILOT_PX4
        )
        status = mav2.MAV_STATE_ACTIVE if self.armed else mav2.MAV_STATE_STANDBY
        if self.failsafe:
            status = mav2.MAV_STATE_CRITICAL
        self._mav.heartbeat_send(self.mav_type, ap, base, self.custom_mode, status)

    def _send_streams(self, now: float) -> None:
        for msg_id, requested in self.intervals.items():
            if now < self._next_due.get(msg_id, 0.0):
                continue
            interval = requested / self.rate_mult + self.stream_slowdown_s
            due = self._next_due.get(msg_id, now) + interval
            self._next_due[msg_id] = due if due > now else now + interval
            self._send_one(msg_id)

    def _send_one(self, msg_id: int) -> None:
        t = self._time_ms()
        x, y, z = self.position
        g = self._noise.gauss
        if msg_id == mav2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            vel = [v + g(0.0, 0.005) for v in self.velocity]
            self._mav.local_position_ned_send(t, x, y, z, *vel)
        elif msg_id == mav2.MAVLINK_MSG_ID_ATTITUDE:
            # a multicopter tilts into its horizontal acceleration (body axes: yaw from north)
            an, ae = self.accel[0], self.accel[1]
            fwd = an * math.cos(self.yaw) + ae * math.sin(self.yaw)
            right = -an * math.sin(self.yaw) + ae * math.cos(self.yaw)
            roll = math.atan2(right, 9.81) + g(0.0, 0.002)
            pitch = -math.atan2(fwd, 9.81) + g(0.0, 0.002)
            rates = [g(0.0, 0.01) for _ in range(3)]
            self._mav.attitude_send(t, roll, pitch, self.yaw, *rates)
        elif msg_id == mav2.MAVLINK_MSG_ID_SYS_STATUS:
            pct = int(max(0.0, min(100.0, (self.battery_v - 13.2) / 3.6 * 100)))
            self._mav.sys_status_send(
                0, 0, 0, 100, int(self.battery_v * 1000), 500, pct, 0, 0, 0, 0, 0, 0
            )
        elif msg_id == mav2.MAVLINK_MSG_ID_BATTERY_STATUS:
            pct = int(max(0.0, min(100.0, (self.battery_v - 13.2) / 3.6 * 100)))
            cell = int(self.battery_v * 250)
            volts = [cell] * 4 + [0xFFFF] * 6
            self._mav.battery_status_send(0, 0, 0, 2500, volts, 500, 100, 10, pct)
        elif msg_id == mav2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._mav.extended_sys_state_send(0, self.landed_state)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main() -> None:
    """Run a vehicle until interrupted (SIGINT/SIGTERM).

    Prints ``{"port": ...}`` once listening and, at exit, a JSON line with the setpoints it
    received (count, first/last arrival, mean rate) for benchmarks.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--signing-key-hex", default=None)
    ap.add_argument("--gcs-timeout", type=float, default=5.0)
    ap.add_argument("--vehicle", choices=sorted(VEHICLES), default="copter")
    ap.add_argument(
        "--sik", type=int, metavar="AIR_KBPS", default=0, help="a SiK radio pair at this AIR_SPEED"
    )
    args = ap.parse_args()
    key = bytes.fromhex(args.signing_key_hex) if args.signing_key_hex else None
    vehicle = MavlinkVehicle(
        args.autopilot,
        port=args.port,
        signing_key=key,
        gcs_timeout=args.gcs_timeout,
        vehicle=args.vehicle,
        radio=SikRadio(args.sik) if args.sik else None,
    )
    signal.signal(signal.SIGTERM, _interrupt)
    print(json.dumps({"port": vehicle.port}), flush=True)
    with vehicle:
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    summary: dict[str, object] = dict(vehicle.setpoint_summary())
    if vehicle.radio is not None:
        summary["radio"] = vehicle.radio.summary()
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
