"""pointctl: control a running pointd over Zenoh (client mode) and systemd.

With no arguments it reaches the daemon on this machine through its local command socket
(`unixsock-stream/$RUNTIME_DIRECTORY/pointd.sock`, /run/pointd by default, see pointd.runtime.security) or,
when there is none, tcp/127.0.0.1:7448; `--connect ENDPOINT` reaches one elsewhere, logging in with
a client certificate (`--cert/--key/--ca`, mTLS) and/or `--user/--password`, `--node NAME` picks one of several daemons. The node is found from the liveliness
tokens `pointd/*/alive`, so it works the same for a daemon started by hand or by systemd.

Exit codes follow systemctl: `status` returns 0 running, 3 not running, 4 unknown (reachable
but no answer); commands return 0 done, 1 refused (the reason is printed), 3 / 4 as above.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import click
import zenoh

from pointd.runtime.config import DEFAULT_ENDPOINT
from pointd.runtime.security import client_config, default_endpoint
from pointd.runtime.wire import dumps, key

log = logging.getLogger(__name__)

EXIT_OK, EXIT_REFUSED, EXIT_NOT_RUNNING, EXIT_UNKNOWN = 0, 1, 3, 4
TIMEOUT_S = 1.0


class NotRunning(Exception):
    """No daemon is reachable (nothing listens, or no liveliness token)."""


class Unknown(Exception):
    """A daemon may be there but did not answer in time."""


@dataclass
class Ctx:
    """Options shared by every subcommand."""

    connect: str
    node: str | None
    timeout: float
    unit: str
    zenoh_config: str | None = None
    login: dict[str, str | None] = field(default_factory=dict)


@contextmanager
def session(
    endpoint: str, base_file: str | None = None, **login: str | None
) -> Iterator[zenoh.Session]:
    """A client-mode Zenoh session to `endpoint`; NotRunning if nothing listens there.

    `login` is `ca`, `cert`, `key`, `user`, `password` for `pointd.runtime.security.client_config`.
    """
    try:
        s = zenoh.open(client_config(endpoint, base_file=base_file, **login))
    except zenoh.ZError as exc:
        raise NotRunning(f"no pointd reachable at {endpoint} ({str(exc).split('!')[0]})") from None
    try:
        yield s
    finally:
        s.close()


def find_nodes(s: zenoh.Session, timeout: float) -> list[str]:
    """Names of the daemons whose liveliness token is visible."""
    nodes = []
    for reply in s.liveliness().get("pointd/*/alive", timeout=timeout):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")
            if len(parts) == 3:
                nodes.append(parts[1])
    return sorted(set(nodes))


def resolve_node(s: zenoh.Session, ctx: Ctx) -> str:
    """The node to talk to: --node, or the only one alive; NotRunning if none."""
    nodes = find_nodes(s, ctx.timeout)
    if ctx.node is not None:
        if ctx.node not in nodes:
            raise NotRunning(f"pointd node {ctx.node!r} is not running (alive: {nodes or 'none'})")
        return ctx.node
    if not nodes:
        raise NotRunning(f"no pointd is running behind {ctx.connect}")
    if len(nodes) > 1:
        raise click.UsageError(f"several daemons are running ({', '.join(nodes)}): pass --node")
    return nodes[0]


def call(s: zenoh.Session, node: str, name: str, args: dict, timeout: float) -> dict:
    """Send one command; returns the decoded reply ({"ok": ..., ...}); Unknown on timeout."""
    for reply in s.get(key(node, "cmd", name), payload=dumps(args), timeout=timeout):
        sample = reply.ok if reply.ok is not None else reply.err
        try:
            body = json.loads(sample.payload.to_bytes())
        except (ValueError, AttributeError):
            return {"ok": False, "error": "undecodable reply"}
        if reply.ok is None and isinstance(body, dict):
            body.setdefault("ok", False)
        return body if isinstance(body, dict) else {"ok": False, "error": repr(body)}
    raise Unknown(
        f"pointd {node} did not answer {name!r} within {timeout} s"
        " (access control drops commands from users who may not send them)"
    )


def run_command(ctx: Ctx, name: str, args: dict, *, as_json: bool = False) -> int:
    """Connect, resolve the node, send `name`, print the outcome; returns the exit code."""
    try:
        with session(ctx.connect, ctx.zenoh_config, **ctx.login) as s:
            node = resolve_node(s, ctx)
            reply = call(s, node, name, args, ctx.timeout)
    except NotRunning as exc:
        click.echo(f"pointd: not running: {exc}", err=True)
        return EXIT_NOT_RUNNING
    except Unknown as exc:
        click.echo(f"pointd: unknown: {exc}", err=True)
        return EXIT_UNKNOWN
    if as_json:
        click.echo(json.dumps(reply, indent=2, sort_keys=True))
    elif not reply.get("ok"):
        click.echo(f"{name}: refused: {reply.get('error', 'no reason given')}", err=True)
    else:
        click.echo(format_result(name, reply.get("result")))
    return EXIT_OK if reply.get("ok") else EXIT_REFUSED


def _link(v: Any) -> str:
    return str(v.get("state", "?")) if isinstance(v, dict) else ("-" if v is None else str(v))


def _battery(v: Any) -> str:
    frac = v.get("fraction") if isinstance(v, dict) else v
    return f"{frac:.0%}" if isinstance(frac, int | float) else "-"


def _vec(v: Any) -> str:
    if isinstance(v, dict):
        v = v.get("position")
    if isinstance(v, list) and v and all(isinstance(x, int | float) for x in v):
        return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"
    return "-" if v is None else str(v)


def format_result(name: str, result: Any) -> str:
    """Human text for a command result (status gets a summary, others compact JSON)."""
    if name != "status" or not isinstance(result, dict):
        return f"{name}: ok" + ("" if not result else f" {json.dumps(result, sort_keys=True)}")
    d = result.get("daemon", {})
    snap = result.get("snapshot") or {}
    users = snap.get("users") or {}
    robots = snap.get("robots") or {}

    def user(n: str) -> str:
        u = users.get(n, {})
        held = f" -> {u['engaged_robot']}" if u.get("engaged_robot") else ""
        return f"{n} ({u.get('state', '?')}{held})" if u else n

    def robot(n: str) -> str:
        r = robots.get(n, {})
        return f"{n} ({r.get('flight_state', '?')}, {_battery(r.get('battery'))})" if r else n

    return "\n".join(
        [
            f"pointd {d.get('node', '?')}: running (pid {d.get('pid', '?')}, "
            f"up {d.get('uptime_s', 0):.0f} s, {d.get('ticks', 0)} ticks at "
            f"{d.get('tick_hz', '?')} Hz, {d.get('overruns', 0)} overruns)",
            f"  users:  {', '.join(user(n) for n in d.get('users', [])) or '-'}",
            f"  robots: {', '.join(robot(n) for n in d.get('robots', [])) or '-'}",
        ]
    )


def render_state(state: dict) -> str:
    """The live view of `watch`: one line per user, robot and localization estimate."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return _vec(v)

    out = [f"pointd {state.get('daemon', {}).get('node', '')}  t={state.get('t', 0):.2f}"]
    out.append("USERS")
    for name, u in (state.get("users") or {}).items():
        out.append(
            f"  {name:<10} {fmt(u.get('state')):<12} ws={fmt(u.get('workspace')):<9} "
            f"robot={fmt(u.get('engaged_robot')):<8} target={_vec(u.get('target'))} "
            f"link={_link(u.get('link'))} batt={_battery(u.get('battery'))}"
        )
    out.append("ROBOTS")
    for name, r in (state.get("robots") or {}).items():
        out.append(
            f"  {name:<10} {fmt(r.get('state')):<12} {fmt(r.get('flight_state')):<10} "
            f"pos={_vec(r.get('pose'))} link={_link(r.get('link'))} "
            f"batt={_battery(r.get('battery'))}"
        )
    out.append("LOCALIZATION")
    for name, loc in (state.get("localization") or {}).items():
        residual = loc.get("residual_deg", loc.get("residual"))
        out.append(
            f"  {name:<10} residual={fmt(residual)} estimate={_vec(loc.get('estimate'))} "
            f"good={fmt(loc.get('good_enough'))}"
        )
    return "\n".join(out)


def _systemctl(*argv: str) -> int:
    exe = shutil.which(argv[0])
    if exe is None:
        click.echo(f"{argv[0]} not found on this machine", err=True)
        return EXIT_UNKNOWN
    return subprocess.call([exe, *argv[1:]])


# -- CLI ----------------------------------------------------------------------------------


@click.group()
@click.option(
    "--connect",
    default=None,
    envvar="POINTD_CONNECT",
    help="Zenoh endpoint of the daemon (env POINTD_CONNECT; default: the local socket, "
    f"else {DEFAULT_ENDPOINT}).",
)
@click.option(
    "--node",
    default=None,
    envvar="POINTD_NODE",
    help="Daemon node name (default: the only one running; env POINTD_NODE).",
)
@click.option("--timeout", default=TIMEOUT_S, show_default=True, type=float, help="Seconds.")
@click.option("--unit", default="pointd", show_default=True, help="systemd unit name.")
@click.option(
    "--zenoh-config",
    default=None,
    envvar="POINTD_ZENOH_CONFIG",
    type=click.Path(exists=True, dir_okay=False),
    help="Zenoh JSON5 file (TLS, credentials) under the client settings.",
)
@click.option("--ca", type=click.Path(exists=True, dir_okay=False), help="CA certificate (TLS).")
@click.option(
    "--cert", type=click.Path(exists=True, dir_okay=False), help="Client certificate (mTLS)."
)
@click.option("--key", type=click.Path(exists=True, dir_okay=False), help="Its private key.")
@click.option("--user", "login_user", envvar="POINTD_USER", help="Zenoh login (env POINTD_USER).")
@click.option("--password", envvar="POINTD_PASSWORD", help="Its password (env POINTD_PASSWORD).")
@click.pass_context
def cli(
    ctx: click.Context,
    connect: str,
    node: str | None,
    timeout: float,
    unit: str,
    zenoh_config: str | None,
    ca: str | None,
    cert: str | None,
    key: str | None,
    login_user: str | None,
    password: str | None,
) -> None:
    """Control a running pointd daemon."""
    if (cert is None) != (key is None):
        raise click.UsageError("--cert and --key go together")
    if (login_user is None) != (password is None):
        raise click.UsageError("--user and --password go together")
    login = {"ca": ca, "cert": cert, "key": key, "user": login_user, "password": password}
    ctx.obj = Ctx(
        connect=connect or default_endpoint(DEFAULT_ENDPOINT),
        node=node,
        timeout=timeout,
        unit=unit,
        zenoh_config=zenoh_config,
        login={k: v for k, v in login.items() if v is not None},
    )


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print the full reply as JSON.")
@click.pass_obj
def status(ctx: Ctx, as_json: bool) -> None:
    """Is the daemon running? Exit 0 running, 3 not running, 4 unknown."""
    code = run_command(ctx, "status", {}, as_json=as_json)
    sys.exit(EXIT_UNKNOWN if code == EXIT_REFUSED else code)


@cli.command()
@click.option("--count", default=0, type=int, help="Stop after N updates (0: until Ctrl-C).")
@click.option("--rate", default=5.0, show_default=True, type=float, help="Redraws per second.")
@click.pass_obj
def watch(ctx: Ctx, count: int, rate: float) -> None:
    """Live view of users, robots and localization."""
    tty = sys.stdout.isatty()
    seen = 0
    last_draw = -1e9
    try:
        with session(ctx.connect, ctx.zenoh_config, **ctx.login) as s:
            node = resolve_node(s, ctx)
            sub = s.declare_subscriber(key(node, "state"))
            deadline = time.monotonic() + max(ctx.timeout, 2.0)
            while count == 0 or seen < count:
                sample = sub.try_recv()
                if sample is None:
                    if seen == 0 and time.monotonic() > deadline:
                        raise Unknown(f"no state from {node} within {ctx.timeout} s")
                    time.sleep(0.02)
                    continue
                now = time.monotonic()
                if now - last_draw < 1.0 / rate:
                    continue
                last_draw = now
                state = json.loads(sample.payload.to_bytes())
                click.echo(("\x1b[H\x1b[2J" if tty else "") + render_state(state))
                seen += 1
    except NotRunning as exc:
        click.echo(f"pointd: not running: {exc}", err=True)
        sys.exit(EXIT_NOT_RUNNING)
    except Unknown as exc:
        click.echo(f"pointd: unknown: {exc}", err=True)
        sys.exit(EXIT_UNKNOWN)
    except KeyboardInterrupt:
        pass


def _simple(name: str, doc: str, *params: click.Parameter) -> None:
    """Register a subcommand whose parameters become the JSON arguments (None left out)."""

    @click.pass_obj
    def cmd(ctx: Ctx, as_json: bool, **kwargs: Any) -> None:
        args = {k: v for k, v in kwargs.items() if v is not None}
        sys.exit(run_command(ctx, name, args, as_json=as_json))

    cmd.__doc__ = doc
    command = click.Command(
        name,
        callback=cmd,
        params=[*params, click.Option(["--json", "as_json"], is_flag=True, help="JSON reply.")],
        help=doc,
    )
    cli.add_command(command)


def _user() -> click.Option:
    return click.Option(["--user", "-u"], default=None, help="User (default: the only one).")


def _robot(required: bool = False) -> click.Parameter:
    return click.Argument(["robot"], required=required)


_simple("takeoff", "Take ROBOT off to its configured height.", _robot())
_simple("land", "Land ROBOT where it is.", _robot())
_simple("engage", "Engage ROBOT for a user (skips point-to-engage).", _robot(), _user())
_simple(
    "release",
    "Release the user's robot (it hovers).",
    _user(),
    click.Option(["--robot", "-r"], default=None, help="Release whoever holds this robot."),
)
_simple(
    "workspace",
    "Set the user's active surface (cylinder, hplane, ...).",
    click.Argument(["surface"]),
    _user(),
)


@cli.command(name="calibrate")
@click.argument("user", required=False)
@click.option("--robot", "-r", default=None, help="Robot to point at (default: the nearest).")
@click.option("--points", default=4, show_default=True, type=click.IntRange(3, 5))
@click.option("--heading", is_flag=True, help="Only make the current arm heading forward.")
@click.option("--json", "as_json", is_flag=True, help="JSON reply.")
@click.pass_obj
def calibrate_cmd(
    ctx: Ctx, user: str | None, robot: str | None, points: int, heading: bool, as_json: bool
) -> None:
    """Body calibration of USER: point at the hovering robot while it flies to POINTS positions;
    the fit (before/after mean angle in `pointctl status` and the log) is stored and used at
    the next start, or refused if it does not improve. --heading: the yaw origin only."""
    args = {k: v for k, v in (("user", user), ("robot", robot)) if v is not None}
    if not heading:
        args |= {"body": True, "points": points}
    sys.exit(run_command(ctx, "calibrate", args, as_json=as_json))

_simple("estop", "Emergency stop ROBOT (default: every robot): motors off or land now.", _robot())
_simple(
    "localize",
    "Localize from motion: hovering robots fly their patterns, the user follows one.",
    _user(),
    click.Option(["--robot", "-r"], default=None, help="Only this robot."),
)


@cli.command(name="call")
@click.argument("name")
@click.argument("args", required=False, default="{}")
@click.pass_obj
def call_cmd(ctx: Ctx, name: str, args: str) -> None:
    """Send any command NAME with a raw JSON object ARGS."""
    try:
        parsed = json.loads(args)
    except json.JSONDecodeError as exc:
        raise click.BadParameter(f"not JSON: {exc}") from None
    sys.exit(run_command(ctx, name, parsed, as_json=True))


@cli.command()
@click.pass_obj
def start(ctx: Ctx) -> None:
    """Start the daemon through systemd."""
    sys.exit(_systemctl("systemctl", "start", ctx.unit))


@cli.command()
@click.pass_obj
def stop(ctx: Ctx) -> None:
    """Stop the daemon through systemd (robots hover or land per on_stop)."""
    sys.exit(_systemctl("systemctl", "stop", ctx.unit))


@cli.command()
@click.pass_obj
def restart(ctx: Ctx) -> None:
    """Restart the daemon through systemd."""
    sys.exit(_systemctl("systemctl", "restart", ctx.unit))


@cli.command()
@click.option("-f", "--follow", is_flag=True, help="Keep following new entries.")
@click.option("-n", "--lines", default=100, show_default=True, type=int)
@click.pass_obj
def logs(ctx: Ctx, follow: bool, lines: int) -> None:
    """Show the daemon's journal."""
    argv = ["journalctl", "-u", ctx.unit, "-n", str(lines), "--no-pager"]
    sys.exit(_systemctl(*argv, *(["-f"] if follow else [])))


def main() -> None:
    """Console entry point."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cli()
