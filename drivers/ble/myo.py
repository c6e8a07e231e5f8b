"""Thalmic Myo armband as an IMU source, speaking the published myohw protocol.

UUIDs are d506XXXX-a904-deb9-4748-2c7f4a124842. Commands `[cmd, len, ...]` go
to 0401: set mode (EMG off, IMU data on, classifier off) `01 03 00 01 00`,
never sleep `09 01 01`, unlock hold `0a 01 02`, vibrate `03 01 1|2|3`, LEDs
`06 06 rgb rgb` (undocumented in myohw.h). IMU
notifications on 0402 are 10 little-endian int16: quaternion w,x,y,z / 16384,
accelerometer / 2048 g, gyroscope / 16 deg/s, at 50 Hz. Battery: 180F/2A19.
On stop: IMU off, normal sleep, lock, unsubscribe.

Driver options: the common `reconnect_max_s`, `stale_after_s`, `battery_poll_s` of drivers.ble.base.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Mapping
from typing import Any

from bleak import BleakClient

from drivers.ble.base import COMMON_KEYS, BleImuSource, Malformed, NotificationDecoder, check_table
from pointd.core.types import Battery, Haptic, Led, LedMode, Sample

logger = logging.getLogger(__name__)


def myo_uuid(short: int) -> str:
    """Expand a 16-bit Myo id into its 128-bit UUID."""
    return f"d506{short:04x}-a904-deb9-4748-2c7f4a124842"


FIRMWARE_CHAR = myo_uuid(0x0201)
COMMAND_CHAR = myo_uuid(0x0401)
IMU_CHAR = myo_uuid(0x0402)
BATTERY_CHAR = "00002a19-0000-1000-8000-00805f9b34fb"

SET_MODE_IMU = bytes.fromhex("0103000100")
SET_MODE_OFF = bytes.fromhex("0103000000")
NEVER_SLEEP, NORMAL_SLEEP = bytes.fromhex("090101"), bytes.fromhex("090100")
UNLOCK_HOLD, LOCK = bytes.fromhex("0a0102"), bytes.fromhex("0a0100")
ORIENTATION_SCALE, ACCEL_SCALE, GYRO_SCALE = 16384.0, 2048.0, 16.0
DEG = math.pi / 180.0


def vibrate_command(haptic: Haptic) -> bytes:
    """The Myo knows short, medium and long: pick by duration (< 300, < 700, else)."""
    ms = haptic.duration_ms
    kind = 1 if ms < 300 else 2 if ms < 700 else 3
    return bytes((0x03, 0x01, kind))


def led_command(led: Led) -> bytes:
    """`06 06 logo_rgb bar_rgb`: not in myohw.h, but what the firmware takes (as dl-myo sends)."""
    rgb = (0, 0, 0) if led.mode == LedMode.OFF else tuple(max(0, min(255, c)) for c in led.rgb)
    return bytes((0x06, 0x06, *rgb, *rgb))


class MyoDecoder(NotificationDecoder):
    """Parses 0402 IMU notifications into samples with accel (g) and gyro (rad/s)."""

    def __init__(self) -> None:
        super().__init__()
        self.on_sample: Any = None

    def decode(self, data: bytes, t: float) -> None:
        """One 20-byte IMU packet -> one Sample."""
        if len(data) != 20:
            raise Malformed(f"IMU packet of {len(data)} bytes")
        v = struct.unpack("<10h", data)
        q = tuple(c / ORIENTATION_SCALE for c in v[0:4])
        norm = math.sqrt(sum(c * c for c in q))
        if not 0.9 < norm < 1.1:
            raise Malformed(f"quaternion norm {norm:.3f}")
        accel = tuple(c / ACCEL_SCALE for c in v[4:7])
        gyro = tuple(c / GYRO_SCALE * DEG for c in v[7:10])
        if self.on_sample is not None:
            self.on_sample(Sample(t=t, q=q, accel=accel, gyro=gyro))  # type: ignore[arg-type]


class Myo(BleImuSource):
    """A Myo armband streaming its IMU at 50 Hz."""

    def __init__(self, cfg: Mapping[str, Any], backend: type | None = None) -> None:
        super().__init__(cfg, MyoDecoder(), backend)
        self.decoder.on_sample = self.emit_sample
        self.firmware: tuple[int, int, int, int] | None = None

    async def _send(self, client: BleakClient, *commands: bytes) -> None:
        for c in commands:
            await client.write_gatt_char(COMMAND_CHAR, c, response=True)

    async def _configure(self, client: BleakClient) -> None:
        raw = await client.read_gatt_char(FIRMWARE_CHAR)
        if len(raw) >= 8:
            self.firmware = struct.unpack_from("<4H", raw)  # type: ignore[assignment]
        await client.start_notify(IMU_CHAR, self._on_notify)
        await self._send(client, SET_MODE_IMU, NEVER_SLEEP, UNLOCK_HOLD)
        await self.read_battery(client)
        logger.info("%s: Myo firmware %s", self.name, self.firmware)

    async def _shutdown(self, client: BleakClient) -> None:
        await self._send(client, SET_MODE_OFF, NORMAL_SLEEP, LOCK)
        await client.stop_notify(IMU_CHAR)

    async def read_battery(self, client: BleakClient | None = None) -> Battery:
        """Read the standard battery level (percent); also delivered to the sink."""
        client = client or self.require_client()
        raw = await client.read_gatt_char(BATTERY_CHAR)
        battery = Battery(fraction=min(raw[0], 100) / 100.0 if raw else None)
        self._sink.on_battery(battery)
        return battery

    async def set_led(self, led: Led) -> None:
        """Logo and bar LEDs to one colour (solid: the armband cannot blink or pulse)."""
        await self._send(self.require_client(), led_command(led))

    async def vibrate(self, haptic: Haptic) -> None:
        """Short, medium or long vibration chosen by the requested duration."""
        await self._send(self.require_client(), vibrate_command(haptic))

    def __repr__(self) -> str:
        return f"Myo({self.name!r}, {self._where()})"


def create_imu(cfg: Mapping[str, Any], *, backend: type | None = None) -> Myo:
    """Build a Myo source from the user's `imu` table (plus `name`); no I/O."""
    check_table(cfg, "myo", COMMON_KEYS)
    return Myo(cfg, backend=backend)
