"""Who may command a drone: Zenoh authentication, access control and the local control socket.

The `[bus.security]` table (present means on) turns the daemon's Zenoh session into:

* a unix socket `unixsock-stream/<runtime dir>/pointd.sock` (runtime dir = $RUNTIME_DIRECTORY,
  else /run/pointd) in a 0750 directory, the socket itself 0660: only the daemon's user and group
  can connect, and whoever can connect is a local operator (file permissions are the credential);
* optional username/password (`credentials`, a Zenoh `user:password` dictionary file) and TLS
  (`tls_ca`, `tls_cert`, `tls_key`, with client certificates required when `mtls`);
* Zenoh access control, deny by default: the `readable` keys (state, events, liveliness) are
  open to anyone the transport admits; `pointd/*/cmd/**` only to the socket and, if
  `network_commands = true`, to `operators` (usernames) and `operator_cns` (certificate common
  names) arriving over TLS or QUIC. Plain TCP never carries a command.

Zenoh's usrpwd is session-wide: once `credentials` is set every client, the local socket
included, must log in. `access_control()` is pure (it only builds the JSON); the functions that
touch the file system are `prepare_socket()` and `secure_socket()`.
"""

from __future__ import annotations

import grp
import json
import logging
import os
import socket as socket_module
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from pointd.runtime.wire import zenoh_config

log = logging.getLogger(__name__)

SOCKET_NAME = "pointd.sock"
DEFAULT_RUNTIME_DIR = "/run/pointd"
DEFAULT_READABLE = ("pointd/*/state", "pointd/*/events", "pointd/*/alive")
COMMAND_KEYS = ("pointd/*/cmd/**",)
SECURE_LINKS = ("tls", "quic")
"""Link protocols over which a network operator may command (encrypted, authenticated)."""
LOCAL_LINK = "unixsock-stream"
SOCKET_MODE = 0o660
DIR_MODE = 0o750

# What a remote session may send the daemon (ingress) and receive from it (egress). Nobody but
# the daemon itself (its own session is not subject to access control) may put, delete,
# declare a liveliness token or declare a queryable anywhere under pointd/: a reader can
# subscribe and ask, never speak for a node.
_READ_INGRESS = ("declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber")
_READ_EGRESS = ("put", "delete", "reply", "liveliness_token")
_COMMAND_INGRESS = ("query",)
_COMMAND_EGRESS = ("reply",)


@dataclass(frozen=True)
class SecurityConfig:
    """The validated `[bus.security]` table; paths are absolute or relative to the CWD."""

    enabled: bool = True
    local_socket: bool = True
    socket: str | None = None
    socket_group: str | None = None
    network_commands: bool = False
    operators: tuple[str, ...] = ()
    operator_cns: tuple[str, ...] = ()
    credentials: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    mtls: bool = True
    readable: tuple[str, ...] = DEFAULT_READABLE

    @property
    def tls(self) -> bool:
        """True when the daemon has a certificate to serve TLS with."""
        return self.tls_cert is not None


# -- parsing ------------------------------------------------------------------------------

_PATH = "bus.security"
_KEYS = set(SecurityConfig.__dataclass_fields__)


def _bad(key: str, why: str) -> ValueError:
    return ValueError(f"{_PATH}.{key}: {why}")


def _get_bool(t: Mapping[str, Any], key: str, default: bool) -> bool:
    value = t.get(key, default)
    if not isinstance(value, bool):
        raise _bad(key, f"must be true or false, got {value!r}")
    return value


def _get_str(t: Mapping[str, Any], key: str) -> str | None:
    value = t.get(key)
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise _bad(key, f"must be a non-empty string, got {value!r}")
    return value


def _get_strs(t: Mapping[str, Any], key: str, default: Sequence[str] = ()) -> tuple[str, ...]:
    value = t.get(key, list(default))
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise _bad(key, f"must be an array of non-empty strings, got {value!r}")
    return tuple(value)


def _get_file(t: Mapping[str, Any], key: str, base: Path | None) -> str | None:
    value = _get_str(t, key)
    if value is None:
        return None
    path = _path(t, key, base)
    try:
        found = path.is_file()
    except (OSError, ValueError):
        found = False
    if not found:
        raise _bad(key, f"no such file: {path}")
    return str(path)


def _path(t: Mapping[str, Any], key: str, base: Path | None) -> Path:
    """The string at `key` as a path, `~` expanded, relative to `base`."""
    try:
        path = Path(str(_get_str(t, key))).expanduser()
    except RuntimeError as exc:  # ~unknown-user
        raise _bad(key, str(exc)) from None
    return path if path.is_absolute() or base is None else base / path


def parse_security(data: object, base: Path | None = None) -> SecurityConfig | None:
    """Validate a `[bus.security]` table (None: absent, security off).

    Raises ValueError("bus.security.<key>: why"); file paths resolve against `base` (the config
    file's folder) and must exist.
    """
    if data is None:
        return None
    if not isinstance(data, Mapping):
        raise ValueError(f"{_PATH}: must be a table, got {data!r}")
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise _bad(unknown[0], f"unknown key (known: {', '.join(sorted(_KEYS))})")
    socket = None if data.get("socket") is None else str(_path(data, "socket", base))
    cfg = SecurityConfig(
        enabled=_get_bool(data, "enabled", True),
        local_socket=_get_bool(data, "local_socket", True),
        socket=socket,
        socket_group=_get_str(data, "socket_group"),
        network_commands=_get_bool(data, "network_commands", False),
        operators=_get_strs(data, "operators"),
        operator_cns=_get_strs(data, "operator_cns"),
        credentials=_get_file(data, "credentials", base),
        tls_ca=_get_file(data, "tls_ca", base),
        tls_cert=_get_file(data, "tls_cert", base),
        tls_key=_get_file(data, "tls_key", base),
        mtls=_get_bool(data, "mtls", True),
        readable=_get_strs(data, "readable", DEFAULT_READABLE),
    )
    check(cfg)
    return cfg


def check(cfg: SecurityConfig) -> None:
    """Reject settings under which nobody, or the wrong people, could command."""
    if (cfg.tls_cert is None) != (cfg.tls_key is None):
        raise _bad(
            "tls_key" if cfg.tls_key is None else "tls_cert", "tls_cert and tls_key go together"
        )
    if cfg.tls and cfg.tls_ca is None:
        raise _bad("tls_ca", "TLS needs the CA that signs the certificates")
    if cfg.operators and cfg.credentials is None:
        raise _bad("operators", "usernames need a credentials file to authenticate against")
    if cfg.operator_cns and not (cfg.tls and cfg.mtls):
        raise _bad("operator_cns", "certificate common names need TLS with mtls = true")
    if cfg.network_commands and not (cfg.operators or cfg.operator_cns):
        raise _bad("network_commands", "no operators or operator_cns to admit")
    if not cfg.network_commands and not cfg.local_socket:
        raise _bad("local_socket", "with network_commands = false nobody could command")
    for k in cfg.readable:
        try:
            opens_commands = zenoh.KeyExpr(k).intersects(zenoh.KeyExpr(COMMAND_KEYS[0]))
        except zenoh.ZError:
            raise _bad("readable", f"{k!r} is not a key expression") from None
        if opens_commands:
            raise _bad("readable", f"{k!r} would open {COMMAND_KEYS[0]} to everyone")
    if cfg.socket_group is not None:
        try:
            grp.getgrnam(cfg.socket_group)
        except (KeyError, ValueError):
            raise _bad("socket_group", f"no such group {cfg.socket_group!r}") from None
    if (cfg.operators or cfg.operator_cns) and not cfg.network_commands:
        log.warning("bus.security: operators are listed but network_commands = false")


# -- the local socket ---------------------------------------------------------------------


def runtime_dir() -> Path:
    """The daemon's runtime directory.

    $RUNTIME_DIRECTORY (systemd), else /run/pointd for root, else $XDG_RUNTIME_DIR/pointd for
    a daemon started by hand by an ordinary user.
    """
    env = os.environ.get("RUNTIME_DIRECTORY", "")
    if env:
        return Path(env.split(":")[0])
    xdg = os.environ.get("XDG_RUNTIME_DIR", "")
    if os.geteuid() != 0 and xdg:
        return Path(xdg) / "pointd"
    return Path(DEFAULT_RUNTIME_DIR)


def socket_path(cfg: SecurityConfig | None = None) -> Path:
    """Where the command socket lives: `socket`, else `<runtime dir>/pointd.sock`."""
    if cfg is not None and cfg.socket:
        return Path(cfg.socket).expanduser()
    return runtime_dir() / SOCKET_NAME


def local_endpoint(path: str | Path | None = None) -> str:
    """The Zenoh endpoint of the unix socket at `path` (default: the runtime-dir socket)."""
    return f"{LOCAL_LINK}/{path if path is not None else socket_path()}"


def socket_candidates() -> list[Path]:
    """Where a client looks for the command socket, in order.

    $POINTD_SOCKET, $RUNTIME_DIRECTORY, the system service's /run/pointd, the user's own
    $XDG_RUNTIME_DIR/pointd: a client run by a member of the socket group (not the daemon's
    user) must still find the system daemon, and a user's own daemon its socket.
    """
    out = []
    if os.environ.get("POINTD_SOCKET"):
        out.append(Path(os.environ["POINTD_SOCKET"]))
    if os.environ.get("RUNTIME_DIRECTORY"):
        out.append(Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0]) / SOCKET_NAME)
    out.append(Path(DEFAULT_RUNTIME_DIR) / SOCKET_NAME)
    if os.environ.get("XDG_RUNTIME_DIR"):
        out.append(Path(os.environ["XDG_RUNTIME_DIR"]) / "pointd" / SOCKET_NAME)
    return list(dict.fromkeys(out))


@dataclass(frozen=True)
class Endpoint:
    """The endpoint a client will use and why; `problem` says why it cannot be used."""

    endpoint: str | None
    why: str
    problem: str | None = None


def default_endpoint() -> Endpoint:
    """pointctl's endpoint when none is given: the first command socket found, never TCP.

    Falling back to loopback TCP would hand an estop to whoever took that port first; a
    daemon that takes commands elsewhere is reached with an explicit `--connect`.
    """
    denied = None
    for path in socket_candidates():
        try:
            mode = path.stat().st_mode
        except PermissionError:
            denied = denied or path
            continue
        except OSError:
            continue
        if stat.S_ISSOCK(mode):
            return Endpoint(local_endpoint(path), f"the local command socket {path}")
    looked = ", ".join(str(p) for p in socket_candidates())
    if denied is not None:
        return Endpoint(
            None,
            f"the command socket under {denied.parent}",
            f"permission denied: {denied.parent} is not open to uid {os.geteuid()}; ask to be"
            " added to the daemon's socket_group",
        )
    return Endpoint(
        None,
        "no command socket",
        f"no command socket (looked at {looked}); for a daemon that takes commands"
        " elsewhere pass --connect ENDPOINT",
    )


def probe(endpoint: str, timeout: float) -> tuple[str, str]:
    """Is anything listening at `endpoint`? ("open"|"absent"|"denied"|"unknown", detail).

    A plain connect() tells apart what a Zenoh open cannot: nothing there (not running), a
    socket we may not use (permission), or a listener that does not answer (stopped daemon).
    Links other than unix sockets and tcp/tls are not probed ("open").
    """
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("#")[0].split("?")[0]
    try:
        if proto == LOCAL_LINK:
            family, target = socket_module.AF_UNIX, addr
        elif proto in ("tcp", "tls"):
            host, _, port = addr.rpartition(":")
            family, target = (
                socket_module.AF_INET6 if ":" in host else socket_module.AF_INET,
                (
                    host.strip("[]"),
                    int(port),
                ),
            )
        else:
            return "open", "not probed"
    except ValueError:
        return "open", "not probed"
    with socket_module.socket(family, socket_module.SOCK_STREAM) as sock:
        sock.settimeout(max(timeout, 0.05))
        try:
            sock.connect(target)
        except PermissionError:
            return "denied", f"permission denied on {addr} (uid {os.geteuid()})"
        except FileNotFoundError:
            return "absent", f"no socket at {addr}"
        except ConnectionRefusedError:
            return "absent", f"nothing listens at {addr}"
        except TimeoutError:
            return "unknown", f"{addr} did not accept within {timeout} s"
        except OSError as exc:
            return "absent", f"{addr}: {exc.strerror or exc}"
    return "open", f"{addr} accepts connections"


class AlreadyRunning(RuntimeError):
    """Another daemon already serves this command socket."""


def pid_path(path: Path) -> Path:
    """The pid file kept next to the socket while the daemon runs."""
    return path.with_name(path.name + ".pid")


def check_not_running(path: Path) -> None:
    """AlreadyRunning if a live daemon answers on the socket at `path` (then Zenoh's lock would
    fail with an opaque EAGAIN); a stale socket left by a kill is fine."""
    if probe(local_endpoint(path), 1.0)[0] != "open":
        return
    try:
        pid = int(pid_path(path).read_text().strip())
    except (OSError, ValueError):
        pid = None
    who = f"pid {pid}" if pid is not None else "pid unknown"
    raise AlreadyRunning(
        f"pointd is already running ({who}) on {path}; stop it first (pointctl stop) or give"
        " this one another bus.security.socket"
    )


def prepare_socket(path: Path, group: str | None = None) -> None:
    """Create the socket's directory and open it to `group` before Zenoh binds there.

    A directory we create is 0750 (0711 when it cannot be given to `group`: then anyone may
    traverse it but the socket's own 0660 mode decides who connects). An existing directory
    (systemd's RuntimeDirectory, owned by the service user) gets the same treatment if we own
    it. The bind happens under umask 0177 (see `open_daemon_session`), so the socket is never
    open to more than its owner before `secure_socket()`.
    """
    parent = path.parent
    try:
        if not parent.exists():
            parent.mkdir(mode=DIR_MODE, parents=True)
    except OSError as exc:
        raise OSError(
            exc.errno,
            f"cannot create the command socket's directory {parent} ({exc.strerror}); run under"
            " systemd (RuntimeDirectory=), set RUNTIME_DIRECTORY, or set bus.security.socket",
        ) from None
    mode = stat.S_IMODE(parent.stat().st_mode)
    if mode & 0o002:
        log.warning("socket directory %s is world-writable (%o)", parent, mode)
    if group is None or parent.stat().st_uid != os.geteuid():
        return
    gid = grp.getgrnam(group).gr_gid
    try:
        if parent.stat().st_gid != gid:
            os.chown(parent, -1, gid)
        os.chmod(parent, DIR_MODE)
    except PermissionError:
        # not a member of `group`: let members traverse, the socket's mode is the check
        os.chmod(parent, 0o711)
        log.info("%s: cannot give it to group %s; made it 0711", parent, group)


def secure_socket(path: Path, group: str | None = None) -> None:
    """Make the bound socket 0660 (owner and group only) and hand it to `group` if given."""
    if group is not None:
        try:
            os.chown(path, -1, grp.getgrnam(group).gr_gid)
        except PermissionError:
            raise PermissionError(
                f"cannot hand the command socket {path} to group {group!r}: the daemon (uid"
                f" {os.geteuid()}) is not a member; add the group to its SupplementaryGroups="
            ) from None
    os.chmod(path, SOCKET_MODE)
    pid_path(path).write_text(f"{os.getpid()}\n")
    log.info(
        "command socket %s (mode %o%s)", path, SOCKET_MODE, f", group {group}" if group else ""
    )


def release_socket(path: Path) -> None:
    """Remove the pid file at stop (Zenoh removes the socket itself)."""
    try:
        pid_path(path).unlink()
    except OSError:
        pass


# -- Zenoh configuration ------------------------------------------------------------------


def _rule(rid: str, flow: str, messages: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def access_control(cfg: SecurityConfig) -> dict[str, Any]:
    """The Zenoh `access_control` section: readable keys for all, commands for operators."""
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    commanders: list[str] = []
    if cfg.local_socket:
        subjects.append({"id": "local", "link_protocols": [LOCAL_LINK]})
        commanders.append("local")
    if cfg.network_commands and cfg.operators:
        subjects.append(
            {"id": "operators", "usernames": list(cfg.operators), "link_protocols": [*SECURE_LINKS]}
        )
        commanders.append("operators")
    if cfg.network_commands and cfg.operator_cns:
        subjects.append(
            {
                "id": "operator_certs",
                "cert_common_names": list(cfg.operator_cns),
                "link_protocols": [*SECURE_LINKS],
            }
        )
        commanders.append("operator_certs")
    rules = [
        _rule("read-in", "ingress", _READ_INGRESS, cfg.readable),
        _rule("read-out", "egress", _READ_EGRESS, cfg.readable),
        _rule("command-in", "ingress", _COMMAND_INGRESS, COMMAND_KEYS),
        _rule("command-out", "egress", _COMMAND_EGRESS, COMMAND_KEYS),
    ]
    policies = [{"id": "readers", "rules": ["read-in", "read-out"], "subjects": ["anyone"]}]
    if commanders:
        policies.append(
            {"id": "commanders", "rules": ["command-in", "command-out"], "subjects": commanders}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_section(
    ca: str | None,
    cert: str | None = None,
    key: str | None = None,
    *,
    mtls: bool = False,
    listen: bool = False,
) -> dict[str, Any]:
    """A `transport/link/tls` section; the daemon (`listen`) serves and connects with one cert."""
    out: dict[str, Any] = {}
    if ca is not None:
        out["root_ca_certificate"] = ca
    if cert is not None and key is not None:
        out["connect_certificate"], out["connect_private_key"] = cert, key
        if listen:
            out["listen_certificate"], out["listen_private_key"] = cert, key
    out["enable_mtls"] = mtls or (not listen and cert is not None)
    return out


def _insert(zcfg: zenoh.Config, key: str, value: object) -> None:
    zcfg.insert_json5(key, json.dumps(value))


def daemon_listen(cfg: SecurityConfig, listen: Sequence[str]) -> list[str]:
    """The daemon's endpoints: the configured ones plus the local socket (first)."""
    out = list(listen)
    if cfg.enabled and cfg.local_socket:
        ep = local_endpoint(socket_path(cfg))
        if ep not in out:
            out.insert(0, ep)
    return out


def secure_config(cfg: SecurityConfig | None, zcfg: zenoh.Config) -> zenoh.Config:
    """Lay `cfg` over a daemon config from `bus.zenoh_config`: socket, auth, TLS, access control.

    None or `enabled = false` leaves `zcfg` as it is.
    """
    if cfg is None or not cfg.enabled:
        return zcfg
    listen = json.loads(zcfg.get_json("listen/endpoints"))
    _insert(
        zcfg, "listen/endpoints", daemon_listen(cfg, listen if isinstance(listen, list) else [])
    )
    if cfg.credentials is not None:
        _insert(zcfg, "transport/auth/usrpwd", {"dictionary_file": cfg.credentials})
    if cfg.tls:
        tls = tls_section(cfg.tls_ca, cfg.tls_cert, cfg.tls_key, mtls=cfg.mtls, listen=True)
        _insert(zcfg, "transport/link/tls", tls)
    _insert(zcfg, "access_control", access_control(cfg))
    return zcfg


def client_config(
    endpoint: str,
    *,
    ca: str | None = None,
    cert: str | None = None,
    key: str | None = None,
    user: str | None = None,
    password: str | None = None,
    base_file: str | None = None,
) -> zenoh.Config:
    """A client-mode config to `endpoint`, logging in with a certificate and/or user/password."""
    if (cert is None) != (key is None):
        raise ValueError("a client certificate needs its key (and the key its certificate)")
    if (user is None) != (password is None):
        raise ValueError("a user needs a password (and a password a user)")
    zcfg = zenoh_config("client", connect=[endpoint], base_file=base_file)
    if ca is not None or cert is not None:
        _insert(zcfg, "transport/link/tls", tls_section(ca, cert, key))
    if user is not None:
        _insert(zcfg, "transport/auth/usrpwd", {"user": user, "password": password})
    return zcfg


def open_daemon_session(cfg: SecurityConfig | None, zcfg: zenoh.Config) -> zenoh.Session:
    """Open the daemon's session: `zcfg` secured by `cfg`, the local socket made group-only."""
    zcfg = secure_config(cfg, zcfg)
    if cfg is None or not cfg.enabled or not cfg.local_socket:
        return zenoh.open(zcfg)
    path = socket_path(cfg)
    check_not_running(path)
    prepare_socket(path, cfg.socket_group)
    old = os.umask(0o177)  # the socket is bound owner-only, then opened by secure_socket()
    try:
        session = zenoh.open(zcfg)
    finally:
        os.umask(old)
    try:
        secure_socket(path, cfg.socket_group)
    except OSError:
        session.close()
        raise
    return session
