"""An emulated Myo armband as a bumble GATT server speaking myohw.

Services as in myohw.h: control (info 0101, firmware 0201, command 0401), IMU
data (0402, notify), battery 180F/2A19. It records and checks the commands
(`[cmd, len, payload]`, lengths must match), streams IMU packets at 50 Hz while
the IMU mode is on (yaw carries a sequence number), records vibrations, and can
drop the link or send malformed packets.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import time

from bumble.device import Connection
from bumble.gatt import Characteristic, CharacteristicValue, Service
from bumble.link import LocalLink

from tests.peers.ble_link import EmulatedPeripheral, seq_quaternion

logger = logging.getLogger(__name__)


def _uuid(short: int) -> str:
    return f"D506{short:04X}-A904-DEB9-4748-2C7F4A124842"


CONTROL_SERVICE, IMU_SERVICE = _uuid(0x0001), _uuid(0x0002)
INFO, FIRMWARE, COMMAND, IMU_DATA = _uuid(0x0101), _uuid(0x0201), _uuid(0x0401), _uuid(0x0402)
#: myohw_command_t -> payload length
COMMAND_LENGTHS = {0x01: 3, 0x03: 1, 0x04: 0, 0x06: 6, 0x09: 1, 0x0A: 1, 0x0B: 1}


class MyoPeer(EmulatedPeripheral):
    """Emulated Myo (firmware 1.5.1970, hardware rev 2)."""

    advertised_service = CONTROL_SERVICE

    def __init__(
        self,
        transport: LocalLink | str,
        *,
        name: str = "Myo",
        address: str | None = None,
        rate_hz: float = 50.0,
    ) -> None:
        super().__init__(transport, name=name, address=address)
        self.rate_hz = rate_hz
        self.received: list[bytes] = []
        self.errors: list[str] = []
        self.mode = (0, 0, 0)  # emg, imu, classifier
        self.sleep_mode = 0
        self.unlocked = 0
        self.vibrations: list[int] = []
        self.leds: tuple[bytes, bytes] | None = None  # (logo rgb, bar rgb)
        self.battery = 64
        self.seq = 0
        self.sent = 0
        self.imu_char: Characteristic | None = None
        self._stream: asyncio.Task | None = None

    def services(self) -> list[Service]:
        """Control, IMU data and battery services."""
        read, ro = Characteristic.Properties.READ, Characteristic.READABLE
        self.imu_char = Characteristic(IMU_DATA, Characteristic.Properties.NOTIFY, ro, b"")
        control = Service(
            CONTROL_SERVICE,
            [
                Characteristic(INFO, read, ro, bytes(20)),
                Characteristic(FIRMWARE, read, ro, struct.pack("<4H", 1, 5, 1970, 2)),
                Characteristic(
                    COMMAND,
                    Characteristic.Properties.WRITE,
                    Characteristic.WRITEABLE,
                    CharacteristicValue(write=self._on_command),
                ),
            ],
        )
        battery = Service(
            "180F",
            [
                Characteristic(
                    "2A19", read, ro, CharacteristicValue(read=lambda _c: bytes([self.battery]))
                )
            ],
        )
        return [control, Service(IMU_SERVICE, [self.imu_char]), battery]

    def _error(self, text: str) -> None:
        logger.warning("myo peer: %s", text)
        self.errors.append(text)

    def _on_command(self, _connection: Connection, value: bytes) -> None:
        data = bytes(value)
        self.received.append(data)
        if len(data) < 2 or data[0] not in COMMAND_LENGTHS:
            self._error(f"unknown command {data.hex()}")
            return
        if data[1] != COMMAND_LENGTHS[data[0]] or len(data) != 2 + data[1]:
            self._error(f"bad length in {data.hex()}")
            return
        cmd = data[0]
        if cmd == 0x01:
            self.mode = (data[2], data[3], data[4])
            self._maybe_stream()
        elif cmd == 0x03:
            if data[2] not in (1, 2, 3):
                self._error(f"bad vibration type {data[2]}")
            self.vibrations.append(data[2])
        elif cmd == 0x06:
            self.leds = (data[2:5], data[5:8])
        elif cmd == 0x09:
            self.sleep_mode = data[2]
        elif cmd == 0x0A:
            self.unlocked = data[2]

    def on_connected(self, connection: Connection) -> None:
        """Resume streaming if the IMU mode survived a drop."""
        self._maybe_stream()

    def on_disconnected(self) -> None:
        """Stop the stream task (nobody to send to)."""
        if self._stream is not None:
            self._stream.cancel()
            self._stream = None

    def _maybe_stream(self) -> None:
        on = self.mode[1] in (1, 3) and self.connection is not None
        if on and self._stream is None:
            self._stream = self.spawn(self._run_stream())
        elif not on and self._stream is not None:
            self._stream.cancel()
            self._stream = None

    def packet(self, seq: int) -> bytes:
        """One IMU packet: sequence-coded orientation, 1 g down, slow yaw rate."""
        q = [round(c * 16384) for c in seq_quaternion(seq)]
        return struct.pack("<10h", *q, 0, 0, 2048, 0, 0, 16)

    async def _run_stream(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while True:
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if await self.notify(self.imu_char, self.packet(self.seq)):
                self.seq += 1
                self.sent += 1

    async def send_malformed(self) -> list[bytes]:
        """Short, long and non-unit-quaternion packets a client must drop."""
        packets = [b"\x00", bytes(19), bytes(21), struct.pack("<10h", *([0] * 10))]
        for p in packets:
            await self.notify(self.imu_char, p)
        return packets
