"""MetaWear (MetaMotionR / RL / S) as an IMU source, speaking mbientlab's GATT protocol.

Commands `[module, register, payload...]` are written without response to
326a9001; everything comes back as notifications on 326a9006 (a read is the
register with bit 7 set). The sequences follow MetaWear-SDK-Cpp exactly:
teardown and stop first (the board keeps subscriptions and running sensors
across disconnects), module discovery, sensor-fusion config (the accelerometer
config byte differs between the BMI160 of the MMR and the BMI270 of the MMS),
quaternion output enable, subscribe, start; on the way out the reverse.

Driver options: `fusion_mode` = "ndof" (default) | "imuplus"; `connection_interval_ms`
(asked of the board, default 7.5, 0 leaves the link alone); `response_timeout_s` (default
2.0), plus the common `reconnect_max_s`, `stale_after_s`, `battery_poll_s` of drivers.ble.base.
"""

from __future__ import annotations

import asyncio
import logging
import struct
from collections.abc import Mapping
from typing import Any

from bleak import BleakClient

from drivers.ble.base import (
    COMMON_KEYS,
    BleImuSource,
    Malformed,
    NotificationDecoder,
    check_table,
    option,
)
from pointd.core.types import Battery, ButtonEvent, Haptic, Led, LedMode, Sample
from pointd.runtime.devices import DeviceError, DeviceTimeout

logger = logging.getLogger(__name__)

COMMAND_CHAR = "326a9001-85cb-9195-d9dd-464cfbbae75a"
NOTIFY_CHAR = "326a9006-85cb-9195-d9dd-464cfbbae75a"
MODEL_CHAR = "00002a24-0000-1000-8000-00805f9b34fb"
FIRMWARE_CHAR = "00002a26-0000-1000-8000-00805f9b34fb"

SWITCH, LED, ACC, HAPTIC, DATAPROC, EVENT, LOGGING, SETTINGS, GYRO, MAG, FUSION = (
    0x01, 0x02, 0x03, 0x08, 0x09, 0x0A, 0x0B, 0x11, 0x13, 0x15, 0x19,
)  # fmt: skip
DISCOVERED = (SWITCH, LED, ACC, HAPTIC, SETTINGS, GYRO, MAG, FUSION)
MODELS = {"5": "MetaMotionR", "8": "MetaMotionS"}
FUSION_MODES = {"ndof": 1, "imuplus": 2}
QUATERNION_BIT = 1 << 3
ACC_RANGE_16G, GYRO_RANGE_2000DPS = 3, 0
LED_COLOURS = ((1, 0), (0, 1), (2, 2))  # (rgb index, board colour): red 1, green 0, blue 2
#: SDK presets: (high, low, rise, high_time, fall, duration) for 31 = full intensity.
LED_PRESETS = {
    LedMode.SOLID: (31, 31, 0, 500, 0, 1000),
    LedMode.BLINK: (31, 0, 0, 50, 0, 500),
    LedMode.PULSE: (31, 0, 725, 500, 725, 2000),
}
GYRO_IMPL_BMI270 = 1


def cmd(*parts: int) -> bytes:
    """Bytes of one command."""
    return bytes(parts)


def acc_config(gyro_impl: int) -> bytes:
    """Accelerometer config for fusion (100 Hz, 16 g): BMI160 `28 0c`, BMI270 `a8 03`."""
    if gyro_impl == GYRO_IMPL_BMI270:
        return cmd(ACC, 0x03, 0xA8, ACC_RANGE_16G)
    return cmd(ACC, 0x03, 0x28, 0x0C)


def fusion_config(mode: str, gyro_impl: int) -> list[bytes]:
    """mbl_mw_sensor_fusion_write_config for 16 g / 2000 dps."""
    out = [
        cmd(FUSION, 0x02, FUSION_MODES[mode], ACC_RANGE_16G | (GYRO_RANGE_2000DPS + 1) << 4),
        acc_config(gyro_impl),
        cmd(GYRO, 0x03, 0x28, GYRO_RANGE_2000DPS),
    ]
    if mode == "ndof":
        out += [cmd(MAG, 0x04, 0x04, 0x0E), cmd(MAG, 0x03, 0x06)]
    return out


def _sensors(mode: str) -> tuple[int, ...]:
    return (ACC, GYRO, MAG) if mode == "ndof" else (ACC, GYRO)


def fusion_start(mode: str) -> list[bytes]:
    """mbl_mw_sensor_fusion_start with only the quaternion output enabled."""
    sensors = _sensors(mode)
    return (
        [cmd(m, 0x02, 0x01, 0x00) for m in sensors]
        + [cmd(m, 0x01, 0x01) for m in sensors]
        + [cmd(FUSION, 0x03, QUATERNION_BIT, 0x00), cmd(FUSION, 0x01, 0x01)]
    )


def fusion_stop(mode: str) -> list[bytes]:
    """mbl_mw_sensor_fusion_stop."""
    sensors = _sensors(mode)
    return (
        [cmd(FUSION, 0x01, 0x00), cmd(FUSION, 0x03, 0x00, 0x7F)]
        + [cmd(m, 0x01, 0x00) for m in sensors]
        + [cmd(m, 0x02, 0x00, 0x01) for m in sensors]
    )


TEARDOWN = [cmd(DATAPROC, 0x08), cmd(EVENT, 0x05), cmd(LOGGING, 0x0A)]
SUBSCRIBE_QUAT, UNSUBSCRIBE_QUAT = cmd(FUSION, 0x07, 0x01), cmd(FUSION, 0x07, 0x00)
SUBSCRIBE_SWITCH, UNSUBSCRIBE_SWITCH = cmd(SWITCH, 0x01, 0x01), cmd(SWITCH, 0x01, 0x00)
LED_PLAY, LED_STOP_CLEAR = cmd(LED, 0x01, 0x01), cmd(LED, 0x02, 0x01)
READ_BATTERY = cmd(SETTINGS, 0x8C)


def led_commands(led: Led) -> list[bytes]:
    """Stop+clear, then one pattern per lit channel (repeat forever), then play."""
    if led.mode == LedMode.OFF or not any(led.rgb):
        return [LED_STOP_CLEAR]
    high, low, rise, high_t, fall, duration = LED_PRESETS[led.mode]
    out = [LED_STOP_CLEAR]
    for index, colour in LED_COLOURS:
        level = led.rgb[index]
        if level <= 0:
            continue
        hi = max(1, round(high * min(level, 255) / 255))
        lo = min(hi, round(low * min(level, 255) / 255))
        out.append(
            cmd(LED, 0x03, colour, 0x02, hi, lo)
            + struct.pack("<HHHHH", rise, high_t, fall, duration, 0)
            + b"\xff"
        )
    out.append(LED_PLAY)
    return out


def haptic_command(haptic: Haptic) -> bytes:
    """Motor: duty = pct/100 * 248, pulse width in ms (u16)."""
    pct = min(100.0, max(0.0, float(haptic.strength_pct)))
    width = int(min(0xFFFF, max(1, round(haptic.duration_ms))))
    return cmd(HAPTIC, 0x01, round(pct / 100 * 248)) + struct.pack("<H", width) + b"\x00"


def connection_parameters(interval_ms: float) -> bytes:
    """`11 09` min/max interval in 1.25 ms units, latency 0, supervision timeout 6 s."""
    units = max(6, round(interval_ms / 1.25))
    return cmd(SETTINGS, 0x09) + struct.pack("<HHHH", units, units, 0, 600)


class MetaWearDecoder(NotificationDecoder):
    """Parses 326a9006 notifications: quaternions, switch, and pending read replies."""

    def __init__(self) -> None:
        super().__init__()
        self.on_sample: Any = None
        self.on_button: Any = None
        self.pending: dict[bytes, asyncio.Future[bytes]] = {}

    def decode(self, data: bytes, t: float) -> None:
        """Dispatch one packet by (module, register)."""
        if len(data) < 2:
            raise Malformed("shorter than a header")
        head = data[:2]
        waiter = self.pending.pop(head, None)
        if waiter is not None:
            if not waiter.done():
                waiter.set_result(data)
            return
        if head == b"\x19\x07":
            if len(data) != 18:
                raise Malformed(f"quaternion of {len(data)} bytes")
            w, x, y, z = struct.unpack_from("<4f", data, 2)
            if not all(abs(v) <= 1.01 for v in (w, x, y, z)):
                raise Malformed("quaternion component out of range")
            if self.on_sample is not None:
                self.on_sample(Sample(t=t, q=(w, x, y, z)))
            return
        if head == b"\x01\x01":
            if len(data) != 3 or data[2] > 1:
                raise Malformed("bad switch payload")
            if self.on_button is not None:
                self.on_button(ButtonEvent(t=t, pressed=data[2] == 1))
            return
        raise Malformed(f"unexpected module/register {head.hex()}")


class MetaWear(BleImuSource):
    """A MetaMotionR/RL/S bracelet streaming sensor-fusion quaternions at 100 Hz."""

    def __init__(self, cfg: Mapping[str, Any], backend: type | None = None) -> None:
        mode = option(cfg, "fusion_mode", str, "ndof").lower()
        if mode not in FUSION_MODES:
            raise ValueError(f"fusion_mode: must be one of {', '.join(FUSION_MODES)}, got {mode!r}")
        self.fusion_mode = mode
        self.interval_request_ms = float(option(cfg, "connection_interval_ms", (int, float), 7.5))
        if self.interval_request_ms < 0 or 0 < self.interval_request_ms < 7.5:
            raise ValueError("connection_interval_ms: must be 0 (leave alone) or >= 7.5")
        self.response_timeout_s = float(option(cfg, "response_timeout_s", (int, float), 2.0))
        if self.response_timeout_s <= 0:
            raise ValueError("response_timeout_s: must be positive")
        super().__init__(cfg, MetaWearDecoder(), backend)
        self.decoder.on_sample = self.emit_sample
        self.decoder.on_button = lambda e: self._sink.on_button(e)
        self.model: str | None = None
        self.firmware: str | None = None
        self.modules: dict[int, tuple[int, int]] = {}

    # wire helpers ------------------------------------------------------------------------

    async def _send(self, client: BleakClient, *commands: bytes) -> None:
        for c in commands:
            await client.write_gatt_char(COMMAND_CHAR, c, response=False)

    async def _request(self, client: BleakClient, command: bytes, what: str) -> bytes:
        """Write a read command and wait for the reply with the same header."""
        head = command[:2]
        future: asyncio.Future[bytes] = asyncio.get_running_loop().create_future()
        pending = self.decoder.pending
        pending[head] = future
        try:
            await self._send(client, command)
            return await asyncio.wait_for(future, self.response_timeout_s)
        except TimeoutError:
            raise DeviceTimeout(
                f"{self.name}: no answer to {what} ({command.hex()}) within "
                f"{self.response_timeout_s:g} s"
            ) from None
        finally:
            if pending.get(head) is future:
                del pending[head]

    async def _discover(self, client: BleakClient) -> None:
        self.modules = {}
        for module in DISCOVERED:
            reply = await self._request(
                client, cmd(module, 0x80), f"discovery of module {module:02x}"
            )
            if len(reply) > 2:
                self.modules[module] = (reply[2], reply[3] if len(reply) > 3 else 0)
        for need in (FUSION, ACC, GYRO):
            if need not in self.modules:
                raise DeviceError(f"{self.name}: board has no module {need:02x} (sensor fusion)")
        if self.fusion_mode == "ndof" and MAG not in self.modules:
            raise DeviceError(
                f"{self.name}: NDOF needs a magnetometer; use fusion_mode = 'imuplus'"
            )

    # hooks -------------------------------------------------------------------------------

    async def _configure(self, client: BleakClient) -> None:
        await client.start_notify(NOTIFY_CHAR, self._on_notify)
        model = (await client.read_gatt_char(MODEL_CHAR)).decode("ascii", "replace").strip("\0 ")
        self.model = MODELS.get(model, f"model {model}")
        self.firmware = (await client.read_gatt_char(FIRMWARE_CHAR)).decode("ascii", "replace")
        # leftovers from a previous session: the board keeps them across disconnects
        await self._send(client, *TEARDOWN, *fusion_stop("ndof"), UNSUBSCRIBE_QUAT,
                         UNSUBSCRIBE_SWITCH, LED_STOP_CLEAR)  # fmt: skip
        await self._discover(client)
        if self.interval_request_ms > 0:
            await self._send(client, connection_parameters(self.interval_request_ms))
        gyro_impl = self.modules[GYRO][0]
        await self._send(client, *fusion_config(self.fusion_mode, gyro_impl))
        await self._send(client, SUBSCRIBE_QUAT, SUBSCRIBE_SWITCH)
        await self._send(client, *fusion_start(self.fusion_mode))
        await self.read_battery(client)
        logger.info(
            "%s: %s fw %s, fusion %s, gyro impl %d",
            self.name, self.model, self.firmware, self.fusion_mode, gyro_impl,
        )  # fmt: skip

    async def _shutdown(self, client: BleakClient) -> None:
        await self._send(client, *fusion_stop(self.fusion_mode), UNSUBSCRIBE_QUAT,
                         UNSUBSCRIBE_SWITCH)  # fmt: skip
        await client.stop_notify(NOTIFY_CHAR)

    # outputs -----------------------------------------------------------------------------

    async def read_battery(self, client: BleakClient | None = None) -> Battery:
        """Read `11 8c` -> charge % and mV; also delivered to the sink."""
        client = client or self.require_client()
        reply = await self._request(client, READ_BATTERY, "battery read")
        if len(reply) < 5:
            raise DeviceError(f"{self.name}: short battery reply {reply.hex()}")
        charge, millivolts = reply[2], struct.unpack_from("<H", reply, 3)[0]
        battery = Battery(fraction=min(charge, 100) / 100.0, volts=millivolts / 1000.0)
        self._sink.on_battery(battery)
        return battery

    async def set_led(self, led: Led) -> None:
        """Show an LED pattern (solid, blink, pulse) in the board's red/green/blue."""
        await self._send(self.require_client(), *led_commands(led))

    async def vibrate(self, haptic: Haptic) -> None:
        """Run the haptic motor at strength % for duration ms."""
        await self._send(self.require_client(), haptic_command(haptic))

    def __repr__(self) -> str:
        return f"MetaWear({self.name!r}, {self._where()}, {self.fusion_mode})"


METAWEAR_KEYS = COMMON_KEYS | {
    "fusion_mode",
    "connection_interval_ms",
    "response_timeout_s",
}


def create_imu(cfg: Mapping[str, Any], *, backend: type | None = None) -> MetaWear:
    """Build a MetaWear source from the user's `imu` table (plus `name`); no I/O."""
    check_table(cfg, "metawear", METAWEAR_KEYS)
    return MetaWear(cfg, backend=backend)


__all__ = ["MetaWear", "create_imu"]
