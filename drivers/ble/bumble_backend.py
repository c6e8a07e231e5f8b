"""A bleak client and scanner backend running on bumble's own host stack.

Why: field laptops whose BlueZ misbehaves can drive a USB dongle directly
(`usb:0`), a serial HCI adapter (`serial:/dev/ttyUSB0,1000000`), and tests or
demos can reach an emulated bracelet through bumble's virtual controllers
(`tcp-client:127.0.0.1:PORT`) or an in-process `LocalLink`. The drivers only
ever see bleak's public API: they pass `client_backend(spec)` as bleak's own
`backend=` argument.

One bumble `Device` (central role) is opened per transport and event loop and
shared by every client and scanner on that transport.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import uuid
from collections.abc import Awaitable, Callable
from typing import Any, ClassVar, TypeVar

from bleak.backends.characteristic import BleakGATTCharacteristic
from bleak.backends.client import BaseBleakClient, NotifyCallback
from bleak.backends.descriptor import BleakGATTDescriptor
from bleak.backends.device import BLEDevice
from bleak.backends.scanner import AdvertisementData, BaseBleakScanner
from bleak.backends.service import BleakGATTService, BleakGATTServiceCollection
from bleak.exc import BleakDeviceNotFoundError, BleakError
from bumble.controller import Controller
from bumble.core import UUID as BumbleUUID
from bumble.core import AdvertisingData
from bumble.device import Connection, Device, Peer
from bumble.hci import Address
from bumble.host import Host
from bumble.link import LocalLink
from bumble.transport import open_transport
from bumble.transport.common import AsyncPipeSink

logger = logging.getLogger(__name__)
T = TypeVar("T")

TransportSpec = str | LocalLink
"""A bumble transport name (`usb:0`, `tcp-client:127.0.0.1:19001`, ...) or a LocalLink."""

_PROPERTY_NAMES = {
    0x01: "broadcast",
    0x02: "read",
    0x04: "write-without-response",
    0x08: "write",
    0x10: "notify",
    0x20: "indicate",
    0x40: "authenticated-signed-writes",
    0x80: "extended-properties",
}
_central_ids = itertools.count(1)


def bleak_uuid(u: BumbleUUID) -> str:
    """Bumble UUID -> bleak's lower-case 128-bit string form."""
    return str(uuid.UUID(bytes=bytes(reversed(u.to_bytes(force_128=True)))))


def _transport_key(transport: TransportSpec) -> str:
    return f"link:{id(transport)}" if isinstance(transport, LocalLink) else transport


class BumbleCentral:
    """A bumble host in the central role on one HCI transport (shared, lazily opened)."""

    def __init__(self, transport: TransportSpec) -> None:
        self.transport = transport
        self.loop = asyncio.get_running_loop()
        self.device: Device | None = None
        self.connect_lock = asyncio.Lock()
        self._hci: Any = None
        self._controller: Controller | None = None
        self._ready = asyncio.Lock()
        self._scan_lock = asyncio.Lock()
        self._scanners = 0

    async def open(self) -> Device:
        """Power the host on (once) and return its Device."""
        async with self._ready:
            if self.device is not None:
                return self.device
            n = next(_central_ids)
            address = Address(f"C0:5E:00:00:{n >> 8 & 0xFF:02X}:{n & 0xFF:02X}")
            if isinstance(self.transport, LocalLink):
                controller = Controller(f"pointd-central-{n}", link=self.transport)
                self._controller = controller
                device = Device(
                    name="pointd", address=address, host=Host(controller, AsyncPipeSink(controller))
                )
            else:
                self._hci = await open_transport(self.transport)
                device = Device.with_hci("pointd", address, self._hci.source, self._hci.sink)
            await device.power_on()
            self.device = device
            logger.info("bumble central up on %s", _transport_key(self.transport))
            return device

    async def start_scan(self) -> None:
        """Start scanning unless another scanner already does (scans are shared, counted)."""
        async with self._scan_lock:
            self._scanners += 1
            if self._scanners == 1 and self.device is not None:
                await self.device.start_scanning(active=True, filter_duplicates=False)

    async def stop_scan(self) -> None:
        """Stop scanning when the last scanner leaves."""
        async with self._scan_lock:
            self._scanners = max(0, self._scanners - 1)
            if self._scanners == 0 and self.device is not None:
                await self.device.stop_scanning()

    async def close(self) -> None:
        """Close the HCI transport (connections drop)."""
        if self._hci is not None:
            await self._hci.close()
            self._hci = None
        self.device = None


_centrals: dict[str, BumbleCentral] = {}


async def get_central(transport: TransportSpec) -> BumbleCentral:
    """The shared central for `transport` in the running loop, opened on first use."""
    key = _transport_key(transport)
    central = _centrals.get(key)
    loop = asyncio.get_running_loop()
    if central is None or central.loop is not loop or central.loop.is_closed():
        central = BumbleCentral(transport)
        _centrals[key] = central
    await central.open()
    return central


async def discard_central(central: BumbleCentral) -> None:
    """Forget a central whose controller may be wedged and let the next user open a new one.

    bumble's virtual controller never completes a cancelled LE Create Connection,
    so after a connect timeout it refuses every later connect. A fresh controller
    (LocalLink) or HCI session avoids that; real controllers do not need it.
    """
    key = _transport_key(central.transport)
    if _centrals.get(key) is central:
        del _centrals[key]
    controller = central._controller
    if isinstance(central.transport, LocalLink) and controller in central.transport.controllers:
        central.transport.remove_controller(controller)
    await central.close()


async def close_central(transport: TransportSpec) -> None:
    """Close and forget the central of `transport` (tests, shutdown)."""
    central = _centrals.pop(_transport_key(transport), None)
    if central is not None and central.loop is asyncio.get_running_loop():
        await central.close()


class BumbleClient(BaseBleakClient):
    """bleak client backend on a bumble central; `transport` is set by `client_backend`."""

    transport: ClassVar[TransportSpec | None] = None
    scanner_class: ClassVar[type[BumbleScanner] | None] = None

    def __init__(self, address_or_ble_device: BLEDevice | str, **kwargs: Any) -> None:
        super().__init__(
            address_or_ble_device,
            disconnected_callback=kwargs.get("disconnected_callback"),
            timeout=kwargs.get("timeout", 10.0),
        )
        if self.transport is None:
            raise BleakError("BumbleClient has no transport: use client_backend(spec)")
        self._connection: Connection | None = None
        self._peer: Peer | None = None
        self._mtu = 23
        self._closing = False
        self._subscribers: dict[int, Callable[[bytes], None]] = {}

    @property
    def name(self) -> str:
        """The peer's address (bumble has no OS-level device name)."""
        return self.address

    @property
    def mtu_size(self) -> int:
        """The ATT MTU negotiated at connect."""
        return self._mtu

    @property
    def is_connected(self) -> bool:
        """True while the LE connection is up."""
        return self._connection is not None

    @property
    def connection_interval_ms(self) -> float | None:
        """The connection interval the link currently gives, in ms."""
        if self._connection is None:
            return None
        return float(self._connection.parameters.connection_interval)

    async def connect(self, pair: bool = False, **kwargs: Any) -> None:
        """Connect over bumble, negotiate the MTU and discover all services."""
        timeout = float(kwargs.get("timeout", self._timeout))
        central = await get_central(self.transport)
        assert central.device is not None
        async with central.connect_lock:
            try:
                # the outer bound matters: some controllers (bumble's virtual one) never
                # complete a cancelled LE Create Connection, which would hang bumble
                connection = await asyncio.wait_for(
                    central.device.connect(Address(self.address), timeout=timeout), timeout + 1.0
                )
            except TimeoutError as exc:
                await discard_central(central)
                raise BleakDeviceNotFoundError(
                    self.address, f"device {self.address} not found (connect timed out)"
                ) from exc
            except Exception as exc:  # bumble raises its own HCI/core errors
                raise BleakError(f"bumble connect to {self.address} failed: {exc}") from exc
        self._connection = connection
        self._closing = False
        connection.on(connection.EVENT_DISCONNECTION, self._on_disconnection)
        peer = Peer(connection)
        self._peer = peer
        try:
            self._mtu = await asyncio.wait_for(peer.request_mtu(247), timeout)
            await asyncio.wait_for(peer.discover_all(), timeout)
        except BaseException:
            await self.disconnect()
            raise
        self.services = self._collect_services(peer)
        logger.debug("connected to %s, mtu %d", self.address, self._mtu)

    def _collect_services(self, peer: Peer) -> BleakGATTServiceCollection:
        services = BleakGATTServiceCollection()
        for sp in peer.services:
            service = BleakGATTService(sp, sp.handle, bleak_uuid(sp.uuid))
            services.add_service(service)
            for cp in sp.characteristics:
                props = [n for bit, n in _PROPERTY_NAMES.items() if cp.properties & bit]
                char = BleakGATTCharacteristic(
                    cp, cp.handle, bleak_uuid(cp.uuid), props, lambda: self._mtu - 3, service
                )
                services.add_characteristic(char)
                for dp in cp.descriptors:
                    desc = BleakGATTDescriptor(dp, dp.handle, bleak_uuid(dp.type), char)
                    services.add_descriptor(desc)
        return services

    def _on_disconnection(self, reason: int) -> None:
        self._connection = None
        self._peer = None
        self._subscribers.clear()
        if not self._closing and self._disconnected_callback is not None:
            logger.info("%s disconnected by peer (reason %s)", self.address, reason)
            self._disconnected_callback()

    async def disconnect(self) -> None:
        """Disconnect (no callback: only unsolicited drops call it)."""
        connection = self._connection
        if connection is None:
            return
        self._closing = True
        try:
            await connection.disconnect()
        except Exception as exc:  # already gone, transport closed
            logger.debug("disconnect of %s: %s", self.address, exc)
        self._connection = None
        self._peer = None

    async def pair(self, *args: Any, **kwargs: Any) -> None:
        """Not supported: the wearables here do not need bonding."""
        raise BleakError("pairing is not supported by the bumble backend")

    async def unpair(self) -> None:
        """Not supported (see pair)."""
        raise BleakError("pairing is not supported by the bumble backend")

    async def _gatt(self, operation: Awaitable[T]) -> T:
        """Await a bumble GATT operation; its own errors become BleakError, as bleak's callers expect."""
        try:
            return await operation
        except BleakError:
            raise
        except Exception as exc:  # bumble ATT/HCI/core errors, link gone mid-operation
            raise BleakError(f"{self.address}: GATT operation failed: {exc!r}") from exc

    def _require_peer(self) -> Peer:
        if self._peer is None:
            raise BleakError(f"not connected to {self.address}")
        return self._peer

    async def read_gatt_char(
        self, characteristic: BleakGATTCharacteristic, *, use_cached: bool = False, **kwargs: Any
    ) -> bytearray:
        """Read a characteristic value."""
        return bytearray(await self._gatt(self._require_peer().read_value(characteristic.obj)))

    async def read_gatt_descriptor(
        self, descriptor: BleakGATTDescriptor, *, use_cached: bool = False, **kwargs: Any
    ) -> bytearray:
        """Read a descriptor value."""
        return bytearray(await self._gatt(self._require_peer().read_value(descriptor.obj)))

    async def write_gatt_char(
        self, characteristic: BleakGATTCharacteristic, data: Any, response: bool
    ) -> None:
        """Write a characteristic, with or without response."""
        await self._gatt(
            self._require_peer().write_value(characteristic.obj, bytes(data), response)
        )

    async def write_gatt_descriptor(self, descriptor: BleakGATTDescriptor, data: Any) -> None:
        """Write a descriptor (with response)."""
        await self._gatt(self._require_peer().write_value(descriptor.obj, bytes(data), True))

    async def start_notify(
        self, characteristic: BleakGATTCharacteristic, callback: NotifyCallback, **kwargs: Any
    ) -> None:
        """Subscribe (writes the CCCD) and forward each notification to `callback`."""

        def subscriber(value: bytes) -> None:
            callback(bytearray(value))

        await self._gatt(self._require_peer().subscribe(characteristic.obj, subscriber))
        self._subscribers[characteristic.handle] = subscriber

    async def stop_notify(self, characteristic: BleakGATTCharacteristic) -> None:
        """Unsubscribe (clears the CCCD)."""
        subscriber = self._subscribers.pop(characteristic.handle, None)
        await self._gatt(self._require_peer().unsubscribe(characteristic.obj, subscriber))


class BumbleScanner(BaseBleakScanner):
    """bleak scanner backend on a bumble central; `transport` set by `scanner_backend`."""

    transport: ClassVar[TransportSpec | None] = None

    def __init__(
        self,
        detection_callback: Any,
        service_uuids: list[str] | None,
        scanning_mode: str = "active",
        **kwargs: Any,
    ) -> None:
        super().__init__(detection_callback, service_uuids)
        if self.transport is None:
            raise BleakError("BumbleScanner has no transport: use scanner_backend(spec)")
        self._central: BumbleCentral | None = None

    async def start(self) -> None:
        """Start LE scanning and report every advertisement."""
        self.seen_devices = {}
        central = await get_central(self.transport)
        self._central = central
        assert central.device is not None
        central.device.on(central.device.EVENT_ADVERTISEMENT, self._on_advertisement)
        await central.start_scan()

    async def stop(self) -> None:
        """Stop scanning (the central keeps scanning while other scanners run)."""
        central, self._central = self._central, None
        if central is None or central.device is None:
            return
        central.device.remove_listener(central.device.EVENT_ADVERTISEMENT, self._on_advertisement)
        try:
            await central.stop_scan()
        except Exception as exc:  # transport gone
            logger.debug("stop_scanning: %s", exc)

    def _on_advertisement(self, adv: Any) -> None:
        data: AdvertisingData = adv.data
        name_raw = data.get(AdvertisingData.COMPLETE_LOCAL_NAME, raw=True) or data.get(
            AdvertisingData.SHORTENED_LOCAL_NAME, raw=True
        )
        name = bytes(name_raw).decode("utf-8", "replace") if name_raw else None
        uuids: list[str] = []
        for kind in (
            AdvertisingData.COMPLETE_LIST_OF_16_BIT_SERVICE_CLASS_UUIDS,
            AdvertisingData.INCOMPLETE_LIST_OF_16_BIT_SERVICE_CLASS_UUIDS,
            AdvertisingData.COMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS,
            AdvertisingData.INCOMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS,
        ):
            for group in data.get_all(kind):
                uuids.extend(bleak_uuid(u) for u in group)
        if not self.is_allowed_uuid(uuids):
            return
        address = str(adv.address).split("/")[0]
        tx = data.get(AdvertisingData.TX_POWER_LEVEL)
        advertisement = AdvertisementData(
            local_name=name,
            manufacturer_data={},
            service_data={},
            service_uuids=uuids,
            tx_power=tx if isinstance(tx, int) else None,
            rssi=int(adv.rssi),
            platform_data=(adv,),
        )
        device = self.create_or_update_device(address, address, name, adv, advertisement)
        self.call_detection_callbacks(device, advertisement)


_client_classes: dict[str, type[BumbleClient]] = {}
_scanner_classes: dict[str, type[BumbleScanner]] = {}


def scanner_backend(transport: TransportSpec) -> type[BumbleScanner]:
    """A BumbleScanner subclass bound to `transport` (cached per transport)."""
    key = _transport_key(transport)
    if key not in _scanner_classes:
        _scanner_classes[key] = type("BumbleScanner", (BumbleScanner,), {"transport": transport})
    return _scanner_classes[key]


def client_backend(transport: TransportSpec) -> type[BumbleClient]:
    """A BumbleClient subclass bound to `transport`, for bleak's `backend=` argument.

    The class also carries `scanner_class`, so a driver that must find a device
    by name scans on the same transport.
    """
    key = _transport_key(transport)
    if key not in _client_classes:
        _client_classes[key] = type(
            "BumbleClient",
            (BumbleClient,),
            {"transport": transport, "scanner_class": scanner_backend(transport)},
        )
    return _client_classes[key]
