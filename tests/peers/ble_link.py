"""Plumbing for emulated BLE peripherals on bumble: in-process LocalLink or an HCI transport.

`EmulatedPeripheral` owns a bumble `Device` in the peripheral role, its GATT
services and its advertising; subclasses (the MetaWear and Myo peers) add the
device protocol. A peripheral can sit on a `LocalLink` shared with the bumble
central of `drivers.ble.bumble_backend` (same process), or on any bumble transport
such as `tcp-client:127.0.0.1:PORT` of `python -m bumble.apps.controllers`.

Sequence numbers are embedded in emulated orientation data as a yaw angle, so
a consumer can count losses exactly from the samples alone (`decode_seq`).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
import os
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest_asyncio
from bumble.controller import Controller
from bumble.core import UUID as BumbleUUID
from bumble.core import AdvertisingData
from bumble.device import Connection, Device
from bumble.gatt import Service
from bumble.hci import Address
from bumble.host import Host
from bumble.link import LocalLink
from bumble.transport import open_transport
from bumble.transport.common import AsyncPipeSink

logger = logging.getLogger(__name__)

SEQ_MODULUS = 4096
REPO = Path(__file__).resolve().parents[2]
_addresses = itertools.count(1)


def next_address() -> str:
    """A fresh static random address for an emulated peripheral."""
    n = next(_addresses)
    return f"F1:00:00:00:{n >> 8 & 0xFF:02X}:{n & 0xFF:02X}"


def seq_quaternion(seq: int) -> tuple[float, float, float, float]:
    """A unit quaternion (w, x, y, z): yaw = seq mod 4096 steps of a full turn."""
    angle = (seq % SEQ_MODULUS) * 2 * math.pi / SEQ_MODULUS
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def decode_seq(q: tuple[float, float, float, float]) -> int:
    """Inverse of `seq_quaternion` (mod 4096)."""
    w, _, _, z = q
    angle = 2 * math.atan2(z, w)
    return round(angle * SEQ_MODULUS / (2 * math.pi)) % SEQ_MODULUS


def count_losses(seqs: list[int]) -> int:
    """Samples missing between consecutive sequence numbers (mod 4096)."""
    lost = 0
    for a, b in itertools.pairwise(seqs):
        lost += (b - a - 1) % SEQ_MODULUS
    return lost


def advertising_data(name: str, service_uuid: str) -> bytes:
    """Flags, one 128-bit service UUID, complete local name (fits in 31 bytes)."""
    return bytes(
        AdvertisingData(
            [
                (AdvertisingData.FLAGS, bytes([0x06])),
                (
                    AdvertisingData.COMPLETE_LIST_OF_128_BIT_SERVICE_CLASS_UUIDS,
                    BumbleUUID(service_uuid).to_bytes(force_128=True),
                ),
                (AdvertisingData.COMPLETE_LOCAL_NAME, name.encode()),
            ]
        )
    )


class EmulatedPeripheral:
    """A bumble peripheral with GATT services, advertising, and fault injection hooks."""

    advertised_service: str = ""

    def __init__(
        self, transport: LocalLink | str, *, name: str, address: str | None = None
    ) -> None:
        self.transport = transport
        self.name = name
        self.address = address or next_address()
        self.device: Device | None = None
        self.connection: Connection | None = None
        self.connections = 0
        self.advertising = True
        self._hci: Any = None
        self._tasks: set[asyncio.Task] = set()

    def services(self) -> list[Service]:
        """GATT services of the device (subclasses)."""
        raise NotImplementedError

    def on_connected(self, connection: Connection) -> None:
        """Hook: a central connected."""

    def on_disconnected(self) -> None:
        """Hook: the link dropped (either side)."""

    async def start(self) -> EmulatedPeripheral:
        """Power on, add the services and advertise (restarting after each disconnect)."""
        if isinstance(self.transport, LocalLink):
            controller = Controller(f"peer-{self.address}", link=self.transport)
            self.device = Device(
                name=self.name,
                address=Address(self.address),
                host=Host(controller, AsyncPipeSink(controller)),
            )
        else:
            self._hci = await open_transport(self.transport)
            self.device = Device.with_hci(
                self.name, Address(self.address), self._hci.source, self._hci.sink
            )
        self.device.add_services(self.services())
        self.device.on(self.device.EVENT_CONNECTION, self._connected)
        await self.device.power_on()
        await self._advertise()
        _live.append(self)
        return self

    async def _advertise(self) -> None:
        assert self.device is not None
        await self.device.start_advertising(
            advertising_data=advertising_data(self.name, self.advertised_service),
            advertising_interval_min=20.0,
            advertising_interval_max=20.0,
        )

    def _connected(self, connection: Connection) -> None:
        self.connection = connection
        self.connections += 1
        connection.on(connection.EVENT_DISCONNECTION, self._disconnected)
        self.on_connected(connection)

    def _disconnected(self, _reason: int) -> None:
        self.connection = None
        self.on_disconnected()
        if self.advertising:
            self.spawn(self._advertise())

    def spawn(self, coro: Any) -> asyncio.Task:
        """Run a background task owned by this peer (cancelled on stop)."""
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def notify(self, characteristic: Any, value: bytes) -> bool:
        """Notify the connected central (if subscribed); False when nobody listens."""
        if self.device is None or self.connection is None:
            return False
        try:
            await self.device.notify_subscriber(self.connection, characteristic, value)
        except Exception as exc:  # link dropped between check and send
            logger.debug("notify failed: %s", exc)
            return False
        return True

    async def disconnect(self, *, readvertise: bool = True) -> None:
        """Drop the link from the device side (as a board that resets or walks away)."""
        self.advertising = readvertise
        if self.connection is not None:
            with contextlib.suppress(Exception):
                await self.connection.disconnect()

    async def stop(self) -> None:
        """Stop advertising, drop the link, cancel tasks, close the transport."""
        self.advertising = False
        await self.disconnect(readvertise=False)
        if self._tasks:  # let in-flight HCI commands finish: bumble dislikes cancelling them
            await asyncio.wait(list(self._tasks), timeout=0.5)
        for task in list(self._tasks):
            task.cancel()
        if self.device is not None:
            with contextlib.suppress(Exception):
                await self.device.stop_advertising()
        if self._hci is not None:
            with contextlib.suppress(Exception):
                await self._hci.close()


# -- test helpers shared by the BLE tests and the benchmark ---------------------------------


class RecordingSink:
    """An ImuSink that keeps everything it is given."""

    def __init__(self) -> None:
        self.samples: list[Any] = []
        self.buttons: list[Any] = []
        self.links: list[Any] = []
        self.batteries: list[Any] = []

    def on_sample(self, sample: Any) -> None:
        self.samples.append(sample)

    def on_button(self, event: Any) -> None:
        self.buttons.append(event)

    def on_link(self, status: Any) -> None:
        self.links.append(status)

    def on_battery(self, battery: Any) -> None:
        self.batteries.append(battery)

    def states(self) -> list[str]:
        """Link states in order, as strings."""
        return [str(s.state) for s in self.links]


_live: list[EmulatedPeripheral] = []


@pytest_asyncio.fixture(autouse=True)
async def stop_peers_after_test() -> Any:
    """Stop every peripheral a test started, cleanly, before its event loop closes.

    Import it into a test module to make it apply there.
    """
    yield
    while _live:
        await _live.pop().stop()


@contextlib.asynccontextmanager
async def running(source: Any, sink: Any) -> Any:
    """Run `source.run(sink)` as a task for the duration of the block, then cancel it."""
    task = asyncio.get_running_loop().create_task(source.run(sink))
    try:
        yield task
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def wait_port(port: int, timeout: float = 10.0) -> None:
    """Wait until something listens on 127.0.0.1:`port`."""
    deadline = asyncio.get_running_loop().time() + timeout
    while True:
        try:
            _reader, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            if asyncio.get_running_loop().time() > deadline:
                raise
            await asyncio.sleep(0.05)
            continue
        writer.close()
        return


@contextlib.contextmanager
def python_process(*args: str) -> Iterator[subprocess.Popen]:
    """`python ARGS` from the repository root (stdout piped), terminated on exit."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, *args], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@contextlib.asynccontextmanager
async def peer_over_tcp(kind: str, address: str, model: str = "MetaMotionR") -> AsyncIterator[str]:
    """An emulated peer in its own process behind bumble's TCP virtual controllers.

    Yields the bumble transport spec for the central (`tcp-client:127.0.0.1:PORT`),
    i.e. what a daemon config names as `transport = "bumble:<spec>"`.
    """
    central_port, peer_port = free_port(), free_port()
    controllers = (f"tcp-server:127.0.0.1:{central_port}", f"tcp-server:127.0.0.1:{peer_port}")
    with python_process("-m", "bumble.apps.controllers", *controllers):
        await wait_port(peer_port)
        peer_args = (kind, f"tcp-client:127.0.0.1:{peer_port}", address, model)
        with python_process("-m", "tests.peers.ble_link", *peer_args) as peer:
            assert peer.stdout is not None
            line = await asyncio.wait_for(asyncio.to_thread(peer.stdout.readline), 20)
            if not line.startswith("READY"):
                raise RuntimeError(f"peer process did not start: {line!r}")
            yield f"tcp-client:127.0.0.1:{central_port}"


async def _serve(kind: str, transport: str, address: str, model: str) -> None:
    if kind == "metawear":
        from tests.peers.metawear_peer import MetaWearPeer

        peer: EmulatedPeripheral = MetaWearPeer(transport, model=model, address=address)
    else:
        from tests.peers.myo_peer import MyoPeer

        peer = MyoPeer(transport, address=address)
    await peer.start()
    print("READY", peer.address, flush=True)
    await asyncio.get_running_loop().create_future()


def main(argv: list[str] | None = None) -> None:
    """`python -m tests.peers.ble_link metawear|myo TRANSPORT ADDRESS [MODEL]`: serve a peer."""
    import sys

    args = sys.argv[1:] if argv is None else argv
    kind, transport, address = args[0], args[1], args[2]
    model = args[3] if len(args) > 3 else "MetaMotionR"
    asyncio.run(_serve(kind, transport, address, model))


if __name__ == "__main__":
    main()
