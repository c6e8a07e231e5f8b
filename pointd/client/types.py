"""Typed views of the bus messages (schemas/*.schema.json); `raw` keeps the whole message.

Decoding is tolerant within a major version: a field added by a newer daemon is kept in `raw`
and otherwise ignored, a missing optional one is None. A different major version is refused
(`SchemaMismatch`), as docs/bus.md's compatibility policy says a client must.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pointd.runtime.wire import SCHEMA_VERSION


class SchemaMismatch(ValueError):
    """A message of another schema major version (or none): this client cannot read it."""


def check_version(msg: Any) -> dict:
    """`msg` if it is an object of our schema major version, else SchemaMismatch."""
    if not isinstance(msg, dict):
        raise SchemaMismatch(f"a bus message must be a JSON object, got {type(msg).__name__}")
    version = msg.get("schema")
    if version != SCHEMA_VERSION:
        raise SchemaMismatch(
            f"message has schema {version!r}, this client reads {SCHEMA_VERSION}: upgrade pointd"
        )
    return msg


def _vec(v: Any) -> tuple[float, ...] | None:
    if isinstance(v, list) and all(isinstance(x, int | float) for x in v):
        return tuple(float(x) for x in v)
    return None


def _fraction(battery: Any) -> float | None:
    f = battery.get("fraction") if isinstance(battery, dict) else None
    return float(f) if isinstance(f, int | float) else None


def _link(link: Any) -> str | None:
    return str(link["state"]) if isinstance(link, dict) and "state" in link else None


@dataclass(frozen=True)
class UserState:
    """One user: interaction phase, pointed target in {H}, wearable link and battery."""

    name: str
    state: str
    engaged_robot: str | None
    workspace: str | None
    target: tuple[float, ...] | None
    ray_origin: tuple[float, ...] | None
    ray_direction: tuple[float, ...] | None
    stale: bool
    link: str | None
    battery: float | None

    @classmethod
    def from_json(cls, name: str, u: dict) -> UserState:
        """Decode `state.users[name]`."""
        ray = u.get("ray") or {}
        return cls(
            name=name,
            state=str(u.get("state")),
            engaged_robot=u.get("engaged_robot"),
            workspace=u.get("workspace"),
            target=_vec(u.get("target")),
            ray_origin=_vec(ray.get("origin")),
            ray_direction=_vec(ray.get("direction")),
            stale=bool(u.get("stale")),
            link=_link(u.get("link")),
            battery=_fraction(u.get("battery")),
        )


@dataclass(frozen=True)
class RobotState:
    """One robot: its pose in its own frame, and in {H} when a frame is known."""

    name: str
    state: str
    flight_state: str
    owner: str | None
    position: tuple[float, ...] | None
    yaw: float | None
    frame: tuple[float, ...] | None
    frame_user: str | None
    pattern: str | None
    link: str | None
    battery: float | None

    @classmethod
    def from_json(cls, name: str, r: dict) -> RobotState:
        """Decode `state.robots[name]`."""
        pose = r.get("pose") or {}
        frame = r.get("frame") or {}
        return cls(
            name=name,
            state=str(r.get("state")),
            flight_state=str(r.get("flight_state")),
            owner=r.get("owner"),
            position=_vec(pose.get("position")),
            yaw=pose.get("yaw"),
            frame=_vec(frame.get("T_hr")),
            frame_user=frame.get("user"),
            pattern=r.get("pattern"),
            link=_link(r.get("link")),
            battery=_fraction(r.get("battery")),
        )

    @property
    def position_h(self) -> tuple[float, float, float] | None:
        """The position in the user frame {H}: p_H = Rz(yaw) p_R + t (None without a frame)."""
        if self.position is None or self.frame is None or len(self.frame) != 4:
            return None
        x, y, z, yaw = self.frame
        px, py, pz = self.position[:3]
        c, s = math.cos(yaw), math.sin(yaw)
        return (c * px - s * py + x, s * px + c * py + y, pz + z)


@dataclass(frozen=True)
class Localization:
    """The newest localization-from-motion estimate for one robot."""

    robot: str
    user: str | None
    residual_deg: float | None
    estimate: tuple[float, ...] | None
    uncertainty: float | None
    good_enough: bool

    @classmethod
    def from_json(cls, robot: str, loc: dict) -> Localization:
        """Decode `state.localization[robot]`."""
        return cls(
            robot=robot,
            user=loc.get("user"),
            residual_deg=loc.get("residual_deg"),
            estimate=_vec(loc.get("estimate")),
            uncertainty=loc.get("uncertainty"),
            good_enough=bool(loc.get("good_enough")),
        )


@dataclass(frozen=True)
class State:
    """One `pointd/<node>/state` sample."""

    node: str
    t: float
    users: dict[str, UserState]
    robots: dict[str, RobotState]
    localization: dict[str, Localization]
    daemon: dict
    raw: dict = field(repr=False)

    @classmethod
    def from_json(cls, node: str, msg: Any) -> State:
        """Decode and version-check a state message."""
        m = check_version(msg)
        return cls(
            node=node,
            t=float(m.get("t", 0.0)),
            users={n: UserState.from_json(n, u) for n, u in (m.get("users") or {}).items()},
            robots={n: RobotState.from_json(n, r) for n, r in (m.get("robots") or {}).items()},
            localization={
                n: Localization.from_json(n, v) for n, v in (m.get("localization") or {}).items()
            },
            daemon=dict(m.get("daemon") or {}),
            raw=m,
        )


@dataclass(frozen=True)
class Event:
    """One `pointd/<node>/events` sample: what happened, when (daemon time), with what."""

    node: str
    t: float
    kind: str
    data: dict

    @classmethod
    def from_json(cls, node: str, msg: Any) -> Event:
        """Decode and version-check an event message."""
        m = check_version(msg)
        return cls(
            node=node, t=float(m.get("t", 0.0)), kind=str(m.get("kind")), data=m.get("data") or {}
        )


@dataclass(frozen=True)
class Reply:
    """The daemon's answer to a command: `ok` and `result`, or `ok = False` and `error`.

    A refusal may carry a `result` too (an estop's per-robot answers, what was done before
    the failure). `raw` is the reply as received with `ok` as decided here (false for a Zenoh
    error reply), or `{"ok": false, "error"}` for a refusal the client made up.
    """

    command: str
    ok: bool
    result: dict | None
    error: str | None
    raw: dict = field(repr=False)

    @classmethod
    def from_json(cls, command: str, msg: Any, *, error_reply: bool = False) -> Reply:
        """Decode a reply; one that is not ours (no schema version, no `ok`) is a refusal.

        `error_reply`: it came as a Zenoh error reply, which is never a success.
        """
        m = check_version(msg)
        if not isinstance(m.get("ok"), bool):
            return cls.refusal(command, "reply without an ok field")
        ok = m["ok"] and not error_reply
        result = m.get("result") if isinstance(m.get("result"), dict) else None
        error = None if ok else str(m.get("error") or "no reason given")
        return cls(command=command, ok=ok, result=result, error=error, raw={**m, "ok": ok})

    @classmethod
    def refusal(cls, command: str, error: str) -> Reply:
        """A refusal made up by the client (an unreadable reply): never a success."""
        return cls(command=command, ok=False, result=None, error=error, raw={"ok": False, "error": error})
