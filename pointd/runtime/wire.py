"""What crosses the bus, below both its users: key expressions, Zenoh configs, JSON payloads.

`pointd.runtime.bus` (the daemon's side) and `pointd.runtime.security` and `pointctl` (the
clients' side) share these, so both ends agree on keys, endpoints, scouting and encoding.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import zenoh

from pointd.core.engine import CommandError

SCHEMA_VERSION = 1
"""Major version of the bus messages (docs/bus.md, schemas/); bumped on an incompatible change."""


def versioned(message: dict) -> dict:
    """`message` with the schema version first: every state, event and reply carries it."""
    return {"schema": SCHEMA_VERSION, **message}


def key(node: str, *parts: str) -> str:
    """The key expression `pointd/<node>/<parts...>`."""
    return "/".join(("pointd", node, *parts))


def zenoh_config(
    mode: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    multicast_scouting: bool = False,
    base_file: str | None = None,
) -> zenoh.Config:
    """A Zenoh config for the daemon (listen) or a client (connect), scouting off by default.

    `base_file` is a Zenoh JSON5 config (TLS, authentication, access control) that the mode,
    endpoints and scouting given here are laid over.
    """
    cfg = zenoh.Config.from_file(base_file) if base_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return cfg


def _jsonable(obj: object) -> Any:
    """json.dumps fallback: numpy arrays/scalars, enums, tuples-as-lists, dataclasses."""
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    value = getattr(obj, "value", None)
    if isinstance(value, str | int | float):
        return value
    fields = getattr(obj, "__dataclass_fields__", None)
    if fields is not None:
        return {name: getattr(obj, name) for name in fields}
    return str(obj)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def dumps(obj: object) -> str:
    """Strict JSON (NaN/inf become null) with numpy and enum support."""
    try:
        return json.dumps(obj, default=_jsonable, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(_finite(json.loads(json.dumps(obj, default=_jsonable))))


def parse_args(payload: bytes | None) -> dict:
    """Decode a command payload: empty means {}, anything else must be a JSON object."""
    if not payload:
        return {}
    try:
        args = json.loads(payload.decode("utf-8"))
    except ValueError as exc:  # bad UTF-8, bad JSON, or an integer past int_max_str_digits
        raise CommandError(f"payload is not valid JSON: {exc}") from None
    except RecursionError:  # nesting deeper than the interpreter's stack allows
        raise CommandError("payload is nested too deeply") from None
    if not isinstance(args, dict):
        raise CommandError(f"payload must be a JSON object, got {type(args).__name__}")
    return args
