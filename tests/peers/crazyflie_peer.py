"""A fake Crazyflie that speaks CRTP over cflib's UDP transport (one packet per datagram).

Unmodified cflib connects to it with `udp://127.0.0.1:PORT`. It answers what cflib
asks at connect (link-service source string, platform protocol version, log reset,
log and param TOCs v2 with a CRC so cflib's TOC cache works, memory count, param
reads) and then behaves like the firmware where the driver depends on it:

- log blocks (create v2 / append v2 / start / stop / delete / reset) and periodic log data;
- param read and write (read-only params are not written);
- link-service echo (cflib's latency ping);
- generic commander: position setpoints, stop, notify-setpoint-stop (meta channel);
- legacy RPYT commander (cflib's close_link sends thrust 0: motors off);
- high-level commander: takeoff(2), land(2), go_to(1/2), stop -- ignored while low-level
  setpoints have priority, exactly like the firmware, until notify-setpoint-stop;
- supervisor: state bitfield query, emergency stop (locks; also the deprecated localization-port
  stop), arming (supervisor port and the deprecated platform-port request);
- localization service, external pose (motion capture): EXT_POSITION on channel 0 and
  EXT_POSE (type 8) on the generic channel 1, decoded into `ext_poses` (see below);
- the supervisor watchdog: 500 ms without low-level setpoints -> level out and hold,
  2 s -> motors cut and the vehicle locked until `reset()` (a reboot);
- the supervisor state machine and its `supervisor.info` bits (see below);
- a simple vehicle model that moves toward its targets.

The supervisor follows bitcraze/crazyflie-firmware `src/modules/src/supervisor.c`,
`supervisor_state_machine.c`, `crtp_supervisor.c` and `platformservice.c`:

- is-flying: true while any motor ran above idle thrust in the last
  IS_FLYING_HYSTERESIS_THRESHOLD (2000 ms) -- so the is-flying bit stays set for 2 s after
  the motors stop, and only then does the state go Flying -> Landed;
- arming: motors run only in Ready to fly / Flying / Landed. `require_arming=True` is a board
  built with CONFIG_MOTORS_REQUIRE_ARMING (Crazyflie 2.1 Brushless, Bolt: configs/cf21bl_defconfig,
  configs/bolt_defconfig): no auto-arm, an arming request is needed in Pre-flight checks passed
  (the only state that accepts one). Otherwise the board arms itself on entering that state.
  Without bidirectional DShot the Arming state passes on the next tick (RPM check always valid);
- a landing disarms: Landed -> Reset after LANDING_TIMEOUT_MS (3000 ms,
  src/platform/interface/platform_defaults.h) or at once on a disarm request, then Pre-flight
  checks (not) passed; Ready to fly disarms after PREFLIGHT_TIMEOUT_MS (30 s) without flying;
- can-fly (bit 3) is set in Ready to fly, Flying and Landed; can-be-armed (bit 0) only in
  Pre-flight checks passed; a tumbled vehicle (`tumbled = True`) or a deck fault (`deck_fault =
  True`, bit 11) fails the pre-flight checks.

External pose: bitcraze/crazyflie-firmware src/modules/src/crtp_localization_service.c
(`locSrvCrtpCB`: channel 0 EXT_POSITION -> `extPositionHandler`, channel 1 GENERIC_TYPE ->
`genericLocHandle`, whose first byte is the type, EXT_POSE = 8 -> `extPoseHandler` reading
from data[1]) and src/modules/interface/crtp_localization_service.h (`struct CrtpExtPosition`
{float x, y, z} and `struct CrtpExtPose` {float x, y, z, qx, qy, qz, qw}, both packed, little
endian: 12 and 28 bytes). The firmware does not check the length; here a short packet is
counted (`ext_pose_short`) and not recorded. Each decoded one becomes an `ExtPoseRx` (arrival
time, kind, position, quaternion (qx, qy, qz, qw) or None, and whether the estimator used
it) in `ext_poses`, in the firmware's world frame, which is the frame the log block's
stateEstimate is in. Only the Kalman estimator (stabilizer.estimator = 2, `estimator=`; the
firmware's default without a positioning deck is the complementary one, 1, which drops them:
src/modules/src/estimator/estimator_complementary.c, estimator.c DEFAULT_ESTIMATOR) uses them;
kalman.resetEstimation = 1 counts a reset (`kalman_resets`).

Faults on request: `silent = True` (sends nothing, ignores what arrives) and
`send_malformed()`. Run standalone (`python -m tests.peers.crazyflie_peer --seconds 60`)
(or `--until-stdin`, as the benchmark runs it); it prints its port, then JSON statistics at the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import socket
import struct
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import NamedTuple

logger = logging.getLogger(__name__)

# CRTP ports
P_CONSOLE, P_PARAM, P_COMMANDER, P_MEM, P_LOG = 0x0, 0x2, 0x3, 0x4, 0x5
P_LOCALIZATION, P_GENERIC, P_HL, P_SUPERVISOR, P_PLATFORM, P_LINK = 0x6, 0x7, 0x8, 0x9, 0xD, 0xF

# log types (fetch/storage ids) and their struct codes
LOG_TYPES = {1: "<B", 2: "<H", 3: "<L", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}
# param types
PARAM_TYPES = {0x08: "<B", 0x09: "<H", 0x0A: "<L", 0x00: "<b", 0x01: "<h", 0x02: "<i", 0x06: "<f"}
PARAM_RO = 0x40

ENOENT, ENOEXEC, EEXIST = 2, 8, 17

LOG_VARS: list[tuple[str, str, int]] = [
    ("stateEstimate", "x", 7),
    ("stateEstimate", "y", 7),
    ("stateEstimate", "z", 7),
    ("stateEstimate", "yaw", 7),
    ("pm", "vbat", 7),
    ("pm", "state", 4),
    ("pm", "batteryLevel", 1),
    ("supervisor", "info", 2),
]

# bits of supervisor.info (firmware supervisor.h)
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_AUTO_ARMED, BIT_CAN_FLY, BIT_IS_FLYING = 0, 1, 2, 3, 4
BIT_IS_TUMBLED, BIT_IS_LOCKED, BIT_IS_CRASHED = 5, 6, 7
BIT_HL_ACTIVE, BIT_HL_FINISHED, BIT_HL_DISABLED, BIT_DECK_FAULT = 8, 9, 10, 11

WATCHDOG_LEVEL_S = 0.5
WATCHDOG_CUTOFF_S = 2.0
IS_FLYING_HYSTERESIS_S = 2.0  # supervisor.c IS_FLYING_HYSTERESIS_THRESHOLD
LANDING_TIMEOUT_S = 3.0  # platform_defaults.h LANDING_TIMEOUT_MS
PREFLIGHT_TIMEOUT_S = 30.0  # platform_defaults.h PREFLIGHT_TIMEOUT_MS

# supervisor states (supervisor_state_machine.c), the Arming state folded into Ready to fly
S_PREFLIGHT_FAIL, S_PREFLIGHT_OK, S_READY = "preflight_not_passed", "preflight_passed", "ready"
S_FLYING, S_LANDED, S_LOCKED = "flying", "landed", "locked"
MOTOR_STATES = frozenset({S_READY, S_FLYING, S_LANDED})  # supervisorAreMotorsAllowedToRun
CAN_FLY_STATES = MOTOR_STATES  # supervisorCanFly


# localization service (crtp_localization_service.c / .h)
LOC_CH_EXT_POSITION, LOC_CH_GENERIC = 0, 1
LOC_EXT_POSE = 8
EXT_POSITION_STRUCT = struct.Struct("<3f")  # struct CrtpExtPosition
EXT_POSE_STRUCT = struct.Struct("<7f")  # struct CrtpExtPose


class ExtPoseRx(NamedTuple):
    """One external pose the localization service received."""

    t: float  # time.monotonic() at arrival
    kind: str  # "position" (EXT_POSITION) or "pose" (EXT_POSE)
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] | None  # (qx, qy, qz, qw), as on the wire
    fused: bool  # the Kalman estimator ran (stabilizer.estimator = 2), so it was used


def toc_crc(entries: list[tuple[str, str, int]]) -> int:
    """CRC32 over the TOC description, so cflib's cache key changes when the TOC does."""
    blob = b"".join(bytes([t]) + f"{g}\0{n}\0".encode() for g, n, t in entries)
    return zlib.crc32(blob) & 0xFFFFFFFF


def header(port: int, channel: int) -> int:
    """CRTP header byte: port in the high nibble, bits 2-3 set (legacy), channel low."""
    return ((port & 0xF) << 4) | 0x0C | (channel & 0x3)


@dataclass
class _Trajectory:
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    yaw0: float
    yaw1: float
    t0: float
    duration: float
    landing: bool = False

    def at(self, t: float) -> tuple[tuple[float, float, float], float, bool]:
        """Position, yaw (deg) and whether finished, with a smoothstep profile."""
        s = 1.0 if self.duration <= 0 else min(max((t - self.t0) / self.duration, 0.0), 1.0)
        k = s * s * (3 - 2 * s)
        pos = tuple(a + (b - a) * k for a, b in zip(self.start, self.end, strict=True))
        return pos, self.yaw0 + (self.yaw1 - self.yaw0) * k, s >= 1.0  # type: ignore[return-value]


@dataclass
class _LogBlock:
    ident: int
    items: list[tuple[int, int]] = field(default_factory=list)  # (var index, fetch type)
    period_s: float = 0.0
    running: bool = False
    next_due: float = 0.0


class FakeCrazyflie:
    """The fake vehicle and its CRTP server, run on a background thread."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        led_deck: bool = True,
        protocol_version: int = 12,
        vbat: float = 3.95,
        max_speed: float = 2.0,
        tau_s: float = 0.12,
        tick_hz: float = 200.0,
        require_arming: bool = False,
        estimator: int = 2,
    ) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self.host, self.port = self._sock.getsockname()
        self.protocol_version = protocol_version
        self.max_speed = max_speed
        self.tau_s = tau_s
        self._tick = 1.0 / tick_hz
        self._client: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.RLock()
        self._outbox: list[bytes] = []
        self.boot = time.monotonic()
        self.silent = False
        # vehicle
        self.pos = [0.0, 0.0, 0.0]
        self.yaw_deg = 0.0
        self.motors_on = False  # the commanders ask for thrust (the supervisor may refuse it)
        self.locked = False
        self.require_arming = require_arming
        self.tumbled = False
        self.deck_fault = False
        self.armed = False
        self.sup_state = S_PREFLIGHT_FAIL
        self.state_since = self.boot
        self.last_thrust_t: float | None = None
        self.state_log: list[tuple[float, str]] = []
        self.arm_requests: list[bool] = []
        self.mode = "idle"  # idle | hl | ll
        self.ll_target: tuple[float, float, float, float] | None = None
        self.ll_priority_high = False
        self.last_ll_t = 0.0
        self.leveled = False
        self.traj: _Trajectory | None = None
        self.vbat = vbat
        self.pm_state = 0
        # params: name -> [type, value]
        self.params: dict[str, list] = {
            "ring.effect": [0x08, 6],
            "ring.solidRed": [0x08, 0],
            "ring.solidGreen": [0x08, 0],
            "ring.solidBlue": [0x08, 0],
            "deck.bcLedRing": [0x08 | PARAM_RO, 1 if led_deck else 0],
            "commander.enHighLevel": [0x08, 1],
            "stabilizer.estimator": [0x08, estimator],
            "kalman.resetEstimation": [0x08, 0],
        }
        self._param_names = list(self.params)
        self._blocks: dict[int, _LogBlock] = {}
        # counters the tests read
        self.counts: dict[str, int] = dict.fromkeys(
            (
                "rx",
                "tx",
                "position_setpoints",
                "setpoints_while_silent",
                "notify_stops",
                "hl_commands",
                "hl_ignored",
                "watchdog_level",
                "watchdog_cutoff",
                "toc_items",
                "param_writes",
                "log_packets",
                "emergency_stops",
                "stop_setpoints",
                "echo",
                "ext_position",
                "ext_pose",
                "ext_pose_short",
                "kalman_resets",
            ),
            0,
        )
        self.hl_log: list[tuple[float, str]] = []
        self.setpoint_times: list[float] = []
        self.record_setpoints = True
        self.ext_poses: list[ExtPoseRx] = []

    # ------------------------------------------------------------------ control
    @property
    def uri(self) -> str:
        """The cflib URI for this peer."""
        return f"udp://{self.host}:{self.port}"

    def start(self) -> FakeCrazyflie:
        """Start serving on a background thread."""
        self._thread = threading.Thread(target=self._serve, name="fake-crazyflie", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the socket."""
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        self._sock.close()

    def reset(self) -> None:
        """A reboot: clears the supervisor lock, motors off, disarmed, on the ground."""
        with self._lock:
            self.locked = False
            self.armed = False
            self.last_thrust_t = None
            self._enter(S_PREFLIGHT_FAIL, time.monotonic())
            self.motors_on = False
            self.mode = "idle"
            self.traj = None
            self.ll_target = None
            self.pos[2] = 0.0

    def malformed_packets(self) -> list[bytes]:
        """Datagrams that break the protocol in the ways a flaky link or firmware bug would."""
        pose = next((b for b in self._blocks.values() if b.items and b.items[0][0] == 0), None)
        pid = pose.ident if pose else 1
        ts = b"\x01\x00\x00"
        nan_payload = b"".join(struct.pack("<f", v) for v in (math.nan, 0.0, 0.5, 0.0))
        extra = b"\x00\x00" if pose and len(pose.items) > 4 else b""
        return [
            bytes([header(P_LOG, 2), pid]) + ts + b"\x00" * 5,  # truncated pose block
            bytes([header(P_LOG, 2), 200]) + ts + b"\x00" * 8,  # unknown block id
            bytes([header(P_LOG, 2), pid]) + ts + nan_payload + extra,  # NaN in pose
            bytes([header(P_LOG, 2)]),  # header only
            bytes([header(0xA, 0), 1, 2, 3]),  # unused port
            bytes([header(P_LINK, 0), 0, 1, 2]),  # short echo
        ]

    def send_malformed(self) -> int:
        """Queue the malformed datagrams (plus an empty one cflib drops); returns how many count."""
        bad = self.malformed_packets()
        with self._lock:
            self._outbox.extend([b""] + bad)
        return len(bad)

    def set_battery(self, vbat: float, state: int) -> None:
        """Change the battery voltage and pm.state (3 = low power)."""
        with self._lock:
            self.vbat, self.pm_state = vbat, state

    def info_bits(self) -> int:
        """The supervisor.info bitfield of the current state (supervisor.c updateLogData)."""
        b = 0
        if self.sup_state == S_PREFLIGHT_OK:
            b |= 1 << BIT_CAN_BE_ARMED
        if self.armed:
            b |= 1 << BIT_IS_ARMED
        if not self.require_arming:
            b |= 1 << BIT_AUTO_ARMED
        if self.sup_state in CAN_FLY_STATES:
            b |= 1 << BIT_CAN_FLY
        if self.sup_state == S_FLYING:
            b |= 1 << BIT_IS_FLYING
        if self.tumbled:
            b |= 1 << BIT_IS_TUMBLED
        if self.locked:
            b |= 1 << BIT_IS_LOCKED
        if self.deck_fault:
            b |= 1 << BIT_DECK_FAULT
        if self.mode == "hl" and self.traj is not None:
            _, _, done = self.traj.at(time.monotonic())
            b |= 1 << (BIT_HL_FINISHED if done else BIT_HL_ACTIVE)
        if self.mode == "ll":
            b |= 1 << BIT_HL_DISABLED
        return b

    @property
    def thrust(self) -> bool:
        """Motors above idle: the commanders ask for thrust and the supervisor lets them run."""
        return self.motors_on and self.sup_state in MOTOR_STATES

    def request_arming(self, arm: bool) -> bool:
        """supervisorRequestArming: arming is accepted only in Pre-flight checks passed."""
        self.arm_requests.append(arm)
        if arm == self.armed:
            return True
        if arm and self.sup_state != S_PREFLIGHT_OK:
            return False
        self.armed = arm
        return True

    def _enter(self, state: str, now: float) -> None:
        """A state transition with the firmware's post-transition actions."""
        if state == self.sup_state:
            return
        self.sup_state, self.state_since = state, now
        self.state_log.append((now, state))
        if state not in MOTOR_STATES:
            self.armed = False  # disarm outside the flight states (also after a landing)
        if state == S_PREFLIGHT_OK and not self.require_arming:
            self.armed = True  # auto-arm

    def _supervise(self, now: float) -> None:
        """One supervisor tick: the conditions, then at most one transition."""
        if self.thrust:
            self.last_thrust_t = now
        flying = (
            self.last_thrust_t is not None and now - self.last_thrust_t < IS_FLYING_HYSTERESIS_S
        )
        st, age = self.sup_state, now - self.state_since
        preflight_fault = self.tumbled or self.deck_fault
        if self.locked:
            self._enter(S_LOCKED, now)
        elif st == S_PREFLIGHT_FAIL:
            if not preflight_fault:
                self._enter(S_PREFLIGHT_OK, now)
        elif st == S_PREFLIGHT_OK:
            if preflight_fault:
                self._enter(S_PREFLIGHT_FAIL, now)
            elif self.armed:
                self._enter(S_READY, now)
        elif st == S_READY:
            if preflight_fault or not self.armed or age > PREFLIGHT_TIMEOUT_S:
                self._enter(S_PREFLIGHT_FAIL, now)
            elif flying:
                self._enter(S_FLYING, now)
        elif st == S_FLYING:
            if not self.armed:
                self._enter(S_PREFLIGHT_FAIL, now)  # via Reset
            elif not flying:
                self._enter(S_LANDED, now)
        elif st == S_LANDED:
            if age > LANDING_TIMEOUT_S or not self.armed:
                self._enter(S_PREFLIGHT_FAIL, now)  # via Reset: a landing disarms
            elif flying:
                self._enter(S_FLYING, now)

    # ------------------------------------------------------------------ I/O loop
    def _send(self, port: int, channel: int, payload: bytes) -> None:
        self._send_raw(bytes([header(port, channel)]) + payload)

    def _send_raw(self, datagram: bytes) -> None:
        if self._client is None or self.silent:
            return
        try:
            self._sock.sendto(datagram, self._client)
            self.counts["tx"] += 1
        except OSError as exc:
            logger.debug("send failed: %s", exc)

    def _serve(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            self._sock.settimeout(timeout if timeout > 0 else 0.0001)
            try:
                data, addr = self._sock.recvfrom(64)
            except (TimeoutError, BlockingIOError):
                data = None
            except OSError:
                if self._stop.is_set():
                    return
                data = None
            with self._lock:
                if data is not None:
                    self.counts["rx"] += 1
                    if self.silent:
                        if data and data[0] >> 4 == P_GENERIC and len(data) > 1 and data[1] == 7:
                            self.counts["setpoints_while_silent"] += 1
                    else:
                        self._client = addr
                        self._handle(data)
                now = time.monotonic()
                if now >= next_tick:
                    self._step(now, self._tick)
                    self._send_logs(now)
                    outbox, self._outbox = self._outbox, []
                    for d in outbox:
                        self._send_raw(d)
                    next_tick = max(next_tick + self._tick, now)

    def _handle(self, data: bytes) -> None:
        if not data:
            return
        if data[0] == 0xFF:  # null packet (scan probe)
            self._send_raw(b"\xff")
            return
        port, ch, payload = data[0] >> 4, data[0] & 3, data[1:]
        handler = {
            P_LINK: self._on_link,
            P_PLATFORM: self._on_platform,
            P_LOG: self._on_log,
            P_PARAM: self._on_param,
            P_MEM: self._on_mem,
            P_GENERIC: self._on_generic,
            P_COMMANDER: self._on_legacy_commander,
            P_HL: self._on_hl,
            P_SUPERVISOR: self._on_supervisor,
            P_LOCALIZATION: self._on_localization,
        }.get(port)
        if handler is None:
            return
        try:
            handler(ch, payload)
        except (struct.error, IndexError) as exc:
            logger.debug("peer dropped a bad packet on port %d: %s", port, exc)

    def _on_link(self, ch: int, payload: bytes) -> None:
        if ch == 0:
            self.counts["echo"] += 1
            self._send(P_LINK, 0, payload)
        elif ch == 1:
            self._send(P_LINK, 1, b"Bitcraze Crazyflie".ljust(30, b"\0"))

    def _on_platform(self, ch: int, payload: bytes) -> None:
        if ch == 0 and payload[0] == 1:  # deprecated armSystem: the reply is the request echoed
            ok = self.request_arming(bool(payload[1])) if len(payload) > 1 else False
            self._send(P_PLATFORM, 0, bytes([1, int(ok), int(self.armed)]))
        elif ch == 1 and payload[0] == 0:
            self._send(P_PLATFORM, 1, bytes([0, self.protocol_version]))
        elif ch == 1 and payload[0] == 1:
            self._send(P_PLATFORM, 1, b"\x01" + b"2025.02 fake")

    def _toc(self, ch: int, payload: bytes, port: int, entries: list[tuple[str, str, int]]) -> None:
        cmd = payload[0]
        if cmd == 3:  # TOC_INFO_V2
            self._send(port, ch, struct.pack("<BHIBB", 3, len(entries), toc_crc(entries), 16, 128))
        elif cmd == 2:  # TOC_GET_ITEM_V2
            ident = struct.unpack("<H", payload[1:3])[0]
            if ident < len(entries):
                self.counts["toc_items"] += 1
                g, n, t = entries[ident]
                self._send(port, ch, struct.pack("<BHB", 2, ident, t) + f"{g}\0{n}\0".encode())

    def _on_log(self, ch: int, payload: bytes) -> None:
        if ch == 0:
            self._toc(ch, payload, P_LOG, LOG_VARS)
            return
        if ch != 1:
            return
        cmd = payload[0]
        bid = payload[1] if len(payload) > 1 else 0
        status = 0
        if cmd == 5:  # reset
            self._blocks.clear()
        elif cmd in (6, 7):  # create / append v2
            if cmd == 6 and bid in self._blocks:
                status = EEXIST
            elif cmd == 7 and bid not in self._blocks:
                status = ENOENT
            else:
                block = self._blocks.setdefault(bid, _LogBlock(bid))
                body = payload[2:]
                for i in range(0, len(body) - 2, 3):
                    fetch = body[i] & 0x0F
                    var = struct.unpack("<H", body[i + 1 : i + 3])[0]
                    if var >= len(LOG_VARS) or fetch not in LOG_TYPES:
                        status = ENOENT
                        break
                    block.items.append((var, fetch))
        elif cmd == 3:  # start
            block = self._blocks.get(bid)
            if block is None:
                status = ENOENT
            else:
                block.period_s = max(payload[2], 1) * 0.010
                block.running = True
                block.next_due = time.monotonic()
        elif cmd == 4:  # stop
            if bid in self._blocks:
                self._blocks[bid].running = False
            else:
                status = ENOENT
        elif cmd == 2:  # delete
            status = 0 if self._blocks.pop(bid, None) else ENOENT
        else:
            status = ENOEXEC
        self._send(P_LOG, 1, bytes([cmd, bid, status]))

    def _var_value(self, index: int) -> float:
        g, n, _ = LOG_VARS[index]
        return {
            "x": self.pos[0],
            "y": self.pos[1],
            "z": self.pos[2],
            "yaw": self.yaw_deg,
            "vbat": self.vbat,
            "state": self.pm_state,
            "batteryLevel": max(0, min(100, int((self.vbat - 3.0) / 1.2 * 100))),
            "info": self.info_bits(),
        }[n]

    def _send_logs(self, now: float) -> None:
        for block in self._blocks.values():
            if not block.running or now < block.next_due:
                continue
            block.next_due = max(block.next_due + block.period_s, now - block.period_s)
            ts = int((now - self.boot) * 1000) & 0xFFFFFF
            body = bytearray([block.ident]) + ts.to_bytes(3, "little")
            for var, fetch in block.items:
                value = self._var_value(var)
                code = LOG_TYPES[fetch]
                body += struct.pack(code, value if code in ("<f", "<e") else int(value))
            self.counts["log_packets"] += 1
            self._send(P_LOG, 2, bytes(body))

    def _on_param(self, ch: int, payload: bytes) -> None:
        entries = [(n.split(".")[0], n.split(".")[1], self.params[n][0]) for n in self._param_names]
        if ch == 0:
            self._toc(ch, payload, P_PARAM, entries)
            return
        ident = struct.unpack("<H", payload[:2])[0]
        if ident >= len(self._param_names):
            return
        name = self._param_names[ident]
        ptype, value = self.params[name]
        code = PARAM_TYPES[ptype & 0x0F]
        if ch == 1:  # read
            self._send(P_PARAM, 1, struct.pack("<HB", ident, 0) + struct.pack(code, value))
        elif ch == 2:  # write
            if not ptype & PARAM_RO:
                (new,) = struct.unpack(code, payload[2 : 2 + struct.calcsize(code)])
                self.params[name][1] = new
                self.counts["param_writes"] += 1
                if name == "kalman.resetEstimation" and new:
                    self.counts["kalman_resets"] += 1
            self._send(
                P_PARAM, 2, struct.pack("<H", ident) + struct.pack(code, self.params[name][1])
            )

    def _on_mem(self, ch: int, payload: bytes) -> None:
        if ch == 0 and payload[0] == 1:  # number of memories
            self._send(P_MEM, 0, bytes([1, 0]))

    # ------------------------------------------------------------------ commanders
    def _on_generic(self, ch: int, payload: bytes) -> None:
        now = time.monotonic()
        if ch == 1 and payload[0] == 0:  # notify setpoint stop
            self.counts["notify_stops"] += 1
            self.ll_priority_high = False
            return
        if ch != 0:
            return
        kind = payload[0]
        if kind == 7:
            x, y, z, yaw = struct.unpack("<ffff", payload[1:17])
            self.counts["position_setpoints"] += 1
            if self.record_setpoints:
                self.setpoint_times.append(now)
            if self.locked:
                return
            self.mode = "ll"
            self.motors_on = True
            self.traj = None
            self.ll_target = (x, y, z, yaw)
            self.ll_priority_high = True
            self.last_ll_t = now
            self.leveled = False
        elif kind == 0:  # stop
            self.counts["stop_setpoints"] += 1
            self._motors_off()

    def _on_legacy_commander(self, ch: int, payload: bytes) -> None:
        _, _, _, thrust = struct.unpack("<fffH", payload[:14])
        if thrust == 0:
            self._motors_off()

    def _motors_off(self) -> None:
        self.motors_on = False
        self.mode = "idle"
        self.traj = None

    def _on_hl(self, ch: int, payload: bytes) -> None:
        cmd = payload[0]
        self.counts["hl_commands"] += 1
        names = {7: "takeoff", 8: "land", 3: "stop", 4: "go_to", 12: "go_to", 0: "group_mask"}
        name = names.get(cmd, f"cmd{cmd}")
        now = time.monotonic()
        if cmd == 0:
            return
        if self.mode == "ll" and self.ll_priority_high:
            self.counts["hl_ignored"] += 1  # low-level setpoints win, as in the firmware
            self.hl_log.append((now, name + ":ignored"))
            return
        self.hl_log.append((now, name))
        if cmd == 3:
            self._motors_off()
            return
        if self.locked:
            return
        here = (self.pos[0], self.pos[1], self.pos[2])
        if cmd in (7, 8):
            _, height, yaw, use_current, duration = struct.unpack("<Bff?f", payload[1:15])
            yaw1 = self.yaw_deg if use_current else math.degrees(yaw)
            end = (here[0], here[1], height)
            self.traj = _Trajectory(here, end, self.yaw_deg, yaw1, now, duration, landing=cmd == 8)
        elif cmd in (4, 12):
            if cmd == 12:
                _, relative, _, x, y, z, yaw, duration = struct.unpack("<BBBfffff", payload[1:24])
            else:
                _, relative, x, y, z, yaw, duration = struct.unpack("<BBfffff", payload[1:23])
            end = (x, y, z)
            yaw1 = math.degrees(yaw)
            if relative:
                end = (here[0] + x, here[1] + y, here[2] + z)
                yaw1 += self.yaw_deg
            self.traj = _Trajectory(here, end, self.yaw_deg, yaw1, now, duration)
        else:
            return
        self.mode = "hl"
        self.motors_on = True

    def _on_supervisor(self, ch: int, payload: bytes) -> None:
        cmd = payload[0]
        if ch == 0 and cmd == 0x0C:
            self._send(P_SUPERVISOR, 0, struct.pack("<BH", 0x8C, self.info_bits()))
        elif ch == 1 and cmd == 0x03:  # emergency stop
            self._emergency_stop()
        elif ch == 1 and cmd == 0x01:  # arm / disarm: reply [success, is armed]
            ok = self.request_arming(bool(payload[1]))
            self._send(P_SUPERVISOR, 1, bytes([0x81, int(ok), int(self.armed)]))

    def _on_localization(self, ch: int, payload: bytes) -> None:
        now = time.monotonic()
        if ch == LOC_CH_EXT_POSITION:
            if len(payload) < EXT_POSITION_STRUCT.size:
                self.counts["ext_pose_short"] += 1
                return
            x, y, z = EXT_POSITION_STRUCT.unpack_from(payload)
            self.counts["ext_position"] += 1
            self.ext_poses.append(ExtPoseRx(now, "position", (x, y, z), None, self._kalman()))
        elif ch == LOC_CH_GENERIC and payload and payload[0] == LOC_EXT_POSE:
            if len(payload) < 1 + EXT_POSE_STRUCT.size:
                self.counts["ext_pose_short"] += 1
                return
            x, y, z, qx, qy, qz, qw = EXT_POSE_STRUCT.unpack_from(payload, 1)
            self.counts["ext_pose"] += 1
            self.ext_poses.append(
                ExtPoseRx(now, "pose", (x, y, z), (qx, qy, qz, qw), self._kalman())
            )
        elif ch == LOC_CH_GENERIC and payload and payload[0] == 3:  # deprecated emergency stop
            self._emergency_stop()

    def _kalman(self) -> bool:
        """Whether external poses are used: only the Kalman estimator (2) takes position and
        pose measurements; the complementary one (1) drops them (estimator_complementary.c)."""
        return self.params["stabilizer.estimator"][1] == 2

    def _emergency_stop(self) -> None:
        self.counts["emergency_stops"] += 1
        self._motors_off()
        self.locked = True

    # ------------------------------------------------------------------ model
    def _step(self, now: float, dt: float) -> None:
        self._supervise(now)
        if not self.thrust:
            self.pos[2] = max(0.0, self.pos[2] - 2.0 * dt)  # falls / rests on the ground
            return
        if self.mode == "ll":
            age = now - self.last_ll_t
            if age > WATCHDOG_CUTOFF_S:
                self.counts["watchdog_cutoff"] += 1
                self._motors_off()
                self.locked = True
                return
            if age > WATCHDOG_LEVEL_S:
                if not self.leveled:
                    self.counts["watchdog_level"] += 1
                    self.leveled = True
                    self.ll_target = (self.pos[0], self.pos[1], self.pos[2], self.yaw_deg)
            if self.ll_target is not None:
                self._track(self.ll_target[:3], dt)
                self.yaw_deg = self.ll_target[3]
        elif self.mode == "hl" and self.traj is not None:
            pos, yaw, done = self.traj.at(now)
            self.pos[:] = pos
            self.yaw_deg = yaw
            if done and self.traj.landing and pos[2] < 0.05:
                self._motors_off()

    def _track(self, target: tuple[float, float, float], dt: float) -> None:
        step = [(t - p) * min(dt / self.tau_s, 1.0) for t, p in zip(target, self.pos, strict=True)]
        norm = math.sqrt(sum(s * s for s in step))
        limit = self.max_speed * dt
        if norm > limit:
            step = [s * limit / norm for s in step]
        for i in range(3):
            self.pos[i] += step[i]
        self.pos[2] = max(0.0, self.pos[2])

    def snapshot(self) -> dict:
        """Counters and vehicle state (for the benchmark and tests)."""
        with self._lock:
            return {
                "counts": dict(self.counts),
                "pos": list(self.pos),
                "mode": self.mode,
                "locked": self.locked,
                "motors_on": self.motors_on,
                "armed": self.armed,
                "supervisor_state": self.sup_state,
                "info": self.info_bits(),
                "boot": self.boot,
                "params": {k: v[1] for k, v in self.params.items()},
            }


def main(argv: list[str] | None = None) -> None:
    """Serve, print the port on the first line and JSON stats at the end.

    Runs for --seconds (0: until Ctrl-C), or with --until-stdin until a line or EOF on stdin.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=0.0)
    ap.add_argument("--until-stdin", action="store_true")
    ap.add_argument(
        "--require-arming", action="store_true", help="a board without auto-arm (2.1 Brushless)"
    )
    args = ap.parse_args(argv)
    peer = FakeCrazyflie(port=args.port, require_arming=args.require_arming).start()
    print(json.dumps({"port": peer.port, "boot": peer.boot}), flush=True)
    t0 = time.process_time()
    try:
        if args.until_stdin:
            sys.stdin.readline()
        else:
            deadline = time.monotonic() + args.seconds if args.seconds > 0 else math.inf
            while time.monotonic() < deadline:
                time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    snap = peer.snapshot()
    times = peer.setpoint_times
    snap["setpoint_times"] = [times[0], times[-1]] if times else []
    snap["setpoint_intervals_ms"] = sorted(
        (b - a) * 1000 for a, b in zip(times, times[1:], strict=False)
    )[-50:]
    snap["setpoint_count"] = len(times)
    snap["cpu_s"] = time.process_time() - t0
    snap["arm_requests"] = list(peer.arm_requests)
    peer.stop()
    print(json.dumps(snap), flush=True)


if __name__ == "__main__":
    main()
