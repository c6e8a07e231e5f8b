"""A WebSocket relay that lets clients of both Foxglove subprotocol names reach the live view.

foxglove-sdk's server (0.30) accepts only `foxglove.sdk.v1` and answers a client offering
`foxglove.websocket.v1` (Lichtblick, older Foxglove Studio) with HTTP 400. Both names denote
the same protocol (Foxglove's stance in foxglove/discussions #1131, quoted by
lichtblick-suite/lichtblick#819, which adds the new name beside the old one), so the relay
accepts either, connects upstream with `foxglove.sdk.v1` and forwards every frame unchanged,
text and binary, both ways. It runs on its own thread and event loop, so it serves the plain
simulation loop and the daemon alike.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading

from websockets.asyncio.client import connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

log = logging.getLogger(__name__)

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
UPSTREAM_SUBPROTOCOL = "foxglove.sdk.v1"


class PortTaken(OSError):
    """The relay's port is in use (another live view, a Foxglove bridge)."""


class SubprotocolRelay:
    """Listens on (host, port) and relays each client to ws://127.0.0.1:`upstream_port`.

    `port` 0 picks a free port; `.port` is the one bound. Raises `PortTaken` (or another
    OSError) if the address cannot be bound. `close()` stops it.
    """

    def __init__(self, host: str, port: int, upstream_port: int) -> None:
        self.host = host
        self.upstream = f"ws://127.0.0.1:{upstream_port}"
        self.port = port
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="live-relay", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join(timeout=5)
            raise self._error

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        try:
            server = await serve(
                self._relay,
                self.host,
                self.port,
                subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
                compression=None,
                max_size=None,
            )
        except OSError as exc:
            if exc.errno in (98, 48, 10048):  # EADDRINUSE (Linux, macOS, Windows)
                self._error = PortTaken(exc.errno, f"port {self.port} on {self.host} is in use")
            else:
                self._error = exc
            self._ready.set()
            return
        self.port = next(iter(server.sockets)).getsockname()[1]
        self._ready.set()
        async with server:
            await self._stop.wait()

    async def _relay(self, client: ServerConnection) -> None:
        try:
            async with connect(
                self.upstream,
                subprotocols=[UPSTREAM_SUBPROTOCOL],  # type: ignore[list-item]
                compression=None,
                max_size=None,
                open_timeout=5,
            ) as server:
                await _pump_both(client, server)
        except (OSError, ConnectionClosed, TimeoutError) as exc:
            log.debug("live relay: client %s: %s", client.remote_address, exc)

    def close(self) -> None:
        """Stop accepting and drop every relayed connection."""
        if self._stop is not None and not self._loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop already ended
                self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5)


async def _pump_both(a: object, b: object) -> None:
    """Forward frames a->b and b->a until either side closes."""

    async def pump(src: object, dst: object) -> None:
        async for frame in src:  # type: ignore[attr-defined]
            await dst.send(frame)  # type: ignore[attr-defined]

    tasks = [asyncio.create_task(pump(a, b)), asyncio.create_task(pump(b, a))]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                await task
