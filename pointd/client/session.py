"""The client's session: connect and log in, find daemons, subscribe, command.

Zenoh's Python API is blocking with callbacks on its own threads; `Client` exposes that as is
(callbacks run on a Zenoh thread: keep them short), `AsyncClient` moves blocking calls to a
worker thread and hands samples to the event loop through queues.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import zenoh

from pointd.client.types import Event, Reply, SchemaMismatch, State
from pointd.runtime.security import client_config, default_endpoint, local_endpoint, socket_path
from pointd.runtime.wire import (
    MAX_STATE_BYTES,
    MAX_STATE_DEPTH,
    CommandMeta,
    PayloadError,
    Verifier,
    dumps,
    key,
    loads_object,
)

log = logging.getLogger(__name__)

DEFAULT_DEADLINE_S = 2.0
LOCAL_FALLBACK = "tcp/127.0.0.1:7448"


class ClientError(Exception):
    """Base of the client's errors; the message is one line for a person."""


class NotRunning(ClientError):
    """Nothing listens at the endpoint, or no daemon (node) is alive behind it."""


class NoAnswer(ClientError):
    """The daemon did not answer within the deadline (or access control dropped the query)."""


class Subscription:
    """A declared subscriber; `close()` undeclares it (also on context exit)."""

    def __init__(self, sub: Any) -> None:
        self._sub = sub

    def close(self) -> None:
        """Stop receiving (idempotent)."""
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except zenoh.ZError:
                log.debug("undeclare failed", exc_info=True)
            self._sub = None

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _node_of(key_expr: str) -> str:
    parts = key_expr.split("/")
    return parts[1] if len(parts) >= 3 else ""


class Client:
    """A blocking client of one or more daemons on the bus.

    `connect` is a Zenoh endpoint (default: the local command socket when it exists, else
    tcp/127.0.0.1:7448). Log in with `user`/`password` (the daemon's `credentials` file) and/or
    a client certificate (`cert`, `key`, checked against `ca`) as `[bus.security]` requires;
    `zenoh_config` is a Zenoh JSON5 file laid under these settings. `node` picks a daemon; by
    default the only one alive.

    The daemon signs its state and events (wire.Signer) and gives its key in the status reply.
    `verify=True` drops every sample not signed by that key (and fails if the key cannot be
    had: a reader that may not command); `None` (default) checks when the key can be had and
    otherwise reads unchecked, with one warning; `False` never checks.
    """

    def __init__(
        self,
        connect: str | None = None,
        *,
        node: str | None = None,
        user: str | None = None,
        password: str | None = None,
        ca: str | None = None,
        cert: str | None = None,
        key: str | None = None,
        zenoh_config: str | None = None,
        timeout_s: float = 1.0,
        verify: bool | None = None,
    ) -> None:
        self.endpoint = connect or default_endpoint(LOCAL_FALLBACK)
        self.timeout_s = timeout_s
        self.verify = verify
        self._keys: dict[str, str | None] = {}  # node -> its signing key (None: not given)
        self.dropped: dict[str, int] = {}  # why -> samples dropped (unsigned, replayed, ...)
        self._node = node
        try:
            zcfg = client_config(
                self.endpoint,
                ca=ca,
                cert=cert,
                key=key,
                user=user,
                password=password,
                base_file=zenoh_config,
            )
            self._session: zenoh.Session | None = zenoh.open(zcfg)
        except zenoh.ZError as exc:
            why = str(exc).split("!")[0]
            raise NotRunning(f"no pointd reachable at {self.endpoint} ({why})") from None
        except ValueError as exc:  # a certificate without its key, a user without a password
            raise ClientError(str(exc)) from None

    @classmethod
    def from_config(
        cls,
        path: str | Path,
        *,
        user: str | None = None,
        password: str | None = None,
        cert: str | None = None,
        key: str | None = None,
        **kwargs: Any,
    ) -> Client:
        """Connect to the daemon of config file `path` the way its `[bus.security]` says.

        The local socket when security keeps one and it exists here, else the first `listen`
        endpoint (a wildcard address becomes loopback), with the config's CA for TLS. A
        username and password (`credentials`) come from the arguments or POINTD_USER and
        POINTD_PASSWORD.
        """
        from pointd.runtime.config import ConfigError, load_config

        try:
            config = load_config(str(path))
        except ConfigError as exc:
            raise ClientError(f"invalid config: {exc}") from None
        sec = config.bus.security
        endpoint = None
        if sec is not None and sec.enabled and sec.local_socket and socket_path(sec).exists():
            endpoint = local_endpoint(socket_path(sec))
        elif config.bus.listen:
            endpoint = config.bus.listen[0].replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
        user = user if user is not None else os.environ.get("POINTD_USER")
        password = password if password is not None else os.environ.get("POINTD_PASSWORD")
        if sec is not None and sec.credentials is not None and (user is None or password is None):
            raise ClientError(
                f"{path}: the daemon requires a login: pass user and password "
                "(or set POINTD_USER and POINTD_PASSWORD)"
            )
        ca = (
            sec.tls_ca
            if sec is not None and endpoint and endpoint.startswith(("tls/", "quic/"))
            else None
        )
        return cls(
            endpoint,
            node=kwargs.pop("node", None) or None,
            user=user,
            password=password,
            ca=ca,
            cert=cert,
            key=key,
            zenoh_config=config.bus.zenoh_config,
            **kwargs,
        )

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def session(self) -> zenoh.Session:
        """The open Zenoh session (ClientError once closed)."""
        if self._session is None:
            raise ClientError("the client is closed")
        return self._session

    def close(self) -> None:
        """Close the session (idempotent)."""
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- daemons --------------------------------------------------------------------------

    def nodes(self, timeout_s: float | None = None) -> list[str]:
        """Names of the daemons whose liveliness token `pointd/<node>/alive` is visible."""
        found = set()
        for reply in self.session.liveliness().get(
            key("*", "alive"), timeout=timeout_s or self.timeout_s
        ):
            if reply.ok is not None:
                node = _node_of(str(reply.ok.key_expr))
                if node:
                    found.add(node)
        return sorted(found)

    def node(self) -> str:
        """The daemon to talk to: the one given, else the only one alive; NotRunning if none."""
        alive = self.nodes()
        if self._node is not None:
            if self._node not in alive:
                raise NotRunning(
                    f"pointd node {self._node!r} is not running (alive: {alive or 'none'})"
                )
            return self._node
        if not alive:
            raise NotRunning(f"no pointd is running behind {self.endpoint}")
        if len(alive) > 1:
            raise ClientError(f"several daemons are running ({', '.join(alive)}): pick a node")
        self._node = alive[0]
        return self._node

    # -- subscriptions --------------------------------------------------------------------

    def signing_key(self, node: str) -> str | None:
        """`node`'s public key from its status reply (cached; None if it gives none)."""
        if node not in self._keys:
            try:
                reply = self.command("status", node=node, deadline_s=max(self.timeout_s, 2.0))
            except NoAnswer:
                reply = None
            daemon = (reply.result or {}).get("daemon") if reply is not None and reply.ok else None
            bus = daemon.get("bus") if isinstance(daemon, dict) else None
            pub = bus.get("public_key") if isinstance(bus, dict) else None
            self._keys[node] = pub if isinstance(pub, str) else None
        return self._keys[node]

    def _verifier(self, node: str | None) -> Callable[[str, bytes, bytes | None], bool]:
        """A check for one subscription's samples (its own replay counters)."""
        if self.verify is False:
            return lambda k, data, att: True
        verifiers: dict[str, Verifier | None] = {}

        def check(key_expr: str, data: bytes, att: bytes | None) -> bool:
            n = _node_of(key_expr)
            if n not in verifiers:  # keys are fetched before subscribing, never in a callback
                pub = self._keys.get(n)
                if pub is None and self.verify:
                    raise ClientError(
                        f"pointd {n} gave no signing key (may this login send status?):"
                        " cannot check its samples"
                    )
                if pub is None:
                    log.warning("pointd %s: no signing key to check samples with; unchecked", n)
                verifiers[n] = None if pub is None else Verifier(pub)
            v = verifiers[n]
            if v is None or v.verify(key_expr, data, att):
                return True
            for why, count in v.dropped.items():
                self.dropped[why] = max(self.dropped.get(why, 0), count)
            return False

        return check

    def _subscribe(
        self,
        topic: str,
        decode: Callable[[str, Any], Any],
        callback: Callable[[Any], None],
        node: str | None,
    ) -> Subscription:
        check = self._verifier(node)
        if self.verify is not False:  # fetch the keys before samples arrive
            for n in [node] if node is not None else self.nodes():
                if self.signing_key(n) is None and self.verify:
                    raise ClientError(
                        f"pointd {n} gave no signing key (may this login send status?):"
                        " cannot check its samples"
                    )

        def on_sample(sample: zenoh.Sample) -> None:
            key_expr = str(sample.key_expr)
            if len(sample.payload) > MAX_STATE_BYTES:
                self.dropped["too large"] = self.dropped.get("too large", 0) + 1
                return
            data = sample.payload.to_bytes()
            att = sample.attachment
            try:
                if not check(key_expr, data, None if att is None else att.to_bytes()):
                    return
                obj = loads_object(data, max_bytes=MAX_STATE_BYTES, max_depth=MAX_STATE_DEPTH)
                msg = decode(_node_of(key_expr), obj)
            except (PayloadError, ValueError, SchemaMismatch, ClientError) as exc:
                log.warning("%s: sample dropped: %s", key_expr, exc)  # the stream goes on
                return
            callback(msg)

        return Subscription(self.session.declare_subscriber(key(node or "*", topic), on_sample))

    def on_state(self, callback: Callable[[State], None], node: str | None = "") -> Subscription:
        """Call `callback(State)` for each state sample (`node`: "" the client's, None all)."""
        return self._subscribe("state", State.from_json, callback, self._pick(node))

    def on_event(self, callback: Callable[[Event], None], node: str | None = "") -> Subscription:
        """Call `callback(Event)` for each event (`node`: "" the client's, None all)."""
        return self._subscribe("events", Event.from_json, callback, self._pick(node))

    def on_raw(
        self, topic: str, callback: Callable[[str, dict], None], node: str | None = ""
    ) -> Subscription:
        """Call `callback(node, message)` with the decoded, version-checked JSON of `topic`."""

        def decode(n: str, msg: Any) -> tuple[str, dict]:
            from pointd.client.types import check_version

            return n, check_version(msg)

        return self._subscribe(topic, decode, lambda pair: callback(*pair), self._pick(node))

    def _pick(self, node: str | None) -> str | None:
        return self.node() if node == "" else node

    def state(self, timeout_s: float | None = None) -> State:
        """The next state sample of the client's node (NoAnswer if none arrives in time)."""
        import queue

        q: queue.Queue[State] = queue.Queue()
        with self.on_state(q.put):
            try:
                return q.get(timeout=max(timeout_s or self.timeout_s, 0.1))
            except queue.Empty:
                raise NoAnswer(
                    f"no state from {self.node()} within {timeout_s or self.timeout_s} s"
                ) from None

    # -- commands -------------------------------------------------------------------------

    def command(
        self,
        name: str,
        args: dict | None = None,
        *,
        deadline_s: float = DEFAULT_DEADLINE_S,
        node: str | None = None,
    ) -> Reply:
        """Send command `name` with `args`; the daemon's reply, NoAnswer if none by the deadline.

        The deadline travels with the command (wire.CommandMeta): the daemon drops a command
        it could not start in time (an estop excepted: it is queued) and says so.
        """
        node = node or self.node()
        meta = CommandMeta.here(deadline_s).encode()
        for reply in self.session.get(
            key(node, "cmd", name), payload=dumps(args or {}), attachment=meta, timeout=deadline_s
        ):
            sample = reply.ok if reply.ok is not None else reply.err
            try:
                body = json.loads(sample.payload.to_bytes())
                out = Reply.from_json(name, body)
            except (ValueError, SchemaMismatch) as exc:
                return Reply(name, False, None, f"undecodable reply: {exc}", {})
            if reply.ok is None and out.ok:  # an error reply is never a success
                return Reply(name, False, None, out.error or "error reply", out.raw)
            return out
        raise NoAnswer(
            f"pointd {node} did not answer {name!r} within {deadline_s} s"
            " (access control drops commands from users who may not send them)"
        )


class AsyncClient:
    """`Client` for asyncio: the same calls awaited, subscriptions as async iterators."""

    def __init__(self, client: Client) -> None:
        self.client = client

    @classmethod
    async def open(cls, *args: Any, **kwargs: Any) -> AsyncClient:
        """Connect like `Client(...)` without blocking the loop."""
        return cls(await asyncio.to_thread(Client, *args, **kwargs))

    @classmethod
    async def from_config(cls, path: str | Path, **kwargs: Any) -> AsyncClient:
        """Connect like `Client.from_config(...)` without blocking the loop."""
        return cls(await asyncio.to_thread(Client.from_config, path, **kwargs))

    async def close(self) -> None:
        """Close the session."""
        await asyncio.to_thread(self.client.close)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def nodes(self, timeout_s: float | None = None) -> list[str]:
        """Daemons alive."""
        return await asyncio.to_thread(self.client.nodes, timeout_s)

    async def node(self) -> str:
        """The daemon this client talks to."""
        return await asyncio.to_thread(self.client.node)

    async def command(
        self, name: str, args: dict | None = None, *, deadline_s: float = DEFAULT_DEADLINE_S
    ) -> Reply:
        """Send a command; the daemon's reply (NoAnswer past the deadline)."""
        return await asyncio.to_thread(self.client.command, name, args, deadline_s=deadline_s)

    async def _stream(
        self, subscribe: Callable[..., Subscription], node: str | None, maxsize: int
    ) -> AsyncIterator[Any]:
        loop = asyncio.get_running_loop()
        q: asyncio.Queue[Any] = asyncio.Queue(maxsize)

        def put(item: Any) -> None:
            if q.full():  # a slow consumer sees the newest, not a growing backlog
                q.get_nowait()
            q.put_nowait(item)

        def push(item: Any) -> None:
            if not loop.is_closed():
                loop.call_soon_threadsafe(put, item)

        sub = await asyncio.to_thread(subscribe, push, node)
        try:
            while True:
                yield await q.get()
        finally:
            await asyncio.to_thread(sub.close)

    def states(self, node: str | None = "", maxsize: int = 8) -> AsyncIterator[State]:
        """`async for state in client.states()`: newest states (older ones dropped if slow)."""
        return self._stream(self.client.on_state, node, maxsize)

    def events(self, node: str | None = "", maxsize: int = 1000) -> AsyncIterator[Event]:
        """`async for event in client.events()`: every event (up to `maxsize` buffered)."""
        return self._stream(self.client.on_event, node, maxsize)
