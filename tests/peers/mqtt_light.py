"""A real MQTT broker (amqtt) on loopback and a smart bulb that behaves as Zigbee2MQTT and Home
Assistant's JSON-schema lights do: it takes {"state": "ON"|"OFF", "brightness": N} on its
command topic, applies it, and publishes its resulting state, retained, on its state topic
(Zigbee2MQTT's "MQTT topics and messages" guide; Home Assistant's MQTT light, JSON schema).
Brightness sent with "OFF" is ignored and an "ON" without brightness keeps the last level,
as both do."""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
from collections.abc import AsyncIterator

import aiomqtt
from amqtt.broker import Broker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.asynccontextmanager
async def broker() -> AsyncIterator[int]:
    """An anonymous MQTT 3.1.1 broker on a free loopback port; yields the port."""
    port = free_port()
    b = Broker(
        {
            "listeners": {"default": {"type": "tcp", "bind": f"127.0.0.1:{port}"}},
            "plugins": {"amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}},
        }
    )
    await b.start()
    try:
        yield port
    finally:
        await b.shutdown()


class Bulb:
    """One dimmable bulb on `command_topic` / `state_topic` with `scale` steps."""

    def __init__(self, port: int, command_topic: str, state_topic: str, scale: int = 254) -> None:
        self.port, self.command_topic, self.state_topic, self.scale = port, command_topic, state_topic, scale
        self.on = False
        self.brightness = scale
        self.commands: list[dict] = []
        self._task: asyncio.Task | None = None
        self.ready = asyncio.Event()

    async def _run(self) -> None:
        async with aiomqtt.Client("127.0.0.1", self.port) as c:
            await c.subscribe(self.command_topic)
            await self._publish(c)
            self.ready.set()
            async for m in c.messages:
                try:
                    body = json.loads(bytes(m.payload))
                except ValueError:
                    continue
                if not isinstance(body, dict):
                    continue
                self.commands.append(body)
                if body.get("state") == "ON":
                    self.on = True
                    b = body.get("brightness")
                    if isinstance(b, int) and 0 <= b <= self.scale:
                        self.brightness = b
                elif body.get("state") == "OFF":
                    self.on = False
                await self._publish(c)

    async def _publish(self, c: aiomqtt.Client) -> None:
        body = {"state": "ON" if self.on else "OFF", "brightness": self.brightness, "linkquality": 120}
        await c.publish(self.state_topic, json.dumps(body).encode(), retain=True)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
