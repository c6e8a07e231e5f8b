"""Who may command: real Zenoh sessions on loopback against a Bus built by pointd.runtime.security.

Certificates (a CA, a second unrelated CA, server and client leaves) are generated per test session
with `cryptography` into a temporary folder. The daemon side is a real `Bus` whose command
handler runs on an event loop in a background thread, so the blocking Zenoh clients (and
pointctl through click's CliRunner) can run in the test thread.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import ipaddress
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
import zenoh
from click.testing import CliRunner
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.cli.pointctl import EXIT_OK, EXIT_UNKNOWN, cli
from pointd.runtime import security
from pointd.runtime.bus import Bus, key, zenoh_config
from pointd.runtime.config import ConfigError, load_config, parse_config
from pointd.runtime.security import SecurityConfig, client_config, parse_security
from pointd.runtime.wire import SCHEMA_VERSION

NODE = "sec"

# -- certificates -------------------------------------------------------------------------


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _cert(subject: str, issuer: tuple, public_key, *, ca: bool) -> x509.Certificate:
    issuer_key, issuer_name = issuer
    now = dt.datetime.now(dt.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(subject))
        .issuer_name(issuer_name)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(hours=1))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if not ca:
        san = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
        b = b.add_extension(x509.ExtendedKeyUsage(usage), critical=False)
    return b.sign(issuer_key, hashes.SHA256())


def _write(folder: Path, stem: str, cert: x509.Certificate, private=None) -> None:
    (folder / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    if private is not None:
        pem = private.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        (folder / f"{stem}.key").write_bytes(pem)


@dataclass(frozen=True)
class Pki:
    """Files of the test PKI: `ca.pem`, `<stem>.pem` + `<stem>.key` for each leaf."""

    folder: Path

    def ca(self) -> str:
        return str(self.folder / "ca.pem")

    def leaf(self, stem: str) -> dict[str, str]:
        """A pointctl/client_config login with this leaf's certificate and key."""
        return {
            "ca": self.ca(),
            "cert": str(self.folder / f"{stem}.pem"),
            "key": str(self.folder / f"{stem}.key"),
        }


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    folder = tmp_path_factory.mktemp("pki")
    cas = {}
    for stem in ("ca", "otherca"):
        k = ec.generate_private_key(ec.SECP256R1())
        cert = _cert(stem, (k, _name(stem)), k.public_key(), ca=True)
        _write(folder, stem, cert)
        cas[stem] = (k, cert.subject)
    leaves = {
        "server": ("pointd-server", "ca"),
        "operator": ("operator-1", "ca"),
        "viewer": ("viewer-1", "ca"),
        "impostor": ("operator-1", "otherca"),  # the operator's name, signed by someone else
    }
    for stem, (cn, ca) in leaves.items():
        k = ec.generate_private_key(ec.SECP256R1())
        _write(folder, stem, _cert(cn, cas[ca], k.public_key(), ca=False), k)
    (folder / "credentials.txt").write_text("alice:s3cret\nbob:readonly\n")
    return Pki(folder)


# -- a daemon-side bus --------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Daemon:
    """A running Bus: its endpoints, the commands its handler ran, and a state publisher."""

    bus: Bus
    tcp: str
    tls: str
    sock: Path
    calls: list[str]

    @property
    def local(self) -> str:
        return security.local_endpoint(self.sock)


@pytest.fixture
def loop() -> Iterator[asyncio.AbstractEventLoop]:
    """An event loop in a background thread (the Bus hands commands to it)."""
    lp = asyncio.new_event_loop()
    t = threading.Thread(target=lp.run_forever, daemon=True)
    t.start()
    yield lp
    lp.call_soon_threadsafe(lp.stop)
    t.join(5)
    lp.close()


@pytest.fixture
def start(tmp_path, loop, pki) -> Iterator:
    """start(**security overrides) -> Daemon listening on tcp, tls and the unix socket."""
    started: list[Bus] = []

    def _start(**overrides: object) -> Daemon:
        tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
        sock = tmp_path / f"run{len(started)}" / "pointd.sock"
        base = SecurityConfig(
            socket=str(sock),
            tls_ca=pki.ca(),
            tls_cert=str(pki.folder / "server.pem"),
            tls_key=str(pki.folder / "server.key"),
        )
        sec = replace(base, **overrides)
        security.check(sec)
        calls: list[str] = []

        def handler(name: str, args: dict) -> dict:
            calls.append(name)
            return {"done": name}

        bus = Bus(NODE, listen=[tcp, tls], security=sec)
        bus.open(handler, loop)
        started.append(bus)
        return Daemon(bus, tcp, tls, security.socket_path(sec), calls)

    yield _start
    for bus in started:
        bus.close()


def connect(endpoint: str, **login: str) -> zenoh.Session:
    return zenoh.open(client_config(endpoint, **login))


def refused_at_open(endpoint: str, **login: str) -> bool:
    """True when the transport refuses the session outright (bad CA, bad password, ...)."""
    try:
        s = connect(endpoint, **login)
    except zenoh.ZError:
        return True
    s.close()
    return False


def command(s: zenoh.Session, name: str = "land", timeout: float = 0.5) -> list[dict]:
    """Send one command; the decoded replies (none when access control drops the query)."""
    out = []
    for reply in s.get(key(NODE, "cmd", name), payload="{}", timeout=timeout):
        sample = reply.ok if reply.ok is not None else reply.err
        body = json.loads(sample.payload.to_bytes())
        assert body.pop("schema") == SCHEMA_VERSION  # every reply carries it (docs/bus.md)
        out.append(body)
    return out


def reads_state(d: Daemon, s: zenoh.Session) -> bool:
    """True when `s` sees the daemon's liveliness token and receives a state sample."""
    alive = [r for r in s.liveliness().get(key(NODE, "alive"), timeout=1.0) if r.ok is not None]
    sub = s.declare_subscriber(key(NODE, "state"))
    deadline = time.monotonic() + 2.0
    got = None
    while got is None and time.monotonic() < deadline:
        d.bus.on_tick(time.monotonic(), lambda: {"t": 0.0}, ())
        time.sleep(0.05)
        got = sub.try_recv()
    sub.undeclare()
    return bool(alive) and got is not None


def operator_succeeds(d: Daemon, endpoint: str, **login: str) -> None:
    with connect(endpoint, **login) as s:
        assert command(s) == [{"ok": True, "result": {"done": "land"}}]
    assert d.calls[-1] == "land"


def reader_is_refused_commands(d: Daemon, endpoint: str, **login: str) -> None:
    before = len(d.calls)
    with connect(endpoint, **login) as s:
        assert reads_state(d, s), "a reader must still see state and liveliness"
        assert command(s) == []
        assert command(s, "estop") == []
    assert len(d.calls) == before, "a refused command must never reach the handler"


# -- mTLS: access keyed on the certificate's common name ----------------------------------


def test_mtls_operator_by_common_name_commands_everyone_else_is_refused(start, pki):
    d = start(network_commands=True, operator_cns=("operator-1",))
    operator_succeeds(d, d.tls, **pki.leaf("operator"))
    # a valid certificate with another name: read-only
    reader_is_refused_commands(d, d.tls, **pki.leaf("viewer"))
    # the operator's name on a certificate from another CA: no session at all
    assert refused_at_open(d.tls, **{**pki.leaf("impostor"), "ca": pki.ca()})
    # TLS without a client certificate: refused by mTLS
    assert refused_at_open(d.tls, ca=pki.ca())
    # unauthenticated plain TCP: reads, never commands
    reader_is_refused_commands(d, d.tcp)


def test_local_socket_commands_and_is_group_only(start):
    d = start(network_commands=True, operator_cns=("operator-1",))
    mode = d.sock.stat().st_mode
    assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == 0o660
    assert stat.S_IMODE(d.sock.parent.stat().st_mode) & 0o007 == 0
    operator_succeeds(d, d.local)


def test_network_commands_are_denied_unless_configured(start, pki):
    d = start()  # defaults: network_commands = false
    operator_succeeds(d, d.local)
    reader_is_refused_commands(d, d.tls, **pki.leaf("operator"))
    reader_is_refused_commands(d, d.tcp)


# -- username / password over TLS ---------------------------------------------------------


def test_password_over_tls_operator_commands_others_refused(start, pki):
    creds = str(pki.folder / "credentials.txt")
    d = start(credentials=creds, mtls=False, network_commands=True, operators=("alice",))
    alice = {"ca": pki.ca(), "user": "alice", "password": "s3cret"}
    operator_succeeds(d, d.tls, **alice)
    assert refused_at_open(d.tls, **{**alice, "password": "wrong"})
    assert refused_at_open(d.tls, ca=pki.ca())  # no credentials at all
    reader_is_refused_commands(d, d.tls, ca=pki.ca(), user="bob", password="readonly")
    # the operator's own login over unencrypted TCP carries no command
    reader_is_refused_commands(d, d.tcp, user="alice", password="s3cret")


# -- pointctl -----------------------------------------------------------------------------


def test_pointctl_uses_the_local_socket_by_default(start, tmp_path, monkeypatch):
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    monkeypatch.delenv("POINTD_CONNECT", raising=False)
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    none = security.default_endpoint()  # no socket yet: no endpoint, never TCP on its own
    assert none.endpoint is None and "no command socket" in none.problem
    assert str(tmp_path / "rt" / "pointd.sock") in none.problem and "--connect" in none.problem
    d = start(socket=None)
    assert d.sock == tmp_path / "rt" / "pointd.sock"
    assert security.default_endpoint().endpoint == d.local
    r = CliRunner().invoke(cli, ["--timeout", "0.5", "land", "sim1"])
    assert r.exit_code == EXIT_OK, r.output
    assert d.calls == ["land"]


def test_pointctl_client_certificate_and_password(start, pki):
    d = start(network_commands=True, operator_cns=("operator-1",))
    runner = CliRunner()

    def pointctl(stem: str, *argv: str) -> int:
        login = pki.leaf(stem)
        opts = ["--ca", login["ca"], "--cert", login["cert"], "--key", login["key"]]
        r = runner.invoke(cli, ["--connect", d.tls, "--timeout", "0.5", *opts, *argv])
        return r.exit_code

    assert pointctl("operator", "land", "r0") == EXIT_OK
    assert d.calls == ["land"]
    assert pointctl("viewer", "land", "r0") == EXIT_UNKNOWN  # found, but no answer
    assert d.calls == ["land"]
    r = runner.invoke(cli, ["--cert", pki.leaf("viewer")["cert"], "status"])
    assert r.exit_code == 2 and "--cert and --key go together" in r.output


# -- configuration ------------------------------------------------------------------------


def test_config_file_security_table_resolves_paths_and_builds_the_bus(tmp_path, pki, loop):
    for name in ("ca.pem", "operator.pem", "server.pem", "server.key", "credentials.txt"):
        (tmp_path / name).write_bytes((pki.folder / name).read_bytes())
    port = free_port()
    (tmp_path / "pointd.toml").write_text(
        f'node = "{NODE}"\n[bus]\nlisten = ["tls/127.0.0.1:{port}"]\n'
        "[bus.security]\n"
        'socket = "run/pointd.sock"\ntls_ca = "ca.pem"\ntls_cert = "server.pem"\n'
        'tls_key = "server.key"\nnetwork_commands = true\noperator_cns = ["operator-1"]\n'
    )
    cfg = load_config(tmp_path / "pointd.toml")
    sec = cfg.bus.security
    assert sec is not None and sec.tls_ca == str(tmp_path / "ca.pem")
    assert sec.socket == str(tmp_path / "run" / "pointd.sock")
    bus = Bus.from_config(cfg)
    calls: list[str] = []
    bus.open(lambda name, args: calls.append(name) or {}, loop)
    try:
        with connect(f"tls/127.0.0.1:{port}", **pki.leaf("operator")) as s:
            assert command(s, "status")[0]["ok"] is True
        with connect(security.local_endpoint(sec.socket)) as s:
            assert command(s, "status")[0]["ok"] is True
        assert calls == ["status", "status"]
    finally:
        bus.close()
    assert not Path(sec.socket).exists()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"bogus": 1}, r"bus.security.bogus: unknown key"),
        ({"operators": ["alice"]}, r"bus.security.operators: usernames need a credentials"),
        ({"operator_cns": ["op"]}, r"bus.security.operator_cns: .*mtls"),
        ({"network_commands": True}, r"bus.security.network_commands: no operators"),
        ({"local_socket": False}, r"bus.security.local_socket: .*nobody could command"),
        ({"tls_ca": "missing.pem"}, r"bus.security.tls_ca: no such file"),
        ({"mtls": "yes"}, r"bus.security.mtls: must be true or false"),
        ({"operator_cns": "op"}, r"bus.security.operator_cns: must be an array"),
        ({"socket_group": "no-such-group-here"}, r"bus.security.socket_group: no such group"),
        ({"readable": ["pointd/**"]}, r"bus.security.readable: 'pointd/\*\*' would open"),
        ({"readable": ["a//b"]}, r"bus.security.readable: 'a//b' is not a key expression"),
    ],
)
def test_bad_security_tables_are_rejected_naming_the_key(tmp_path, table, message):
    with pytest.raises(ConfigError, match=f"^{message}"):
        parse_config({"node": NODE, "bus": {"security": table}}, source=str(tmp_path / "x.toml"))


def test_no_security_table_means_local_control_by_default():
    cfg = parse_config({"node": NODE})
    sec = cfg.bus.security
    assert sec is not None and sec.enabled and sec.local_socket and not sec.network_commands
    acl = security.access_control(sec)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


def test_security_disabled_means_no_access_control():
    cfg = parse_config({"node": NODE, "bus": {"security": {"enabled": False}}})
    assert cfg.bus.security is None or not cfg.bus.security.enabled
    zcfg = security.secure_config(None, zenoh_config("peer", listen=["tcp/127.0.0.1:0"]))
    assert json.loads(zcfg.get_json("access_control"))["enabled"] is False
    off = SecurityConfig(enabled=False)
    zcfg = security.secure_config(off, zenoh_config("peer", listen=["tcp/127.0.0.1:0"]))
    assert json.loads(zcfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_daemon_config_puts_the_socket_first_and_denies_by_default(tmp_path):
    sec = SecurityConfig(socket=str(tmp_path / "p.sock"))
    zcfg = security.secure_config(sec, zenoh_config("peer", listen=["tcp/127.0.0.1:7448"]))
    assert json.loads(zcfg.get_json("listen/endpoints")) == [
        f"unixsock-stream/{tmp_path / 'p.sock'}",
        "tcp/127.0.0.1:7448",
    ]
    acl = json.loads(zcfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


names = st.lists(st.text("abcdefgh-.", min_size=1, max_size=8), max_size=4, unique=True)


@settings(max_examples=200, deadline=None)
@given(users=names, cns=names, network=st.booleans(), local=st.booleans())
def test_only_operators_on_secure_links_or_the_socket_may_command(users, cns, network, local):
    """Whatever is configured, the command rule goes only to the socket or to named operators
    over TLS/QUIC, and the readable rule never covers the command subtree."""
    cfg = SecurityConfig(
        local_socket=local,
        network_commands=network,
        operators=tuple(users),
        operator_cns=tuple(cns),
    )
    acl = security.access_control(cfg)
    subjects = {s["id"]: s for s in acl["subjects"]}
    rules = {r["id"]: r for r in acl["rules"]}
    assert acl["default_permission"] == "deny"
    assert not any("cmd" in k for r in ("read-in", "read-out") for k in rules[r]["key_exprs"])
    # nobody remote may speak for a node: no ingress put, delete, token or queryable anywhere
    speaking = {"put", "delete", "liveliness_token", "declare_queryable", "reply"}
    for rule in acl["rules"]:
        if "ingress" in rule["flows"]:
            assert not speaking & set(rule["messages"]), rule
    commanders = [s for p in acl["policies"] if "command-in" in p["rules"] for s in p["subjects"]]
    for sid in commanders:
        subject = subjects[sid]
        links = subject.get("link_protocols")
        assert links, "a commanding subject is always restricted by link"
        if links == [security.LOCAL_LINK]:
            assert local
        else:
            assert network and set(links) <= set(security.SECURE_LINKS)
            named = subject.get("usernames") or subject.get("cert_common_names")
            assert named and set(named) <= set(users) | set(cns)
    expected = int(local) + int(network and bool(users)) + int(network and bool(cns))
    assert len(commanders) == expected


def test_client_config_rejects_half_logins():
    with pytest.raises(ValueError, match="certificate needs its key"):
        client_config("tls/127.0.0.1:1", cert="c.pem")
    with pytest.raises(ValueError, match="user needs a password"):
        client_config("tls/127.0.0.1:1", user="alice")


def test_runtime_dir_and_default_endpoint(monkeypatch, tmp_path):
    assert parse_security(None) is None
    monkeypatch.setenv("RUNTIME_DIRECTORY", f"{tmp_path}:/elsewhere")
    assert security.socket_path() == tmp_path / "pointd.sock"
    (tmp_path / "pointd.sock").write_text("not a socket")
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    if not Path("/run/pointd/pointd.sock").exists():
        assert security.default_endpoint().endpoint is None
    monkeypatch.delenv("RUNTIME_DIRECTORY")
    assert security.socket_path() == Path("/run/pointd/pointd.sock")


_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-3, 3),
    st.text(max_size=6),
    st.lists(st.text(max_size=4), max_size=3),
)


@settings(max_examples=300, deadline=None)
@given(table=st.dictionaries(st.sampled_from(sorted(security._KEYS) + ["x"]), _values, max_size=6))
def test_fuzzed_security_tables_raise_only_keyed_value_errors(table):
    try:
        cfg = parse_security(table)
    except ValueError as exc:
        assert str(exc).startswith("bus.security"), str(exc)
    else:
        assert cfg is not None and (cfg.local_socket or cfg.network_commands)


def test_pointd_run_with_security_end_to_end(tmp_path):
    """`pointd run` on sim.toml plus `[bus.security]`: pointctl commands over the socket that
    $RUNTIME_DIRECTORY points at, and is refused over TCP; the socket goes away on SIGTERM."""
    repo = Path(__file__).resolve().parents[1]
    tcp = f"tcp/127.0.0.1:{free_port()}"
    text = (repo / "config" / "sim.toml").read_text()
    text = text.replace('listen = ["tcp/127.0.0.1:7448"]', f'listen = ["{tcp}"]\n[bus.security]')
    assert "[bus.security]" in text
    (tmp_path / "sim.toml").write_text(f'node = "{NODE}"\n' + text)
    env = {**os.environ, "PYTHONPATH": str(repo), "RUNTIME_DIRECTORY": str(tmp_path / "rt")}
    env.pop("POINTD_CONNECT", None)
    log = (tmp_path / "daemon.log").open("w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pointd", "run", "--config", str(tmp_path / "sim.toml")],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=tmp_path,
        env=env,
    )
    sock = tmp_path / "rt" / "pointd.sock"

    def pointctl(*argv: str) -> subprocess.CompletedProcess:
        code = "from pointd.cli.pointctl import main; main()"
        return subprocess.run(
            [sys.executable, "-c", code, "--timeout", "1", *argv],
            capture_output=True,
            text=True,
            timeout=20,
            env=env,
        )

    try:
        deadline = time.monotonic() + 20
        while not sock.exists() or "running:" not in log.read():
            assert proc.poll() is None and time.monotonic() < deadline, "daemon did not start"
            time.sleep(0.05)
            log.seek(0)
        assert stat.S_IMODE(sock.stat().st_mode) == 0o660
        r = pointctl("status")  # no --connect: the local socket
        assert r.returncode == EXIT_OK and "running" in r.stdout, r.stderr
        r = pointctl("--connect", tcp, "land", "sim1")
        assert r.returncode == EXIT_UNKNOWN and "access control" in r.stderr
        r = pointctl("takeoff", "sim1")  # reaches the engine, which acts on it
        assert r.returncode == EXIT_OK and "takeoff: ok" in r.stdout, r.stderr
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        log.close()
    assert not sock.exists()


# -- refusals say what they are -----------------------------------------------------------


def test_a_tls_refusal_is_reported_as_such_not_as_not_running(start, pki):
    d = start(network_commands=True, operator_cns=("operator-1",))
    runner = CliRunner()
    impostor = {**pki.leaf("impostor"), "ca": pki.ca()}  # signed by another CA
    opts = ["--ca", impostor["ca"], "--cert", impostor["cert"], "--key", impostor["key"]]
    r = runner.invoke(cli, ["--connect", d.tls, "--timeout", "2", *opts, "status"])
    assert r.exit_code == EXIT_UNKNOWN, r.output
    assert "refused the session" in r.output and "not running" not in r.output
    assert d.calls == []


def test_pointctl_never_falls_back_to_tcp_on_its_own(tmp_path, monkeypatch):
    """No socket found: pointctl says where it looked and how to reach a daemon elsewhere; it
    does not hand the command to whoever listens on the default TCP port."""
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "empty"))
    for name in ("POINTD_CONNECT", "POINTD_SOCKET", "XDG_RUNTIME_DIR"):
        monkeypatch.delenv(name, raising=False)
    if Path("/run/pointd/pointd.sock").exists():
        pytest.skip("a system pointd runs on this machine; its socket would be found")
    r = CliRunner().invoke(cli, ["--timeout", "0.5", "estop"])
    assert r.exit_code == 3, r.output
    assert "no command socket" in r.output and "--connect" in r.output
    assert "tcp/" not in r.output.split("--connect")[0]  # no endpoint was tried


def test_the_client_tells_a_refused_login_from_a_missing_daemon(start, pki):
    """pointd.client (which pointctl runs on): a certificate of another CA or a wrong password
    is Refused (exit 4, "unknown": a daemon is there), a right one commands, nothing at the
    port is NotRunning (3)."""
    from pointd.client import Client, NotRunning, Refused

    creds = str(pki.folder / "credentials.txt")
    d = start(credentials=creds, network_commands=True, operators=("alice",),
              operator_cns=("operator-1",))  # fmt: skip
    good = {**pki.leaf("operator"), "user": "alice", "password": "s3cret"}
    with Client(d.tls, timeout_s=2.0, open_timeout_s=5.0, **good) as c:
        assert c.command("land", deadline_s=5.0).ok and d.calls == ["land"]
    for bad in ({**good, "password": "wrong"}, {**good, **pki.leaf("impostor"), "ca": pki.ca()}):
        with pytest.raises(Refused, match="refused the session") as err:
            Client(d.tls, open_timeout_s=5.0, **bad)
        assert err.value.exit_code == 4 and err.value.status == "unknown"
    with pytest.raises(NotRunning, match="no pointd reachable") as err:
        Client(f"tls/127.0.0.1:{free_port()}", **good)
    assert err.value.exit_code == 3
