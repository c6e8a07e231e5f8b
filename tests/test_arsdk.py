"""ARSDK3 protocol: framing, command codec (golden bytes from arsdk-xml ids), reliable link."""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import arsdk
from pointd.runtime.devices import DeviceError, DeviceTimeout
from tests.peers import wait_until

# --- golden bytes, written by hand from the arsdk-xml ids and the ARNetworkAL header ----------


def test_takeoff_frame_bytes():
    payload = arsdk.encode_command("Piloting.TakeOff")
    assert payload == bytes([1, 0, 1, 0])  # project ardrone3, class Piloting, cmd 1 (u16 LE)
    frame = arsdk.encode_frame(arsdk.Frame(arsdk.FRAME_DATA_WITH_ACK, 11, 5, payload))
    assert frame == bytes([4, 11, 5, 11, 0, 0, 0, 1, 0, 1, 0])


def test_pcmd_bytes():
    payload = arsdk.encode_command(
        "Piloting.PCMD", flag=1, roll=-10, pitch=20, yaw=-1, gaz=100, timestampAndSeqNum=0x01020304
    )
    assert payload == bytes([1, 0, 2, 0, 1, 0xF6, 20, 0xFF, 100, 4, 3, 2, 1])


def test_settings_and_emergency_ids():
    assert arsdk.encode_command("PilotingSettings.MaxAltitude", current=2.5) == bytes(
        [1, 2, 0, 0]
    ) + struct.pack("<f", 2.5)
    assert arsdk.encode_command("PilotingSettings.MaxDistance", value=20.0)[:4] == bytes(
        [1, 2, 3, 0]
    )
    assert arsdk.encode_command(
        "PilotingSettings.NoFlyOverMaxDistance", shouldNotFlyOver=1
    ) == bytes([1, 2, 4, 0, 1])
    assert arsdk.encode_command("GPSSettings.ReturnHomeDelay", delay=300) == bytes(
        [1, 23, 4, 0, 44, 1]
    )
    assert arsdk.encode_command("Piloting.Emergency") == bytes([1, 0, 4, 0])
    assert arsdk.encode_command("Piloting.Landing") == bytes([1, 0, 3, 0])
    assert arsdk.encode_command("Common.AllStates") == bytes([0, 4, 0, 0])


def test_decode_states_from_bytes():
    battery = arsdk.decode_command(bytes([0, 5, 1, 0, 55]))
    assert battery == arsdk.Command("CommonState.BatteryStateChanged", {"percent": 55})
    flying = arsdk.decode_command(bytes([1, 4, 1, 0]) + struct.pack("<i", 2))
    assert flying is not None and arsdk.FLYING_STATES[flying.args["state"]] == "hovering"
    speed = arsdk.decode_command(bytes([1, 4, 5, 0]) + struct.pack("<fff", 1.5, -2.0, 0.25))
    assert speed is not None and speed.args == {"speedX": 1.5, "speedY": -2.0, "speedZ": 0.25}
    alt = arsdk.decode_command(bytes([1, 4, 8, 0]) + struct.pack("<d", 1.25))
    assert alt is not None and alt.args["altitude"] == 1.25


def test_unknown_and_malformed_commands():
    assert arsdk.decode_command(bytes([1, 99, 0, 0, 1, 2])) is None
    with pytest.raises(arsdk.CommandError):
        arsdk.decode_command(bytes([1, 4]))
    with pytest.raises(arsdk.CommandError):
        arsdk.decode_command(bytes([1, 4, 5, 0]) + b"\x00" * 11)  # SpeedChanged one byte short
    with pytest.raises(arsdk.CommandError):
        arsdk.decode_command(bytes([0, 5, 1, 0, 1, 2]))  # trailing byte
    with pytest.raises(arsdk.CommandError):
        arsdk.encode_command("Piloting.PCMD", flag=1)
    with pytest.raises(arsdk.CommandError):
        arsdk.encode_command(
            "Piloting.PCMD", flag=1, roll=200, pitch=0, yaw=0, gaz=0, timestampAndSeqNum=0
        )


def test_several_frames_in_one_datagram_and_bad_frames():
    a = arsdk.encode_frame(arsdk.Frame(arsdk.FRAME_DATA, 127, 1, b"abcd"))
    b = arsdk.encode_frame(arsdk.Frame(arsdk.FRAME_ACK, 139, 9, b"\x05"))
    assert arsdk.decode_frames(a + b) == [
        arsdk.Frame(arsdk.FRAME_DATA, 127, 1, b"abcd"),
        arsdk.Frame(arsdk.FRAME_ACK, 139, 9, b"\x05"),
    ]
    for bad in (a[:5], a + b[:3], bytes([7]) + a[1:], a[:3] + struct.pack("<I", 6) + a[7:]):
        with pytest.raises(arsdk.FrameError):
            arsdk.decode_frames(bad)


_values = {
    "u8": st.integers(0, 255),
    "i8": st.integers(-128, 127),
    "u16": st.integers(0, 65535),
    "i16": st.integers(-32768, 32767),
    "u32": st.integers(0, 2**32 - 1),
    "enum": st.integers(0, 8),
    "float": st.floats(width=32, allow_nan=False),
    "double": st.floats(allow_nan=False),
}


@st.composite
def _commands(draw):
    cdef = draw(st.sampled_from(list(arsdk.COMMANDS.values())))
    return cdef.name, {n: draw(_values[t]) for n, t in cdef.args}


@given(_commands())
def test_command_roundtrip(cmd):
    name, args = cmd
    assert arsdk.decode_command(arsdk.encode_command(name, **args)) == arsdk.Command(name, args)


@given(
    st.sampled_from(arsdk.FRAME_TYPES),
    st.integers(0, 255),
    st.integers(0, 255),
    st.binary(max_size=200),
)
def test_frame_roundtrip(ftype, buf, seq, payload):
    frame = arsdk.Frame(ftype, buf, seq, payload)
    assert arsdk.decode_frames(arsdk.encode_frame(frame) * 2) == [frame, frame]


@given(st.binary(max_size=40))
def test_random_bytes_never_crash_decoders(data):
    try:
        frames = arsdk.decode_frames(data)
    except arsdk.FrameError:
        return
    for f in frames:
        try:
            arsdk.decode_command(f.payload)
        except arsdk.CommandError:
            pass


def test_table_ids_are_unique():
    assert len(arsdk.BY_KEY) == len(arsdk.COMMANDS)


# --- the link over loopback ---------------------------------------------------------------------


async def _pair(**kw):
    loop = asyncio.get_running_loop()
    got_a: list = []
    got_b: list = []
    a = arsdk.ArsdkLink(lambda c, b, t: got_a.append((c, b)), **kw)
    b = arsdk.ArsdkLink(lambda c, buf, t: got_b.append((c, buf)), **kw)
    ta, _ = await loop.create_datagram_endpoint(lambda: a, local_addr=("127.0.0.1", 0))
    tb, _ = await loop.create_datagram_endpoint(lambda: b, local_addr=("127.0.0.1", 0))
    a.remote = tb.get_extra_info("sockname")
    b.remote = ta.get_extra_info("sockname")
    return a, b, got_a, got_b


async def test_acked_send_ping_and_sequence():
    a, b, got_a, got_b = await _pair()
    try:
        for _ in range(3):
            await a.send_ack(arsdk.BUF_C2D_ACK, arsdk.encode_command("Piloting.TakeOff"))
        assert [c.name for c, _ in got_b] == ["Piloting.TakeOff"] * 3
        assert a._seq[arsdk.BUF_C2D_ACK] == 2  # per-buffer sequence numbers 0, 1, 2
        a.send_ping()
        await asyncio.sleep(0.05)
        assert a.stats.pongs_received == 1 and a.rtt is not None and 0 <= a.rtt < 0.05
    finally:
        a.close()
        b.close()


async def test_duplicate_acked_frames_delivered_once_but_acked_twice():
    a, b, _, got_b = await _pair()
    try:
        frame = arsdk.encode_frame(
            arsdk.Frame(arsdk.FRAME_DATA_WITH_ACK, 11, 42, arsdk.encode_command("Piloting.Landing"))
        )
        a.transmit(frame)
        a.transmit(frame)
        await asyncio.sleep(0.05)
        assert len(got_b) == 1 and b.stats.duplicates == 1
        assert b.stats.tx_frames == 2  # both copies acknowledged
    finally:
        a.close()
        b.close()


async def test_ack_timeout_retries_then_raises():
    a, b, _, _ = await _pair(ack_timeout=0.03, retries=3)
    b.close()  # nobody answers
    await asyncio.sleep(0.01)
    try:
        with pytest.raises(DeviceTimeout):
            await a.send_ack(arsdk.BUF_C2D_ACK, arsdk.encode_command("Piloting.TakeOff"))
        assert a.stats.retries == 3 and a.stats.ack_timeouts == 1 and a.stats.tx_frames == 4
    finally:
        a.close()
    with pytest.raises(DeviceError):
        await a.send_ack(arsdk.BUF_C2D_ACK, arsdk.encode_command("Piloting.TakeOff"))


async def test_unlimited_retries_until_closed_with_a_hook_per_retry():
    """retries=-1 repeats until acknowledged or the link closes (libARNetwork's infinite
    number, used by Parrot for the emergency buffer), calling on_retry for every repeat."""
    a, b, _, _ = await _pair(ack_timeout=0.02, retries=2)
    b.close()  # nobody answers
    seen: list[int] = []
    send = asyncio.create_task(
        a.send_ack(
            arsdk.BUF_C2D_EMERGENCY,
            arsdk.encode_command("Piloting.Emergency"),
            retries=-1,
            on_retry=seen.append,
        )
    )
    try:
        await wait_until(lambda: len(seen) >= 10, 20.0, "10 repeats")  # far past retries=2
        assert not send.done() and seen[:3] == [1, 2, 3]
    finally:
        a.close()
    with pytest.raises(DeviceError):
        await send
    assert a.stats.ack_timeouts == 0  # it never gave up on its own


async def test_malformed_datagrams_counted():
    a, b, _, got_b = await _pair()
    try:
        a.transmit(b"\x02\x0a")
        a.transmit(arsdk.encode_frame(arsdk.Frame(arsdk.FRAME_DATA, 10, 0, b"\x01\x00")))
        a.transmit(arsdk.encode_frame(arsdk.Frame(arsdk.FRAME_DATA, 10, 1, bytes([1, 77, 0, 0]))))
        await asyncio.sleep(0.05)
        assert b.stats.malformed == 2 and b.stats.unknown_commands == 1 and got_b == []
    finally:
        a.close()
        b.close()


async def test_discovery_handshake_roundtrip_and_refusal():
    seen: list[bytes] = []

    async def serve(reader, writer, status=0):
        seen.append(await reader.readuntil(b"\x00"))
        writer.write(b'{"status": %d, "c2d_port": 54321}\x00' % status)
        await writer.drain()
        writer.close()

    ok = await asyncio.start_server(serve, "127.0.0.1", 0)
    bad = await asyncio.start_server(lambda r, w: serve(r, w, status=-1), "127.0.0.1", 0)
    ok_port = ok.sockets[0].getsockname()[1]
    try:
        reply = await arsdk.discovery_handshake("127.0.0.1", ok_port, 43210)
        assert reply["c2d_port"] == 54321
        assert b'"d2c_port": 43210' in seen[0] and b'"controller_type"' in seen[0]
        with pytest.raises(DeviceError, match="refused"):
            await arsdk.discovery_handshake("127.0.0.1", bad.sockets[0].getsockname()[1], 43210)
    finally:
        ok.close()
        bad.close()
    with pytest.raises(DeviceError):
        await arsdk.discovery_handshake("127.0.0.1", ok_port, 1, timeout=0.5)  # closed: refused


def test_ping_payload_is_timespec():
    assert arsdk.PING_FORMAT.size == 16
    sec, nsec = arsdk.PING_FORMAT.unpack(arsdk.PING_FORMAT.pack(12, 500_000_000))
    assert sec + nsec / 1e9 == pytest.approx(12.5)
    assert math.isfinite(sec)
