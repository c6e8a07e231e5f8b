"""Config sections of the thesis's other ways in: `[[things]]`, `[pointing_things]`, `[mqtt]`,
`[[turrets]]`, `[speech]`, `[tracking]`, `[camera]`.

Validated with the rest of the file (pointd.runtime.config calls `parse_things`); a problem is
a ValueError whose message starts with the key path. The driver-side keys of a thing (how to
reach it over MQTT) stay in its raw table, checked here, used by drivers/mqtt_things.py.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from pointd.core.laser import TurretSpec
from pointd.core.markers import MarkerSpec
from pointd.core.things import THING_ACTIONS, ThingsConfig, ThingSpec

THING_KEYS = {"name", "position", "box", "action", "cone_deg", "preview_brightness",
              "protocol", "topic", "command_topic", "state_topic", "brightness_scale"}  # fmt: skip
PROTOCOLS = ("zigbee2mqtt", "homeassistant")
MQTT_KEYS = {"host", "port", "username", "password", "client_id", "base_topic"}
POINTING_KEYS = {"hold_s", "still_deg", "button"}


def _vec3(v: object, path: str) -> tuple[float, float, float]:
    ok = isinstance(v, list) and len(v) == 3
    ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    if not ok:
        raise ValueError(f"{path}: must be [x, y, z] in metres, got {v!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _float(v: object, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{path}: must be a number, got {v!r}")
    return float(v)


def _user_names(data: Mapping[str, Any]) -> list[object]:
    users = data.get("users", [])
    if not isinstance(users, list | tuple):
        return []
    return [u.get("name") for u in users if isinstance(u, Mapping)]


def _keys(t: object, allowed: set[str], path: str) -> Mapping[str, Any]:
    if not isinstance(t, Mapping):
        raise ValueError(f"{path}: must be a table, got {type(t).__name__}")
    unknown = sorted(set(t) - allowed)
    if unknown:
        raise ValueError(f"{_join(path, unknown[0])}: unknown key (known: {', '.join(sorted(allowed))})")
    return t


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _thing(t: object, path: str) -> ThingSpec:
    t = _keys(t, THING_KEYS, path)
    name = t.get("name")
    if not isinstance(name, str) or not name:
        raise ValueError(f"{path}.name: missing (a string)")
    position = _vec3(t["position"], f"{path}.position") if "position" in t else None
    box = None
    if "box" in t:
        b = t["box"]
        if not (isinstance(b, list) and len(b) == 2):
            raise ValueError(f"{path}.box: must be [[x, y, z], [x, y, z]] (min and max corners)")
        box = (_vec3(b[0], f"{path}.box[0]"), _vec3(b[1], f"{path}.box[1]"))
    action = t.get("action", "toggle")
    if action not in THING_ACTIONS:
        raise ValueError(f"{path}.action: must be one of {', '.join(THING_ACTIONS)}, got {action!r}")
    for k in ("topic", "command_topic", "state_topic"):
        if k in t and not isinstance(t[k], str):
            raise ValueError(f"{path}.{k}: must be a string (an MQTT topic), got {t[k]!r}")
    protocol = t.get("protocol", "zigbee2mqtt")
    if protocol not in PROTOCOLS:
        raise ValueError(f"{path}.protocol: must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if protocol == "homeassistant" and not isinstance(t.get("command_topic"), str):
        raise ValueError(f"{path}.command_topic: missing (homeassistant lights need one)")
    scale = t.get("brightness_scale", 254 if protocol == "zigbee2mqtt" else 255)
    if isinstance(scale, bool) or not (isinstance(scale, int) and 1 <= scale <= 65535):
        raise ValueError(f"{path}.brightness_scale: must be a positive integer, got {scale!r}")
    kw: dict[str, Any] = {}
    for k in ("cone_deg", "preview_brightness"):
        if k in t:
            kw[k] = _float(t[k], f"{path}.{k}")
    try:
        return ThingSpec(name, position=position, box=box, action=action, **kw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def parse_things(data: Mapping[str, Any]) -> tuple[tuple[ThingSpec, ...], ThingsConfig]:
    """The `[[things]]` and `[pointing_things]` of a parsed file; checks `[mqtt]` too."""
    raw = data.get("things", [])
    if not isinstance(raw, list):
        raise ValueError("things: must be an array of tables ([[things]])")
    specs = tuple(_thing(t, f"things[{i}]") for i, t in enumerate(raw))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"things: names must be unique, got {names}")
    p = _keys(data.get("pointing_things", {}), POINTING_KEYS, "pointing_things")
    button = p.get("button")
    if button is not None and not (isinstance(button, int) and not isinstance(button, bool) and button >= 0):
        raise ValueError(f"pointing_things.button: must be a button number >= 0, got {button!r}")
    try:
        cfg = ThingsConfig(
            hold_s=_float(p.get("hold_s", 2.0), "pointing_things.hold_s"),
            still_deg=_float(p.get("still_deg", 4.0), "pointing_things.still_deg"),
            button=button,
        )
    except ValueError as exc:
        raise ValueError(f"pointing_things: {exc}") from None
    m = _keys(data.get("mqtt", {}), MQTT_KEYS, "mqtt")
    port = m.get("port", 1883)
    if isinstance(port, bool) or not (isinstance(port, int) and 0 < port < 65536):
        raise ValueError(f"mqtt.port: must be a TCP port, got {port!r}")
    for k in ("host", "username", "password", "client_id", "base_topic"):
        if k in m and not isinstance(m[k], str):
            raise ValueError(f"mqtt.{k}: must be a string, got {m[k]!r}")
    if specs and "host" not in m:
        raise ValueError("mqtt.host: missing ([[things]] are reached through an MQTT broker)")
    return specs, cfg


TURRET_KEYS = {"name", "port", "baudrate", "position", "yaw_deg", "min_depression_deg",
               "max_range_m", "pan_limit_deg", "user"}  # fmt: skip


def parse_turrets(data: Mapping[str, Any]) -> tuple[TurretSpec, ...]:
    """The `[[turrets]]` of a parsed file (laser-dot feedback); `port` is for the driver."""
    raw = data.get("turrets", [])
    if not isinstance(raw, list):
        raise ValueError("turrets: must be an array of tables ([[turrets]])")
    out = []
    for i, t in enumerate(raw):
        path = f"turrets[{i}]"
        t = _keys(t, TURRET_KEYS, path)
        name = t.get("name")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{path}.name: missing (a string)")
        if not isinstance(t.get("port"), str):
            raise ValueError(f"{path}.port: missing (the serial device, e.g. /dev/ttyUSB0)")
        kw: dict[str, Any] = {}
        if "position" in t:
            kw["position"] = _vec3(t["position"], f"{path}.position")
        if "yaw_deg" in t:
            kw["yaw"] = math.radians(_float(t["yaw_deg"], f"{path}.yaw_deg"))
        for k in ("min_depression_deg", "max_range_m", "pan_limit_deg"):
            if k in t:
                kw[k] = _float(t[k], f"{path}.{k}")
        if "user" in t:
            if t["user"] not in _user_names(data):
                raise ValueError(f"{path}.user: {t['user']!r} is not a configured user")
            kw["user"] = str(t["user"])
        baud = t.get("baudrate", 115200)
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"{path}.baudrate: must be a positive integer, got {baud!r}")
        try:
            out.append(TurretSpec(name, **kw))
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
    return tuple(out)


SPEECH_KEYS = {"recognizer", "model", "user", "device", "samplerate", "restrict"}
RECOGNIZERS = ("vosk", "pocketsphinx", "none")


def parse_speech(data: Mapping[str, Any]) -> dict | None:
    """The `[speech]` table (an offline recognizer on a microphone), or None if absent/none.

    `recognizer` is "vosk" (default; `model` is its model directory), "pocketsphinx" (its
    bundled US English model unless `model` names an acoustic model directory) or "none".
    """
    if "speech" not in data:
        return None
    t = _keys(data["speech"], SPEECH_KEYS, "speech")
    rec = t.get("recognizer", "vosk")
    if rec not in RECOGNIZERS:
        raise ValueError(f"speech.recognizer: must be one of {', '.join(RECOGNIZERS)}, got {rec!r}")
    if rec == "none":
        return None
    if rec == "vosk" and not isinstance(t.get("model"), str):
        raise ValueError("speech.model: missing (the directory of a Vosk model)")
    if "model" in t and not isinstance(t["model"], str):
        raise ValueError(f"speech.model: must be a directory, got {t['model']!r}")
    rate = t.get("samplerate", 16000)
    if isinstance(rate, bool) or not (isinstance(rate, int) and 8000 <= rate <= 48000):
        raise ValueError(f"speech.samplerate: must be an integer in [8000, 48000], got {rate!r}")
    if rec == "pocketsphinx" and rate != 16000:
        raise ValueError(f"speech.samplerate: pocketsphinx's model needs 16000, got {rate!r}")
    users = _user_names(data)
    if "user" in t and t["user"] not in users:
        raise ValueError(f"speech.user: {t['user']!r} is not a configured user ({users})")
    if not isinstance(t.get("restrict", True), bool):
        raise ValueError(f"speech.restrict: must be true or false, got {t['restrict']!r}")
    dev = t.get("device")
    if dev is not None and (isinstance(dev, bool) or not isinstance(dev, str | int)):
        raise ValueError(f"speech.device: must be a device name or number, got {dev!r}")
    return dict(t)


def parse_tracking(data: Mapping[str, Any]) -> tuple[str, ...]:
    """`[tracking] users = [...]`: whose poses come over the bus (drivers/user_pose.py)."""
    t = _keys(data.get("tracking", {}), {"users"}, "tracking")
    users = t.get("users", [])
    known = _user_names(data)
    if not isinstance(users, list | tuple) or not all(isinstance(u, str) for u in users):
        raise ValueError(f"tracking.users: must be a list of user names, got {users!r}")
    for u in users:
        if u not in known:
            raise ValueError(f"tracking.users: {u!r} is not a configured user ({known})")
    return tuple(users)


CAMERA_KEYS = {"source", "fx", "fy", "cx", "cy", "dist", "marker_size_m", "dictionary", "user",
               "max_fps", "markers"}  # fmt: skip


def parse_camera(data: Mapping[str, Any]) -> tuple[MarkerSpec, ...]:
    """`[camera]` (a wrist camera) and `[camera.markers]` (robot name = base ArUco id)."""
    if "camera" not in data:
        return ()
    t = _keys(data["camera"], CAMERA_KEYS, "camera")
    src = t.get("source")
    if isinstance(src, bool) or not isinstance(src, int | str):
        raise ValueError(f"camera.source: missing (a device number, a file or a URL), got {src!r}")
    for k in ("fx", "fy", "cx", "cy"):
        if k not in t:
            raise ValueError(f"camera.{k}: missing (the camera's intrinsics, pixels)")
        if not _float(t[k], f"camera.{k}") > 0:
            raise ValueError(f"camera.{k}: must be positive")
    dist = t.get("dist", [])
    if not isinstance(dist, list | tuple) or len(dist) not in (0, 4, 5, 8):
        raise ValueError(f"camera.dist: must be 0, 4, 5 or 8 distortion coefficients, got {dist!r}")
    for i, v in enumerate(dist):
        _float(v, f"camera.dist[{i}]")
    size = _float(t.get("marker_size_m", 0.08), "camera.marker_size_m")
    if not 0.005 < size < 2:
        raise ValueError(f"camera.marker_size_m: must be in (0.005, 2) m, got {size!r}")
    if not isinstance(t.get("dictionary", "DICT_4X4_50"), str):
        raise ValueError("camera.dictionary: must be an ArUco dictionary name")
    if "user" in t and t["user"] not in _user_names(data):
        raise ValueError(f"camera.user: {t['user']!r} is not a configured user")
    _float(t.get("max_fps", 30.0), "camera.max_fps")
    markers = _keys(t.get("markers", {}), set(_robot_names(data)), "camera.markers")
    out = []
    for robot, base in markers.items():
        if isinstance(base, bool) or not isinstance(base, int) or base < 0:
            raise ValueError(f"camera.markers.{robot}: must be an ArUco id >= 0, got {base!r}")
        out.append(MarkerSpec(robot, base, size_m=size))
    ids = sorted(m.base_id for m in out)
    if any(b - a < 4 for a, b in zip(ids, ids[1:], strict=False)):
        raise ValueError("camera.markers: each robot's cube uses 4 ids (base..base+3): keep bases 4 apart")
    return tuple(out)


def _robot_names(data: Mapping[str, Any]) -> list[str]:
    robots = data.get("robots", [])
    if not isinstance(robots, list | tuple):
        return []
    return [str(r.get("name")) for r in robots if isinstance(r, Mapping)]
