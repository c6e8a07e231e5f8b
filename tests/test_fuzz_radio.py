"""Fuzz the robot-side parsers: CRTP (Crazyflie), MAVLink and ARSDK3 (issue 6, "Bad input").

Each harness feeds 10,000 generated inputs through the driver's own receive path:

* CRTP: `cflib.crtp.crtpstack.CRTPPacket` objects go to `CrazyflieRobot._on_packet`
  (cflib calls it unguarded for every packet, so it must never raise), then
  through cflib's real `Log` packet callback into `LogConfig.unpack_log_data` and
  the driver's pose / battery handlers, as cflib's dispatcher does.
* MAVLink: datagrams go to `MavlinkRobot._on_bytes` (pymavlink's parser inside):
  garbage, bit-flipped and truncated valid frames, and valid frames whose fields
  carry random values (NaN, inf, extremes).
* ARSDK3: datagrams go to `ArsdkLink.datagram_received` and the decoded commands
  to `BebopDriver._on_command`; `decode_frames` / `decode_command` round-trip.

Nothing may raise out of the receive path, every input is either accepted or
counted as dropped, and a valid frame after garbage is still decoded. Values
that reach the sink are counted (non-finite ones go to tests/test_found_bugs.py).
"""

from __future__ import annotations

import logging
import math
import random
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cflib.crazyflie.log import Log, LogConfig
from cflib.crtp.crtpstack import CRTPPacket
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.fuzz import Mutator, quiet
from drivers import arsdk
from drivers.bebop import BebopConfig, BebopDriver
from drivers.crazyflie import PORT_LOG, PORT_SUPERVISOR, CrazyflieRobot, classify_packet
from drivers.mavlink import MavlinkOptions, MavlinkRobot, mav2
from pointd.core.types import FlightState
from tests.peers import RobotRecorder

N_INPUTS = 10_000
N_EXAMPLES = 1_000
PROBE_EVERY = 50

pytestmark = pytest.mark.timeout(60)


class ErrorCounter(logging.Handler):
    """Counts ERROR records: a driver that logs an exception on input has a bug there."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.count = 0
        self.first: str | None = None

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1
        if self.first is None:
            self.first = record.getMessage()


def _random_float(rng: random.Random) -> float:
    return rng.choice(
        (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e38, -1e38, 1e-40, rng.uniform(-1e3, 1e3))
    )


# -- CRTP -----------------------------------------------------------------------------------


class _ImmediateLoop:
    """Stands in for the event loop cflib's threads hand results to: runs them now."""

    def call_soon_threadsafe(self, fn: Callable[..., Any], *args: Any) -> None:
        fn(*args)


class _NoLink:
    """The Crazyflie object cflib's Log registers its port callback on."""

    def add_port_callback(self, port: int, cb: Callable) -> None:
        pass


POSE_BLOCK, BATTERY_BLOCK = 1, 2
POSE_FMT, BATTERY_FMT = "<ffffH", "<fb"  # stateEstimate x, y, z, yaw + supervisor.info; vbat, state


def _crtp_setup() -> tuple[CrazyflieRobot, Log, RobotRecorder]:
    robot = CrazyflieRobot("cf", "radio://0/80/2M/E7E7E7E7E7")
    sink = RobotRecorder()
    robot._loop = _ImmediateLoop()  # type: ignore[assignment]
    robot._sink = sink
    robot._connected = True
    robot._log_sizes = {
        POSE_BLOCK: struct.calcsize(POSE_FMT),
        BATTERY_BLOCK: struct.calcsize(BATTERY_FMT),
    }
    log = Log(_NoLink())
    pose = LogConfig("pose", 20)
    for v in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw"):
        pose.add_variable(v, "float")
    pose.add_variable("supervisor.info", "uint16_t")
    battery = LogConfig("battery", 500)
    battery.add_variable("pm.vbat", "float")
    battery.add_variable("pm.state", "int8_t")
    pose.id, battery.id = POSE_BLOCK, BATTERY_BLOCK
    pose.data_received_cb.add_callback(robot._on_pose_data)
    battery.data_received_cb.add_callback(robot._on_battery_data)
    log.log_blocks = [pose, battery]
    return robot, log, sink


def crtp_log_packet(block: int, ts_ms: int, payload: bytes) -> bytes:
    """A log-data packet (port 5, channel 2) as raw header + data bytes."""
    return bytes([PORT_LOG << 4 | 0x0C | 2, block]) + ts_ms.to_bytes(3, "little") + payload


def _crtp_seeds() -> list[bytes]:
    return [
        crtp_log_packet(POSE_BLOCK, 1234, struct.pack(POSE_FMT, 0.5, -0.2, 1.0, 90.0, 1 << 4)),
        crtp_log_packet(BATTERY_BLOCK, 1300, struct.pack(BATTERY_FMT, 3.9, 0)),
        bytes([PORT_SUPERVISOR << 4 | 0x0C, 0x81, 0x10, 0x00]),  # supervisor state reply
        bytes([0xF3]) + bytes(9),  # link echo (port 15 channel 0, 9 bytes)
        bytes([0x2C, 0x00, 0x01]),  # a param packet
        bytes([0x5C, 0x00, 0x01, 0x00]),  # log settings channel
    ]


def fuzz_crtp(n: int, seed: int) -> dict:
    """Feed `n` CRTP packets through the driver's and cflib's log-data receive path."""
    with quiet("cflib", "drivers.crazyflie"):
        return _fuzz_crtp(n, seed)


def _fuzz_crtp(n: int, seed: int) -> dict:
    robot, log, sink = _crtp_setup()
    gen = Mutator(_crtp_seeds(), seed=seed)
    rng = random.Random(seed + 1)
    counts = dict.fromkeys(("fed", "log_data", "accepted", "dropped", "cflib_errors"), 0)
    probe = struct.pack(POSE_FMT, 1.25, 2.5, 0.75, 45.0, 1 << 4)
    for i in range(n):
        raw = gen.generate()
        if rng.random() < 0.3:  # field-level: a well-framed pose or battery with odd values
            if rng.random() < 0.5:
                vals = [_random_float(rng) for _ in range(4)] + [rng.randrange(1 << 16)]
                raw = crtp_log_packet(
                    POSE_BLOCK, rng.randrange(1 << 24), struct.pack(POSE_FMT, *vals)
                )
            else:
                payload = struct.pack(BATTERY_FMT, _random_float(rng), rng.randrange(-128, 128))
                raw = crtp_log_packet(BATTERY_BLOCK, rng.randrange(1 << 24), payload)
        if not raw:
            raw = b"\x00"
        pk = CRTPPacket(raw[0], raw[1:])
        counts["fed"] += 1
        malformed0 = robot._stats["malformed_frames"]
        poses0, batteries0 = len(sink.poses), len(sink.batteries)
        robot._on_packet(pk)  # unguarded in cflib: must not raise
        verdict = classify_packet(pk.port, pk.channel, bytes(pk.data), robot._log_sizes)
        assert (robot._stats["malformed_frames"] - malformed0) == (verdict is not None)
        if pk.port == PORT_SUPERVISOR:
            robot._on_supervisor_packet(pk)
        elif pk.port == PORT_LOG and pk.channel == 2:
            counts["log_data"] += 1
            try:  # cflib's dispatcher guards port callbacks; count what it would swallow
                log._new_packet_cb(pk)
            except Exception:
                counts["cflib_errors"] += 1
                assert verdict is not None, f"driver accepted a packet cflib fails on: {raw.hex()}"
            delivered = len(sink.poses) - poses0 + len(sink.batteries) - batteries0
            dropped = robot._stats["malformed_frames"] - malformed0
            # accepted (delivered) and dropped (counted) cover every log packet; a packet
            # cflib decodes although the driver flagged it may be both, never neither
            assert delivered + dropped >= 1, raw.hex()
            counts["accepted"] += delivered
            counts["dropped"] += min(dropped, 1)
        if i % PROBE_EVERY == PROBE_EVERY - 1:
            pk = CRTPPacket(PORT_LOG << 4 | 2, crtp_log_packet(POSE_BLOCK, 5000, probe)[1:])
            robot._on_packet(pk)
            log._new_packet_cb(pk)
            assert sink.poses[-1].position == pytest.approx((1.25, 2.5, 0.75))
            assert sink.poses[-1].yaw == pytest.approx(math.radians(45.0))
    counts["nonfinite_poses"] = sink.nonfinite_poses()
    counts["nonfinite_battery"] = sum(
        b.volts is not None and not math.isfinite(b.volts) for b in sink.batteries
    )
    return counts


# -- MAVLink --------------------------------------------------------------------------------

VEHICLE_SYS, VEHICLE_COMP = 1, 1


def _vehicle() -> Any:
    class _Out:
        def write(self, buf: bytes) -> None:
            pass

    return mav2.MAVLink(_Out(), VEHICLE_SYS, VEHICLE_COMP)


def _mav_messages(rng: random.Random, f: Callable[[], float]) -> list[Any]:
    """One of each message the driver handles, with field values from `f`."""
    u = rng.randrange
    return [
        mav2.MAVLink_heartbeat_message(
            mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, u(256), u(1 << 32), 4, 3
        ),
        mav2.MAVLink_local_position_ned_message(u(1 << 32), f(), f(), f(), f(), f(), f()),
        mav2.MAVLink_attitude_message(u(1 << 32), f(), f(), f(), f(), f(), f()),
        mav2.MAVLink_sys_status_message(
            0, 0, 0, u(1001), u(1 << 16), u(1 << 15), u(-128, 128), 0, 0, 0, 0, 0, 0
        ),
        mav2.MAVLink_battery_status_message(
            0, 0, 0, u(1 << 15), [u(1 << 16) for _ in range(10)], -1, -1, -1, u(-128, 128)
        ),
        mav2.MAVLink_extended_sys_state_message(0, u(256)),
        mav2.MAVLink_command_ack_message(u(1 << 16), u(256)),
        mav2.MAVLink_timesync_message(u(1 << 62) - (1 << 61), u(1 << 62) - (1 << 61)),
        mav2.MAVLink_radio_status_message(u(256), u(256), u(256), 0, 0, 0, 0),
        mav2.MAVLink_statustext_message(6, bytes(rng.randbytes(u(51)))),
    ]


def _mavlink_setup() -> tuple[MavlinkRobot, RobotRecorder]:
    opts = MavlinkOptions.from_config(
        {"name": "mav", "kind": "mavlink", "uri": "udpout:127.0.0.1:9"}
    )
    robot = MavlinkRobot(opts, clock=lambda: 100.0)
    sink = RobotRecorder()
    robot._sink = sink
    return robot, sink


def fuzz_mavlink(n: int, seed: int) -> dict:
    """Feed `n` datagrams to `MavlinkRobot._on_bytes`; assert it never raises and recovers."""
    robot, sink = _mavlink_setup()
    mav = _vehicle()
    rng = random.Random(seed + 2)
    valid = [m.pack(mav) for m in _mav_messages(rng, lambda: rng.uniform(-5, 5))]
    valid.append(valid[0] + valid[1])  # two frames in one datagram
    gen = Mutator(valid, seed=seed, max_random=300)
    errors = ErrorCounter()
    logging.getLogger("drivers.mavlink").addHandler(errors)
    logging.getLogger("drivers.mavlink").propagate = False  # contained tracebacks: count only
    fed = 0
    try:
        robot._on_bytes(valid[0])  # the heartbeat that binds the vehicle's sysid
        assert robot._sysid == VEHICLE_SYS
        for i in range(n):
            if rng.random() < 0.3:
                msg = rng.choice(_mav_messages(rng, lambda: _random_float(rng)))
                data = msg.pack(mav)
            else:
                data = gen.generate()
            robot._on_bytes(data)  # must not raise
            fed += 1
            assert robot._mav.buf_len() == 0, "a datagram left bytes in the parser"
            if i % PROBE_EVERY == PROBE_EVERY - 1:
                x = float(i % 7)
                msg = mav2.MAVLink_local_position_ned_message(i, x, 2.0, -1.5, 0.0, 0.0, 0.0)
                robot._on_bytes(msg.pack(mav))
                assert sink.poses and sink.poses[-1].position == pytest.approx((2.0, x, 1.5)), (
                    "a valid frame after garbage was not decoded"
                )
    finally:
        logging.getLogger("drivers.mavlink").removeHandler(errors)
        logging.getLogger("drivers.mavlink").propagate = True
    stats = robot.stats
    return {
        "fed": fed,
        "rx_messages": stats["rx_messages"],
        "malformed": stats["malformed_frames"],
        "bad_signature": stats["bad_signature"],
        "poses": len(sink.poses),
        "nonfinite_poses": sink.nonfinite_poses(),
        "handler_errors": errors.count,  # contained by _on_bytes; see tests/test_found_bugs.py
    }


SIGNING_KEY = bytes(range(32))
FORGED = 666.0  # NED y (ENU x) of every pose a forger or an unsigned sender tries to inject


def _signer(key: bytes | None, link_id: int = 0) -> Any:
    mav = _vehicle()
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = 1
    return mav


def fuzz_mavlink_signed(n: int, seed: int) -> dict:
    """`n` datagrams to a signing MavlinkRobot: only frames signed with its key count.

    Frames from a forger (another key) and unsigned ones carry a marker pose that
    must never reach the sink, and a genuine frame after garbage (including corrupted
    or tampered genuine frames, which once locked the vehicle out: see
    tests/test_found_bugs.py) is still decoded.
    """
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp) / "mav.key"
        key_file.write_bytes(SIGNING_KEY)
        opts = MavlinkOptions.from_config(
            {"name": "mav", "kind": "mavlink", "uri": "udpout:127.0.0.1:9"}
            | {"signing_key_file": str(key_file)}
        )
        robot, sink = MavlinkRobot(opts, clock=lambda: 100.0), RobotRecorder()  # reads the key
    robot._sink = sink
    robot._update_signing_time()  # both ends on the real signing clock (10 us since 2015)
    # the forger signs on its own link id: on the vehicle's it would lock the vehicle out
    vehicle, forger, plain = _signer(SIGNING_KEY), _signer(bytes(32), 1), _signer(None)
    vehicle.signing.timestamp = forger.signing.timestamp = robot._mav.signing.timestamp
    rng = random.Random(seed + 4)
    hb = _mav_messages(rng, lambda: 0.0)[0]
    robot._on_bytes(hb.pack(vehicle))
    assert robot._sysid == VEHICLE_SYS, "the signed heartbeat did not bind the vehicle"

    def position(x: float) -> Any:
        return mav2.MAVLink_local_position_ned_message(0, 1.0, x, -1.0, 0.0, 0.0, 0.0)

    seeds = [position(1.0).pack(forger), hb.pack(plain), position(1.0).pack(vehicle)]
    gen = Mutator(seeds, seed=seed, max_random=120)
    counts = {"fed": 0, "forged": 0, "signed_probes": 0, "probes_accepted": 0}
    with quiet("drivers.mavlink"):
        for i in range(n):
            u = rng.random()
            if u < 0.3:
                data = position(FORGED).pack(rng.choice((forger, plain)))
                counts["forged"] += 1
            elif u < 0.4:  # a genuine frame with a flipped bit (tampered or corrupted)
                data = bytearray(position(FORGED).pack(vehicle))
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
                data = bytes(data)
            else:
                data = gen.generate()
            robot._on_bytes(data)
            counts["fed"] += 1
            if i % PROBE_EVERY == PROBE_EVERY - 1:
                x = 1.0 + i / n
                n_poses = len(sink.poses)
                robot._on_bytes(position(x).pack(vehicle))
                counts["signed_probes"] += 1
                assert len(sink.poses) == n_poses + 1, "a genuine frame after garbage was lost"
                assert sink.poses[-1].position[:2] == pytest.approx((x, 1.0))
                counts["probes_accepted"] += 1
    assert not [p for p in sink.poses if p.position[0] == FORGED], "a forged pose got through"
    stats = robot.stats
    counts.update(bad_signature=stats["bad_signature"], malformed=stats["malformed_frames"])
    counts["poses"] = len(sink.poses)
    return counts


def mavlink_target() -> Callable[[bytes], None]:
    """A one-input callable for atheris: `_on_bytes` never raises, the parser is emptied."""
    robot, _sink = _mavlink_setup()

    def target(data: bytes) -> None:
        robot._on_bytes(data)
        assert robot._mav.buf_len() == 0

    return target


# -- ARSDK3 ---------------------------------------------------------------------------------

_INT_RANGES = {
    "u8": (0, 255),
    "i8": (-128, 127),
    "u16": (0, 65535),
    "i16": (-32768, 32767),
    "u32": (0, 2**32 - 1),
    "enum": (-(2**31), 2**31 - 1),
}


def _random_args(rng: random.Random, cdef: arsdk.CommandDef) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, atype in cdef.args:
        if atype in ("float", "double"):
            out[name] = _random_float(rng)
        elif atype == "string":
            out[name] = rng.choice(("", "x", "naïve", "a" * 40))
        else:
            lo, hi = _INT_RANGES[atype]
            out[name] = rng.choice((lo, hi, 0, 1, rng.randint(lo, hi)))
    return out


def _arsdk_datagram(rng: random.Random, payloads: list[bytes]) -> bytes:
    """One datagram of 1-3 frames of random type and buffer around the payloads."""
    frames = []
    for p in rng.sample(payloads, rng.randint(1, min(3, len(payloads)))):
        ftype = rng.choice(sorted(arsdk.FRAME_TYPES))
        buf = rng.choice((arsdk.BUF_PING, arsdk.BUF_PONG, 10, 11, 127, arsdk.ACK_OFFSET + 11))
        frames.append(arsdk.encode_frame(arsdk.Frame(ftype, buf, rng.randrange(256), p)))
    return b"".join(frames)


def _bebop_setup() -> tuple[arsdk.ArsdkLink, BebopDriver, RobotRecorder, list[arsdk.Command]]:
    driver = BebopDriver(
        BebopConfig.from_table({"name": "bebop", "kind": "bebop", "uri": "127.0.0.1"})
    )
    sink = RobotRecorder()
    driver._sink = sink
    got: list[arsdk.Command] = []

    def on_command(cmd: arsdk.Command, buffer: int, t: float) -> None:
        got.append(cmd)
        driver._on_command(cmd, buffer, t)  # must not raise either

    clock = iter(range(10**9))
    link = arsdk.ArsdkLink(on_command, clock=lambda: next(clock) * 0.02)
    return link, driver, sink, got


def fuzz_arsdk(n: int, seed: int) -> dict:
    """Feed `n` datagrams to an ArsdkLink wired to a BebopDriver; assert the counters add up."""
    with quiet("drivers.arsdk", "drivers.bebop"):
        return _fuzz_arsdk(n, seed)


def _fuzz_arsdk(n: int, seed: int) -> dict:
    link, driver, sink, got = _bebop_setup()
    rng = random.Random(seed + 3)
    cmds = list(arsdk.COMMANDS.values())
    valid = [arsdk.encode_command(c.name, **_random_args(rng, c)) for c in cmds]
    seeds = [_arsdk_datagram(rng, valid) for _ in range(40)]
    gen = Mutator(seeds, seed=seed, max_random=80)
    probe = arsdk.encode_command("PilotingState.FlyingStateChanged", state=2)  # hovering
    malformed_datagrams = escaped = 0
    first_escape = ""
    for i in range(n):
        if rng.random() < 0.3:
            c = rng.choice(cmds)
            data = _arsdk_datagram(rng, [arsdk.encode_command(c.name, **_random_args(rng, c))])
        else:
            data = gen.generate()
        before = link.stats.malformed, link.stats.rx_frames
        try:
            frames = arsdk.decode_frames(data)
        except arsdk.FrameError:
            frames = None
        try:
            link.datagram_received(data, ("127.0.0.1", 44444))  # must not raise
        except Exception as exc:  # a driver bug: counted here, asserted in test_found_bugs.py
            escaped += 1
            first_escape = first_escape or f"{data.hex()}: {type(exc).__name__}: {exc}"
            continue
        if frames is None:
            malformed_datagrams += 1
            assert link.stats.malformed == before[0] + 1 and link.stats.rx_frames == before[1]
        else:
            assert b"".join(arsdk.encode_frame(f) for f in frames) == data  # exact round trip
            assert link.stats.rx_frames == before[1] + len(frames)
        if i % PROBE_EVERY == PROBE_EVERY - 1:
            n_got = len(got)
            frame = arsdk.Frame(arsdk.FRAME_DATA, 127, i & 0xFF, probe)
            link.datagram_received(arsdk.encode_frame(frame), ("127.0.0.1", 44444))
            assert len(got) == n_got + 1 and got[-1].args == {"state": 2}
            assert driver.flight_state == FlightState.FLYING
    return {
        "fed": n,
        "malformed_datagrams": malformed_datagrams,
        **link.stats.as_dict(),
        "commands": len(got),
        "escaped": escaped,
        "first_escape": first_escape,
        "poses": len(sink.poses),
        "nonfinite_poses": sink.nonfinite_poses(),
    }


def arsdk_target() -> Callable[[bytes], None]:
    """A one-input callable for atheris: the link and the driver never raise."""
    link, _driver, _sink, _got = _bebop_setup()

    def target(data: bytes) -> None:
        link.datagram_received(data, ("127.0.0.1", 1))

    return target


# -- tests ----------------------------------------------------------------------------------


def test_crtp_fuzz():
    counts = fuzz_crtp(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS
    assert counts["log_data"] > 2000 and counts["accepted"] > 1000 and counts["dropped"] > 500
    assert counts["cflib_errors"] > 0  # cflib itself trips on short packets; the driver must not


def test_mavlink_fuzz():
    counts = fuzz_mavlink(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS
    assert counts["malformed"] > 1000 and counts["rx_messages"] > 2000
    assert counts["poses"] > N_INPUTS // 50


def test_mavlink_signed_fuzz():
    counts = fuzz_mavlink_signed(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS
    assert counts["bad_signature"] + counts["malformed"] >= counts["forged"] > 2000
    assert counts["signed_probes"] == N_INPUTS // PROBE_EVERY == counts["probes_accepted"]


def test_arsdk_fuzz():
    counts = fuzz_arsdk(N_INPUTS, seed=6)
    assert counts["fed"] == N_INPUTS
    assert counts["malformed_datagrams"] > 1000 and counts["commands"] > 1000
    assert counts["malformed"] > counts["malformed_datagrams"]  # bad commands in good frames too
    assert counts["unknown_commands"] > 0 and counts["duplicates"] > 0


@settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None)
@given(payload=st.binary(max_size=40))
def test_decode_command_any_payload(payload):
    try:
        cmd = arsdk.decode_command(payload)
    except arsdk.CommandError:
        return
    if cmd is None:
        assert arsdk.command_key(payload) not in arsdk.BY_KEY
        return
    strings = [a for a, t in arsdk.COMMANDS[cmd.name].args if t == "string"]
    if not any("\ufffd" in cmd.args[a] for a in strings):
        assert arsdk.encode_command(cmd.name, **cmd.args) == payload


@settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None)
@given(port=st.integers(0, 15), channel=st.integers(0, 3), data=st.binary(max_size=31))
def test_classify_packet_total(port, channel, data):
    sizes = {POSE_BLOCK: struct.calcsize(POSE_FMT)}
    why = classify_packet(port, channel, data, sizes)
    assert why is None or isinstance(why, str)
    if why is None and port == PORT_LOG and channel == 2:
        assert len(data) == 4 + sizes[data[0]]
