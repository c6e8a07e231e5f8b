"""Pointing at things (thesis 7.2): the pure flow, the `things` scenario, the config section,
and the daemon switching smart lights through a real MQTT broker (amqtt) with a bulb that
speaks Zigbee2MQTT's or Home Assistant's JSON convention."""

from __future__ import annotations

import asyncio
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pointd.core.pointing import Ray
from pointd.core.things import ThingsConfig, ThingSet, ThingsFlow, ThingSpec
from pointd.runtime.config import ConfigError, parse_config
from pointd.sim.runner import run_scenario
from tests.peers import pointing_person, wait_until

REPO = Path(__file__).resolve().parents[1]


class Fx:
    def __init__(self):
        self.actions, self.events = [], []

    def act(self, a):
        self.actions.append(a)

    def event(self, t, kind, **data):
        self.events.append((t, kind, data))


def _ray(target, origin=(0.0, 0.0, 1.7)):
    o = np.asarray(origin)
    d = np.asarray(target, dtype=float) - o
    return Ray(o, d / np.linalg.norm(d))


LAMP = ThingSpec("lamp", position=(2.0, 0.0, 2.0))
DESK = ThingSpec("desk", box=((1.0, -2.0, 0.7), (1.6, -1.4, 1.0)))


def test_preview_then_latch_then_nothing_more_until_pointed_away():
    flow = ThingsFlow((LAMP, DESK), ThingsConfig(hold_s=2.0))
    fx = Fx()
    for k in range(151):  # 3 s still on the lamp at 50 Hz
        flow.step_user(fx, "u", _ray(LAMP.position), True, k * 0.02)
    sets = [a for a in fx.actions if isinstance(a, ThingSet)]
    assert sets == [ThingSet("lamp", True, 0.3), ThingSet("lamp", True, 1.0)]
    assert [e[1] for e in fx.events] == ["thing_preview", "thing"]
    assert fx.events[1][0] == pytest.approx(2.0, abs=0.03)  # latched after hold_s of stillness


def test_pointing_away_before_the_latch_restores_the_light():
    flow = ThingsFlow((LAMP,), ThingsConfig(hold_s=2.0))
    flow.on_state("lamp", False, 1.0, 0.0)
    fx = Fx()
    for k in range(50):
        flow.step_user(fx, "u", _ray(LAMP.position), True, k * 0.02)
    flow.on_state("lamp", True, 0.3, 0.5)  # the bulb echoes the preview
    flow.step_user(fx, "u", _ray((3.0, 3.0, 0.0)), True, 1.0)
    sets = [a for a in fx.actions if isinstance(a, ThingSet)]
    assert sets == [ThingSet("lamp", True, 0.3), ThingSet("lamp", False, 1.0)]


def test_toggle_starts_from_the_reported_state_and_a_box_is_hit_by_the_ray():
    flow = ThingsFlow((DESK,), ThingsConfig(hold_s=1.0))
    flow.on_state("desk", True, 1.0, 0.0)  # the light is already on: a toggle switches it off
    fx = Fx()
    for k in range(80):
        flow.step_user(fx, "u", _ray((1.3, -1.7, 0.85)), True, k * 0.02)
    assert ThingSet("desk", False, 1.0) in fx.actions
    assert flow.pointed(_ray((1.3, -1.0, 0.85))) is None  # beside the box


def test_a_busy_user_points_at_nothing():
    flow = ThingsFlow((LAMP,))
    fx = Fx()
    for k in range(200):
        flow.step_user(fx, "u", _ray(LAMP.position), False, k * 0.02)
    assert fx.actions == []


def test_thing_spec_is_validated():
    with pytest.raises(ValueError, match="exactly one of position or box"):
        ThingSpec("x")
    with pytest.raises(ValueError, match="min must be below max"):
        ThingSpec("x", box=((1, 1, 1), (0, 2, 2)))


def test_things_scenario_end_to_end():
    res = run_scenario("things", seed=2)
    assert res["completed"], res["failure"]
    assert res["lights"] == {"ceiling": "off", "desk": "on"}
    assert res["switches"] == 3
    assert res["previews"] >= 4  # three latches and the glance (a sweeping arm may add one)


def _sim_config(things: str, port: int) -> dict:
    text = pointing_person((REPO / "config" / "sim.toml").read_text())
    text = text.replace("target = [2.0, 0.5, 0.0]", "target = [2.0, 0.0, 2.0]")
    data = tomllib.loads(text + things.replace("PORT", str(port)))
    data["bus"] = {"enabled": False}
    return data


def test_config_refuses_things_without_a_broker_and_bad_boxes():
    with pytest.raises(ConfigError, match=r"^mqtt.host: missing"):
        parse_config(_sim_config('[[things]]\nname = "lamp"\nposition = [2, 0, 2]\n', 1))
    with pytest.raises(ConfigError, match=r"^things\[0\].box"):
        parse_config(_sim_config('[mqtt]\nhost = "h"\n[[things]]\nname = "l"\nbox = [1, 2]\n', 1))
    with pytest.raises(ConfigError, match=r"^things\[0\].command_topic: missing"):
        parse_config(
            _sim_config('[mqtt]\nhost = "h"\n[[things]]\nname = "l"\nposition = [1, 2, 3]\n'
                        'protocol = "homeassistant"\n', 1)
        )


Z2M = """
[mqtt]
host = "127.0.0.1"
port = PORT
[pointing_things]
hold_s = 1.5
[[things]]
name = "lamp"
position = [2.0, 0.0, 2.0]
cone_deg = 20.0  # sim.toml's body model has no shoulder offset: the ray is biased (eq. 3.13)
"""

HA = """
[mqtt]
host = "127.0.0.1"
port = PORT
[[things]]
name = "lamp"
position = [2.0, 0.0, 2.0]
cone_deg = 20.0
protocol = "homeassistant"
command_topic = "home/lamp/set"
state_topic = "home/lamp/state"
"""


@pytest.mark.parametrize(
    ("conf", "cmd", "state", "scale"),
    [(Z2M, "zigbee2mqtt/lamp/set", "zigbee2mqtt/lamp", 254), (HA, "home/lamp/set", "home/lamp/state", 255)],
)
async def test_daemon_switches_a_light_through_a_real_broker(conf, cmd, state, scale):
    from drivers.modalities import observers
    from pointd.runtime.daemon import Supervisor
    from pointd.runtime.sdnotify import Notifier
    from tests.peers.mqtt_light import Bulb, broker

    async with broker() as port:
        bulb = Bulb(port, cmd, state, scale)
        bulb.start()
        await asyncio.wait_for(bulb.ready.wait(), 20)
        cfg = parse_config(_sim_config(conf, port))
        obs = observers(cfg)
        sup = Supervisor(cfg, observers=obs, notifier=Notifier(None))
        stop = asyncio.Event()
        task = asyncio.create_task(sup.run(stop))
        try:
            # the person points at the lamp from the start and holds still: preview, then latch
            await wait_until(lambda: bulb.on and bulb.brightness == scale, 30, "the bulb at full")
            assert bulb.commands[0] == {"state": "ON", "brightness": round(0.3 * scale)}
            assert bulb.commands[-1] == {"state": "ON", "brightness": scale}
            # the bulb's own report reached the engine: what pointd shows is true of the device
            await wait_until(
                lambda: sup.engine.snapshot(sup.clock())["things"]["lamp"]["on"] is True
                and obs[0].reports >= 2,
                10,
                "the state report",
            )
        finally:
            stop.set()
            await asyncio.wait_for(task, 20)
            obs[0].close()
            await bulb.stop()


def test_missing_mqtt_extra_names_it(monkeypatch):
    import builtins

    import drivers.mqtt_things as mt

    real = builtins.__import__

    def no_aiomqtt(name, *a, **k):
        if name == "aiomqtt":
            raise ImportError("No module named 'aiomqtt'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_aiomqtt)
    with pytest.raises(RuntimeError, match=r"needs the 'mqtt' extra: pip install 'pointd\[mqtt\]'"):
        mt.MqttThings({}, "127.0.0.1")
