"""Myo driver against an emulated armband over bleak + bumble (in-process LocalLink)."""

from __future__ import annotations

import math
import struct

import pytest
from bumble.link import LocalLink

from drivers.ble.bumble_backend import client_backend
from drivers.ble.myo import create_imu, vibrate_command
from pointd.core.types import Battery, Haptic, Led, LedMode
from tests.peers import wait_until
from tests.peers.ble_link import (
    RecordingSink,
    count_losses,
    decode_seq,
    running,
    stop_peers_after_test,  # noqa: F401
)
from tests.peers.myo_peer import MyoPeer

pytestmark = pytest.mark.timeout(60)


async def armband(**cfg: object):
    link = LocalLink()
    peer = await MyoPeer(link).start()
    imu = create_imu(
        {"kind": "myo", "name": "carol", "address": peer.address, **cfg},
        backend=client_backend(link),
    )
    return peer, imu


async def test_connect_configure_stream_and_stop():
    peer, imu = await armband()
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: len(sink.samples) >= 40, what="40 IMU samples")
        # myohw: set mode (EMG off, IMU data, classifier off), never sleep, unlock hold
        assert [c.hex() for c in peer.received] == ["0103000100", "090101", "0a0102"]
        assert peer.errors == []
        s = sink.samples[-1]
        assert s.accel == (0.0, 0.0, 1.0)
        assert s.gyro == pytest.approx((0.0, 0.0, math.radians(1.0)))
        seqs = [decode_seq(x.q) for x in sink.samples]
        assert count_losses(seqs) == 0 and seqs[0] == 0
        await wait_until(lambda: len(sink.samples) >= 100, what="100 samples")
        assert 40 < imu.stats["rate_hz"] < 60
        assert sink.batteries == [Battery(fraction=0.64)]
        assert imu.firmware == (1, 5, 1970, 2)
    assert [c.hex() for c in peer.received[3:]] == ["0103000000", "090100", "0a0100"]
    assert peer.mode == (0, 0, 0) and peer.sleep_mode == 0 and peer.unlocked == 0


async def test_vibrate_short_medium_long():
    peer, imu = await armband()
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: sink.samples, what="stream")
        for ms in (100, 500, 1500):
            await imu.vibrate(Haptic(100, ms))
        await imu.set_led(Led((255, 0, 40), LedMode.BLINK))  # shown solid
        await wait_until(lambda: len(peer.vibrations) == 3 and peer.leds, what="outputs")
        assert peer.leds == (b"\xff\x00\x28", b"\xff\x00\x28")
        await imu.set_led(Led((255, 0, 40), LedMode.OFF))
        await wait_until(lambda: peer.leds == (bytes(3), bytes(3)), what="LEDs off")
    assert peer.vibrations == [1, 2, 3]
    assert peer.errors == []
    assert vibrate_command(Haptic(10, 299)) == bytes.fromhex("030101")


async def test_disconnect_reconnect_and_malformed():
    peer, imu = await armband(reconnect_max_s=0.5)
    sink = RecordingSink()
    async with running(imu, sink) as task:
        await wait_until(lambda: len(sink.samples) >= 20, what="stream")
        sent = await peer.send_malformed()
        await wait_until(lambda: imu.stats["dropped_malformed"] == len(sent), what="drops")
        await peer.disconnect()
        before = len(sink.samples)
        await wait_until(lambda: imu.stats["connects"] == 2, timeout=10, what="reconnect")
        await wait_until(lambda: len(sink.samples) > before + 20, what="stream resumes")
        assert not task.done()
        assert peer.connections == 2 and imu.stats["reconnects"] == 1
        assert "stale" in sink.states()
        # the second session configured the armband again
        assert [c.hex() for c in peer.received].count("0103000100") == 2


def test_decoder_scales():
    imu = create_imu({"kind": "myo", "name": "x", "address": "AA:BB:CC:DD:EE:FF"})
    got = []
    imu.decoder.on_sample = got.append
    imu.decoder.feed(struct.pack("<10h", 0, 16384, 0, 0, -2048, 1024, 0, 160, 0, -16), 3.0)
    assert got[0].q == (0.0, 1.0, 0.0, 0.0)
    assert got[0].accel == (-1.0, 0.5, 0.0)
    assert got[0].gyro == pytest.approx((math.radians(10), 0.0, -math.radians(1)))
    imu.decoder.feed(b"\x01\x02", 3.1)
    assert imu.decoder.dropped_malformed == 1 and imu.decoder.received == 2


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"address": "AA:BB:CC:DD:EE:FF", "fusion_mode": "ndof"}, "fusion_mode"),
        ({"device_name": 7}, "device_name"),
        ({"address": "AA:BB:CC:DD:EE:FF", "stale_after_s": "soon"}, "stale_after_s"),
    ],
)
def test_bad_config_names_the_key(table, key):
    with pytest.raises(ValueError, match=key):
        create_imu({"kind": "myo", "name": "carol", **table})
