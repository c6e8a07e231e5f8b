"""An emulated MetaWear board (MetaMotionR or MetaMotionS) as a bumble GATT server.

It answers module discovery with the bytes MetaWear-SDK-Cpp's own tests use
for a real MMR (model "5", BMI160: gyro impl 0) and MMS (model "8", BMI270:
gyro impl 1), records every command and CHECKS them against the SDK's exact
sequences (literal bytes below, copied from the SDK's expected lists, not from
the driver). Like the real board it keeps running sensors and subscriptions
across disconnects. It streams quaternions at 100 Hz (yaw carries a sequence
number), emits button presses, answers battery reads, applies LED and haptic
commands, and on request drops the link or sends malformed packets.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import time
from typing import Any

from bumble.device import Connection
from bumble.gatt import Characteristic, CharacteristicValue, Service
from bumble.link import LocalLink

from tests.peers.ble_link import EmulatedPeripheral, seq_quaternion

logger = logging.getLogger(__name__)

SERVICE = "326A9000-85CB-9195-D9DD-464CFBBAE75A"
COMMAND = "326A9001-85CB-9195-D9DD-464CFBBAE75A"
NOTIFY = "326A9006-85CB-9195-D9DD-464CFBBAE75A"


def _h(*items: str) -> list[bytes]:
    return [bytes.fromhex(i) for i in items]


#: Module discovery replies of the SDK tests (test/common.py), per model.
DISCOVERY = {
    "MetaMotionR": dict(
        (b[0], b)
        for b in _h(
            "01800000",
            "02800000",
            "03800101",
            "0480010000030102",
            "058000010303030301",
            "06800000",
            "07800000",
            "08800000",
            "098000001c",
            "0a8000001c",
            "0b80000208802b0000",
            "0c80000008",
            "0d800001",
            "0f80000108",
            "1080",
            "11800003",
            "12800000",
            "13800001",
            "14800000",
            "15800001",
            "1680",
            "1780",
            "1880",
            "198000000300060002000100",
            "fe800002",
        )  # fmt: skip
    ),
    "MetaMotionS": dict(
        (b[0], b)
        for b in _h(
            "01800000",
            "028000010300",
            "03800400",
            "0480010000030102",
            "0580000203030303030301",
            "06800000",
            "07800000",
            "08800000",
            "098000001c",
            "0a8000001c",
            "0b800003080000fb030002",
            "0c80000008",
            "0d800001",
            "0e80",
            "0f8000020800",
            "1080",
            "118000090700",
            "12800000",
            "13800100",
            "14800000",
            "15800002",
            "1680",
            "1780",
            "1880",
            "198000030300060002000100",
            "fe80000503",
        )  # fmt: skip
    ),
}
MODEL_NUMBER = {"MetaMotionR": b"5", "MetaMotionS": b"8"}

#: The SDK's expected command lists (test_metawearboard TestTearDown, test_sensor_fusion,
#: test_sensor_fusion_config, test_accelerometer_bmi270) for 16 g / 2000 dps, quaternion.
TEARDOWN = _h("0908", "0a05", "0b0a")
CONFIG = {
    ("MetaMotionR", "ndof"): _h("19020113", "0303280c", "13032800", "1504040e", "150306"),
    ("MetaMotionR", "imuplus"): _h("19020213", "0303280c", "13032800"),
    ("MetaMotionS", "ndof"): _h("19020113", "0303a803", "13032800", "1504040e", "150306"),
    ("MetaMotionS", "imuplus"): _h("19020213", "0303a803", "13032800"),
}
START = {
    "ndof": _h(
        "03020100", "13020100", "15020100", "030101", "130101", "150101", "19030800", "190101"
    ),  # fmt: skip
    "imuplus": _h("03020100", "13020100", "030101", "130101", "19030800", "190101"),
}
STOP = {
    "ndof": _h(
        "190100", "1903007f", "030100", "130100", "150100", "03020001", "13020001", "15020001"
    ),  # fmt: skip
    "imuplus": _h("190100", "1903007f", "030100", "130100", "03020001", "13020001"),
}
MODES = {1: "ndof", 2: "imuplus"}
#: Commands outside the fusion config/start/stop sequences that a client may send.
SIDE_COMMANDS = ("0101", "1907", "1109", "0203", "0201", "0202", "0801")


class MetaWearPeer(EmulatedPeripheral):
    """Emulated MetaMotionR / MetaMotionS board."""

    advertised_service = SERVICE

    def __init__(
        self,
        transport: LocalLink | str,
        *,
        model: str = "MetaMotionR",
        name: str = "MetaWear",
        address: str | None = None,
        rate_hz: float = 100.0,
    ) -> None:
        if model not in DISCOVERY:
            raise ValueError(f"model must be one of {sorted(DISCOVERY)}")
        super().__init__(transport, name=name, address=address)
        self.model = model
        self.rate_hz = rate_hz
        self.received: list[bytes] = []
        self.errors: list[str] = []
        self.session_start = 0
        self.silent_modules: set[int] = set()
        self.battery = (87, 4012)
        self.leds: dict[int, bytes] = {}
        self.led_playing = False
        self.led_log: list[bytes] = []
        self.haptics: list[tuple[int, int]] = []
        self.interval_requests: list[tuple[int, int, int, int]] = []
        # board state that survives disconnects, as on the real board
        self.fusion_running = False
        self.fusion_mode: str | None = None
        self.output_mask = 0
        self.quat_subscribed = False
        self.switch_subscribed = False
        self.seq = 0
        self.sent = 0
        self.sent_at: list[float] = []  # host time of each quaternion sent, by sequence
        self.starts = 0
        self._stream: asyncio.Task | None = None
        self.notify_char: Characteristic | None = None

    # GATT --------------------------------------------------------------------------------

    def services(self) -> list[Service]:
        """MetaWear service (command + notify) and Device Information (model, firmware)."""
        self.notify_char = Characteristic(
            NOTIFY, Characteristic.Properties.NOTIFY, Characteristic.READABLE, b""
        )
        command = Characteristic(
            COMMAND,
            Characteristic.Properties.WRITE | Characteristic.Properties.WRITE_WITHOUT_RESPONSE,
            Characteristic.WRITEABLE,
            CharacteristicValue(write=self._on_command),
        )
        info = Service(
            "180A",
            [
                Characteristic(
                    "2A24",
                    Characteristic.Properties.READ,
                    Characteristic.READABLE,
                    MODEL_NUMBER[self.model],
                ),  # fmt: skip
                Characteristic(
                    "2A26", Characteristic.Properties.READ, Characteristic.READABLE, b"1.7.3"
                ),  # fmt: skip
                Characteristic(
                    "2A29",
                    Characteristic.Properties.READ,
                    Characteristic.READABLE,
                    b"MbientLab Inc",
                ),  # fmt: skip
            ],
        )
        return [Service(SERVICE, [command, self.notify_char]), info]

    def on_connected(self, connection: Connection) -> None:
        """A new session: checks apply from here."""
        self.session_start = len(self.received)
        self._maybe_stream()

    def on_disconnected(self) -> None:
        """The link dropped: sensors keep running on the board (but nobody hears them)."""
        if self._stream is not None:
            self._stream.cancel()
            self._stream = None

    # commands ----------------------------------------------------------------------------

    def session(self) -> list[bytes]:
        """Commands of the current connection, discovery reads excluded."""
        return [
            c for c in self.received[self.session_start :] if not (len(c) == 2 and c[1] == 0x80)
        ]

    def _error(self, text: str) -> None:
        logger.warning("metawear peer: %s", text)
        self.errors.append(text)

    def _reply(self, data: bytes) -> None:
        self.spawn(self.notify(self.notify_char, data))

    def _on_command(self, _connection: Connection, value: bytes) -> None:
        data = bytes(value)
        self.received.append(data)
        if len(data) < 2:
            self._error(f"command too short: {data.hex()}")
            return
        module, register = data[0], data[1]
        if register == 0x80:
            if module in self.silent_modules:
                return
            self._reply(DISCOVERY[self.model].get(module, bytes([module, 0x80])))
        elif data == b"\x11\x8c":
            charge, mv = self.battery
            self._reply(b"\x11\x8c" + struct.pack("<BH", charge, mv))
        elif module == 0x19:
            self._fusion(data)
        elif module == 0x01 and register == 0x01 and len(data) == 3:
            self.switch_subscribed = data[2] == 1
        elif module == 0x02:
            self._led(data)
        elif module == 0x08 and register == 0x01 and len(data) == 6 and data[5] == 0:
            self.haptics.append((data[2], struct.unpack_from("<H", data, 3)[0]))
        elif data[:2] == b"\x11\x09" and len(data) == 10:
            self.interval_requests.append(struct.unpack_from("<4H", data, 2))
            self.spawn(self._update_interval(*self.interval_requests[-1]))
        elif data in TEARDOWN or module in (0x03, 0x13, 0x15):
            pass  # sensor registers are checked as part of the fusion sequences
        else:
            self._error(f"unexpected command {data.hex()}")

    def _fusion(self, data: bytes) -> None:
        register = data[1]
        if register == 0x02 and len(data) == 4:
            if self.fusion_running:
                self._error("fusion reconfigured while still running (leftovers not stopped)")
            self.fusion_mode = MODES.get(data[2])
            if self.fusion_mode is None:
                self._error(f"unknown fusion mode {data[2]}")
        elif register == 0x03 and len(data) == 4:
            self.output_mask = (self.output_mask | data[2]) & ~data[3]
        elif register == 0x07 and len(data) == 3:
            self.quat_subscribed = data[2] == 1
        elif register == 0x01 and len(data) == 3:
            if data[2] == 1:
                self._check_start()
                self.fusion_running = True
                self.starts += 1
            else:
                self.fusion_running = False
            self._maybe_stream()
        else:
            self._error(f"unexpected sensor fusion command {data.hex()}")

    def _check_start(self) -> None:
        """On `19 01 01`: the session must hold teardown, then config + start, as the SDK sends."""
        session = self.session()
        if session[:3] != TEARDOWN:
            self._error(
                f"session did not start with the SDK teardown: {[c.hex() for c in session[:3]]}"
            )
        configs = [i for i, c in enumerate(session) if c[:2] == b"\x19\x02"]
        if not configs:
            self._error("fusion started without a config")
            return
        mode = self.fusion_mode or "?"
        sequence = [c for c in session[configs[-1] :] if c[:2].hex() not in SIDE_COMMANDS]
        expected = CONFIG.get((self.model, mode), []) + START.get(mode, [])
        if sequence != expected:
            self._error(
                f"config/start for {self.model} {mode} differs from the SDK: got "
                f"{[c.hex() for c in sequence]}, want {[c.hex() for c in expected]}"
            )

    def stop_sequence_seen(self, mode: str) -> bool:
        """True when the SDK's stop sequence arrived, in order, in this session."""
        want = STOP[mode]
        session = [c for c in self.session() if c[:2].hex() not in SIDE_COMMANDS]
        return any(session[i : i + len(want)] == want for i in range(len(session)))

    def _led(self, data: bytes) -> None:
        self.led_log.append(data)
        if data[1] == 0x03 and len(data) == 17:
            self.leds[data[2]] = data
        elif data == b"\x02\x01\x01":
            self.led_playing = True
        elif data == b"\x02\x02\x01":
            self.leds.clear()
            self.led_playing = False
        else:
            self._error(f"unexpected LED command {data.hex()}")

    async def _update_interval(self, lo: int, hi: int, latency: int, timeout: int) -> None:
        if self.connection is None:
            return
        try:
            await self.connection.update_parameters(lo * 1.25, hi * 1.25, latency, timeout * 10.0)
        except Exception as exc:  # controllers may refuse; the request is still recorded
            logger.debug("connection update refused: %s", exc)

    # streaming ---------------------------------------------------------------------------

    def _maybe_stream(self) -> None:
        if self.fusion_running and self.connection is not None and self._stream is None:
            self._stream = self.spawn(self._run_stream())
        elif not self.fusion_running and self._stream is not None:
            self._stream.cancel()
            self._stream = None

    async def _run_stream(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while True:
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if not (self.quat_subscribed and self.output_mask & 0x08):
                continue
            w, x, y, z = seq_quaternion(self.seq)
            t = time.monotonic()
            if await self.notify(self.notify_char, b"\x19\x07" + struct.pack("<4f", w, x, y, z)):
                self.sent_at.append(t)
                self.seq += 1
                self.sent += 1

    # test controls -----------------------------------------------------------------------

    async def press_button(self, pressed: bool = True) -> bool:
        """Notify a switch press or release (only if the client subscribed)."""
        if not self.switch_subscribed:
            return False
        return await self.notify(self.notify_char, b"\x01\x01" + bytes([int(pressed)]))

    async def send_malformed(self) -> list[bytes]:
        """Send packets a client must drop: short, wrong module, garbage, bad values."""
        packets = [
            b"\x19",
            b"\x19\x07\x00\x00",
            b"\x42\x42\x01\x02",
            b"\x19\x07" + struct.pack("<4f", float("nan"), 0, 0, 0),
            b"\x19\x07" + struct.pack("<4f", 7.0, 0, 0, 0),
            b"\x01\x01\x07",
            bytes(range(20)),
        ]
        for p in packets:
            await self.notify(self.notify_char, p)
        return packets

    def status(self) -> dict[str, Any]:
        """A summary for assertions and logs."""
        return {
            "connections": self.connections,
            "fusion_running": self.fusion_running,
            "sent": self.sent,
            "errors": list(self.errors),
        }
