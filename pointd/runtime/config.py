"""The daemon's configuration: one TOML file, validated completely before anything starts.

`load_config(path)` / `parse_config(data)` turn the file into a frozen `Config`; any problem raises
`ConfigError` whose message starts with the key path (`robots[1].uri: missing`), so nothing is ever
half-applied. Degrees appear only here, at the edge (`frame.yaw_deg`); the engine gets radians.
Each device keeps its raw TOML table for its driver, and `build_devices()` turns those tables
into device objects through the driver module of each `kind`, imported lazily so a missing
optional stack only fails for that kind.

Top-level keys: `node` (default: host name), `tick_hz` (50), `on_stop` ("hover" | "land"),
`[bus]`, `[safety]`, `[interaction]`, `[recording]`, `[[users]]`, `[[robots]]`; see
config/pointd.toml for every key with its meaning.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import importlib
import importlib.util
import logging
import math
import os
import re
import socket
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pointd.core.engine import (
    BatteryLimits,
    EngineConfig,
    InteractionConfig,
    RobotSpec,
    SafetyConfig,
    UserSpec,
)
from pointd.core.frames import LOCALIZATION_METHODS
from pointd.core.pointing import BodyModel, mount_rotation
from pointd.runtime.devices import ImuSource, Robot
from pointd.runtime.modalities_config import (
    parse_camera,
    parse_speech,
    parse_things,
    parse_tracking,
    parse_turrets,
)
from pointd.runtime.poses import PoseSourceConfig, PoseSourceError, wrap_robot
from pointd.runtime.security import SecurityConfig, parse_security

log = logging.getLogger(__name__)

DEFAULT_PORT = 7448
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
"""Where a daemon listens and pointctl connects unless told otherwise."""

IMU_KINDS = {
    "metawear": "drivers.ble.metawear",
    "myo": "drivers.ble.myo",
    "sim": "pointd.sim.devices",
}
ROBOT_KINDS = {
    "crazyflie": "drivers.crazyflie",
    "mavlink": "drivers.mavlink",
    "bebop": "drivers.bebop",
    "sim": "pointd.sim.devices",
}
BUS_MODES = ("peer", "client", "router")
ON_STOP = ("hover", "land")
TICK_PHASES = ("input", "free")
POINTING_MODELS = ("eye-finger", "shoulder-finger")

_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_ENDPOINT_RE = re.compile(r"^[a-z0-9-]+/\S+$")


class ConfigError(ValueError):
    """An invalid configuration; the message names the key path and the reason."""


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session settings: mode, endpoints, scouting and the state publish rate."""

    enabled: bool = True
    mode: str = "peer"
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    state_hz: float = 20.0
    zenoh_config: str | None = None
    security: SecurityConfig | None = None  # [bus.security]; None: no auth or access control


@dataclass(frozen=True)
class RecordingConfig:
    """Where and whether runs are recorded (MCAP); `dir` relative to the state directory."""

    enabled: bool = True
    dir: str = "recordings"
    flush_s: float = 1.0

    def path(self, env: Mapping[str, str] | None = None) -> Path:
        """The recordings folder: `dir` if absolute, else under $STATE_DIRECTORY (systemd's
        StateDirectory) when set, else under the working directory."""
        env = os.environ if env is None else env
        folder = Path(self.dir).expanduser()
        if folder.is_absolute():
            return folder
        state = env.get("STATE_DIRECTORY", "").split(":")[0]
        return Path(state) / folder if state else folder


@dataclass(frozen=True)
class DeviceConfig:
    """One device: the name it is known by, its kind, and its raw TOML table for the driver."""

    name: str
    kind: str
    table: Mapping[str, Any]

    def driver_table(self) -> dict[str, Any]:
        """A mutable deep copy of the table, as handed to the driver factory."""
        return _thaw(self.table)


@dataclass(frozen=True)
class Config:
    """A validated configuration; `engine` is what `Engine(...)` takes."""

    node: str
    tick_hz: float
    on_stop: str
    tick_phase: str
    bus: BusConfig
    recording: RecordingConfig
    engine: EngineConfig
    imus: tuple[DeviceConfig, ...]
    robots: tuple[DeviceConfig, ...]
    source: str | None = None
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def user_names(self) -> tuple[str, ...]:
        """Names of the configured users, in file order."""
        return tuple(u.name for u in self.engine.users)

    @property
    def robot_names(self) -> tuple[str, ...]:
        """Names of the configured robots, in file order."""
        return tuple(r.name for r in self.engine.robots)


# -- small typed readers: each raises ConfigError naming the path ---------------------------


def _fail(path: str, reason: str) -> ConfigError:
    return ConfigError(f"{path}: {reason}")


def _table(value: object, path: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _fail(path, f"must be a table, got {type(value).__name__}")
    return value


def _check_keys(table: Mapping[str, Any], allowed: set[str], path: str) -> None:
    for key in table:
        if key not in allowed:
            raise _fail(
                _join(path, key),
                f"unknown key{_did_you_mean(key, allowed)} (known: {', '.join(sorted(allowed))})",
            )


def _did_you_mean(word: str, candidates: object) -> str:
    """ "; did you mean X?" for the closest candidate, or "" if none is close."""
    close = difflib.get_close_matches(word, sorted(candidates), n=1, cutoff=0.75)  # type: ignore[arg-type]
    return f"; did you mean {close[0]}?" if close else ""


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _number(
    value: object, path: str, *, positive: bool = False, minimum: float | None = None
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, f"must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise _fail(path, f"must be finite, got {value!r}")
    if positive and value <= 0:
        raise _fail(path, f"must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise _fail(path, f"must be >= {minimum}, got {value!r}")
    return value


def _string(value: object, path: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(value, str):
        raise _fail(path, f"must be a string, got {value!r}")
    if choices is not None and value not in choices:
        raise _fail(path, f"must be one of {', '.join(choices)}, got {value!r}")
    return value


def _bool(value: object, path: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(path, f"must be true or false, got {value!r}")
    return value


def _name(value: object, path: str) -> str:
    name = _string(value, path)
    if not _NAME_RE.match(name):
        raise _fail(path, f"{name!r} is not a valid name (letters, digits, '_', '.', '-')")
    return name


def _vec3(value: object, path: str) -> tuple[float, float, float]:
    if not isinstance(value, list) or len(value) != 3:
        raise _fail(path, f"must be an array of 3 numbers, got {value!r}")
    x, y, z = (_number(v, f"{path}[{i}]") for i, v in enumerate(value))
    return (x, y, z)


def _endpoints(value: object, path: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list):
        raise _fail(path, f"must be an array of endpoints, got {value!r}")
    out = []
    for i, ep in enumerate(value):
        ep = _string(ep, f"{path}[{i}]")
        if not _ENDPOINT_RE.match(ep):
            raise _fail(f"{path}[{i}]", f"{ep!r} is not a Zenoh endpoint like {DEFAULT_ENDPOINT}")
        out.append(ep)
    return tuple(out)


def _coerce_field(annotation: str, default: object, value: object, path: str) -> object:
    """Coerce a TOML value to a dataclass field's type (its annotation, else its default).

    TOML has no null: for an optional field (`float | None`), `false` means None (off).
    """
    if value is False and re.search(r"\bNone\b", annotation):
        return None
    kind = type(default).__name__ if default is not None else ""
    for name in ("bool", "int", "float", "str", "Vec3", "tuple"):
        if re.search(rf"\b{name}\b", annotation):
            kind = name
            break
    if kind == "bool":
        return _bool(value, path)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(path, f"must be an integer, got {value!r}")
        return value
    if kind == "float":
        return _number(value, path)
    if kind == "str":
        return _string(value, path)
    if kind in ("Vec3", "tuple"):
        return _vec3(value, path)
    return value


def _dataclass_from_table(cls: type, table: Mapping[str, Any], path: str) -> Any:
    """Build a frozen dataclass from a TOML table, each key checked against its field."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    _check_keys(table, set(fields), path)
    kwargs: dict[str, object] = {}
    for key, value in table.items():
        f = fields[key]
        default = f.default if f.default is not dataclasses.MISSING else None
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        kwargs[key] = _coerce_field(annotation, default, value, _join(path, key))
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        # Dataclass validators name the field first ("arm_length: must ..."): extend the path.
        key, sep, reason = str(exc).partition(": ")
        if sep and key in fields:
            raise _fail(_join(path, key), reason) from None
        raise _fail(path, str(exc)) from None


# -- sections ----------------------------------------------------------------------------


def _parse_bus(data: object, base: Path | None = None) -> BusConfig:
    t = _table(data, "bus")
    _check_keys(t, {f.name for f in dataclasses.fields(BusConfig)}, "bus")
    d = BusConfig()
    return BusConfig(
        enabled=_bool(t.get("enabled", d.enabled), "bus.enabled"),
        mode=_string(t.get("mode", d.mode), "bus.mode", BUS_MODES),
        listen=_endpoints(t.get("listen", list(d.listen)), "bus.listen"),
        connect=_endpoints(t.get("connect", []), "bus.connect"),
        multicast_scouting=_bool(t.get("multicast_scouting", False), "bus.multicast_scouting"),
        state_hz=_number(t.get("state_hz", d.state_hz), "bus.state_hz", minimum=10.0),
        zenoh_config=_zenoh_file(t.get("zenoh_config"), base),
        security=_security(t.get("security", {}), base),
    )


def _security(value: object, base: Path | None) -> SecurityConfig | None:
    try:
        return parse_security(value, base)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _zenoh_file(value: object, base: Path | None) -> str | None:
    """An optional Zenoh JSON5 file (relative to the config file); it must exist."""
    if value is None:
        return None
    path = Path(_string(value, "bus.zenoh_config")).expanduser()
    if not path.is_absolute() and base is not None:
        path = base / path
    if not path.is_file():
        raise _fail("bus.zenoh_config", f"no such file: {path}")
    return str(path)


def _parse_recording(data: object) -> RecordingConfig:
    t = _table(data, "recording")
    _check_keys(t, {"enabled", "dir", "flush_s"}, "recording")
    d = RecordingConfig()
    rec_dir = _string(t.get("dir", d.dir), "recording.dir")
    if not rec_dir:
        raise _fail("recording.dir", "must not be empty")
    return RecordingConfig(
        enabled=_bool(t.get("enabled", d.enabled), "recording.enabled"),
        dir=rec_dir,
        flush_s=_number(t.get("flush_s", d.flush_s), "recording.flush_s", positive=True),
    )


def _parse_safety(data: object) -> SafetyConfig:
    cfg = _dataclass_from_table(SafetyConfig, _table(data, "safety"), "safety")
    for i, (lo, hi) in enumerate(zip(cfg.geofence_min, cfg.geofence_max, strict=True)):
        if lo >= hi:
            raise _fail(f"safety.geofence_max[{i}]", f"must exceed geofence_min[{i}] ({lo})")
    for key in ("keep_out_radius", "max_speed", "stale_timeout_s"):
        if getattr(cfg, key) < 0 or (key != "keep_out_radius" and getattr(cfg, key) == 0):
            raise _fail(f"safety.{key}", f"must be positive, got {getattr(cfg, key)!r}")
    return cfg


IMU_KEYS = {"kind", "address", "device_name", "transport", "arm", "mount"}


def _parse_imu(data: object, path: str, user: str) -> tuple[DeviceConfig, str | None, object]:
    """Validate a user's `imu` table; returns the device, the arm side and the mount spec."""
    t = _table(data, path)
    if "kind" not in t:
        raise _fail(f"{path}.kind", f"missing (one of {', '.join(IMU_KINDS)})")
    kind = _string(t["kind"], f"{path}.kind", tuple(IMU_KINDS))
    for key in ("address", "device_name"):
        if key in t:
            _string(t[key], f"{path}.{key}")
    if kind != "sim" and "address" not in t and "device_name" not in t:
        raise _fail(f"{path}.address", "missing (give address or device_name)")
    transport = _string(t.get("transport", "bluez"), f"{path}.transport")
    if transport != "bluez" and not (transport.startswith("bumble:") and len(transport) > 7):
        raise _fail(f"{path}.transport", f"must be 'bluez' or 'bumble:<spec>', got {transport!r}")
    arm = _string(t["arm"], f"{path}.arm", ("left", "right")) if "arm" in t else None
    mount: object = t.get("mount", kind if kind in ("metawear", "myo") else None)
    if isinstance(mount, list):
        mount = tuple(tuple(row) if isinstance(row, list) else row for row in mount)
    try:
        mount_rotation(mount)
    except ValueError as exc:
        raise _fail(f"{path}.mount", str(exc).removeprefix("mount: ")) from None
    table = dict(t)
    table.setdefault("name", user)
    return DeviceConfig(name=user, kind=kind, table=_freeze(table)), arm, mount


def _parse_user(data: object, path: str) -> tuple[UserSpec, DeviceConfig]:
    t = _table(data, path)
    _check_keys(t, {"name", "body", "model", "imu", "world_pose"}, path)
    if "name" not in t:
        raise _fail(f"{path}.name", "missing")
    name = _name(t["name"], f"{path}.name")
    if "imu" not in t:
        raise _fail(f"{path}.imu", "missing (a table with at least kind)")
    imu, arm, mount = _parse_imu(t["imu"], f"{path}.imu", name)
    body_table = dict(_table(t.get("body", {}), f"{path}.body"))
    if arm is not None:
        if "handedness" in body_table and body_table["handedness"] != arm:
            raise _fail(f"{path}.imu.arm", f"{arm!r} contradicts body.handedness")
        body_table["handedness"] = arm
    body = _dataclass_from_table(BodyModel, body_table, f"{path}.body")
    model = _string(t.get("model", "eye-finger"), f"{path}.model", POINTING_MODELS)
    world = _parse_frame(t["world_pose"], f"{path}.world_pose") if "world_pose" in t else None
    return UserSpec(name=name, body=body, mount=mount, model=model, world_pose=world), imu


ROBOT_KEYS = {"name", "kind", "uri", "takeoff_height", "frame", "battery", "pose", "localization"}
#: Keys only the runtime reads: not handed to the driver (which refuses keys it does not know).
#: (`pose` stays in the table: building the robot takes it out, see _construct.)
RUNTIME_ONLY_KEYS = {"battery", "localization"}


def _parse_frame(data: object, path: str) -> tuple[float, float, float, float]:
    t = _table(data, path)
    _check_keys(t, {"x", "y", "z", "yaw_deg"}, path)
    x, y, z, yaw = (_number(t.get(k, 0.0), f"{path}.{k}") for k in ("x", "y", "z", "yaw_deg"))
    return (x, y, z, math.radians(yaw))


def _parse_robot(data: object, path: str) -> tuple[RobotSpec, DeviceConfig]:
    """Validate the keys the runtime knows; per-kind options stay in the table for the driver."""
    t = _table(data, path)
    if "name" not in t:
        raise _fail(f"{path}.name", "missing")
    name = _name(t["name"], f"{path}.name")
    if "kind" not in t:
        raise _fail(f"{path}.kind", f"missing (one of {', '.join(ROBOT_KINDS)})")
    kind = _string(t["kind"], f"{path}.kind", tuple(ROBOT_KINDS))
    if "uri" in t:
        _string(t["uri"], f"{path}.uri")
    elif kind != "sim":
        raise _fail(f"{path}.uri", "missing")
    driver_words = _driver_words(ROBOT_KINDS[kind])
    for key in t:  # a typo of a generic key is ours to name, not the driver's
        if key not in ROBOT_KEYS and key not in driver_words:
            hint = _did_you_mean(key, ROBOT_KEYS)
            if hint:
                raise _fail(f"{path}.{key}", f"unknown key{hint}")
    height = _number(t.get("takeoff_height", 1.0), f"{path}.takeoff_height", positive=True)
    frame = _parse_frame(t["frame"], f"{path}.frame") if "frame" in t else None
    if "pose" in t:  # an external pose source (pointd.runtime.poses)
        try:
            PoseSourceConfig.from_table(_table(t["pose"], f"{path}.pose"), name)
        except ValueError as exc:
            key, _, reason = str(exc).partition(": ")
            raise _fail(f"{path}.pose.{key}", reason) from None
    battery = _dataclass_from_table(
        BatteryLimits, _table(t.get("battery", {}), f"{path}.battery"), f"{path}.battery"
    )
    loc = _string(t.get("localization", "motion"), f"{path}.localization", LOCALIZATION_METHODS)
    spec = RobotSpec(
        name=name, kind=kind, takeoff_height=height, frame=frame, battery=battery, localization=loc
    )
    table = {k: v for k, v in t.items() if k not in RUNTIME_ONLY_KEYS}
    return spec, DeviceConfig(name=name, kind=kind, table=_freeze(table))


#: Each kind's own ceiling key in its [[robots]] table and that driver's default for it
#: (drivers/crazyflie.py `max_height`, drivers/bebop.py `max_altitude`, sent to the drone).
VEHICLE_CEILINGS = {"crazyflie": ("max_height", 2.5), "bebop": ("max_altitude", 3.0)}
#: Speed keys a driver table may carry (m/s): positive numbers, checked with their key path.
SPEED_KEYS = ("max_speed", "takeoff_speed", "max_climb", "max_vertical_speed")


def _check_limits(
    safety: SafetyConfig,
    ic: InteractionConfig,
    robots: list[RobotSpec],
    devices: list[DeviceConfig],
) -> None:
    """Every height, speed and position of the file against the geofence and the vehicle.

    A take-off point is the robot's frame origin in {H} (its `frame`; without one the robot
    is assumed to start on the user's floor), so its hover height there is frame.z +
    takeoff_height; it must lie inside the geofence, outside the keep-out zone and under the
    vehicle's own ceiling; its speed limits must be positive numbers. The engine checks the
    hover height again before each take-off.
    """
    lo, hi = safety.geofence_min, safety.geofence_max
    fence = f"safety.geofence_min/max z {lo[2]:g}..{hi[2]:g} m"
    if ic.ground_follow_height is not None and not lo[2] <= ic.ground_follow_height <= hi[2]:
        raise _fail(
            "interaction.ground_follow_height",
            f"{ic.ground_follow_height:g} m is outside the geofence ({fence})",
        )
    for i, (spec, dev) in enumerate(zip(robots, devices, strict=True)):
        path = f"robots[{i}]"
        x, y, z0 = (spec.frame[0], spec.frame[1], spec.frame[2]) if spec.frame else (0.0, 0.0, 0.0)
        z = z0 + spec.takeoff_height
        where = f" (frame.z {z0:g} + takeoff_height)" if spec.frame else ""
        if not lo[2] <= z <= hi[2]:
            raise _fail(
                f"{path}.takeoff_height",
                f"{spec.takeoff_height:g} m hovers at {z:g} m{where}, outside the geofence "
                f"({fence}); lower takeoff_height or change the fence",
            )
        if spec.frame is not None:
            if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]):
                raise _fail(
                    f"{path}.frame",
                    f"the robot takes off at ({x:g}, {y:g}), outside the geofence "
                    f"x {lo[0]:g}..{hi[0]:g}, y {lo[1]:g}..{hi[1]:g} m",
                )
            if math.hypot(x, y) < safety.keep_out_radius:
                raise _fail(
                    f"{path}.frame",
                    f"the robot takes off {math.hypot(x, y):.2f} m from the user, inside "
                    f"safety.keep_out_radius ({safety.keep_out_radius:g} m)",
                )
        if spec.kind in VEHICLE_CEILINGS:
            key, default = VEHICLE_CEILINGS[spec.kind]
            ceiling = _number(dev.table.get(key, default), f"{path}.{key}", positive=True)
            if spec.takeoff_height > ceiling:
                raise _fail(
                    f"{path}.takeoff_height",
                    f"{spec.takeoff_height:g} m is above the vehicle's own ceiling "
                    f"{key} = {ceiling:g} m",
                )
        for key in SPEED_KEYS:  # the vehicle may be faster than safety.max_speed lets it fly
            if key in dev.table:
                _number(dev.table[key], f"{path}.{key}", positive=True)


def _unique(names: list[str], section: str) -> None:
    seen: set[str] = set()
    for i, name in enumerate(names):
        if name in seen:
            raise _fail(f"{section}[{i}].name", f"duplicate name {name!r}")
        seen.add(name)


def _disjoint(users: list[UserSpec], robots: list[RobotSpec]) -> None:
    """Refuse a robot named like a user: the Engine (and the bus key space) needs them apart."""
    user_names = {u.name for u in users}
    for i, robot in enumerate(robots):
        if robot.name in user_names:
            raise _fail(f"robots[{i}].name", f"{robot.name!r} is already a user name")


def _array_of_tables(data: dict[str, Any], key: str) -> list[object]:
    value = data.get(key, [])
    if not isinstance(value, list):
        raise _fail(key, f"must be an array of tables ([[{key}]]), got {type(value).__name__}")
    return value


TOP_KEYS = {
    "node",
    "tick_hz",
    "tick_phase",
    "on_stop",
    "bus",
    "safety",
    "interaction",
    "recording",
    "users",
    "robots",
    "live",
    "things",  # pointing at things (pointd.runtime.modalities_config)
    "pointing_things",
    "mqtt",
    "turrets",
    "speech",
    "tracking",
    "camera",
}


def parse_config(data: dict, *, source: str | None = None) -> Config:
    """Validate a parsed TOML document completely and build the typed `Config`."""
    data = _table(data, "<config>")
    _check_keys(data, TOP_KEYS, "")
    node = _name(data.get("node") or _default_node(), "node")
    tick_hz = _number(data.get("tick_hz", 50.0), "tick_hz", positive=True)
    if tick_hz > 1000:
        raise _fail("tick_hz", f"must be <= 1000, got {tick_hz!r}")
    on_stop = _string(data.get("on_stop", "hover"), "on_stop", ON_STOP)
    tick_phase = _string(data.get("tick_phase", "input"), "tick_phase", TICK_PHASES)
    base = Path(source).parent if source else None
    bus = _parse_bus(data.get("bus", {}), base)
    recording = _parse_recording(data.get("recording", {}))
    safety = _parse_safety(data.get("safety", {}))
    interaction = _dataclass_from_table(
        InteractionConfig, _table(data.get("interaction", {}), "interaction"), "interaction"
    )
    _check_live(data.get("live"))
    try:
        things, things_config = parse_things(data)
        turrets = parse_turrets(data)
        parse_speech(data)  # these observers read the raw tables (drivers.modalities)
        parse_tracking(data)
        markers = parse_camera(data)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    users, imus = [], []
    for i, entry in enumerate(_array_of_tables(data, "users")):
        spec, imu = _parse_user(entry, f"users[{i}]")
        users.append(spec)
        imus.append(imu)
    robots, robot_devs = [], []
    for i, entry in enumerate(_array_of_tables(data, "robots")):
        spec, dev = _parse_robot(entry, f"robots[{i}]")
        robots.append(spec)
        robot_devs.append(dev)
    _unique([u.name for u in users], "users")
    _unique([r.name for r in robots], "robots")
    _disjoint(users, robots)
    _check_limits(safety, interaction, robots, robot_devs)
    engine = EngineConfig(
        users=tuple(users),
        robots=tuple(robots),
        safety=safety,
        interaction=interaction,
        tick_hz=tick_hz,
        on_stop=on_stop,
        things=things,
        things_config=things_config,
        turrets=turrets,
        markers=markers,
    )
    return Config(
        node=node,
        tick_hz=tick_hz,
        on_stop=on_stop,
        tick_phase=tick_phase,
        bus=bus,
        recording=recording,
        engine=engine,
        imus=tuple(imus),
        robots=tuple(robot_devs),
        source=source,
        raw=_freeze(data),
    )


#: The live view's defaults (pointd.record.live serves it).
DEFAULT_SCENE_HZ = 10.0
DEFAULT_PORT = 8765


@dataclass(frozen=True)
class LiveSettings:
    """Where the live server listens and how often it sends the scene."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    scene_hz: float = DEFAULT_SCENE_HZ

    @classmethod
    def from_table(cls, table: Mapping[str, Any] | None) -> LiveSettings:
        """Validate a `[live]` table; ValueError names the key."""
        t = dict(table or {})
        unknown = set(t) - {"enabled", "host", "port", "scene_hz"}
        if unknown:
            raise ValueError(f"live.{sorted(unknown)[0]}: unknown key")
        d = cls()
        port = t.get("port", d.port)
        if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 65535:
            raise ValueError(f"live.port: must be an integer in 0..65535, got {port!r}")
        hz = t.get("scene_hz", d.scene_hz)
        if not isinstance(hz, int | float) or isinstance(hz, bool) or hz <= 0:
            raise ValueError(f"live.scene_hz: must be a positive number, got {hz!r}")
        host = t.get("host", d.host)
        if not isinstance(host, str) or not host:
            raise ValueError(f"live.host: must be a host name or address, got {host!r}")
        return cls(bool(t.get("enabled", d.enabled)), host, port, float(hz))

    @classmethod
    def from_config(cls, config: object) -> LiveSettings:
        """The `[live]` table of a daemon Config's raw TOML (defaults if absent)."""
        raw = getattr(config, "raw", None) or {}
        return cls.from_table(raw.get("live"))


def _check_live(table: object) -> None:
    """Validate the `[live]` table (the Foxglove live view, pointd.record.live) up front."""
    if table is None:
        return
    _table(table, "live")
    try:
        LiveSettings.from_table(table)
    except ValueError as exc:
        key, sep, reason = str(exc).partition(": ")
        raise (_fail(key, reason) if sep else _fail("live", str(exc))) from None


def load_config(path: str | Path) -> Config:
    """Read and validate one TOML file; ConfigError (with the key path) if anything is wrong."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:  # tomllib decodes the bytes itself; TOML must be UTF-8
        raise ConfigError(f"{path}: not UTF-8 at byte {exc.start}: {exc.reason}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    return parse_config(data, source=str(path))


def _default_node() -> str:
    host = socket.gethostname().split(".")[0]
    return re.sub(r"[^A-Za-z0-9_.-]", "-", host) or "pointd"


def _freeze(value: object) -> Any:
    if isinstance(value, dict):
        return MappingProxyType({k: _freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def _thaw(value: object) -> Any:
    if isinstance(value, Mapping):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_thaw(v) for v in value]
    return value


# -- device construction ------------------------------------------------------------------


def _factory(modules: Mapping[str, str], kind: str, attr: str, path: str) -> Any:
    try:
        module = importlib.import_module(modules[kind])
    except ImportError as exc:
        raise _fail(f"{path}.kind", f"driver for {kind!r} is not available: {exc}") from None
    factory = getattr(module, attr, None)
    if factory is None:
        raise _fail(f"{path}.kind", f"{modules[kind]} has no {attr}()")
    return factory


_WORD_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@functools.cache
def _driver_words(module: str) -> frozenset[str]:
    """Every identifier in a driver module's source (read, not imported: no optional stack
    is loaded), so a key the driver knows is never taken for a typo of a generic one."""
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return frozenset()
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        return frozenset()
    try:
        source = Path(spec.origin).read_text()
    except OSError:
        return frozenset()
    return frozenset(_WORD_RE.findall(source))


def _named_key(message: str, table: Mapping[str, Any]) -> str | None:
    """The table key a driver's error message is about: named in it, else whose string
    value it quotes ("could not convert string to float: 'fast'")."""
    head = re.split(r"\[|\(known|\bknown:", message)[0]  # not the driver's list of known keys
    named = [
        (m.start(), k)
        for k in table
        if k not in ("name", "kind")
        and (m := re.search(rf"(?<![\w.]){re.escape(k)}(?![\w])", head))
    ]
    if named:
        return min(named)[1]
    quoted = [k for k, v in table.items() if isinstance(v, str) and repr(v) in message]
    return quoted[0] if len(quoted) == 1 else None


def _construct(factory: Any, dev: DeviceConfig, path: str) -> Any:
    table = dev.driver_table()
    pose = table.pop("pose", None)
    try:
        if pose is not None:
            return wrap_robot(factory, table, pose, dev.name)
        return factory(table)
    except PoseSourceError as exc:
        raise _fail(f"{path}.pose", str(exc)) from None
    except (ValueError, TypeError, KeyError) as exc:
        message = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
        key = _named_key(message, dev.table)
        if key is None:
            raise _fail(path, f"{dev.kind} driver refused the table: {message}") from None
        reason = re.sub(rf"^{re.escape(key)}:\s*", "", message)
        if "unknown" in reason:
            words = _driver_words(getattr(factory, "__module__", "") or "") | ROBOT_KEYS
            reason += _did_you_mean(key, words - {key})
        raise _fail(f"{path}.{key}", f"{reason} ({dev.kind} driver)") from None


def _build(
    devices: tuple[DeviceConfig, ...], modules: Mapping[str, str], attr: str, fmt: str
) -> dict:
    out = {}
    for i, dev in enumerate(devices):
        path = fmt.format(i)
        out[dev.name] = _construct(_factory(modules, dev.kind, attr, path), dev, path)
    return out


def build_imus(config: Config) -> dict[str, ImuSource]:
    """Construct every configured IMU via its driver's `create_imu(table)` (no I/O yet)."""
    return _build(config.imus, IMU_KINDS, "create_imu", "users[{}].imu")


def build_robots(config: Config) -> dict[str, Robot]:
    """Construct every configured robot via its driver's `create_robot(table)` (no I/O yet)."""
    return _build(config.robots, ROBOT_KINDS, "create_robot", "robots[{}]")


def build_devices(config: Config) -> tuple[dict[str, ImuSource], dict[str, Robot]]:
    """All devices of the config, keyed by user / robot name; ConfigError names the table."""
    return build_imus(config), build_robots(config)
