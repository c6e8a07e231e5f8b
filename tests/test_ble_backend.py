"""The bumble bleak backend, scan(), transports, and the decoders' robustness.

Includes the out-of-process path the daemon's config uses: an emulated board in
another process behind bumble's TCP virtual controllers, reached through
`transport = "bumble:tcp-client:127.0.0.1:PORT"`.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from bleak import BleakClient
from bleak.exc import BleakDeviceNotFoundError
from bumble.link import LocalLink
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.ble.base import METAWEAR_SERVICE, classify, parse_transport, scan
from drivers.ble.bumble_backend import client_backend, close_central
from drivers.ble.metawear import MetaWearDecoder
from drivers.ble.metawear import create_imu as create_metawear
from drivers.ble.myo import MyoDecoder
from drivers.ble.myo import create_imu as create_myo
from tests.peers import wait_until
from tests.peers.ble_link import (
    RecordingSink,
    count_losses,
    decode_seq,
    peer_over_tcp,
    running,
    seq_quaternion,
    stop_peers_after_test,  # noqa: F401
)
from tests.peers.metawear_peer import MetaWearPeer
from tests.peers.myo_peer import MyoPeer

pytestmark = pytest.mark.timeout(60)
REPO = Path(__file__).resolve().parents[1]


async def test_scan_lists_wearables_with_progress():
    link = LocalLink()
    mw = await MetaWearPeer(link, name="MetaWear").start()
    myo = await MyoPeer(link, name="Myo").start()
    progress: list[tuple[float, int]] = []
    results = await scan(
        0.6, backend=client_backend(link), on_progress=lambda f, n: progress.append((f, n))
    )
    by_address = {r.address: r for r in results}
    assert by_address[mw.address].kind == "metawear"
    assert by_address[mw.address].name == "MetaWear"
    assert by_address[myo.address].kind == "myo"
    assert all(isinstance(r.rssi, int) for r in results)
    fractions = [f for f, _ in progress]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and len(fractions) >= 4
    assert progress[-1][1] >= 2


async def test_client_read_write_notify_and_peer_disconnect():
    link = LocalLink()
    peer = await MetaWearPeer(link, model="MetaMotionS").start()
    dropped = asyncio.Event()
    client = BleakClient(
        peer.address, disconnected_callback=lambda _c: dropped.set(), backend=client_backend(link)
    )
    await client.connect()
    assert client.is_connected
    assert client.services.get_service(METAWEAR_SERVICE) is not None
    assert await client.read_gatt_char("00002a24-0000-1000-8000-00805f9b34fb") == b"8"
    replies: list[bytes] = []
    await client.start_notify(
        "326a9006-85cb-9195-d9dd-464cfbbae75a", lambda _c, d: replies.append(bytes(d))
    )
    await client.write_gatt_char(
        "326a9001-85cb-9195-d9dd-464cfbbae75a", b"\x13\x80", response=False
    )
    await wait_until(lambda: replies, what="discovery reply")
    assert replies == [bytes.fromhex("13800100")]  # MMS gyro: BMI270, impl 1
    assert client.mtu_size > 23
    await peer.disconnect(readvertise=False)
    await asyncio.wait_for(dropped.wait(), 5)
    assert not client.is_connected


async def test_connect_to_absent_device_fails_clearly_then_recovers():
    link = LocalLink()
    client = BleakClient("F1:DE:AD:00:00:01", backend=client_backend(link), timeout=0.3)
    with pytest.raises(BleakDeviceNotFoundError, match="not found"):
        await client.connect()
    peer = await MetaWearPeer(link).start()  # the shared central still connects afterwards
    client = BleakClient(peer.address, backend=client_backend(link), timeout=5)
    await client.connect()
    assert client.is_connected
    await client.disconnect()
    assert not client.is_connected


def test_transport_parsing():
    assert parse_transport("bluez") is None
    assert parse_transport("bumble:usb:0") == "usb:0"
    assert parse_transport("bumble:tcp-client:127.0.0.1:19001") == "tcp-client:127.0.0.1:19001"
    for bad in ("bumble:", "hci0", "", 3):
        with pytest.raises(ValueError, match="transport"):
            parse_transport(bad)
    assert classify(None, ["d5060001-a904-deb9-4748-2c7f4a124842"]) == "myo"
    assert classify("MetaWear", []) == "metawear"
    assert classify("Speaker", ["0000180f-0000-1000-8000-00805f9b34fb"]) is None


@given(st.lists(st.binary(max_size=24), max_size=40))
@settings(max_examples=200, deadline=None)
def test_decoders_never_raise_and_account_for_every_packet(packets):
    mw, myo = MetaWearDecoder(), MyoDecoder()
    out: list[object] = []
    mw.on_sample = mw.on_button = myo.on_sample = out.append
    for i, p in enumerate(packets):
        mw.feed(p, float(i))
        myo.feed(p, float(i))
    assert mw.received == myo.received == len(packets)
    assert len(out) + mw.dropped_malformed + myo.dropped_malformed == 2 * len(packets)


@given(st.integers(min_value=0, max_value=10**6))
def test_sequence_code_round_trips(seq):
    assert decode_seq(seq_quaternion(seq)) == seq % 4096


def test_loss_count_is_exact():
    assert count_losses([0, 1, 2, 5, 6, 4095, 0, 1]) == 2 + 4095 - 7


async def test_peer_in_other_process_over_tcp_virtual_controllers():
    """The daemon's path: config transport `bumble:tcp-client:...`, no backend argument."""
    address = "F1:AA:00:00:00:07"
    async with peer_over_tcp("metawear", address, "MetaMotionS") as spec:
        imu = create_metawear(
            {"kind": "metawear", "name": "dan", "address": address, "transport": f"bumble:{spec}"}
        )
        sink = RecordingSink()
        try:
            async with running(imu, sink):
                await wait_until(lambda: len(sink.samples) >= 100, timeout=20, what="samples")
                assert imu.model == "MetaMotionS"
                await wait_until(lambda: imu.stats["rate_hz"] > 80, what="rate")
                seqs = [decode_seq(s.q) for s in sink.samples]
                assert count_losses(seqs) == 0
        finally:
            await close_central(spec)


@pytest.mark.parametrize(("filename", "kind"), [("metawear.toml", "metawear"), ("myo.toml", "myo")])
def test_example_configs_build_real_drivers(filename, kind):
    import tomllib

    from pointd.runtime.config import build_imus, parse_config
    from pointd.runtime.devices import ImuSource

    cfg = parse_config(tomllib.loads((REPO / "config" / filename).read_text()))
    (imu,) = build_imus(cfg).values()
    assert isinstance(imu, ImuSource)
    assert type(imu).__module__ == f"drivers.ble.{kind}"
    assert imu.target.transport == "bluez" and imu.target.arm == "right"


async def test_two_wearables_share_one_bumble_central():
    link = LocalLink()
    mw = await MetaWearPeer(link).start()
    myo = await MyoPeer(link).start()
    backend = client_backend(link)
    a = create_metawear({"kind": "metawear", "name": "a", "address": mw.address}, backend=backend)
    b = create_myo({"kind": "myo", "name": "b", "address": myo.address}, backend=backend)
    sa, sb = RecordingSink(), RecordingSink()
    async with running(a, sa), running(b, sb):
        await wait_until(lambda: len(sa.samples) >= 100 and len(sb.samples) >= 50, what="both")
        assert count_losses([decode_seq(s.q) for s in sa.samples]) == 0
        assert count_losses([decode_seq(s.q) for s in sb.samples]) == 0
        assert sb.samples[-1].accel is not None and sa.samples[-1].accel is None
