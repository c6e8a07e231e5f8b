"""Smart lights over MQTT for pointing at things (thesis 7.2), with two common conventions.

* ``zigbee2mqtt``: a bulb paired to Zigbee2MQTT is commanded on ``<base>/<name>/set`` with a
  JSON object ``{"state": "ON"|"OFF", "brightness": 0..254}`` and publishes its state as the
  same kind of object on ``<base>/<name>`` (base topic ``zigbee2mqtt``; see Zigbee2MQTT's
  "MQTT topics and messages" guide). ``topic`` overrides ``<base>/<name>``.
* ``homeassistant``: a light of Home Assistant's MQTT light integration, JSON schema: commands
  ``{"state": "ON"|"OFF", "brightness": 0..brightness_scale}`` on ``command_topic`` (scale 255
  by default), state in the same form on ``state_topic`` (ESPHome, Tasmota and others speak it).

`MqttThings` is a daemon observer: `start(supervisor)` registers it as the carrier of
`ThingSet` actions and runs the client (aiomqtt) with reconnects; each state report goes to
`Engine.on_thing_state`, so a toggle starts from what the light really is. Needs the `mqtt`
extra (``pip install 'pointd[mqtt]'``); without it the daemon refuses to start with that
message.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from drivers.passive import PassiveObserver
from pointd.core.things import ThingSet
from pointd.runtime import versions

log = logging.getLogger(__name__)

MISSING = "pointing at things over MQTT needs the 'mqtt' extra: pip install 'pointd[mqtt]'"
RECONNECT_S = (0.5, 1.0, 2.0, 5.0)


def _aiomqtt() -> Any:
    try:
        import aiomqtt
    except ImportError:
        raise RuntimeError(MISSING) from None
    if problem := versions.problem("aiomqtt", needed_by="pointing at things over MQTT"):
        raise RuntimeError(problem)
    return aiomqtt


@dataclass(frozen=True)
class Light:
    """How one thing is reached: its command and state topics and its brightness scale."""

    name: str
    command_topic: str
    state_topic: str | None
    scale: int

    def command(self, action: ThingSet) -> bytes:
        """The JSON command for `action`."""
        body: dict[str, Any] = {"state": "ON" if action.on else "OFF"}
        if action.on:
            body["brightness"] = max(1, round(min(1.0, max(0.0, action.brightness)) * self.scale))
        return json.dumps(body).encode()

    def parse_state(self, payload: bytes) -> tuple[bool, float | None] | None:
        """(on, brightness in [0, 1]) from a state report, or None if it is not one."""
        try:
            body = json.loads(payload)
        except (ValueError, UnicodeDecodeError):
            body = payload.decode(errors="replace").strip()  # some devices say plain ON/OFF
        if isinstance(body, str):
            state, brightness = body, None
        elif isinstance(body, dict):
            state, brightness = body.get("state"), body.get("brightness")
        else:
            return None
        if not isinstance(state, str) or state.upper() not in ("ON", "OFF"):
            return None
        level = None
        if isinstance(brightness, int | float) and not isinstance(brightness, bool):
            level = float(brightness) / self.scale
        return state.upper() == "ON", level


def lights_from_config(things: list[Mapping[str, Any]], base_topic: str = "zigbee2mqtt") -> dict[str, Light]:
    """The `Light` of every `[[things]]` table (validated by pointd.runtime.modalities_config)."""
    out = {}
    for t in things:
        name = str(t["name"])
        if t.get("protocol", "zigbee2mqtt") == "zigbee2mqtt":
            topic = str(t.get("topic", f"{base_topic}/{name}"))
            out[name] = Light(name, f"{topic}/set", topic, int(t.get("brightness_scale", 254)))
        else:
            st = t.get("state_topic")
            out[name] = Light(
                name, str(t["command_topic"]), None if st is None else str(st),
                int(t.get("brightness_scale", 255)),
            )  # fmt: skip
    return out


class MqttThings(PassiveObserver):
    """Carries `ThingSet` actions to MQTT lights and their state reports back to the engine."""

    def __init__(
        self,
        lights: Mapping[str, Light],
        host: str,
        port: int = 1883,
        *,
        username: str | None = None,
        password: str | None = None,
        client_id: str | None = None,
    ) -> None:
        self.aiomqtt = _aiomqtt()  # fail at construction, before the daemon starts
        self.lights = dict(lights)
        self.host, self.port = host, port
        self.login = {"username": username, "password": password}
        self.client_id = client_id
        self._client: Any = None
        self._task: asyncio.Task | None = None
        self._sup: Any = None
        self.connected = asyncio.Event()
        self.reports = 0

    @classmethod
    def from_config(cls, raw: Mapping[str, Any]) -> MqttThings:
        """From the parsed TOML document (its `[mqtt]` and `[[things]]`)."""
        m = raw.get("mqtt", {})
        lights = lights_from_config(list(raw.get("things", [])), m.get("base_topic", "zigbee2mqtt"))
        return cls(
            lights, m["host"], int(m.get("port", 1883)), username=m.get("username"),
            password=m.get("password"), client_id=m.get("client_id"),
        )  # fmt: skip

    # -- observer ---------------------------------------------------------------------

    async def start(self, supervisor: Any) -> None:
        """Register as the carrier of ThingSet and run the client in the background."""
        self._sup = supervisor
        supervisor.extra_actions[ThingSet] = self.send
        self._task = asyncio.create_task(self._run(), name="mqtt-things")

    def close(self) -> None:
        """Stop the client."""
        if self._task is not None:
            self._task.cancel()

    # -- the client ----------------------------------------------------------------------

    async def _run(self) -> None:
        attempt = 0
        while True:
            try:
                async with self.aiomqtt.Client(
                    self.host, self.port, identifier=self.client_id, **self.login
                ) as client:
                    self._client = client
                    attempt = 0
                    for light in self.lights.values():
                        if light.state_topic:
                            await client.subscribe(light.state_topic)
                    self.connected.set()
                    log.info("mqtt: connected to %s:%d, %d things", self.host, self.port, len(self.lights))
                    async for message in client.messages:
                        self._on_message(str(message.topic), bytes(message.payload))
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                self.connected.clear()
                self._client = None
                delay = RECONNECT_S[min(attempt, len(RECONNECT_S) - 1)]
                attempt += 1
                log.warning("mqtt: %s:%d: %s; retrying in %.1f s", self.host, self.port, exc, delay)
                await asyncio.sleep(delay)

    def _on_message(self, topic: str, payload: bytes) -> None:
        for light in self.lights.values():
            if light.state_topic == topic:
                state = light.parse_state(payload)
                if state is None:
                    log.debug("mqtt: %s: not a state report: %r", topic, payload[:80])
                    return
                self.reports += 1
                if self._sup is not None:
                    self._sup.engine.on_thing_state(light.name, state[0], state[1], self._sup.clock())
                return

    async def send(self, action: ThingSet) -> None:
        """Publish the command for `action`; raises if the broker is not connected."""
        light = self.lights.get(action.thing)
        if light is None:
            raise KeyError(action.thing)
        if self._client is None:
            raise ConnectionError(f"mqtt broker {self.host}:{self.port} not connected")
        await self._client.publish(light.command_topic, light.command(action))
