"""User poses from a tracker over Zenoh, for a walking user (4.5) and the global frame (4.1).

Message: on ``pointd/<node>/user/<user>/pose`` a JSON object giving the user frame {H} in the
tracker's world frame {W}: ``{"position": [x, y, z], "yaw": rad}`` (the point on the floor
under the user's eyes, metres; their forward heading, counter-clockwise from {W}'s x axis),
or ``"orientation": [w, x, y, z]`` instead of ``yaw`` (a phone's AR pose; its heading about
the vertical is used). A publisher holding a phone in the pointing hand converts the phone's
pose to the user's with the pointing model first (eq. 4.12). Poses are stamped on arrival.

`UserPoses` is a daemon observer: it declares its subscriber on the bus's own session (so
the bus's endpoints and access control apply) and hands each pose to `Engine.on_user_pose`
on the event loop. Malformed messages are counted and dropped, never raised.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
from collections.abc import Sequence
from typing import Any

from pointd.runtime.wire import key

log = logging.getLogger(__name__)


def parse_pose(payload: bytes) -> tuple[float, float, float, float] | None:
    """(x, y, z, yaw) from a pose message, or None if it is not one."""
    try:
        body = json.loads(payload)
        p = [float(v) for v in body["position"]]
        if len(p) != 3:
            return None
        if "yaw" in body:
            yaw = float(body["yaw"])
        else:
            w, x, y, z = (float(v) for v in body["orientation"])
            yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    except (ValueError, KeyError, TypeError, AttributeError):
        return None
    if not all(math.isfinite(v) for v in (*p, yaw)):
        return None
    return (p[0], p[1], p[2], yaw)


class UserPoses:
    """Subscribes to the configured users' pose keys (see module docstring)."""

    def __init__(self, node: str, users: Sequence[str]) -> None:
        self.node, self.users = node, list(users)
        self.received = 0
        self.dropped = 0
        self._subs: list[Any] = []

    async def start(self, supervisor: Any) -> None:
        """Declare the subscribers on the bus's session (the bus starts first)."""
        bus = next((o for o in supervisor.observers if getattr(o, "session", None) is not None), None)
        if bus is None:
            raise RuntimeError("[tracking] needs the bus: enable [bus] to receive user poses")
        loop = asyncio.get_running_loop()
        for user in self.users:

            def on_sample(sample: Any, user: str = user) -> None:  # a Zenoh thread
                pose = parse_pose(sample.payload.to_bytes())
                if pose is None:
                    self.dropped += 1
                    return
                self.received += 1
                loop.call_soon_threadsafe(
                    lambda: supervisor.engine.on_user_pose(user, pose, supervisor.clock())
                )

            self._subs.append(bus.session.declare_subscriber(key(self.node, "user", user, "pose"), on_sample))
        log.info("tracking: poses of %s on %s", ", ".join(self.users), key(self.node, "user", "*", "pose"))

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Not used."""

    def on_tick(self, t: float, snapshot: Any, actions: Any) -> None:
        """Not used."""

    def on_events(self, events: Any) -> None:
        """Not used."""

    def close(self) -> None:
        """Undeclare the subscribers."""
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._subs = []
