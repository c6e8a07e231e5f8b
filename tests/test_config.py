"""Config validation: good files parse into the engine's types; every error names its key."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.engine import EngineConfig
from pointd.runtime.config import (
    DEFAULT_ENDPOINT,
    ConfigError,
    build_devices,
    load_config,
    parse_config,
)

REPO = Path(__file__).resolve().parents[1]

GOOD = {
    "node": "lab",
    "tick_hz": 100,
    "on_stop": "land",
    "bus": {"listen": ["tcp/127.0.0.1:7500"], "state_hz": 25},
    "safety": {"geofence_min": [-3, -3, 0], "geofence_max": [3, 3, 2], "max_speed": 1.0},
    "interaction": {"engage_hold_s": 2.5, "clutch": True, "countdown_ticks": 4},
    "recording": {"dir": "rec", "enabled": False},
    "users": [
        {
            "name": "alice",
            "body": {"shoulder_height": 1.5, "arm_length": 0.7},
            "model": "eye-finger",
            "imu": {"kind": "metawear", "address": "C8:4B:11:22:33:44", "arm": "left"},
        },
        {
            "name": "bob",
            "imu": {
                "kind": "myo",
                "device_name": "Myo",
                "transport": "bumble:tcp-client:127.0.0.1:6402",
            },
        },
    ],
    "robots": [
        {
            "name": "cf1",
            "kind": "crazyflie",
            "uri": "udp://127.0.0.1:19850",
            "takeoff_height": 0.8,
            "extra_opt": 3,
        },
        {"name": "sim1", "kind": "sim", "frame": {"x": 2.0, "y": 1.0, "z": 0.0, "yaw_deg": 90}},
    ],
}


def test_good_config_builds_engine_config():
    cfg = parse_config(copy.deepcopy(GOOD))
    assert cfg.node == "lab" and cfg.tick_hz == 100.0 and cfg.on_stop == "land"
    assert isinstance(cfg.engine, EngineConfig)
    assert cfg.engine.tick_hz == 100.0 and cfg.engine.on_stop == "land"
    assert cfg.bus.listen == ("tcp/127.0.0.1:7500",) and cfg.bus.state_hz == 25.0
    assert cfg.recording.enabled is False and cfg.recording.dir == "rec"
    assert cfg.engine.safety.geofence_max == (3.0, 3.0, 2.0) and cfg.engine.safety.max_speed == 1.0
    assert cfg.engine.interaction.engage_hold_s == 2.5 and cfg.engine.interaction.clutch is True
    alice, bob = cfg.engine.users
    assert alice.body.shoulder_height == 1.5 and alice.body.handedness == "left"  # from imu.arm
    assert alice.mount == "metawear" and bob.mount == "myo"  # preset follows the kind
    cf1, sim1 = cfg.engine.robots
    assert cf1.kind == "crazyflie" and cf1.takeoff_height == 0.8 and cf1.frame is None
    assert sim1.frame == pytest.approx((2.0, 1.0, 0.0, math.pi / 2))  # degrees at the edge only
    # the raw table is kept for the driver, per-kind options included, as a mutable copy
    table = cfg.robots[0].driver_table()
    assert table["extra_opt"] == 3 and table["uri"] == "udp://127.0.0.1:19850"
    table["extra_opt"] = 4
    assert cfg.robots[0].driver_table()["extra_opt"] == 3
    assert cfg.imus[1].driver_table()["name"] == "bob"


def test_optional_fields_take_false_for_none():
    cfg = parse_config({"safety": {"robot_stale_timeout_s": False}})
    assert cfg.engine.safety.robot_stale_timeout_s is None
    with pytest.raises(ConfigError, match="safety.max_speed: must be a number"):
        parse_config({"safety": {"max_speed": False}})  # not optional: false is refused


def test_defaults():
    cfg = parse_config({})
    assert cfg.tick_hz == 50.0 and cfg.on_stop == "hover" and cfg.node
    assert cfg.bus.listen == (DEFAULT_ENDPOINT,) and cfg.bus.mode == "peer"
    assert cfg.engine.users == () and cfg.engine.robots == ()


def _with(path: str, value: object) -> dict:
    """GOOD with one key replaced (value None deletes it); path like 'robots[0].uri'."""
    data = copy.deepcopy(GOOD)
    parts = path.replace("]", "").replace("[", ".").split(".")
    node = data
    for part in parts[:-1]:
        node = node[int(part)] if part.isdigit() else node[part]
    last = parts[-1]
    if value is None:
        del node[last]
    else:
        node[last] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "expect"),
    [
        ("robots[0].uri", None, "robots[0].uri: missing"),
        ("robots[1].kind", "zeppelin", "robots[1].kind: must be one of"),
        ("robots[1].name", "cf1", "robots[1].name: duplicate"),
        ("robots[0].takeoff_height", -1, "robots[0].takeoff_height: must be > 0"),
        ("robots[1].frame", {"yaw": 3}, "robots[1].frame.yaw: unknown key"),
        ("robots[1].frame", {"yaw_deg": "north"}, "robots[1].frame.yaw_deg: must be a number"),
        ("robots[0].name", "a/b", "robots[0].name: 'a/b' is not a valid name"),
        ("users[0].imu", None, "users[0].imu: missing"),
        ("users[0].imu.kind", None, "users[0].imu.kind: missing"),
        ("users[0].imu.address", None, "users[0].imu.address: missing"),
        ("users[0].imu.arm", "middle", "users[0].imu.arm: must be one of left, right"),
        ("users[1].imu.transport", "usb", "users[1].imu.transport: must be 'bluez' or 'bumble:"),
        ("users[0].imu.mount", "wrist", "users[0].imu.mount: unknown preset"),
        ("users[0].imu.mount", [1, 2], "users[0].imu.mount:"),
        ("users[0].body.arm_length", -0.7, "users[0].body.arm_length: must be positive"),
        ("users[0].body.handedness", "right", "users[0].imu.arm: 'left' contradicts"),
        ("users[0].body.legs", 2, "users[0].body.legs: unknown key"),
        ("users[0].model", "laser", "users[0].model: must be one of"),
        ("users[1].name", "alice", "users[1].name: duplicate"),
        ("users[0].nickname", "al", "users[0].nickname: unknown key"),
        ("tick_hz", 0, "tick_hz: must be > 0"),
        ("tick_hz", "fast", "tick_hz: must be a number"),
        ("on_stop", "crash", "on_stop: must be one of hover, land"),
        ("bus.mode", "mesh", "bus.mode: must be one of"),
        (
            "bus.listen",
            ["127.0.0.1:7448"],
            "bus.listen[0]: '127.0.0.1:7448' is not a Zenoh endpoint",
        ),
        ("bus.state_hz", 2, "bus.state_hz: must be >= 10"),
        ("safety.geofence_max", [3, -4, 2], "safety.geofence_max[1]: must exceed"),
        ("safety.geofence_min", [0, 0], "safety.geofence_min: must be an array of 3 numbers"),
        ("safety.max_speed", 0, "safety.max_speed: must be positive"),
        ("safety.on_link_loss", "panic", "safety.on_link_loss: must be one of"),
        ("safety.robot_stale_timeout_s", "1s", "safety.robot_stale_timeout_s: must be a number"),
        ("interaction.clutch", "yes", "interaction.clutch: must be true or false"),
        ("interaction.countdown_ticks", 2.5, "interaction.countdown_ticks: must be an integer"),
        ("interaction.hold_forever", 1, "interaction.hold_forever: unknown key"),
        ("recording.dir", "", "recording.dir: must not be empty"),
        ("live", {"port": "x"}, "live.port: must be an integer"),
        ("live", {"prt": 1}, "live.prt: unknown key"),
        ("users", {"name": "x"}, "users: must be an array of tables"),
        ("robotz", [], "robotz: unknown key"),
    ],
)
def test_each_error_names_the_key(path, value, expect):
    with pytest.raises(ConfigError) as info:
        parse_config(_with(path, value))
    assert str(info.value).startswith(expect), str(info.value)


def test_load_config_reports_toml_errors_and_missing_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("node = \n")
    with pytest.raises(ConfigError, match="bad.toml: invalid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_build_devices_names_the_table_of_a_missing_or_refusing_driver(monkeypatch):
    import sys
    import types

    from pointd.runtime import config as config_mod

    cfg = parse_config({"robots": [{"name": "b", "kind": "bebop", "uri": "udp://127.0.0.1:1"}]})
    monkeypatch.setitem(config_mod.ROBOT_KINDS, "bebop", "drivers.no_such_driver_module")
    with pytest.raises(
        ConfigError, match=r"^robots\[0\]\.kind: driver for 'bebop' is not available"
    ):
        build_devices(cfg)

    def create_robot(table):
        raise ValueError(f"speed: unknown key in {sorted(table)}")

    fake = types.ModuleType("fake_bebop")
    fake.create_robot = create_robot
    monkeypatch.setitem(sys.modules, "fake_bebop", fake)
    monkeypatch.setitem(config_mod.ROBOT_KINDS, "bebop", "fake_bebop")
    with pytest.raises(ConfigError, match=r"^robots\[0\]: bebop driver refused the table: speed"):
        build_devices(cfg)
    fake.create_robot = lambda table: ("built", table["name"], table["uri"])
    imus, robots = build_devices(cfg)
    assert imus == {} and robots == {"b": ("built", "b", "udp://127.0.0.1:1")}


@pytest.mark.parametrize("name", ["sim.toml", "pointd.toml"])
def test_shipped_configs_are_valid(name):
    cfg = load_config(REPO / "config" / name)
    assert cfg.engine.users and cfg.engine.robots
    assert cfg.bus.listen == (DEFAULT_ENDPOINT,)


_toml_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True), st.text(max_size=5)
)


@settings(max_examples=300, deadline=None)
@given(
    key=st.sampled_from(
        ["tick_hz", "on_stop", "node", "bus", "safety", "users", "robots", "interaction"]
    ),
    value=st.one_of(_toml_scalars, st.lists(_toml_scalars, max_size=3)),
)
def test_fuzzed_values_raise_only_config_error(key, value):
    data = copy.deepcopy(GOOD)
    if value is None:
        data.pop(key, None)
    else:
        data[key] = value
    try:
        parse_config(data)
    except ConfigError as exc:
        assert ":" in str(exc)


def test_annotated_example_lists_every_engine_key():
    import dataclasses
    import tomllib

    from pointd.core.engine import InteractionConfig, SafetyConfig

    text = (REPO / "config" / "pointd.toml").read_text()
    data = tomllib.loads(text)
    for section, cls in (("interaction", InteractionConfig), ("safety", SafetyConfig)):
        for f in dataclasses.fields(cls):
            assert f.name in data[section] or f"# {f.name} =" in text, f"{section}.{f.name}"


def test_recording_path_follows_the_state_directory(tmp_path):
    rec = parse_config({"recording": {"dir": "recs"}}).recording
    assert rec.path({"STATE_DIRECTORY": str(tmp_path)}) == tmp_path / "recs"
    assert rec.path({"STATE_DIRECTORY": f"{tmp_path}:/other"}) == tmp_path / "recs"
    assert rec.path({}) == Path("recs")
    absolute = parse_config({"recording": {"dir": str(tmp_path / "abs")}}).recording
    assert absolute.path({"STATE_DIRECTORY": "/var/lib/pointd"}) == tmp_path / "abs"


def test_bus_zenoh_config_file_is_resolved_next_to_the_config(tmp_path):
    (tmp_path / "zenoh.json5").write_text("{ scouting: { multicast: { enabled: false } } }")
    cfg_file = tmp_path / "pointd.toml"
    cfg_file.write_text('[bus]\nzenoh_config = "zenoh.json5"\n')
    assert load_config(cfg_file).bus.zenoh_config == str(tmp_path / "zenoh.json5")
    cfg_file.write_text('[bus]\nzenoh_config = "missing.json5"\n')
    with pytest.raises(ConfigError, match=r"^bus.zenoh_config: no such file: .*missing.json5"):
        load_config(cfg_file)
