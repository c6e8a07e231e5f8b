"""One JSON Schema per JSON topic (pointd.record.recorder lists the topics), so Foxglove's
panels know every field of a live channel or a recording before the first message.

`schema_for(topic)` gives (name, schema dict); names are `pointd.<Kind>`. A topic of no
known family still gets its own named schema (an object with `t`), never an empty one.
"""

from __future__ import annotations

import re

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_STR = {"type": "string"}
_STR_OR_NULL = {"type": ["string", "null"]}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_VEC3_OR_NULL = {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3}
_QUAT = {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4, "description": "w, x, y, z"}
_FRAME = {
    "type": ["object", "null"],
    "properties": {"user": _STR, "T_hr": {"type": "array", "items": _NUM, "minItems": 4}},
    "description": "T_hr as [x, y, z, yaw (rad)]: robot frame {R} in user frame {H}",
}
_LINK = {
    "state": _STR,
    "quality": _NUM_OR_NULL,
    "latency_ms": _NUM_OR_NULL,
    "detail": _STR_OR_NULL,
}
_BATTERY = {"fraction": _NUM_OR_NULL, "volts": _NUM_OR_NULL}


def _obj(title: str, props: dict, description: str = "") -> dict:
    out = {
        "title": title,
        "type": "object",
        "properties": {"t": {**_NUM, "description": "engine time, s"}, **props},
        "required": ["t"],
    }
    if description:
        out["description"] = description
    return out


#: (topic pattern, schema name, properties, description)
_FAMILIES: list[tuple[str, str, dict, str]] = [
    (r"/imu/[^/]+/sample", "ImuSample",
     {"rx_t": _NUM, "q": _QUAT, "accel": _VEC3_OR_NULL, "gyro": _VEC3_OR_NULL},
     "wearable orientation; accel in g, gyro in rad/s"),
    (r"/imu/[^/]+/button", "Button", {"rx_t": _NUM, "pressed": {"type": "boolean"},
                                      "button": {"type": "integer"}}, ""),
    (r"/(imu|robot)/[^/]+/link", "LinkStatus", _LINK, "link health, on change"),
    (r"/(imu|robot)/[^/]+/battery", "Battery", _BATTERY, "charge fraction 0..1, volts"),
    (r"/robot/[^/]+/pose", "RobotPose", {"rx_t": _NUM, "position": _VEC3, "yaw": _NUM},
     "odometry in the robot's frame {R}, m and rad"),
    (r"/robot/[^/]+/flight_state", "FlightState", {"state": _STR}, ""),
    (r"/robot/[^/]+/state", "RobotState",
     {"state": _STR, "flight_state": _STR, "owner": _STR_OR_NULL, "position_r": _VEC3_OR_NULL,
      "position_h": _VEC3_OR_NULL, "yaw": _NUM_OR_NULL, "frame": _FRAME},
     "the engine's view of a robot every tick; positions in m, {H} the user frame"),
    (r"/robot/[^/]+/setpoint", "Setpoint",
     {"position": _VEC3, "yaw": _NUM_OR_NULL, "velocity": _VEC3_OR_NULL,
      "position_h": _VEC3_OR_NULL}, "position target sent to the robot, {R} (and {H})"),
    (r"/user/[^/]+/ray", "PointingRay",
     {"origin": _VEC3_OR_NULL, "direction": _VEC3_OR_NULL, "target": _VEC3_OR_NULL,
      "workspace": _STR_OR_NULL, "state": _STR, "engaged_robot": _STR_OR_NULL,
      "stale": {"type": "boolean"}}, "the pointing ray and pointed target in {H}, m"),
    (r"/tick", "Tick", {}, "one engine step"),
    (r"/commands", "Command", {"name": _STR, "args": {"type": "object"}}, "operator command"),
    (r"/actions", "Action", {"action": _STR, "robot": _STR_OR_NULL, "user": _STR_OR_NULL}, ""),
    (r"/events", "Event", {"kind": _STR, "data": {"type": "object"}},
     "engine and daemon events (engaged, refused, battery_low, localization_failed, ...)"),
    (r"/state", "Snapshot", {"users": {"type": "object"}, "robots": {"type": "object"},
                             "localization": {"type": "object"}}, "Engine.snapshot"),
    (r"/meta/session", "Session", {"epoch_offset": _NUM, "wall_time": _STR,
                                   "engine_config": {"type": "object"}}, ""),
    (r"/sim/scenario", "SimScenario",
     {"name": _STR, "description": _STR, "targets": {"type": "object"},
      "order": {"type": "array", "items": _STR}, "landing_spot": _VEC3_OR_NULL,
      "follow": _STR_OR_NULL, "seed": {"type": "integer"}, "robots": {"type": "array"}}, ""),
    (r"/sim/truth/[^/]+", "SimTruth", {"position_h": _VEC3, "position_r": _VEC3_OR_NULL},
     "a simulated robot's true position"),
    (r"/sim/progress", "SimProgress", {"text": _STR}, ""),
    (r"/sim/result", "SimResult", {"scenario": _STR, "completed": {"type": "boolean"}}, ""),
]  # fmt: skip


def schema_for(topic: str) -> tuple[str, dict]:
    """The schema name and JSON Schema of a JSON topic."""
    for pattern, name, props, description in _FAMILIES:
        if re.fullmatch(pattern, topic):
            return f"pointd.{name}", _obj(f"pointd.{name}", props, description)
    words = re.sub(r"[^A-Za-z0-9]+", " ", topic).title().replace(" ", "")
    name = f"pointd.{words or 'Message'}"
    return name, _obj(name, {})
