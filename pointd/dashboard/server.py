"""`pointd dashboard`: a web page of the bus, for a laptop or a tablet in the field.

It is a bus client like any other (pointd.client), not a channel into the daemon: one reader
session subscribes to state and events and fans them out to browsers as server-sent events;
an operator's emergency stop is sent with that operator's own login, so the daemon's
authentication and access control decide as they do for pointctl. The HTTP server is the
standard library's (one thread per browser); the page is plain HTML, JS and SVG shipped in the
package, no CDN.

Who may do what follows `[bus.security]`: with a `credentials` file, people log in with the
same user:password accounts Zenoh checks, and those in `operators` may stop robots; everyone
else who logs in only watches. Without credentials the page is view-only and serves loopback
only (a browser on this machine; nothing to log in with). Beyond this machine (a tablet) it
needs logins and TLS: it serves HTTPS with the daemon's `tls_cert` and `tls_key`, as the bus
carries no command over plain TCP either.
"""

from __future__ import annotations

import hmac
import http.server
import ipaddress
import json
import logging
import queue
import secrets
import ssl
import threading
import time
import urllib.parse
from collections import deque
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from pointd.client import Client, ClientError, RobotState
from pointd.runtime.config import Config

log = logging.getLogger(__name__)

COOKIE = "pointd_session"
STATE_PERIOD_S = 0.1
"""Browsers get at most 10 states a second: a map needs no more, a tablet's radio thanks us."""
EVENT_BACKLOG = 200
TRAIL_POINTS = 400
"""Positions kept per robot for a page that opens late (0.1 m apart at most every 0.1 s)."""
STATIC = {
    "app.js": "text/javascript",
    "style.css": "text/css",
    "index.html": "text/html",
    "login.html": "text/html",
}


@dataclass(frozen=True)
class Accounts:
    """Web logins: the daemon's credentials file and its operators (empty: view-only)."""

    passwords: dict[str, str]
    operators: frozenset[str]

    @classmethod
    def from_config(cls, config: Config) -> Accounts:
        """Read `[bus.security] credentials` (Zenoh's `user:password` lines) and `operators`."""
        sec = config.bus.security
        if sec is None or not sec.enabled or sec.credentials is None:
            return cls({}, frozenset())
        passwords = {}
        for line in Path(sec.credentials).read_text().splitlines():
            user, sep, password = line.strip().partition(":")
            if sep and user:
                passwords[user] = password
        return cls(passwords, frozenset(sec.operators))

    @property
    def required(self) -> bool:
        """True when people log in (a credentials file is configured)."""
        return bool(self.passwords)

    def check(self, user: str, password: str) -> bool:
        """True if `password` is `user`'s (compared in constant time)."""
        known = self.passwords.get(user)
        return known is not None and hmac.compare_digest(known.encode(), password.encode())

    def role(self, user: str | None) -> str:
        """ "operator" or "viewer"."""
        return "operator" if user is not None and user in self.operators else "viewer"


class Hub:
    """The newest state and the recent events from the reader client, for every browser."""

    def __init__(self, backlog: int = EVENT_BACKLOG) -> None:
        self._lock = threading.Lock()
        self.state: dict | None = None
        self.state_seq = 0
        self.events: deque[dict] = deque(maxlen=backlog)
        self.trails: dict[str, deque[list[float]]] = {}
        self._listeners: set[queue.Queue] = set()

    def on_state(self, node: str, msg: dict) -> None:
        """Reader callback (Zenoh thread): keep the newest state and each robot's trail."""
        with self._lock:
            self.state = {"node": node, **msg}
            self.state_seq += 1
            for name, r in (msg.get("robots") or {}).items():
                p = RobotState.from_json(name, r).position_h if isinstance(r, dict) else None
                trail = self.trails.setdefault(name, deque(maxlen=TRAIL_POINTS))
                if p is not None and (
                    not trail or abs(trail[-1][0] - p[0]) + abs(trail[-1][1] - p[1]) > 0.01
                ):
                    trail.append([round(p[0], 3), round(p[1], 3)])

    def trail_snapshot(self) -> dict[str, list[list[float]]]:
        """Every robot's trail in {H} (x, y), oldest first."""
        with self._lock:
            return {name: list(t) for name, t in self.trails.items()}

    def on_event(self, node: str, msg: dict) -> None:
        """Reader callback (Zenoh thread): keep the event and hand it to every browser."""
        ev = {"node": node, **msg}
        with self._lock:
            self.events.append(ev)
            listeners = list(self._listeners)
        for q in listeners:
            try:
                q.put_nowait(ev)
            except queue.Full:  # a browser that stopped reading loses events, not the server
                pass

    def listen(self) -> tuple[queue.Queue, list[dict]]:
        """A new browser's queue and the backlog it starts from."""
        q: queue.Queue = queue.Queue(maxsize=1000)
        with self._lock:
            self._listeners.add(q)
            return q, list(self.events)

    def unlisten(self, q: queue.Queue) -> None:
        """Forget a browser."""
        with self._lock:
            self._listeners.discard(q)


class Dashboard:
    """The HTTP server, the reader client and the web sessions."""

    def __init__(
        self,
        config: Config,
        config_path: str,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        reader: Client | None = None,
        user: str | None = None,
        password: str | None = None,
    ) -> None:
        self.config = config
        self.config_path = config_path
        self.accounts = Accounts.from_config(config)
        sec = config.bus.security
        self.tls = sec is not None and sec.enabled and sec.tls
        if not _loopback(host) and not (self.accounts.required and self.tls):
            raise ValueError(
                f"serving {host} beyond this machine needs logins and TLS: set [bus.security]"
                " credentials, operators, tls_cert and tls_key in the daemon's config,"
                " or serve 127.0.0.1"
            )
        self.hub = Hub()
        self.reader = reader or Client.from_config(
            config_path, user=user, password=password, verify=True, node=config.node
        )
        self._subs = [
            self.reader.on_raw("state", self.hub.on_state, node=config.node),
            self.reader.on_raw("events", self.hub.on_event, node=config.node),
        ]
        self._sessions: dict[str, str] = {}  # token -> user
        self._logins: dict[str, str] = {}  # operator -> password, for their command sessions
        self._commanders: dict[str, Client] = {}
        self._lock = threading.Lock()
        self.httpd = http.server.ThreadingHTTPServer((host, port), _handler(self))
        self.httpd.daemon_threads = True
        if self.tls:  # the handshake runs in the request's thread, not the accept loop
            ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            ctx.load_cert_chain(sec.tls_cert, sec.tls_key)
            self.httpd.socket = ctx.wrap_socket(
                self.httpd.socket, server_side=True, do_handshake_on_connect=False
            )
        self.stopping = threading.Event()

    @property
    def url(self) -> str:
        """Where the page is served."""
        host, port = self.httpd.server_address[:2]
        return f"{'https' if self.tls else 'http'}://{host}:{port}/"

    def serve(self) -> None:
        """Serve until `close()` (blocking)."""
        self.httpd.serve_forever(poll_interval=0.2)

    def close(self) -> None:
        """Stop serving and close every bus session."""
        self.stopping.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        for sub in self._subs:
            sub.close()
        for c in [*self._commanders.values(), self.reader]:
            c.close()

    # -- sessions -------------------------------------------------------------------------

    def login(self, user: str, password: str) -> str | None:
        """A session token if the login is right, else None."""
        if not self.accounts.check(user, password):
            return None
        token = secrets.token_urlsafe(32)
        with self._lock:
            self._sessions[token] = user
            if self.accounts.role(user) == "operator":
                self._logins[user] = password
        return token

    def who(self, token: str | None) -> tuple[bool, str | None]:
        """(admitted, user) for a session cookie; without logins everyone is an anonymous viewer."""
        if not self.accounts.required:
            return True, None
        with self._lock:
            user = self._sessions.get(token or "")
        return user is not None, user

    def logout(self, token: str | None) -> None:
        """Forget a session."""
        with self._lock:
            self._sessions.pop(token or "", None)

    def hello(self, user: str | None) -> dict:
        """What a page needs once: who it is, what it may do, the geofence and keep-out zone."""
        s = self.config.engine.safety
        return {
            "user": user,
            "role": self.accounts.role(user),
            "logins": self.accounts.required,
            "node": self.config.node,
            "geofence": {"min": list(s.geofence_min), "max": list(s.geofence_max)},
            "keep_out_radius": s.keep_out_radius,
        }

    def estop(self, user: str | None, robot: str | None) -> tuple[int, dict]:
        """Send `estop` as `user` (operators only); the HTTP status and the daemon's reply."""
        if self.accounts.role(user) != "operator":
            who = "without a login" if user is None else f"{user} is a viewer:"
            return 403, {"ok": False, "error": f"refused: {who} only operators may stop robots"}
        try:
            client = self._commander(user)
            reply = client.command(
                "estop", {} if robot is None else {"robot": robot}, deadline_s=3.0
            )
        except ClientError as exc:
            return 502, {"ok": False, "error": str(exc)}
        return (200 if reply.ok else 409), {
            "ok": reply.ok,
            "result": reply.result,
            "error": reply.error,
        }

    def _commander(self, user: str) -> Client:
        with self._lock:
            c = self._commanders.get(user)
            password = self._logins.get(user)
        if c is None:
            c = Client.from_config(
                self.config_path, user=user, password=password, node=self.config.node
            )
            with self._lock:
                self._commanders[user] = c
        return c


def _loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _asset(name: str) -> bytes:
    return resources.files("pointd.dashboard").joinpath("static", name).read_bytes()


def _handler(dash: Dashboard) -> type[http.server.BaseHTTPRequestHandler]:
    class Handler(http.server.BaseHTTPRequestHandler):
        server_version = "pointd-dashboard"

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("%s " + fmt, self.client_address[0], *args)

        def _token(self) -> str | None:
            for part in self.headers.get("Cookie", "").split(";"):
                name, _, value = part.strip().partition("=")
                if name == COOKIE:
                    return value
            return None

        def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header(
                "Content-Security-Policy",
                "default-src 'self'; style-src 'self'; img-src 'self' data:",
            )
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _json(self, code: int, obj: dict) -> None:
            self._send(code, json.dumps(obj).encode(), "application/json")

        def _redirect(self, where: str, headers: dict | None = None) -> None:
            self._send(303, b"", "text/plain", {"Location": where, **(headers or {})})

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            path = urllib.parse.urlsplit(self.path).path
            admitted, user = dash.who(self._token())
            if path == "/login":
                return self._send(200, _asset("login.html"), STATIC["login.html"])
            if path == "/favicon.ico":
                return self._send(204, b"", "image/x-icon")
            if path.startswith("/static/") and path[8:] in STATIC:
                return self._send(200, _asset(path[8:]), STATIC[path[8:]])
            if not admitted:
                return (
                    self._redirect("/login")
                    if path == "/"
                    else self._json(401, {"error": "log in"})
                )
            if path == "/":
                return self._send(200, _asset("index.html"), STATIC["index.html"])
            if path == "/api/hello":
                return self._json(200, dash.hello(user))
            if path == "/api/stream":
                return self._stream()
            self._json(404, {"error": "no such page"})

        def do_POST(self) -> None:  # noqa: N802
            path = urllib.parse.urlsplit(self.path).path
            length = min(int(self.headers.get("Content-Length") or 0), 10_000)
            body = self.rfile.read(length)
            if path == "/login":
                form = urllib.parse.parse_qs(body.decode("utf-8", "replace"))
                token = dash.login(form.get("user", [""])[0], form.get("password", [""])[0])
                if token is None:
                    return self._redirect("/login?failed=1")
                cookie = f"{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/"
                if dash.tls:
                    cookie += "; Secure"
                return self._redirect("/", {"Set-Cookie": cookie})
            admitted, user = dash.who(self._token())
            if not admitted:
                return self._json(401, {"ok": False, "error": "log in first"})
            if path == "/logout":
                dash.logout(self._token())
                return self._redirect("/login")
            if path == "/api/estop":
                if self.headers.get("Content-Type", "").split(";")[0] != "application/json":
                    return self._json(415, {"ok": False, "error": "send JSON"})  # no form CSRF
                try:
                    args = json.loads(body or b"{}")
                except ValueError:
                    args = None
                if not isinstance(args, dict):
                    return self._json(400, {"ok": False, "error": "send a JSON object"})
                robot = args.get("robot")
                code, reply = dash.estop(user, robot if isinstance(robot, str) else None)
                log.warning("estop by %s from %s: %s", user or "-", self.client_address[0], reply)
                return self._json(code, reply)
            self._json(404, {"ok": False, "error": "no such action"})

        def _stream(self) -> None:
            """Server-sent events: `state` at most every STATE_PERIOD_S, every `event`."""
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            q, backlog = dash.hub.listen()
            seq = -1
            last = 0.0
            try:
                self._sse("trails", dash.hub.trail_snapshot())
                for ev in backlog:
                    self._sse("event", ev)
                while not dash.stopping.is_set():
                    try:
                        self._sse("event", q.get(timeout=STATE_PERIOD_S))
                    except queue.Empty:
                        pass
                    now = time.monotonic()
                    if dash.hub.state_seq != seq and now - last >= STATE_PERIOD_S:
                        seq, last = dash.hub.state_seq, now
                        if dash.hub.state is not None:
                            self._sse("state", dash.hub.state)
                    elif now - last > 10.0:
                        self.wfile.write(b": keepalive\n\n")
                        self.wfile.flush()
                        last = now
            except (BrokenPipeError, ConnectionResetError):
                pass
            finally:
                dash.hub.unlisten(q)

        def _sse(self, name: str, obj: dict) -> None:
            self.wfile.write(f"event: {name}\ndata: {json.dumps(obj)}\n\n".encode())
            self.wfile.flush()

    return Handler
