"""pointctl: control a running pointd over Zenoh (client mode) and systemd.

It parses arguments, calls `pointd.client` (the session, login, node lookup, commands with
their deadlines, signature checks: all of the transport) and prints.

With no arguments it reaches the daemon on this machine through its local command socket
($POINTD_SOCKET, $RUNTIME_DIRECTORY, /run/pointd, then $XDG_RUNTIME_DIR/pointd; see
pointd.runtime.security.socket_candidates); it never falls back to loopback TCP on its own, since
whoever took that port first would receive the commands. `--connect ENDPOINT` reaches a daemon
elsewhere, logging in with a client certificate (`--cert/--key/--ca`, mTLS) and/or
`--user/--password`; `status` says which endpoint was used and why. `--node NAME` picks one of
several daemons, found from the liveliness tokens `pointd/*/alive`. `estop` needs no node: it
goes to every daemon it can reach and reports each.

Everything read back is untrusted: replies and state are size- and depth-checked, state is
checked against the daemon's signature (its key comes with the status reply) and what fails is
counted and skipped, never a traceback. `--timeout` bounds every step (opening the session,
finding the node, the reply): a stopped daemon is "unknown" (exit 4) after about that long.

Exit codes follow systemctl: `status` returns 0 running, 3 not running, 4 unknown (reachable
but no answer, or the socket or the login was refused: the message says which); commands
return 0 done, 1 refused (the reason is printed; for estop: some robot could not be stopped),
3 / 4 as above.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import math
import queue
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import click

from pointd.client import Client, ClientError, NoAnswer, SeveralNodes, Subscription
from pointd.runtime.config import DEFAULT_ENDPOINT

log = logging.getLogger(__name__)

EXIT_OK, EXIT_REFUSED, EXIT_NOT_RUNNING, EXIT_UNKNOWN = 0, 1, 3, 4
TIMEOUT_S = 1.0


@dataclass
class Ctx:
    """Options shared by every subcommand."""

    connect: str | None
    node: str | None
    timeout: float
    unit: str
    zenoh_config: str | None = None
    login: dict[str, str | None] = field(default_factory=dict)
    started: float = field(default_factory=time.monotonic)

    def left(self, floor: float = 0.05) -> float:
        """Seconds left of --timeout (at least `floor`, so a last step still gets a chance)."""
        return max(self.timeout - (time.monotonic() - self.started), floor)


@contextmanager
def client(ctx: Ctx, verify: bool | None = None) -> Iterator[Client]:
    """A pointd.client session to --connect (default: the local command socket), opened
    within what is left of --timeout; every ClientError says what failed (exit_code)."""
    c = Client(
        ctx.connect,
        node=ctx.node,
        zenoh_config=ctx.zenoh_config,
        timeout_s=ctx.timeout,
        open_timeout_s=ctx.left(),
        verify=verify,
        why="--connect / POINTD_CONNECT" if ctx.connect else None,
        **ctx.login,
    )
    try:
        yield c
    except SeveralNodes as exc:
        raise click.UsageError(
            f"several daemons are running ({', '.join(exc.nodes)}): pass --node"
        ) from None
    finally:
        c.close()


def _fail(exc: ClientError) -> int:
    click.echo(f"pointd: {exc.status}: {exc}", err=True)
    return exc.exit_code


def run_command(ctx: Ctx, name: str, args: dict, *, as_json: bool = False) -> int:
    """Connect, resolve the node, send `name`, print the outcome; returns the exit code."""
    try:
        with client(ctx) as c:
            node = c.node(ctx.left())
            reply = c.command(name, args, deadline_s=ctx.left(), node=node)
            via = f"{c.endpoint} ({c.why})"
    except ClientError as exc:
        if as_json:
            click.echo(json.dumps({"ok": False, "error": str(exc)}, indent=2))
        return _fail(exc)
    if as_json:
        click.echo(json.dumps(reply.raw, indent=2, sort_keys=True))
    elif not reply.ok:
        click.echo(f"{name}: refused: {reply.error}", err=True)
    else:
        click.echo(format_result(name, reply.result))
        if name == "status":
            click.echo(f"  via:    {via}")
    return EXIT_OK if reply.ok else EXIT_REFUSED


def estop_all(ctx: Ctx, robot: str | None, *, as_json: bool = False) -> int:
    """Emergency-stop every daemon reachable (or --node): one query to `pointd/*/cmd/estop`
    (Client.command_every), so a forged or unknown node cannot block it.

    Each daemon's reply is printed; a node that is alive but did not answer is reported too.
    Exit 0 only when every robot of every daemon was stopped.
    """
    args = {} if robot is None else {"robot": robot}
    try:
        with client(ctx) as c:
            results, silent = c.command_every("estop", args, deadline_s=ctx.left(), node=ctx.node)
            endpoint = c.endpoint
    except ClientError as exc:
        return _fail(exc)
    if as_json:
        out = {"replies": {n: r.raw for n, r in results.items()}, "no_answer": silent}
        click.echo(json.dumps(out, indent=2, sort_keys=True))
    for node, reply in sorted(results.items()):
        if as_json:
            break
        detail = _estop_detail(reply.result)
        if reply.ok:
            click.echo(f"estop {node}: ok {detail}".rstrip())
        else:
            click.echo(f"estop {node}: FAILED: {reply.error or '?'} {detail}".rstrip(), err=True)
    for node in silent:
        if not as_json:
            click.echo(
                f"estop {node}: no answer within {ctx.timeout} s (stopped or overloaded, or"
                " access control does not let this login command it)",
                err=True,
            )
    if not results:
        if not silent:
            click.echo(f"pointd: not running: no pointd answered behind {endpoint}", err=True)
            return EXIT_NOT_RUNNING
        return EXIT_UNKNOWN
    if silent or not all(r.ok for r in results.values()):
        return EXIT_REFUSED
    return EXIT_OK


def _estop_detail(result: Any) -> str:
    if not isinstance(result, dict) or not isinstance(result.get("devices"), dict):
        return ""
    return "(" + ", ".join(f"{r}: {v}" for r, v in sorted(result["devices"].items())) + ")"


def _d(v: Any) -> dict:
    return v if isinstance(v, dict) else {}


def _link(v: Any) -> str:
    return str(v.get("state", "?")) if isinstance(v, dict) else ("-" if v is None else str(v))


def _battery(v: Any) -> str:
    frac = v.get("fraction") if isinstance(v, dict) else v
    ok = isinstance(frac, int | float) and not isinstance(frac, bool) and frac == frac
    return f"{frac:.0%}" if ok and abs(frac) < 1e6 else "-"


def _num(v: Any, spec: str = ".2f") -> str:
    ok = isinstance(v, int | float) and not isinstance(v, bool) and abs(v) < 1e15
    return format(v, spec) if ok else "?"


def _vec(v: Any) -> str:
    if isinstance(v, dict):
        v = v.get("position")
    if isinstance(v, list) and v and all(isinstance(x, int | float) for x in v):
        return "(" + ", ".join(_num(x, "+.2f") for x in v[:6]) + ")"
    return "-" if v is None else _short(v)


def _short(v: Any, n: int = 40) -> str:
    text = str(v) if not isinstance(v, dict | list) else json.dumps(v)[: n + 1]
    return text if len(text) <= n else text[: n - 3] + "..."


def format_result(name: str, result: Any) -> str:
    """Human text for a command result (status gets a summary, others compact JSON)."""
    if name != "status" or not isinstance(result, dict):
        return f"{name}: ok" + ("" if not result else f" {json.dumps(result, sort_keys=True)}")
    d = _d(result.get("daemon"))
    snap = _d(result.get("snapshot"))
    users = _d(snap.get("users"))
    robots = _d(snap.get("robots"))

    def user(n: Any) -> str:
        u = _d(users.get(n)) if isinstance(n, str) else {}
        held = f" -> {_short(u['engaged_robot'])}" if u.get("engaged_robot") else ""
        return f"{_short(n)} ({_short(u.get('state', '?'))}{held})" if u else _short(n)

    def robot(n: Any) -> str:
        r = _d(robots.get(n)) if isinstance(n, str) else {}
        flight = _short(r.get("flight_state", "?"))
        return f"{_short(n)} ({flight}, {_battery(r.get('battery'))})" if r else _short(n)

    def names(v: Any) -> list:
        return v if isinstance(v, list) else []

    lines = [
        f"pointd {_short(d.get('node', '?'))}: running (pid {_short(d.get('pid', '?'))}, "
        f"up {_num(d.get('uptime_s', 0), '.0f')} s, {_short(d.get('ticks', 0))} ticks at "
        f"{_short(d.get('tick_hz', '?'))} Hz, {_short(d.get('overruns', 0))} overruns)",
        f"  users:  {', '.join(user(n) for n in names(d.get('users'))) or '-'}",
        f"  robots: {', '.join(robot(n) for n in names(d.get('robots'))) or '-'}",
    ]
    rec = d.get("recording")
    if isinstance(rec, dict):
        errors = rec.get("errors")
        if isinstance(errors, list) and errors:
            lines.append(f"  recording: FAILED: {_short(errors[0], 200)}")
        elif rec.get("active"):
            lines.append(f"  recording: {_short(rec.get('path'), 200)}")
        else:
            lines.append("  recording: off")
    return "\n".join(lines)


def render_state(state: dict, dropped: int = 0) -> str:
    """The live view of `watch`: one line per user, robot and localization estimate.

    `state` is untrusted: any field may be missing or of the wrong type; it shows as ? or -.
    """

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return _num(v, ".3f")
        return _vec(v)

    daemon = _d(state.get("daemon"))
    up = daemon.get("uptime_s")
    since = f"up {_num(up, '.0f')} s" if isinstance(up, int | float) else f"t={_num(state.get('t', 0))}"
    out = [f"pointd {_short(daemon.get('node', ''))}  {since}  (positions in m: _H user frame, _R robot frame)"]
    out.append("USERS")
    for name, u in _d(state.get("users")).items():
        u = _d(u)
        out.append(
            f"  {_short(name):<10} {fmt(u.get('state')):<12} ws={fmt(u.get('workspace')):<9} "
            f"robot={fmt(u.get('engaged_robot')):<8} target_H={_vec(u.get('target'))} "
            f"link={_link(u.get('link'))} batt={_battery(u.get('battery'))}"
        )
    out.append("ROBOTS")
    for name, r in _d(state.get("robots")).items():
        r = _d(r)
        out.append(
            f"  {_short(name):<10} {fmt(r.get('state')):<12} {fmt(r.get('flight_state')):<10} "
            f"pos_R={_vec(r.get('pose'))} link={_link(r.get('link'))} "
            f"batt={_battery(r.get('battery'))}"
        )
    out.append("LOCALIZATION")
    for name, loc in _d(state.get("localization")).items():
        out.append(f"  {_short(name):<10} {_localization_line(_d(loc))}")
    if dropped:
        out.append(f"({dropped} samples dropped: unsigned, forged, replayed or malformed)")
    return "\n".join(out)


def _localization_line(loc: dict) -> str:
    """One robot's localization with units: state, T_hr (m, deg), residual and uncertainty."""
    try:
        return _localization_text(loc)
    except (TypeError, ValueError, IndexError):  # untrusted payload: say so, never raise
        return f"malformed: {_short(loc)}"


def _localization_text(loc: dict) -> str:
    what = str(loc.get("state") or "not localized")
    if what == "failed":
        return f"failed: {loc.get('reason', '')}"
    est = loc.get("estimate")
    parts = [what]
    if est:
        x, y, z, yaw = (float(v) for v in est[:4])
        parts.append(f"T_hr x {x:.2f} m, y {y:.2f} m, z {z:.2f} m, yaw {math.degrees(yaw):.1f} deg")
    if loc.get("residual_deg") is not None:
        parts.append(f"residual {float(loc['residual_deg']):.1f} deg")
    if loc.get("uncertainty") is not None:
        parts.append(f"+/- {float(loc['uncertainty']):.2f} m")
    if what == "localizing" and loc.get("elapsed_s") is not None:
        parts.append(f"{float(loc['elapsed_s']):.0f} s, {'good' if loc.get('good_enough') else 'not yet good'}")
    return "  ".join(parts)


def _systemctl(*argv: str) -> int:
    exe = shutil.which(argv[0])
    if exe is None:
        click.echo(f"{argv[0]} not found on this machine", err=True)
        return EXIT_UNKNOWN
    return subprocess.call([exe, *argv[1:]])


# -- CLI ----------------------------------------------------------------------------------


def _version() -> str:
    try:
        return importlib.metadata.version("pointd")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(_version(), "-V", "--version", prog_name="pointctl")
@click.option(
    "--connect",
    default=None,
    envvar="POINTD_CONNECT",
    help="Zenoh endpoint of the daemon (env POINTD_CONNECT; default: the local command socket, "
    f"never TCP on its own; e.g. {DEFAULT_ENDPOINT} for a daemon without access control).",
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
@click.option(
    "--login",
    "login_user",
    envvar="POINTD_USER",
    help="Zenoh login name (env POINTD_USER); not the person, which commands take as -u/--user.",
)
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
    if timeout <= 0:
        raise click.UsageError("--timeout must be positive")
    ctx.obj = Ctx(
        connect=connect or None,
        node=node,
        timeout=timeout,
        unit=unit,
        zenoh_config=zenoh_config,
        login={k: v for k, v in login.items() if v is not None},
    )


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print the full reply as JSON.")
@click.option("--fleet", is_flag=True, help="Every daemon, user, robot and owner of the fleet (--connect the router).")
@click.pass_obj
def status(ctx: Ctx, as_json: bool, fleet: bool) -> None:
    """Is the daemon running? Exit 0 running, 3 not running, 4 unknown."""
    if fleet:
        sys.exit(fleet_status(ctx, as_json))
    code = run_command(ctx, "status", {}, as_json=as_json)
    sys.exit(EXIT_UNKNOWN if code == EXIT_REFUSED else code)


def fleet_status(ctx: Ctx, as_json: bool) -> int:
    """`status --fleet`: one line per daemon and per robot, with its owner (pointd.runtime.fleet)."""
    from pointd.runtime.fleet import render_fleet

    try:
        with client(ctx) as c:
            seen = c.fleet(min(ctx.left(), 1.5))
            endpoint = c.endpoint
    except ClientError as exc:
        return _fail(exc)
    if not seen["alive"]:
        click.echo(f"no fleet daemon answers at {endpoint}", err=True)
        return EXIT_NOT_RUNNING
    if as_json:
        click.echo(json.dumps(seen, indent=2, sort_keys=True))
        return EXIT_OK
    click.echo("\n".join(render_fleet(seen)))
    return EXIT_OK


@cli.command()
@click.option("--count", default=0, type=int, help="Stop after N updates (0: until Ctrl-C).")
@click.option("--rate", default=5.0, show_default=True, type=float, help="Redraws per second.")
@click.option("--fleet", is_flag=True, help="Every daemon, user, robot and owner of the fleet, redrawn as it changes (--connect the router).")
@click.pass_obj
def watch(ctx: Ctx, count: int, rate: float, fleet: bool) -> None:
    """Live view of users, robots and localization (signed state only)."""
    if rate <= 0:
        raise click.UsageError("--rate must be positive")
    if fleet:
        sys.exit(fleet_watch(ctx, count, rate))
    tty = sys.stdout.isatty()
    states: queue.Queue[dict] = queue.Queue()
    try:
        with client(ctx, verify=True) as c:
            node = c.node(ctx.left())
            with c.on_raw("state", lambda _node, msg: states.put(msg), node=node) as sub:
                _draw(states, sub, node, max(ctx.timeout, 2.0), count, rate, tty)
    except ClientError as exc:
        sys.exit(_fail(exc))
    except KeyboardInterrupt:
        pass


def fleet_watch(ctx: Ctx, count: int, rate: float) -> int:
    """`watch --fleet`: pointd.runtime.fleet.watch_fleet's frames until Ctrl-C or --count."""
    from pointd.runtime.fleet import NoFleet, watch_fleet

    tty = sys.stdout.isatty()
    endpoint = ctx.connect
    try:
        with client(ctx) as c:
            endpoint = c.endpoint
            first = max(ctx.timeout, 2.0)
            for text in watch_fleet(c.session, rate=rate, count=count, first_within=first):
                click.echo(("\x1b[H\x1b[2J" if tty else "") + text + ("" if tty else "\n"))
    except ClientError as exc:
        return _fail(exc)
    except NoFleet as exc:
        click.echo(f"{exc} at {endpoint}", err=True)
        return EXIT_NOT_RUNNING
    except KeyboardInterrupt:
        pass
    return EXIT_OK


def _draw(
    states: queue.Queue[dict],
    sub: Subscription,
    node: str,
    wait: float,
    count: int,
    rate: float,
    tty: bool,
) -> None:
    """Redraw the newest signed state at most `rate` times a second, `count` times (0: ever).

    The count of samples `sub` dropped (unsigned, forged, replayed, malformed) is shown."""
    seen = 0
    last_draw = -1e9
    deadline = time.monotonic() + wait
    while count == 0 or seen < count:
        try:
            state = states.get(timeout=0.1)
        except queue.Empty:
            if seen == 0 and time.monotonic() > deadline:
                raise NoAnswer(f"no state from {node} within {wait} s") from None
            continue
        now = time.monotonic()
        if now - last_draw < 1.0 / rate:
            continue
        last_draw = now
        click.echo(("\x1b[H\x1b[2J" if tty else "") + render_state(state, sum(sub.dropped.values())))
        seen += 1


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

@cli.command()
@click.argument("robot", required=False)
@click.option("--json", "as_json", is_flag=True, help="JSON replies.")
@click.pass_obj
def estop(ctx: Ctx, robot: str | None, as_json: bool) -> None:
    """Emergency stop ROBOT (default: every robot of every daemon reached): motors off now.

    Exit 0 when every daemon answered and stopped every robot; 1 when some robot could not be
    stopped or some daemon did not answer; 3 when no daemon was reached.
    """
    sys.exit(estop_all(ctx, robot, as_json=as_json))


_simple("reset", "Clear ROBOT's emergency stop, on the ground only (the vehicle's recovery).", _robot())
_simple(
    "localize",
    "Localize from motion: hovering robots fly their patterns, the user follows one.",
    _user(),
    click.Option(["--robot", "-r"], default=None, help="Only this robot."),
)


@cli.command()
@click.argument("text", nargs=-1, required=True)
@click.option("--user", "-u", default=None, help="User (default: the only one).")
@click.option("--json", "as_json", is_flag=True, help="JSON reply.")
@click.pass_obj
def say(ctx: Ctx, text: tuple[str, ...], user: str | None, as_json: bool) -> None:
    """Say TEXT as a spoken command with the pointing of the moment ("You!", "Go there!")."""
    args = {"text": " ".join(text), **({"user": user} if user else {})}
    sys.exit(run_command(ctx, "say", args, as_json=as_json))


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


def _daemon_info(ctx: Ctx) -> tuple[str, dict] | None:
    """(node, daemon status) of the daemon reachable now, or None."""
    try:
        with client(ctx) as c:
            node = c.node(ctx.left())
            reply = c.command("status", deadline_s=ctx.left(), node=node)
    except (ClientError, click.UsageError):
        return None
    return (node, _d(_d(reply.result).get("daemon"))) if reply.ok else None


@cli.command()
@click.pass_obj
def stop(ctx: Ctx) -> None:
    """Stop the daemon: through systemd if it runs under it, else over the bus.

    Robots in the air hover or land per on_stop; the reply lists them.
    """
    info = _daemon_info(ctx)
    ctx.started = time.monotonic()
    if info is not None and not info[1].get("systemd"):
        sys.exit(run_command(ctx, "stop", {}))
    if shutil.which("systemctl") is None:
        if info is None:
            click.echo("pointd: not running (and systemctl is not on this machine)", err=True)
            sys.exit(EXIT_NOT_RUNNING)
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
    """Show the daemon's log: its journal under systemd, else the daemon's own recent log."""
    info = _daemon_info(ctx)
    ctx.started = time.monotonic()
    if info is None or info[1].get("systemd"):
        if shutil.which("journalctl") is None:
            click.echo("pointd: not running, and no journal on this machine", err=True)
            sys.exit(EXIT_NOT_RUNNING)
        argv = ["journalctl", "-u", ctx.unit, "-n", str(lines), "--no-pager"]
        sys.exit(_systemctl(*argv, *(["-f"] if follow else [])))
    node = info[0]
    after = 0
    try:
        with client(ctx) as c:
            while True:
                args = {"lines": lines, "after": after}
                reply = c.command("logs", args, deadline_s=ctx.timeout, node=node)
                if not reply.ok:
                    click.echo(f"logs: refused: {reply.error}", err=True)
                    sys.exit(EXIT_REFUSED)
                result = _d(reply.result)
                for entry in result.get("lines") or []:
                    click.echo(_short(entry, 2000))
                if isinstance(result.get("last"), int):
                    after = result["last"]
                if not follow:
                    break
                time.sleep(0.5)
    except ClientError as exc:
        sys.exit(_fail(exc))
    except KeyboardInterrupt:
        pass


def main() -> None:
    """Console entry point."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cli()
