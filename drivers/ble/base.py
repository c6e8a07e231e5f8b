"""Shared BLE plumbing for the wearable drivers (bleak on BlueZ or on bumble).

What lives here, once: transport selection (`bluez` or `bumble:<spec>`), `scan()`
for `pointd scan`, config validation common to the IMU drivers, a notification
decoder base that counts and drops malformed packets, a sample-rate meter, and
`BleImuSource`, the connect / configure / stream / reconnect-with-backoff loop
that the MetaWear and Myo drivers specialise with a few small hooks.

Keys every BLE IMU table takes: `kind`, `name` (the user's), `address` or
`device_name`, `transport`, `arm`, `mount` (passed through to the core), and
`reconnect_max_s` (backoff cap, default 5), `stale_after_s` (no samples for this
long marks the link STALE, default 0.5), `battery_poll_s` (default 60, 0 = only
at connect).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from bleak import BleakClient, BleakScanner
from bleak.backends.device import BLEDevice
from bleak.exc import BleakError
from bleak_retry_connector import calculate_backoff_time, establish_connection

from drivers.ble.hints import ble_problem
from pointd.core.types import Battery, ButtonEvent, LinkState, LinkStatus, Sample
from pointd.runtime.devices import DeviceError, DeviceTimeout, ImuSink, honour_cancellation

logger = logging.getLogger(__name__)

METAWEAR_SERVICE = "326a9000-85cb-9195-d9dd-464cfbbae75a"
MYO_CONTROL_SERVICE = "d5060001-a904-deb9-4748-2c7f4a124842"
KIND_BY_SERVICE = {METAWEAR_SERVICE: "metawear", MYO_CONTROL_SERVICE: "myo"}

COMMON_KEYS = {
    "kind", "name", "address", "device_name", "transport", "arm", "mount",
    "reconnect_max_s", "stale_after_s", "battery_poll_s",
}  # fmt: skip


# -- transports ---------------------------------------------------------------------------


def parse_transport(transport: object) -> str | None:
    """`bluez` -> None (bleak's platform backend); `bumble:<spec>` -> the bumble spec."""
    if not isinstance(transport, str):
        raise ValueError(f"transport: expected a string, got {transport!r}")
    if transport == "bluez":
        return None
    if transport.startswith("bumble:") and len(transport) > len("bumble:"):
        return transport[len("bumble:") :]
    raise ValueError(f"transport: must be 'bluez' or 'bumble:<spec>', got {transport!r}")


def backends_for(transport: str) -> tuple[type | None, type | None]:
    """(client backend, scanner backend) for a config transport string."""
    spec = parse_transport(transport)
    if spec is None:
        return None, None
    from drivers.ble.bumble_backend import client_backend  # bumble only when asked for

    client = client_backend(spec)
    return client, client.scanner_class


def scanner_for(backend: type | str | None) -> type | None:
    """Accept a scanner backend, a client backend carrying `scanner_class`, or a transport."""
    if isinstance(backend, str):
        return backends_for(backend)[1]
    if backend is not None and hasattr(backend, "scanner_class"):
        return backend.scanner_class
    return backend


# -- scanning -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ScanResult:
    """One advertiser seen by `scan()`; `kind` is 'metawear', 'myo' or None."""

    name: str | None
    address: str
    rssi: int
    kind: str | None


def classify(name: str | None, service_uuids: list[str]) -> str | None:
    """Recognise a wearable by advertised service UUID, else by its usual name."""
    for u in service_uuids:
        if u.lower() in KIND_BY_SERVICE:
            return KIND_BY_SERVICE[u.lower()]
    lowered = (name or "").lower()
    if lowered.startswith(("metawear", "metamotion", "mmr", "mms")):
        return "metawear"
    if lowered.startswith("myo"):
        return "myo"
    return None


async def scan(
    timeout: float = 5.0,
    backend: type | str | None = None,
    on_progress: Callable[[float, int], None] | None = None,
) -> list[ScanResult]:
    """Scan for `timeout` s and list advertisers, wearables first, then by signal.

    `backend` is a bleak scanner backend class, a bumble client backend (its
    scanner is used) or a transport string. `on_progress(fraction, seen)` is
    called about 10 times a second so the CLI can show progress.
    """
    seen: dict[str, ScanResult] = {}

    def detected(device: BLEDevice, adv: Any) -> None:
        prev = seen.get(device.address)
        name = adv.local_name or device.name or (prev.name if prev else None)
        kind = classify(name, list(adv.service_uuids)) or (prev.kind if prev else None)
        seen[device.address] = ScanResult(name, device.address, int(adv.rssi), kind)

    scanner = BleakScanner(detection_callback=detected, backend=scanner_for(backend))
    start = time.monotonic()
    await scanner.start()
    try:
        while (elapsed := time.monotonic() - start) < timeout:
            if on_progress is not None:
                on_progress(min(1.0, elapsed / timeout), len(seen))
            await asyncio.sleep(min(0.1, max(0.0, timeout - elapsed)))
    finally:
        await scanner.stop()
    if on_progress is not None:
        on_progress(1.0, len(seen))
    return sorted(seen.values(), key=lambda r: (r.kind is None, -r.rssi, r.address))


# -- notification decoding ----------------------------------------------------------------


class Malformed(ValueError):
    """A notification that does not parse; counted and dropped."""


class RateMeter:
    """Sample rate over a sliding window of host timestamps."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def add(self, t: float) -> None:
        """Record one arrival at host time `t`."""
        self._times.append(t)
        while self._times and t - self._times[0] > self.window_s:
            self._times.popleft()

    def rate_hz(self) -> float:
        """Arrivals per second in the window (0 with fewer than two)."""
        if len(self._times) < 2:
            return 0.0
        span = self._times[-1] - self._times[0]
        return (len(self._times) - 1) / span if span > 0 else 0.0


class NotificationDecoder:
    """Base for a device's notification parser: counts, never raises.

    Subclasses implement `decode(data, t)`, raising `Malformed` for anything that
    does not parse; `feed` catches it (and any other parse error), counts and
    drops the packet, so garbage never reaches the event loop.
    """

    def __init__(self) -> None:
        self.received = 0
        self.dropped_malformed = 0
        self.samples = 0
        self.rate = RateMeter()

    def feed(self, data: bytes | bytearray, t: float) -> None:
        """Handle one notification received at host time `t`."""
        self.received += 1
        try:
            self.decode(bytes(data), t)
        except Exception as exc:  # malformed input must never escape
            self.dropped_malformed += 1
            logger.debug("dropped notification %s: %s", bytes(data).hex(), exc)

    def decode(self, data: bytes, t: float) -> None:
        """Parse one packet; raise Malformed when it does not fit."""
        raise NotImplementedError

    def sample_seen(self, t: float) -> None:
        """Book-keeping for one delivered sample."""
        self.samples += 1
        self.rate.add(t)


# -- config helpers -----------------------------------------------------------------------


def check_table(cfg: Mapping[str, Any], kind: str, allowed: set[str]) -> None:
    """Refuse a table of another kind or with unknown keys, naming the key."""
    if cfg.get("kind", kind) != kind:
        raise ValueError(f"kind: expected {kind!r}, got {cfg.get('kind')!r}")
    for key in cfg:
        if key not in allowed:
            raise ValueError(f"{key}: unknown key (known: {', '.join(sorted(allowed))})")


def option(cfg: Mapping[str, Any], key: str, kind: type | tuple[type, ...], default: Any) -> Any:
    """A typed optional key; ValueError naming the key when the type is wrong."""
    value = cfg.get(key, default)
    if isinstance(value, bool) and kind in (int, float, (int, float)):
        raise ValueError(f"{key}: expected a number, got {value!r}")
    if not isinstance(value, kind):
        raise ValueError(f"{key}: expected {getattr(kind, '__name__', kind)}, got {value!r}")
    return value


@dataclass(frozen=True, slots=True)
class BleTarget:
    """Where and how to reach one wearable, validated from its config table."""

    name: str
    address: str | None
    device_name: str | None
    transport: str
    arm: str | None
    mount: object


def parse_target(cfg: Mapping[str, Any]) -> BleTarget:
    """Validate the keys every BLE IMU shares; ValueError names the bad key."""
    name = option(cfg, "name", str, "imu")
    address = cfg.get("address")
    device_name = cfg.get("device_name")
    if address is not None and not isinstance(address, str):
        raise ValueError(f"address: expected a string, got {address!r}")
    if device_name is not None and not isinstance(device_name, str):
        raise ValueError(f"device_name: expected a string, got {device_name!r}")
    if not address and not device_name:
        raise ValueError("address: missing (give address or device_name)")
    transport = option(cfg, "transport", str, "bluez")
    parse_transport(transport)
    arm = cfg.get("arm")
    if arm is not None and arm not in ("left", "right"):
        raise ValueError(f"arm: must be 'left' or 'right', got {arm!r}")
    mount = cfg.get("mount")
    if mount is not None and not isinstance(mount, (str, list, tuple)):
        raise ValueError(f"mount: expected a preset name or a matrix, got {mount!r}")
    return BleTarget(name, address, device_name, transport, arm, mount)


# -- the source loop ----------------------------------------------------------------------


class NullSink:
    """Sink used before `run()` is called (drops everything)."""

    def on_sample(self, sample: Sample) -> None: ...
    def on_button(self, event: ButtonEvent) -> None: ...
    def on_link(self, status: LinkStatus) -> None: ...
    def on_battery(self, battery: Battery) -> None: ...


class BleImuSource:
    """Connect, configure, stream and reconnect for one BLE wearable.

    Subclasses set `decoder` and implement `_configure(client)` (after connect:
    clean up leftovers, configure, subscribe, start) and `_shutdown(client)`
    (stop sensors and unsubscribe). The loop here does device lookup, the
    connection with bleak-retry-connector, exponential backoff between attempts,
    link status (STALE while disconnected or silent) and the statistics.
    """

    stale_after_s = 0.5
    backoff_max_s = 5.0
    connect_timeout_s = 10.0

    def __init__(
        self,
        cfg: Mapping[str, Any],
        decoder: NotificationDecoder,
        backend: type | None = None,
    ) -> None:
        target = parse_target(cfg)
        self.backoff_max_s = float(option(cfg, "reconnect_max_s", (int, float), 5.0))
        self.stale_after_s = float(option(cfg, "stale_after_s", (int, float), 0.5))
        if self.backoff_max_s <= 0 or self.stale_after_s <= 0:
            raise ValueError("reconnect_max_s/stale_after_s: must be positive")
        self.battery_poll_s = float(option(cfg, "battery_poll_s", (int, float), 60.0))
        if self.battery_poll_s < 0:
            raise ValueError("battery_poll_s: must be >= 0 (0 = only at connect)")
        self.name = target.name
        self.target = target
        self.decoder = decoder
        if backend is None:
            backend, scanner = backends_for(target.transport)
        else:
            scanner = scanner_for(backend)
        self._backend = backend
        self._scanner = scanner
        self._sink: ImuSink = NullSink()
        self._client: BleakClient | None = None
        self._lost = asyncio.Event()
        self._connected = False
        self._stale = False
        self._last_sample_t: float | None = None
        self.reconnects = 0
        self.connects = 0

    # statistics ---------------------------------------------------------------------------

    @property
    def stats(self) -> dict[str, Any]:
        """Counters: received, dropped_malformed, samples, rate_hz, reconnects, interval."""
        d = self.decoder
        return {
            "received": d.received,
            "dropped_malformed": d.dropped_malformed,
            "samples": d.samples,
            "rate_hz": round(d.rate.rate_hz(), 2),
            "connects": self.connects,
            "reconnects": self.reconnects,
            "connection_interval_ms": self.connection_interval_ms,
            "connected": self._connected,
        }

    # hooks ---------------------------------------------------------------------------------

    async def _configure(self, client: BleakClient) -> None:
        raise NotImplementedError

    async def _shutdown(self, client: BleakClient) -> None:
        raise NotImplementedError

    async def read_battery(self, client: BleakClient | None = None) -> Battery:
        """Read the battery and deliver it to the sink (each driver implements it)."""
        raise NotImplementedError

    # helpers for subclasses ----------------------------------------------------------------

    def emit_sample(self, sample: Sample) -> None:
        """Deliver a sample and mark the link fresh."""
        self.decoder.sample_seen(sample.t)
        self._last_sample_t = sample.t
        if self._stale and self._connected:
            self._stale = False
            self._sink.on_link(LinkStatus(LinkState.CONNECTED, detail="streaming"))
        self._sink.on_sample(sample)

    def require_client(self) -> BleakClient:
        """The connected client, or DeviceError when the wearable is not connected."""
        if self._client is None or not self._connected:
            raise DeviceError(f"{self.name}: not connected")
        return self._client

    def _on_notify(self, _char: Any, data: bytearray) -> None:
        self.decoder.feed(data, time.monotonic())

    @property
    def connection_interval_ms(self) -> float | None:
        """The interval the link gives now (bumble backend); None where bleak cannot tell."""
        client = self._client
        backend = getattr(client, "_backend", None) if self._connected else None
        interval = getattr(backend, "connection_interval_ms", None)
        return float(interval) if isinstance(interval, (int, float)) else None

    # the loop ------------------------------------------------------------------------------

    async def _find_device(self) -> BLEDevice:
        t = self.target
        # scan first even by address: connecting blind to an absent device wedges some
        # controllers (see drivers.ble.bumble_backend.discard_central), and bleak wants a BLEDevice
        if t.address:
            found = await BleakScanner.find_device_by_address(
                t.address, timeout=self.connect_timeout_s, backend=self._scanner
            )
        else:
            assert t.device_name is not None
            found = await BleakScanner.find_device_by_name(
                t.device_name, timeout=self.connect_timeout_s, backend=self._scanner
            )
        if found is None:
            raise DeviceTimeout(f"{self.name}: {t.address or t.device_name} not found by scan")
        return found

    def _on_disconnected(self, _client: BleakClient) -> None:
        self._lost.set()

    async def _connect_once(self) -> BleakClient:
        device = await self._find_device()
        kwargs: dict[str, Any] = {}
        if self._backend is not None:
            kwargs["backend"] = self._backend
        client = await establish_connection(
            BleakClient,
            device,
            self.name,
            disconnected_callback=self._on_disconnected,
            max_attempts=2,
            **kwargs,
        )
        return client

    async def _poll_battery(self) -> None:
        try:
            await self.read_battery()
        except Exception as exc:  # a missed battery reading is not a link failure
            logger.info("%s: battery read failed: %s", self.name, exc)

    async def _watch(self) -> None:
        """Wait for a drop; report STALE when samples stop arriving; poll the battery."""
        next_battery = time.monotonic() + (self.battery_poll_s or float("inf"))
        poll: asyncio.Task | None = None
        try:
            while not self._lost.is_set():
                honour_cancellation()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._lost.wait(), self.stale_after_s / 2)
                last = self._last_sample_t
                now = time.monotonic()
                if now >= next_battery and (poll is None or poll.done()):
                    next_battery = now + self.battery_poll_s
                    poll = asyncio.get_running_loop().create_task(self._poll_battery())
                if not self._stale and last is not None and now - last > self.stale_after_s:
                    self._stale = True
                    self._sink.on_link(LinkStatus(LinkState.STALE, detail="no samples"))
        finally:
            if poll is not None and not poll.done():
                poll.cancel()

    async def run(self, sink: ImuSink) -> None:
        """Connect, configure, stream; reconnect with backoff; return only when cancelled."""
        self._sink = sink
        attempt = 0
        try:
            while True:
                honour_cancellation()
                self._lost.clear()
                sink.on_link(LinkStatus(LinkState.CONNECTING, detail=self._where()))
                try:
                    self._client = await self._connect_once()
                    self._connected = True
                    await self._configure(self._client)
                    self.connects += 1
                    attempt = 0
                    self._stale = False
                    self._last_sample_t = time.monotonic()
                    sink.on_link(
                        LinkStatus(
                            LinkState.CONNECTED,
                            latency_ms=self.connection_interval_ms,
                            detail=self._where(),
                        )
                    )
                    await self._watch()
                    self.reconnects += 1
                    logger.warning("%s: link lost, reconnecting", self.name)
                    reason = "link lost"
                except Exception as exc:  # a failure is a link state, never a crash
                    expected = isinstance(exc, (BleakError, DeviceError, OSError, TimeoutError))
                    reason = ble_problem(exc, self.target.transport)
                    logger.warning("%s: %s", self.name, reason, exc_info=not expected)
                    await self._drop_client()
                    self._connected = False
                    self._client = None
                    delay = min(self.backoff_max_s, calculate_backoff_time(exc) * 2**attempt)
                    attempt += 1
                    sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail=reason))
                    await asyncio.sleep(delay)
                    continue
                self._connected = False
                await self._drop_client()
                self._client = None
                sink.on_link(LinkStatus(LinkState.STALE, detail=reason))
        except asyncio.CancelledError:
            await self._close_on_cancel()
            sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail="stopped"))
            raise

    def _where(self) -> str:
        t = self.target
        via = (
            t.transport
            if t.transport != "bluez" or self._backend is None
            else self._backend.__name__
        )
        return f"{t.address or t.device_name} via {via}"

    async def _drop_client(self) -> None:
        client = self._client
        if client is not None:
            with contextlib.suppress(Exception):
                await client.disconnect()

    async def _close_on_cancel(self) -> None:
        client = self._client
        self._client = None
        if client is None:
            return
        try:
            if self._connected and client.is_connected:
                await asyncio.wait_for(self._shutdown(client), 3.0)
        except Exception as exc:  # best effort: the board may already be gone
            logger.info("%s: shutdown incomplete: %s", self.name, exc)
        self._connected = False
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.disconnect(), 3.0)
