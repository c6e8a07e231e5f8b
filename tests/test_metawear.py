"""MetaWear driver against emulated MetaMotionR / MetaMotionS boards over bleak + bumble.

Everything goes through bleak's public API with the bumble backend on an
in-process LocalLink; the emulated board checks the SDK's byte sequences.
"""

from __future__ import annotations

import asyncio
import struct
import time

import pytest
from bumble.link import LocalLink

from drivers.ble.bumble_backend import client_backend
from drivers.ble.metawear import create_imu, haptic_command, led_commands
from pointd.core.types import Battery, Haptic, Led, LedMode
from tests.peers import wait_until
from tests.peers.ble_link import (
    RecordingSink,
    count_losses,
    decode_seq,
    running,
    stop_peers_after_test,  # noqa: F401
)
from tests.peers.metawear_peer import MetaWearPeer

pytestmark = pytest.mark.timeout(60)


async def board(model: str = "MetaMotionR", **cfg: object):
    link = LocalLink()
    peer = await MetaWearPeer(link, model=model).start()
    table = {"kind": "metawear", "name": "alice", "address": peer.address, **cfg}
    imu = create_imu(table, backend=client_backend(link))
    return peer, imu


@pytest.mark.parametrize(
    ("model", "mode", "acc_cfg"),
    [
        ("MetaMotionR", "ndof", "0303280c"),
        ("MetaMotionS", "ndof", "0303a803"),
        ("MetaMotionS", "imuplus", "0303a803"),
    ],
)
async def test_connect_configure_stream(model, mode, acc_cfg):
    peer, imu = await board(model, fusion_mode=mode)
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: len(sink.samples) >= 60, what="60 samples")
        assert peer.errors == []
        session = [c.hex() for c in peer.session()]
        assert session[:3] == ["0908", "0a05", "0b0a"]
        assert acc_cfg in session
        assert ("1504040e" in session) == (mode == "ndof")
        assert session.index("190701") < session.index("190101")
        assert imu.model == model
        seqs = [decode_seq(s.q) for s in sink.samples]
        assert count_losses(seqs) == 0
        assert seqs[:5] == [0, 1, 2, 3, 4]
        await wait_until(lambda: len(sink.samples) >= 150, what="150 samples")
        assert 80 < imu.stats["rate_hz"] < 120
        assert imu.stats["connection_interval_ms"] is not None
        assert peer.interval_requests == [(6, 6, 0, 600)]
        states = sink.states()
        assert states[0] == "connecting" and "connected" in states
        assert sink.batteries == [Battery(fraction=0.87, volts=4.012)]
        assert all(abs(sum(c * c for c in s.q) - 1) < 1e-5 for s in sink.samples)
    assert peer.stop_sequence_seen(mode)
    assert not peer.fusion_running and not peer.quat_subscribed and not peer.switch_subscribed
    assert sink.states()[-1] == "disconnected"


async def test_connection_interval_requested_and_reported():
    peer, imu = await board(connection_interval_ms=30)
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: sink.samples, what="streaming")
        assert peer.interval_requests == [(24, 24, 0, 600)]  # 30 ms / 1.25
        await wait_until(lambda: imu.stats["connection_interval_ms"] == 30.0, what="30 ms link")
    assert imu.stats["connection_interval_ms"] is None  # no link, nothing to report


async def test_button_led_haptic():
    peer, imu = await board()
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: sink.samples, what="streaming")
        assert await peer.press_button(True)
        assert await peer.press_button(False)
        await wait_until(lambda: len(sink.buttons) == 2, what="two button events")
        assert [b.pressed for b in sink.buttons] == [True, False]

        await imu.set_led(Led((0, 255, 0), LedMode.BLINK))
        await wait_until(lambda: peer.led_playing, what="LED play")
        # SDK test_led blink preset (green), repeat forever (ff), no delay
        assert peer.leds == {0: bytes.fromhex("020300021f00000032000000f4010000ff")}
        await imu.set_led(Led((255, 0, 255), LedMode.PULSE))
        await wait_until(lambda: set(peer.leds) == {1, 2} and peer.led_playing, what="pulse")
        assert peer.leds[1][4:16] == bytes.fromhex("1f00d502f401d502d0070000")
        await imu.set_led(Led((0, 0, 0), LedMode.OFF))
        await wait_until(lambda: not peer.led_playing, what="LED off")
        assert peer.leds == {}

        await imu.vibrate(Haptic(strength_pct=50, duration_ms=300))
        await wait_until(lambda: peer.haptics, what="haptic")
        assert peer.haptics == [(124, 300)]
        assert peer.errors == []


def test_output_encodings_match_sdk():
    # mbl_mw_haptic_start_motor(100 %, 500 ms) -> 08 01 f8 f4 01 00
    assert haptic_command(Haptic(100, 500)) == bytes.fromhex("0801f8f40100")
    solid_red = led_commands(Led((255, 0, 0), LedMode.SOLID))
    assert solid_red[0] == bytes.fromhex("020201")
    assert solid_red[1] == bytes.fromhex("020301021f1f0000f4010000e8030000ff")
    assert solid_red[-1] == bytes.fromhex("020101")
    half = led_commands(Led((128, 0, 0), LedMode.SOLID))[1]
    assert half[4] == 16 and half[5] == 16


async def test_device_disconnect_then_reconnect_and_resubscribe():
    peer, imu = await board("MetaMotionS", reconnect_max_s=0.5)
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: len(sink.samples) >= 30, what="first stream")
        await peer.disconnect()
        await wait_until(lambda: "stale" in sink.states(), what="stale after drop")
        before = len(sink.samples)
        await wait_until(lambda: imu.stats["connects"] == 2, timeout=10, what="reconnect")
        await wait_until(lambda: len(sink.samples) >= before + 30, what="stream resumes")
        assert peer.connections == 2
        assert imu.stats["reconnects"] == 1
        assert peer.errors == []  # second session again began with teardown + stop
        assert peer.starts == 2
        seqs = [decode_seq(s.q) for s in sink.samples[before:]]
        assert count_losses(seqs) == 0


async def test_malformed_notifications_are_counted_and_dropped():
    peer, imu = await board()
    sink = RecordingSink()
    async with running(imu, sink) as task:
        await wait_until(lambda: len(sink.samples) >= 10, what="stream")
        sent = await peer.send_malformed()
        await wait_until(
            lambda: imu.stats["dropped_malformed"] == len(sent), what="all malformed dropped"
        )
        n = len(sink.samples)
        await wait_until(lambda: len(sink.samples) > n + 10, what="stream continues")
        assert not task.done()
        assert all(abs(c) <= 1.0 for s in sink.samples for c in s.q)


async def test_unanswered_discovery_times_out_clearly():
    peer, imu = await board(response_timeout_s=0.2, reconnect_max_s=0.2)
    peer.silent_modules = {0x19}
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: peer.connections >= 2, timeout=10, what="retry after timeout")
    details = [s.detail for s in sink.links if str(s.state) == "disconnected"]
    assert any("no answer to discovery of module 19" in d for d in details), details
    assert sink.samples == []


async def test_outputs_refused_while_disconnected():
    _peer, imu = await board()
    with pytest.raises(Exception, match="not connected"):
        await imu.vibrate(Haptic())


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"address": "AA:BB:CC:DD:EE:FF", "colour": "red"}, "colour"),
        ({"address": "AA:BB:CC:DD:EE:FF", "fusion_mode": "compass"}, "fusion_mode"),
        ({"address": "AA:BB:CC:DD:EE:FF", "transport": "hci0"}, "transport"),
        ({"address": "AA:BB:CC:DD:EE:FF", "arm": "middle"}, "arm"),
        ({"address": "AA:BB:CC:DD:EE:FF", "connection_interval_ms": 2}, "connection_interval_ms"),
        ({}, "address"),
        ({"address": "AA:BB:CC:DD:EE:FF", "kind": "myo"}, "kind"),
    ],
)
def test_bad_config_names_the_key(table, key):
    with pytest.raises(ValueError, match=key):
        create_imu({"kind": "metawear", "name": "bob", **table})


def test_config_accepts_documented_keys():
    imu = create_imu(
        {
            "kind": "metawear",
            "name": "bob",
            "device_name": "MetaWear",
            "transport": "bumble:tcp-client:127.0.0.1:19001",
            "arm": "right",
            "mount": "metawear",
            "fusion_mode": "imuplus",
            "connection_interval_ms": 15,
        }  # fmt: skip
    )
    assert imu.name == "bob" and imu.fusion_mode == "imuplus"
    assert imu.target.device_name == "MetaWear"


async def test_quaternion_decoding_of_sdk_packet():
    # test_sensor_fusion.py: 19 07 ... -> w=0.940, x=-0.050, y=-0.154, z=-0.301
    _peer, imu = await board()
    got = []
    imu.decoder.on_sample = got.append
    imu.decoder.feed(bytes.fromhex("19071b9b703f8c5e4dbd077f1dbe78029abe"), 1.0)
    assert [round(c, 3) for c in got[0].q] == [0.940, -0.050, -0.154, -0.301]
    assert got[0].t == 1.0
    imu.decoder.feed(b"\x19\x07" + struct.pack("<3f", 1, 0, 0), 2.0)
    assert imu.decoder.dropped_malformed == 1 and len(got) == 1


async def test_daemon_with_emulated_metawear():
    """The daemon runs with an emulated MetaWear instead of the simulated person."""
    from pointd.core.actions import UserLed, Vibrate
    from pointd.runtime.config import parse_config
    from pointd.runtime.daemon import Supervisor

    link = LocalLink()
    peer = await MetaWearPeer(link, model="MetaMotionS").start()
    imu_table = {"kind": "metawear", "address": peer.address, "arm": "right"}
    cfg = parse_config(
        {
            "tick_hz": 50,
            "recording": {"enabled": False},
            "users": [{"name": "alice", "imu": imu_table}],
        }
    )
    imu = create_imu({**imu_table, "name": "alice"}, backend=client_backend(link))
    sup = Supervisor(cfg, imus={"alice": imu})
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:

        def alice() -> dict:
            return sup.engine.snapshot(time.monotonic())["users"]["alice"]

        await wait_until(lambda: alice()["ray"] is not None, timeout=10, what="ray from samples")
        await wait_until(lambda: not alice()["stale"], what="fresh input in the engine")
        assert imu.stats["samples"] > 0 and alice()["link"]["state"] == "connected"
        assert alice()["battery"]["fraction"] == pytest.approx(0.87)
        assert await peer.press_button(True)
        await wait_until(lambda: alice()["buttons"] == [0], what="button held in the engine")
        # the engine answers a press with its own haptic cue, which reaches the board
        await wait_until(lambda: peer.haptics, what="engine's haptic cue")
        sup.dispatch(Vibrate("alice", Haptic(80, 120)))
        sup.dispatch(UserLed("alice", Led((0, 0, 255), LedMode.SOLID)))
        await wait_until(lambda: (198, 120) in peer.haptics and peer.led_playing, what="feedback")
        blue = bytes.fromhex("020302021f1f0000f4010000e8030000ff")
        assert blue in peer.led_log
        assert peer.errors == []
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 15) == 0
    assert peer.stop_sequence_seen("ndof")


async def test_found_by_advertised_name_and_battery_polled():
    link = LocalLink()
    peer = await MetaWearPeer(link, name="MetaWear-7").start()
    await MetaWearPeer(link, name="MetaWear-8").start()  # a neighbour that must not be taken
    imu = create_imu(
        {"kind": "metawear", "name": "erin", "device_name": "MetaWear-7", "battery_poll_s": 0.2},
        backend=client_backend(link),
    )
    sink = RecordingSink()
    async with running(imu, sink):
        await wait_until(lambda: sink.samples, what="stream from the named board")
        assert peer.connections == 1
        peer.battery = (55, 3800)
        await wait_until(
            lambda: sink.batteries[-1] == Battery(fraction=0.55, volts=3.8), what="battery poll"
        )
        assert peer.errors == []
