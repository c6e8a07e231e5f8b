"""The client's session: connect and log in, find daemons, subscribe, command.

Zenoh's Python API is blocking with callbacks on its own threads; `Client` exposes that as is
(callbacks run on a Zenoh thread: keep them short), `AsyncClient` moves blocking calls to a
worker thread and hands samples to the event loop through queues.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import zenoh

from pointd.client.types import Event, Reply, SchemaMismatch, State
from pointd.runtime.security import (
    client_config,
    default_endpoint,
    local_endpoint,
    probe,
    socket_path,
)
from pointd.runtime.wire import (
    MAX_COMMAND_BYTES,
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
REKEY_AFTER_S = 2.0


class ClientError(Exception):
    """Base of the client's errors; the message is one line for a person.

    `status` and `exit_code` are what a command-line tool reports, as `systemctl status`
    does: "unknown" (4) unless a subclass knows better.
    """

    status = "unknown"
    exit_code = 4


class NotRunning(ClientError):
    """Nothing listens at the endpoint, or no daemon (node) is alive behind it."""

    status = "not running"
    exit_code = 3


class NoAnswer(ClientError):
    """The daemon did not answer within the deadline (or access control dropped the query)."""


class Refused(ClientError):
    """The command socket, the TLS handshake or the login was refused: a daemon may be there."""


class TooLarge(ClientError):
    """Arguments over the daemon's command limit: refused here, as the daemon's bus session
    drops them unanswered: a client would otherwise only see its deadline pass."""

    status = "refused"
    exit_code = 2


def _payload(name: str, args: dict | None) -> bytes:
    """`args` encoded for command `name`; TooLarge past MAX_COMMAND_BYTES."""
    data = dumps(args or {})
    if len(data) > MAX_COMMAND_BYTES:
        raise TooLarge(
            f"{name}: arguments are {len(data)} bytes, the daemon takes at most "
            f"{MAX_COMMAND_BYTES}; send less"
        )
    return data


class SeveralNodes(ClientError):
    """Several daemons are alive and none was picked; `nodes` names them."""

    def __init__(self, nodes: list[str]) -> None:
        super().__init__(f"several daemons are running ({', '.join(nodes)}): pick a node")
        self.nodes = nodes


class Subscription:
    """A declared subscriber; `close()` undeclares it (also on context exit).

    `dropped` counts the samples it did not pass on, by why: unsigned, bad signature, replayed
    (wire.Verifier), too large, malformed (not a bounded JSON object, or not of our schema).
    """

    def __init__(self, sub: Any, checks: _Checks) -> None:
        self._sub = sub
        self._checks = checks

    @property
    def dropped(self) -> dict[str, int]:
        """Samples dropped so far, by why."""
        return self._checks.dropped()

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


def _node_of(key_expr: object) -> str:
    parts = str(key_expr).split("/") if key_expr is not None else []
    return parts[1] if len(parts) >= 3 and parts[0] == "pointd" else ""


class _Checks:
    """One subscription's signature checks: a Verifier per node, and what was dropped.

    A node whose samples all fail for `REKEY_AFTER_S` has restarted with a new key (or is
    forged); its key is fetched again on a worker thread, never in Zenoh's callback.
    """

    def __init__(self, client: Client) -> None:
        self.client = client
        self.verifiers: dict[str, Verifier | None] = {}
        self.retired: list[Verifier] = []  # replaced on a new key: their counts still count
        self.other: dict[str, int] = {}
        self.last_good: dict[str, float] = {}
        self.last_try: dict[str, float] = {}
        self.rekeying: set[str] = set()

    def count(self, why: str) -> None:
        self.other[why] = self.other.get(why, 0) + 1

    def dropped(self) -> dict[str, int]:
        out = dict(self.other)
        for v in [*self.retired, *(v for v in list(self.verifiers.values()) if v is not None)]:
            for why, n in v.dropped.items():
                out[why] = out.get(why, 0) + n
        return out

    def ok(self, key_expr: str, data: bytes, att: bytes | None) -> bool:
        """True for a sample to pass on (signed by its node's key, or unchecked by choice)."""
        if self.client.verify is False:
            return True
        n = _node_of(key_expr)
        if n not in self.verifiers:
            pub = self.client._keys.get(n)
            if pub is None and self.client.verify:
                self.count("unsigned")  # a node we hold no key for: nothing it sends is checked
                self._rekey(n)
                return False
            if pub is None:
                log.warning("pointd %s: no signing key to check samples with; unchecked", n)
            self.verifiers[n] = None if pub is None else Verifier(pub)
            self.last_good[n] = time.monotonic()
        v = self.verifiers[n]
        if v is None or v.verify(key_expr, data, att):
            self.last_good[n] = time.monotonic()
            return True
        if time.monotonic() - self.last_good.get(n, 0.0) > REKEY_AFTER_S:
            self._rekey(n)
        return False

    def _rekey(self, n: str) -> None:
        """Fetch `n`'s key again, at most once per REKEY_AFTER_S (a forger cannot make us poll)."""
        now = time.monotonic()
        if n in self.rekeying or not n or now - self.last_try.get(n, -math.inf) < REKEY_AFTER_S:
            return
        self.rekeying.add(n)
        self.last_try[n] = now

        def fetch() -> None:
            try:
                pub = self.client.signing_key(n, fresh=True)
            except (ClientError, zenoh.ZError):  # closed meanwhile, or the daemon is gone
                pub = None
            old = self.verifiers.get(n)
            if pub is not None and (old is None or old.public_hex != pub):
                if old is not None:
                    self.retired.append(old)
                self.verifiers[n] = Verifier(pub)
            self.rekeying.discard(n)

        threading.Thread(target=fetch, name=f"pointd-rekey-{n}", daemon=True).start()


class Client:
    """A blocking client of one or more daemons on the bus.

    `connect` is a Zenoh endpoint; by default the local command socket
    (security.default_endpoint: $POINTD_SOCKET, $RUNTIME_DIRECTORY, /run/pointd, then
    $XDG_RUNTIME_DIR/pointd), never loopback TCP on its own, since whoever took that port first
    would receive the commands. `why` says how the endpoint was chosen (`status` reports it).
    Log in with `user`/`password` (the daemon's `credentials` file) and/or a client certificate
    (`cert`, `key`, checked against `ca`) as `[bus.security]` requires; `zenoh_config` is a
    Zenoh JSON5 file laid under these settings. `node` picks a daemon; by default the only one
    alive. `timeout_s` bounds finding daemons, `open_timeout_s` opening the session (None:
    Zenoh's own).

    Before opening, a plain connect() tells apart nothing listening (NotRunning), a socket this
    uid may not use (Refused) and a listener that does not accept (NoAnswer); a session the
    daemon will not open is Refused (TLS, login), or NoAnswer when it hangs past the timeout.

    The daemon signs its state and events (wire.Signer) and gives its key in the status reply.
    `verify=True` drops every sample not signed by that key (and fails if the key cannot be
    had: a reader that may not command); `None` (default) checks when the key can be had and
    otherwise reads unchecked, with one warning; `False` never checks. A daemon that restarts
    signs with a new key: after `REKEY_AFTER_S` of failing samples the key is fetched again.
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
        open_timeout_s: float | None = None,
        verify: bool | None = None,
        why: str | None = None,
    ) -> None:
        if connect is None:
            found = default_endpoint()
            if found.endpoint is None:
                problem = found.problem or "no command socket"
                raise (Refused if problem.startswith("permission denied") else NotRunning)(problem)
            connect, why = found.endpoint, why or found.why
        self.endpoint: str = connect
        self.why = why or "given"
        self.timeout_s = timeout_s
        self.verify = verify
        self._keys: dict[str, str | None] = {}  # node -> its signing key (None: not given)
        self._checks: list[_Checks] = []
        self._node = node
        self._session: zenoh.Session | None = None
        login = {"ca": ca, "cert": cert, "key": key, "user": user, "password": password}
        self._session = self._open(login, zenoh_config, open_timeout_s)

    def _open(
        self, login: dict[str, str | None], base_file: str | None, open_timeout_s: float | None
    ) -> zenoh.Session:
        endpoint = self.endpoint
        state, detail = probe(endpoint, open_timeout_s or self.timeout_s)
        if state == "absent":
            raise NotRunning(f"no pointd reachable at {endpoint} ({detail})")
        if state == "denied":
            raise Refused(f"{detail}: ask to be added to the daemon's socket_group")
        if state == "unknown":
            raise NoAnswer(f"{endpoint}: {detail}")
        try:
            zcfg = client_config(endpoint, base_file=base_file, **login)
            if open_timeout_s is not None:
                ms = json.dumps(max(int(open_timeout_s * 1000), 1))
                zcfg.insert_json5("transport/unicast/open_timeout", ms)
            took_max = json.loads(zcfg.get_json("transport/unicast/open_timeout")) / 1000
        except (ValueError, zenoh.ZError) as exc:
            raise ClientError(f"bad client settings for {endpoint}: {exc}") from None
        began = time.monotonic()
        try:
            return zenoh.open(zcfg)
        except zenoh.ZError as exc:
            if time.monotonic() - began >= 0.8 * took_max:
                raise NoAnswer(
                    f"{endpoint} accepts connections but did not open a session within"
                    f" {took_max:.1f} s (a stopped or overloaded daemon?)"
                ) from None
            reason = str(exc).split("!")[0].split(" at /")[0]
            raise Refused(
                f"{endpoint} refused the session ({reason}): check the TLS certificate and key,"
                " the CA, or the login and password"
            ) from None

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
        endpoint = why = None
        if sec is not None and sec.enabled and sec.local_socket and socket_path(sec).exists():
            endpoint, why = local_endpoint(socket_path(sec)), f"the command socket of {path}"
        elif config.bus.listen:
            endpoint = config.bus.listen[0].replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
            why = f"the first listen endpoint of {path}"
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
            why=kwargs.pop("why", None) or why,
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
                node = _node_of(reply.ok.key_expr)
                if node and str(reply.ok.key_expr) == key(node, "alive"):
                    found.add(node)
        return sorted(found)

    def node(self, timeout_s: float | None = None) -> str:
        """The daemon to talk to: the one given, else the only one alive.

        NotRunning if it (or any) is not alive, SeveralNodes if there is no telling which.
        """
        alive = self.nodes(timeout_s)
        if self._node is not None:
            if self._node not in alive:
                raise NotRunning(
                    f"pointd node {self._node!r} is not running (alive: {alive or 'none'})"
                )
            return self._node
        if not alive:
            raise NotRunning(f"no pointd is running behind {self.endpoint}")
        if len(alive) > 1:
            raise SeveralNodes(alive)
        self._node = alive[0]
        return self._node

    def fleet(self, wait_s: float = 1.2) -> dict:
        """What a `[fleet]` says about itself within `wait_s`: {"alive", "nodes", "robots"}.

        Daemons in the fleet (liveliness `pointd/*/fleet/alive`), each one's summary and
        every robot's latest state with its owner (pointd.runtime.fleet.collect_fleet).
        """
        from pointd.runtime.fleet import collect_fleet

        return collect_fleet(self.session, wait_s)

    # -- subscriptions --------------------------------------------------------------------

    def signing_key(self, node: str, *, fresh: bool = False) -> str | None:
        """`node`'s public key from its status reply (cached unless `fresh`; None if none)."""
        if fresh or node not in self._keys:
            try:
                reply = self.command("status", node=node, deadline_s=max(self.timeout_s, 2.0))
            except NoAnswer:
                reply = None
            daemon = (reply.result or {}).get("daemon") if reply is not None and reply.ok else None
            bus = daemon.get("bus") if isinstance(daemon, dict) else None
            pub = bus.get("public_key") if isinstance(bus, dict) else None
            try:
                if isinstance(pub, str):
                    Verifier(pub)
            except ValueError:
                raise ClientError(f"pointd {node} gave an unusable signing key {pub!r}") from None
            self._keys[node] = pub if isinstance(pub, str) else None
        return self._keys[node]

    @property
    def dropped(self) -> dict[str, int]:
        """Samples dropped by every subscription so far, by why (see `Subscription.dropped`)."""
        out: dict[str, int] = {}
        for checks in self._checks:
            for why, n in checks.dropped().items():
                out[why] = out.get(why, 0) + n
        return out

    def _subscribe(
        self,
        topic: str,
        decode: Callable[[str, Any], Any],
        callback: Callable[[Any], None],
        node: str | None,
    ) -> Subscription:
        checks = _Checks(self)
        self._checks.append(checks)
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
                checks.count("too large")
                return
            data = sample.payload.to_bytes()
            att = sample.attachment
            if not checks.ok(key_expr, data, None if att is None else att.to_bytes()):
                return
            try:
                obj = loads_object(data, max_bytes=MAX_STATE_BYTES, max_depth=MAX_STATE_DEPTH)
                msg = decode(_node_of(key_expr), obj)
            except (PayloadError, ValueError, TypeError, AttributeError) as exc:
                checks.count("malformed")  # signed, yet not a message we can read
                log.debug("%s: sample dropped: %s", key_expr, exc)  # the stream goes on
                return
            callback(msg)

        sub = self.session.declare_subscriber(key(node or "*", topic), on_sample)
        return Subscription(sub, checks)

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
        it could not start in time (an estop excepted: it is queued) and says so. The reply is
        size- and depth-checked; one that cannot be read is a refusal saying so.
        """
        payload = _payload(name, args)
        node = node or self.node()
        meta = CommandMeta.here(deadline_s).encode()
        for reply in self.session.get(
            key(node, "cmd", name), payload=payload, attachment=meta, timeout=deadline_s
        ):
            return _decode_reply(name, reply)
        raise NoAnswer(
            f"pointd {node} did not answer {name!r} within {deadline_s} s"
            " (access control drops commands from users who may not send them)"
        )

    def command_every(
        self,
        name: str,
        args: dict | None = None,
        *,
        deadline_s: float = DEFAULT_DEADLINE_S,
        node: str | None = None,
    ) -> tuple[dict[str, Reply], list[str]]:
        """Send `name` to every daemon at once (or only `node`): one query to pointd/*/cmd/NAME.

        For an emergency stop: the query goes to every queryable whatever the liveliness
        tokens say, so a forged or unknown token cannot block it. Returns the replies by node
        (from the reply's key, else its body's `node`, else "?N") and the daemons alive that
        did not answer by the deadline.
        """
        payload = _payload(name, args)
        began = time.monotonic()
        meta = CommandMeta.here(deadline_s).encode()
        replies: dict[str, Reply] = {}
        for reply in self.session.get(
            key(node or "*", "cmd", name),
            payload=payload,
            attachment=meta,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=deadline_s,
        ):
            sample = reply.ok if reply.ok is not None else reply.err
            out = _decode_reply(name, reply)
            said = out.raw.get("node")
            n = _node_of(getattr(sample, "key_expr", None)) or (said if isinstance(said, str) else "")
            replies.setdefault(n or f"?{len(replies)}", out)
        try:
            alive = self.nodes(max(deadline_s - (time.monotonic() - began), 0.3))
        except zenoh.ZError:
            alive = []
        silent = [n for n in alive if n not in replies and (node is None or n == node)]
        return replies, silent


def _decode_reply(name: str, reply: zenoh.Reply) -> Reply:
    """A Zenoh reply as the daemon's `Reply` (bounded; an error reply is never a success)."""
    sample = reply.ok if reply.ok is not None else reply.err
    try:
        body = loads_object(
            sample.payload.to_bytes(),
            max_bytes=MAX_STATE_BYTES,
            max_depth=MAX_STATE_DEPTH,
            what="reply",
        )
        return Reply.from_json(name, body, error_reply=reply.ok is None)
    except (PayloadError, SchemaMismatch) as exc:
        return Reply.refusal(name, f"undecodable reply: {exc}")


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

    async def node(self, timeout_s: float | None = None) -> str:
        """The daemon this client talks to."""
        return await asyncio.to_thread(self.client.node, timeout_s)

    async def command(self, name: str, args: dict | None = None, **kw: Any) -> Reply:
        """`Client.command` (`deadline_s`, `node`): the daemon's reply, NoAnswer past the deadline."""
        return await asyncio.to_thread(self.client.command, name, args, **kw)

    async def command_every(
        self, name: str, args: dict | None = None, **kw: Any
    ) -> tuple[dict[str, Reply], list[str]]:
        """`Client.command_every`: every daemon's reply, and the alive ones that gave none."""
        return await asyncio.to_thread(self.client.command_every, name, args, **kw)

    async def fleet(self, wait_s: float = 1.2) -> dict:
        """`Client.fleet`: the fleet's daemons, their summaries and robots."""
        return await asyncio.to_thread(self.client.fleet, wait_s)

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
