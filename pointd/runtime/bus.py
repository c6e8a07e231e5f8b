"""The Zenoh bus: state, events, liveliness and command queryables under `pointd/<node>/`.

Key expressions (all relative to `pointd/<node>/`):
  state        JSON engine snapshot plus a `daemon` summary, published at `bus.state_hz` (>= 10 Hz)
  events       one JSON object per event: {"t", "kind", "data"}
  alive        liveliness token, present while the daemon runs
  cmd/<name>   queryables (status, takeoff, land, engage, release, workspace, calibrate, estop,
               localize); the payload is a JSON object of arguments. Commands live in their own
               subtree so access control can guard `pointd/*/cmd/**` with one rule.

Every message carries `"schema": wire.SCHEMA_VERSION` (docs/bus.md). Replies are JSON:
{"ok": true, "result": {...}} or, through `reply_err`, {"ok": false,
"error": "why"}; a bad command never raises into the daemon. Zenoh has no asyncio API: its
callbacks run on Zenoh threads, so a query is handed to the event loop with
`asyncio.run_coroutine_threadsafe`, answered from the Zenoh thread, and always dropped.
`zenoh_config()` is shared with pointctl so both sides agree on endpoints and scouting.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from pointd.core.engine import COMMANDS, CommandError, Event
from pointd.runtime.security import SecurityConfig, open_daemon_session
from pointd.runtime.wire import dumps, key, parse_args, versioned, zenoh_config

log = logging.getLogger(__name__)

COMMAND_TIMEOUT_S = 2.0


class Bus:
    """An Observer that publishes the daemon on Zenoh and serves its commands."""

    def __init__(
        self,
        node: str,
        *,
        mode: str = "peer",
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        multicast_scouting: bool = False,
        state_hz: float = 20.0,
        zenoh_file: str | None = None,
        security: SecurityConfig | None = None,
    ) -> None:
        self.node = node
        self._security = security  # None: no authentication or access control
        self._zcfg = (mode, tuple(listen), tuple(connect), multicast_scouting)
        self._zenoh_file = zenoh_file
        self.state_period = 1.0 / state_hz
        self._last_state = -math.inf
        self._session: zenoh.Session | None = None
        self._handler: Callable[[str, dict], dict] | None = None
        self._status: Callable[[], dict] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self.published = 0
        self.commands_served = 0

    @classmethod
    def from_config(cls, config: Any) -> Bus:
        """Build from a `pointd.runtime.config.Config`."""
        b = config.bus
        return cls(
            config.node,
            mode=b.mode,
            listen=b.listen,
            connect=b.connect,
            multicast_scouting=b.multicast_scouting,
            state_hz=b.state_hz,
            zenoh_file=b.zenoh_config,
            security=b.security,
        )

    # -- lifecycle ------------------------------------------------------------------------

    def open(
        self,
        handler: Callable[[str, dict], dict],
        loop: asyncio.AbstractEventLoop,
        status: Callable[[], dict] | None = None,
    ) -> None:
        """Open the session and declare everything; `handler(name, args)` runs on `loop`."""
        mode, listen, connect, scouting = self._zcfg
        self._handler, self._loop, self._status = handler, loop, status

        self._session = s = open_daemon_session(
            self._security,
            zenoh_config(
                mode,
                listen=listen,
                connect=connect,
                multicast_scouting=scouting,
                base_file=self._zenoh_file,
            ),
        )
        self._state_pub = s.declare_publisher(key(self.node, "state"))
        self._events_pub = s.declare_publisher(key(self.node, "events"))
        self._entities = [
            self._state_pub,
            self._events_pub,
            s.declare_queryable(key(self.node, "cmd", "**"), self._on_query),
            s.liveliness().declare_token(key(self.node, "alive")),
        ]
        log.info("bus open: node %s, %s %s", self.node, mode, ", ".join(listen or connect))

    async def start(self, supervisor: Any) -> None:
        """Observer start hook: open against the supervisor's command handler."""
        self.open(supervisor.command, asyncio.get_running_loop(), supervisor.daemon_status)

    def close(self) -> None:
        """Undeclare the token and queryable, close the session (idempotent)."""
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    # -- observer -------------------------------------------------------------------------

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Raw inputs are not published on the bus (the recorder keeps them)."""

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: Sequence[Any]) -> None:
        """Publish the state snapshot when the publish period has elapsed."""
        if self._session is None or t - self._last_state < self.state_period:
            return
        self._last_state = t
        state = dict(snapshot())
        if self._status is not None:
            state["daemon"] = self._status()
        self._state_pub.put(dumps(versioned(state)))
        self.published += 1

    def on_events(self, events: Sequence[Event]) -> None:
        """Publish each event as one JSON sample."""
        if self._session is None:
            return
        for ev in events:
            self._events_pub.put(dumps(versioned({"t": ev.t, "kind": ev.kind, "data": ev.data})))

    # -- commands (Zenoh thread) ----------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            ok, body = self._answer(str(query.key_expr), query.payload)
            if ok:
                query.reply(query.key_expr, dumps(versioned({"ok": True, "result": body})))
            else:
                query.reply_err(dumps(versioned({"ok": False, "error": body})))
        except Exception:
            log.exception("failed to answer query on %s", query.key_expr)
        finally:
            query.drop()

    def _answer(self, key_expr: str, payload: Any) -> tuple[bool, Any]:
        prefix = key(self.node, "cmd") + "/"
        name = key_expr[len(prefix) :] if key_expr.startswith(prefix) else key_expr
        if name not in COMMANDS:
            return False, f"unknown command {name!r} (known: {', '.join(COMMANDS)})"
        try:
            args = parse_args(payload.to_bytes() if payload is not None else None)
        except CommandError as exc:
            return False, str(exc)
        loop, handler = self._loop, self._handler
        if loop is None or handler is None or loop.is_closed():
            return False, "daemon is not running"

        async def call() -> dict:
            return handler(name, args)

        try:
            fut = asyncio.run_coroutine_threadsafe(call(), loop)
            result = fut.result(COMMAND_TIMEOUT_S)
        except CommandError as exc:
            return False, str(exc)
        except (TimeoutError, concurrent.futures.TimeoutError):
            return False, f"{name}: no answer from the daemon within {COMMAND_TIMEOUT_S} s"
        except RuntimeError as exc:
            return False, f"daemon is not running ({exc})"
        except Exception as exc:
            log.exception("command %s failed", name)
            return False, f"{name} failed: {type(exc).__name__}: {exc}"
        self.commands_served += 1
        return True, result
