"""The Zenoh bus: state, events, liveliness and command queryables under `pointd/<node>/`.

Key expressions (all relative to `pointd/<node>/`):
  state        JSON engine snapshot plus a `daemon` summary, published at `bus.state_hz` (>= 10 Hz)
  events       one JSON object per event: {"t", "kind", "data"}
  alive        liveliness token, present while the daemon runs
  cmd/<name>   queryables (status, takeoff, land, engage, release, workspace, calibrate, estop,
               localize); the payload is a JSON object of arguments. Commands live in their own
               subtree so access control can guard `pointd/*/cmd/**` with one rule.

Every message carries `"schema": wire.SCHEMA_VERSION` (docs/bus.md). Replies are JSON: {"ok": true, "result": {...}} or, through `reply_err`, {"ok": false,
"error": "why"} (plus "result" when part of it happened, e.g. an estop that reached some
robots); a bad command never raises into the daemon. Zenoh has no asyncio API: its callbacks
run on Zenoh threads, so a query is handed to the event loop with
`asyncio.run_coroutine_threadsafe`, answered from the Zenoh thread, and always dropped.
`zenoh_config()` is shared with pointctl so both sides agree on endpoints and scouting.

Command intake, on the Zenoh thread: the size is checked before the payload is copied into
Python and the nesting before it is decoded (pointd.runtime.wire), so a 10 MB payload costs the
tick nothing. Each command carries a deadline (its `CommandMeta` attachment: the client's
timeout, less the time in transit): one that is not taken by the loop before it is dropped,
never run later, and the reply says so; an estop is the exception, it is kept and runs when the
loop resumes (stopping late is safe; the reply says it is queued). Every command is logged with
who sent it, what and the outcome (the audit trail); an estop at warning level.

State and events are signed (`wire.Signer`); the status reply carries the public key in
`daemon.bus.public_key` (hex, raw Ed25519) for subscribers to check them with
(`wire.Verifier`). A sample's attachment is 76 bytes: b"pd1\\0", a big-endian u64 sequence
number, and the Ed25519 signature of key expression + b"\\0" + that u64 + payload; a subscriber
drops a sample whose signature fails or whose number is not above the last one on its key.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from pointd.core.engine import COMMANDS, CommandError, Event
from pointd.runtime.security import (
    SecurityConfig,
    open_daemon_session,
    release_socket,
    socket_path,
)
from pointd.runtime.wire import (
    DAEMON_COMMANDS,
    MAX_BUS_MESSAGE_BYTES,
    MAX_COMMAND_BYTES,
    REQUEST,
    CommandMeta,
    Request,
    Signer,
    dumps,
    key,
    limit_intake,
    parse_args,
    payload_size,
    versioned,
    zenoh_config,
)

log = logging.getLogger(__name__)

COMMAND_TIMEOUT_S = 2.0
"""How long a command without a deadline of its own may wait for the loop."""
MAX_COMMAND_TIMEOUT_S = 30.0
REPLY_MARGIN_S = 0.1
"""The reply leaves this much before the client's deadline, so it still arrives in time."""
KNOWN_COMMANDS = (*COMMANDS, *DAEMON_COMMANDS)


class _Slot:
    """A command handed to the loop: taken by the loop, or abandoned by the Zenoh thread first."""

    __slots__ = ("lock", "taken", "abandoned")

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.taken = False
        self.abandoned = False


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
        self._next_state = -math.inf
        self.signer = Signer()
        self._session: zenoh.Session | None = None
        self._handler: Callable[[str, dict], dict] | None = None
        self._status: Callable[[], dict] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._entities: list[Any] = []
        self.published = 0
        self.commands_served = 0
        self.commands_expired = 0
        self.commands_refused = 0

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
            limit_intake(
                zenoh_config(
                    mode,
                    listen=listen,
                    connect=connect,
                    multicast_scouting=scouting,
                    base_file=self._zenoh_file,
                ),
                MAX_BUS_MESSAGE_BYTES,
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

    @property
    def session(self) -> zenoh.Session | None:
        """The open Zenoh session (None before `open`): others may declare on it (user poses)."""
        return self._session

    async def start(self, supervisor: Any) -> None:
        """Observer start hook: open against the supervisor's command handler (`serve`, which
        answers with what the device layer did, where it has one)."""
        handler = getattr(supervisor, "serve", supervisor.command)
        self.open(handler, asyncio.get_running_loop(), supervisor.daemon_status)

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
            sec = self._security
            if sec is not None and sec.enabled and sec.local_socket:
                release_socket(socket_path(sec))

    # -- observer -------------------------------------------------------------------------

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Raw inputs are not published on the bus (the recorder keeps them)."""

    def on_tick(self, t: float, snapshot: Callable[[], dict], actions: Sequence[Any]) -> None:
        """Publish the state snapshot when it is due.

        Due times advance by exactly one period (not from the tick that published), so 20 Hz
        on a 50 Hz tick is 20 Hz on average (ticks 0, 3, 5, 8, 10, ...), not 16.7 Hz; after a
        stall the schedule restarts instead of bursting.
        """
        if self._session is None or t < self._next_state:
            return
        due = self._next_state + self.state_period
        self._next_state = due if due > t else t + self.state_period
        state = dict(snapshot())
        if self._status is not None:
            state["daemon"] = self._status()
        self._put(self._state_pub, "state", dumps(versioned(state)))
        self.published += 1

    def on_events(self, events: Sequence[Event]) -> None:
        """Publish each event as one JSON sample."""
        if self._session is None:
            return
        for ev in events:
            self._put(
                self._events_pub, "events", dumps(versioned({"t": ev.t, "kind": ev.kind, "data": ev.data}))
            )

    def _put(self, pub: Any, what: str, text: str) -> None:
        data = text.encode()
        pub.put(data, attachment=self.signer.attachment(key(self.node, what), data))

    # -- commands (Zenoh thread) ----------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            name, ok, body = self._answer(query)
            if ok:
                reply_key = key(self.node, "cmd", name) if name in KNOWN_COMMANDS else None
                query.reply(reply_key or query.key_expr, dumps(versioned({"ok": True, "result": body})))
            else:
                error, result = body if isinstance(body, tuple) else (body, None)
                reply: dict[str, Any] = {"ok": False, "error": error, "node": self.node}
                if result is not None:
                    reply["result"] = result
                query.reply_err(dumps(versioned(reply)))
        except Exception:
            log.exception("failed to answer query on %s", query.key_expr)
        finally:
            query.drop()

    def _command_name(self, key_expr: str) -> str:
        """The command a query asks for: `pointd/<node>/cmd/<name>`, the node part possibly a
        wildcard (pointctl's estop asks `pointd/*/cmd/estop`, reaching every daemon)."""
        parts = key_expr.split("/", 3)
        if len(parts) == 4 and parts[0] == "pointd" and parts[2] == "cmd":
            if parts[1] == self.node or "*" in parts[1]:
                return parts[3]
        return key_expr

    def _answer(self, query: zenoh.Query) -> tuple[str, bool, Any]:
        """(command, ok, result or error) for one query, logged for the audit trail."""
        rx = time.monotonic()
        att = query.attachment
        meta = CommandMeta.decode(None if att is None else att.to_bytes()[:2048])
        name = self._command_name(str(query.key_expr))
        ok, body = self._serve(name, query.payload, meta, rx)
        self._audit(name, meta, ok, body)
        return name, ok, body

    def _audit(self, name: str, meta: CommandMeta, ok: bool, body: Any) -> None:
        if name == "status" and ok:
            return  # polled all the time; logged only when it fails
        outcome = "ok" if ok else f"refused: {body[0] if isinstance(body, tuple) else body}"
        level = logging.WARNING if name == "estop" else logging.INFO
        log.log(level, "command %s from %s: %s", name, meta.who, outcome)

    def _serve(self, name: str, payload: Any, meta: CommandMeta, rx: float) -> tuple[bool, Any]:
        if name not in KNOWN_COMMANDS:
            return False, f"unknown command {name!r} (known: {', '.join(KNOWN_COMMANDS)})"
        size = payload_size(payload)
        if size > MAX_COMMAND_BYTES:  # refused before a byte of it is copied into Python
            self.commands_refused += 1
            return False, f"payload is {size} bytes, more than the {MAX_COMMAND_BYTES} allowed"
        try:
            args = parse_args(payload.to_bytes() if payload is not None else None)
        except CommandError as exc:
            self.commands_refused += 1
            return False, str(exc)
        remaining = meta.remaining(time.time())
        if remaining is None:
            remaining = COMMAND_TIMEOUT_S
        remaining = min(remaining, MAX_COMMAND_TIMEOUT_S)
        if remaining <= 0 and name != "estop":
            self.commands_expired += 1
            return False, (
                f"{name} expired before it arrived ({-remaining:.2f} s late; sent by a client"
                " whose clock may differ from the daemon's): dropped, not executed"
            )
        deadline = rx + max(remaining - min(REPLY_MARGIN_S, remaining / 5), 0.0)
        loop, handler = self._loop, self._handler
        if loop is None or handler is None or loop.is_closed():
            return False, "daemon is not running"
        slot = _Slot()
        request = Request(name, meta, deadline)

        async def call() -> Any:
            with slot.lock:
                if slot.abandoned:
                    return None
                slot.taken = True
            REQUEST.set(request)
            result = handler(name, args)
            if inspect.isawaitable(result):
                result = await result
            return result

        try:
            fut = asyncio.run_coroutine_threadsafe(call(), loop)
        except RuntimeError as exc:  # the loop is closing
            return False, f"daemon is not running ({exc})"
        done = _wait(fut, deadline - time.monotonic())
        if not done:
            with slot.lock:
                if not slot.taken and name != "estop":
                    slot.abandoned = True
            if slot.abandoned:
                self.commands_expired += 1
                return False, (
                    f"{name} expired: the daemon's loop did not take it within"
                    f" {remaining:.2f} s; dropped, not executed"
                )
            if not slot.taken:  # an estop: kept, runs as soon as the loop resumes
                return False, (
                    "estop queued: the daemon's loop did not answer in time; the stop runs as"
                    " soon as it resumes"
                )
            done = _wait(fut, 1.0)  # taken: the handler keeps to the deadline itself
            if not done:
                return False, f"{name} was taken but did not finish in time; see the log"
        try:
            result = fut.result(0)
        except CommandError as exc:
            partial = getattr(exc, "result", None)
            return False, (str(exc), partial) if partial is not None else str(exc)
        except RecursionError as exc:
            log.exception("command %s failed", name)
            return False, f"{name} failed: RecursionError: {exc}"
        except Exception as exc:
            log.exception("command %s failed", name)
            return False, f"{name} failed: {type(exc).__name__}: {exc}"
        self.commands_served += 1
        if name == "status" and isinstance(result, dict) and isinstance(result.get("daemon"), dict):
            result = {**result, "daemon": {**result["daemon"], "bus": self.bus_status()}}
        return True, result

    def bus_status(self) -> dict:
        """The bus's part of the daemon status: its signing key and command counters."""
        return {
            "public_key": self.signer.public_hex,
            "commands_served": self.commands_served,
            "commands_expired": self.commands_expired,
            "commands_refused": self.commands_refused,
        }


def _wait(fut: Any, timeout: float) -> bool:
    """Wait for a concurrent future up to `timeout` s; True when it is done."""
    try:
        fut.result(max(timeout, 0.0))
    except TimeoutError:
        return fut.done()
    except BaseException:  # noqa: BLE001 - its outcome is read by the caller
        return True
    return True
