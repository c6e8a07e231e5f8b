"""The `pointd` command: run the daemon, run a simulation, scan for wearables, check a config.

`pointd run --config FILE` validates the whole file (and constructs every device) before
anything starts; an invalid file exits with status 2 and a message naming the key and the
reason. Without --config, `run` and `check-config` read the first of DEFAULT_CONFIGS that
exists. Logs go to stderr (journald takes them under systemd).

Exit codes (README, "Exit codes"): 0 done, 1 failed (a device, the daemon, a scenario or a
check), 2 bad input (usage, config, file), 130 interrupted.
"""

from __future__ import annotations

import asyncio
import importlib
import importlib.metadata
import json
import logging
import math
import os
import sys
from pathlib import Path
from typing import Any

import click

from pointd.runtime.config import Config, ConfigError, build_devices, load_config

log = logging.getLogger(__name__)

EXIT_FAILED = 1
EXIT_CONFIG = 2
LOG_LEVELS = ("debug", "info", "warning", "error")


def default_configs(env: dict[str, str] | None = None) -> list[Path]:
    """Where `pointd` looks for its config without --config: the system file, then the
    user's ($XDG_CONFIG_HOME or ~/.config)/pointd/pointd.toml."""
    env = dict(os.environ) if env is None else env
    user_dir = Path(env.get("XDG_CONFIG_HOME") or Path(env.get("HOME", "~")) / ".config")
    return [Path("/etc/pointd/pointd.toml"), user_dir.expanduser() / "pointd" / "pointd.toml"]


def _config_path(given: str | None) -> str:
    """--config, else the first default config that exists; exits 2 saying where it looked."""
    if given is not None:
        return given
    for path in default_configs():
        if path.is_file():
            return str(path)
    looked = " or ".join(str(p) for p in default_configs())
    click.echo(
        f"pointd: no config: give --config FILE, or create {looked} (pointd init writes one)",
        err=True,
    )
    sys.exit(EXIT_CONFIG)


def _scenario_names() -> list[str]:
    """Every scenario `pointd sim` runs: the thesis's studies and the other ways in."""
    from pointd.sim import modalities
    from pointd.sim.scenarios import SCENARIOS

    modalities.register()
    return [*SCENARIOS, "fleet"]  # fleet: several daemons, pointd.sim.fleet


def _version() -> str:
    try:
        return importlib.metadata.version("pointd")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _load(path: str, *, devices: bool = True) -> tuple[Config, tuple[dict, dict]]:
    """Load, validate and (optionally) construct devices; exits 2 with the reason if invalid."""
    try:
        config = load_config(path)
        built = build_devices(config) if devices else ({}, {})
    except ConfigError as exc:
        click.echo(f"pointd: invalid config: {exc}", err=True)
        sys.exit(EXIT_CONFIG)
    return config, built


def _recorder(config: Config) -> Any | None:
    """The MCAP recorder observer, if `pointd.record.recorder` provides `Recorder.from_config`."""
    if not config.recording.enabled:
        return None
    try:
        module = importlib.import_module("pointd.record.recorder")
    except ImportError:
        log.warning("recording enabled but pointd.record.recorder is not available; not recording")
        return None
    factory = getattr(getattr(module, "Recorder", None), "from_config", None)
    if factory is None:
        log.warning("pointd.record.recorder has no Recorder.from_config; not recording")
        return None
    return factory(config)


async def run_daemon(config: Config, imus: dict, robots: dict, *, live: bool = False) -> int:
    """Assemble the Supervisor with the bus (and recorder) and run it until stopped."""
    from pointd.runtime.bus import Bus
    from pointd.runtime.calibrations import CalibrationStore, calibration_dir
    from pointd.runtime.daemon import Supervisor

    observers: list[Any] = [CalibrationStore(calibration_dir(config.calibration_dir))]
    if config.bus.enabled:
        observers.append(Bus.from_config(config))
    recorder = _recorder(config)
    if recorder is not None:
        observers.append(recorder)
    view = _live_view(config, recorder, live)
    if view is not None:
        observers.append(view)
    from drivers.modalities import observers as modality_observers

    try:
        observers += modality_observers(config)  # MQTT lights for [[things]]
    except RuntimeError as exc:  # a missing optional extra: say which
        log.error("pointd: %s", exc)
        return 2
    from pointd.runtime.fleet import FleetNode  # a [fleet] table: join it (docs/fleet.md)

    fleet = FleetNode.from_config(config)
    if fleet is not None:
        observers.append(fleet)
    sup = Supervisor(config, imus=imus, robots=robots, observers=observers)
    try:
        return await sup.run()
    except Exception as exc:  # e.g. the bus endpoint is taken: fail, and let systemd retry
        log.error("pointd stopped on an error: %s: %s", type(exc).__name__, exc)
        log.debug("traceback", exc_info=True)
        return 1


def _live_view(config: Config, recorder: Any | None, live: bool) -> Any | None:
    """The live 3D view when `--live` is given or `[live] enabled = true`."""
    from pointd.record.live import LiveSettings, live_observer

    try:
        enabled = live or LiveSettings.from_config(config).enabled
        view = live_observer(config, recorder) if enabled else None
    except (ValueError, RuntimeError) as exc:  # e.g. the port is taken: run without it
        log.error("live view not started: %s", exc)
        return None
    if view is not None:
        click.echo(live_banner(view.url, config.source), err=True)
    return view


def live_banner(url: str, config_path: str | None = None) -> str:
    """The line that tells the user where the live view is and how to get its layout."""
    layout = f"pointd layout --config {config_path}" if config_path else "pointd layout"
    return f"live view: {url} (connect Foxglove or Lichtblick; layout: {layout} > layout.json)"


# Commands whose own progress lines already tell the story: their log defaults to warnings.
QUIET_COMMANDS = frozenset({"sim", "analyze"})


CONTEXT = {"help_option_names": ["-h", "--help"]}
CONFIG_HELP = "TOML config (default: /etc/pointd/pointd.toml, then ~/.config/pointd/pointd.toml)."


@click.group(context_settings=CONTEXT)
@click.version_option(_version(), "-V", "--version", prog_name="pointd")
@click.option(
    "--log-level",
    default=None,
    type=click.Choice(LOG_LEVELS, case_sensitive=False),
    help="Log detail on stderr (default: info; warning for sim and analyze, which print progress).",
)
@click.pass_context
def cli(ctx: click.Context, log_level: str | None) -> None:
    """pointd: command drones by pointing at where they should go.

    \b
    Shell completion (bash; for zsh or fish use zsh_source or fish_source):
      eval "$(_POINTD_COMPLETE=bash_source pointd)"
    """
    if log_level is None:
        log_level = "warning" if ctx.invoked_subcommand in QUIET_COMMANDS else "info"
    _setup_logging(log_level)


@cli.command()
@click.option(
    "--config", "config_path", default=None, type=click.Path(dir_okay=False), help=CONFIG_HELP
)
@click.option("--live", is_flag=True, help="Serve the live 3D view for Foxglove.")
def run(config_path: str | None, live: bool) -> None:
    """Run the daemon with the devices of one TOML config."""
    config, (imus, robots) = _load(_config_path(config_path))
    sys.exit(asyncio.run(run_daemon(config, imus, robots, live=live)))


@cli.command(
    help="Run a simulated session, print its metrics.\n\nSCENARIO is one of: "
    + ", ".join(_scenario_names())
    + " (default study3d).\n\nExit 1 if the SCENARIO did not pass."
)
@click.argument(
    "scenario", default="study3d", metavar="[SCENARIO]", type=click.Choice(_scenario_names())
)
@click.option("--json", "json_out", is_flag=True, help="Print the metrics as JSON.")
@click.option("--realtime", is_flag=True, help="Pace at wall-clock rate (demos).")
@click.option(
    "--config",
    "config_path",
    default=None,
    type=click.Path(dir_okay=False),
    help="Fly the devices of this config (emulated or real robots) with the simulated person.",
)
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed of the person.")
@click.option("--record", default=None, type=click.Path(dir_okay=False), help="MCAP output.")
@click.option("--live", is_flag=True, help="Serve the live 3D view (implies --realtime).")
@click.option("--port", default=8765, show_default=True, type=int, help="Live view port.")
@click.option(
    "--placement",
    default=None,
    metavar="X,Y,Z,YAW_DEG",
    help="With --config: where a robot without a frame truly stands in the user's frame "
    "(hidden from the engine, which localizes it; default: the scenario's start position).",
)
@click.option("--people", default=None, help="Run it for N simulated people (or seeds A-B).")
@click.option("--bus", is_flag=True, help="With --config: publish on Zenoh as `pointd run` does.")
def sim(
    scenario: str,
    json_out: bool,
    realtime: bool,
    config_path: str | None,
    seed: int,
    record: str | None,
    live: bool,
    port: int,
    placement: str | None,
    people: str | None,
    bus: bool,
) -> None:
    """Run a simulated session, print its metrics.

    Exit 1 if the SCENARIO did not pass."""
    if scenario == "fleet":  # three daemons through a router on loopback (pointd.sim.fleet)
        from pointd.sim.fleet import run_fleet_cli

        sys.exit(run_fleet_cli(json_out))
    from pointd.sim.runner import run_cli

    if people is not None:
        from pointd.sim.runner import run_people_cli

        sys.exit(run_people_cli(scenario, people, json_out, seed))
    frame = None
    if placement is not None:
        try:
            x, y, z, yaw_deg = (float(v) for v in placement.split(","))
        except ValueError:
            raise click.BadParameter("give four numbers: X,Y,Z,YAW_DEG", param_hint="--placement") from None
        frame = (x, y, z, math.radians(yaw_deg))
    live_port = port if live else None
    sys.exit(run_cli(scenario, json_out, realtime, config_path, seed, record, live_port, placement=frame, bus=bus))


@cli.command()
@click.option("--timeout", default=5.0, show_default=True, type=float, help="Seconds.")
@click.option("--transport", default=None, help="BLE stack: bluez (default) or bumble:<spec>.")
@click.option("--json", "json_out", is_flag=True, help="Print the results as JSON.")
def scan(timeout: float, transport: str | None, json_out: bool) -> None:
    """Scan for MetaWear and Myo wearables.

    Over Bluetooth LE; put the address it lists in [users.imu]."""
    from drivers.ble.base import parse_transport
    from drivers.ble.base import scan as ble_scan
    from drivers.ble.hints import ble_problem

    try:
        parse_transport(transport or "bluez")
    except ValueError:
        raise click.BadParameter(
            f"{transport!r}: use bluez or bumble:<spec> (e.g. bumble:usb:0, bumble:tcp-client:HOST:PORT)",
            param_hint="--transport",
        ) from None

    def field(r: Any, name: str) -> Any:
        return r.get(name) if isinstance(r, dict) else getattr(r, name, None)

    def progress(fraction: float, seen: int) -> None:
        if sys.stderr.isatty():
            click.echo(f"\rscanning {fraction:4.0%}  {seen} seen", err=True, nl=False)

    try:
        results = asyncio.run(ble_scan(timeout=timeout, backend=transport, on_progress=progress))
    except Exception as exc:  # no Bluetooth, no dongle, no permission: one line, not a trace
        log.debug("scan failed", exc_info=True)
        if sys.stderr.isatty():
            click.echo("", err=True)
        click.echo(f"pointd scan: {ble_problem(exc, transport)}", err=True)
        sys.exit(EXIT_FAILED)
    if sys.stderr.isatty():
        click.echo("", err=True)
    rows = [{k: field(r, k) for k in ("address", "rssi", "kind", "name")} for r in results]
    if json_out:
        click.echo(json.dumps(rows, indent=2))
        return
    if not rows:
        click.echo("no devices found")
    for r in rows:
        rssi = "" if r["rssi"] is None else r["rssi"]
        click.echo(f"{r['address'] or '?':<20} {rssi:>5} {r['kind'] or '-':<9} {r['name'] or ''}")


@cli.command()
@click.argument("recording", type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--speed",
    default=1.0,
    show_default=True,
    type=float,
    help="Only 1: the engine's timing runs on the wall clock (use --check for a fast exact replay).",
)
@click.option(
    "--config",
    "config_path",
    default=None,
    type=click.Path(dir_okay=False),
    help="Replay with this config's engine settings instead of the recorded ones.",
)
@click.option("--live", is_flag=True, help="Serve the live 3D view while replaying.")
@click.option("--port", default=None, type=int, help="Live view port (default 8765).")
@click.option("--record", default=None, type=click.Path(dir_okay=False), help="MCAP output.")
@click.option("--check", is_flag=True, help="Exact replay: compare rays/targets and exit.")
def replay(
    recording: str,
    speed: float,
    config_path: str | None,
    live: bool,
    port: int | None,
    record: str | None,
    check: bool,
) -> None:
    """Play a recording through the pipeline.

    Its inputs become devices again; exit 2 if the file is unreadable."""
    from pointd.record.replay import run_cli as replay_cli

    sys.exit(replay_cli(recording, speed, config_path, live, port, record, check))


@cli.command()
@click.argument("recordings", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--out", default="results/analysis", show_default=True, type=click.Path(file_okay=False)
)
@click.option("--group", default=None, help="Metadata key to compare by (e.g. interface).")
@click.option(
    "--subject", default="subject", show_default=True, help="Metadata key of the subject."
)
def analyze(recordings: tuple[str, ...], out: str, group: str | None, subject: str) -> None:
    """Analyse recordings: metrics and plots.

    The thesis's measures per session, written under --out."""
    from pointd.record.report import run_cli as analyze_cli

    sys.exit(analyze_cli(recordings, out, group, subject))


@cli.command()
@click.argument("recording", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", default=None, type=click.Path(dir_okay=False), help="Output file.")
def recover(recording: str, out: str | None) -> None:
    """Make a recording cut short by a kill readable.

    Rewrites it so MCAP readers and Foxglove open it (up to its last flush)."""
    from pointd.record.recorder import recover as recover_file

    try:
        done = recover_file(recording, out)
    except ValueError as exc:  # not a recording: bad input, as for replay and analyze
        click.echo(f"pointd recover: {exc}", err=True)
        sys.exit(EXIT_CONFIG)
    except OSError as exc:
        click.echo(f"pointd recover: {exc}", err=True)
        sys.exit(EXIT_FAILED)
    ended = "cut short; its last chunk is lost" if done.truncated else "complete"
    click.echo(f"{done.path}: {done.messages} messages ({recording} was {ended})")


@cli.command()
@click.option(
    "--config", "config_path", default=None, type=click.Path(dir_okay=False), help=CONFIG_HELP
)
@click.option(
    "--scenario",
    default=None,
    type=click.Choice(_scenario_names()),
    help="The layout for a `pointd sim` scenario's names instead of a config's.",
)
@click.option(
    "--output",
    "-o",
    default="-",
    show_default=True,
    type=click.Path(dir_okay=False, allow_dash=True),
)
def layout(config_path: str | None, scenario: str | None, output: str) -> None:
    """Write the Foxglove layout for a config.

    Its panels follow the config's user and robot names; import it in Foxglove or Lichtblick."""
    from pointd.record.layout import foxglove_layout

    if scenario is not None:
        from pointd.sim.scenarios import get

        ec = get(scenario).engine_config()
        users, robots = [u.name for u in ec.users], [r.name for r in ec.robots]
    else:
        config, _ = _load(_config_path(config_path), devices=False)
        users, robots = list(config.user_names), list(config.robot_names)
    text = json.dumps(foxglove_layout(users, robots), indent=2) + "\n"
    if output == "-":
        click.echo(text, nl=False)
        return
    try:
        Path(output).write_text(text)
    except OSError as exc:
        click.echo(f"pointd layout: cannot write {output}: {exc.strerror or exc}", err=True)
        sys.exit(EXIT_FAILED)
    click.echo(f"wrote {output} (users: {', '.join(users)}; robots: {', '.join(robots)})", err=True)


@cli.command()
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False))
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to serve (a tablet: the laptop's).")
@click.option("--port", default=8080, show_default=True, type=int)
@click.option("--user", envvar="POINTD_USER", help="Bus login to read with, if the daemon needs one.")
@click.option("--password", envvar="POINTD_PASSWORD", help="Its password (env POINTD_PASSWORD).")
def dashboard(config_path: str, host: str, port: int, user: str | None, password: str | None) -> None:
    """Serve the web dashboard of a daemon.

    A page of the bus of the daemon that runs the config: map, robots, events, estop."""
    from pointd.client import ClientError
    from pointd.dashboard.server import Dashboard

    config, _ = _load(config_path, devices=False)
    try:
        dash = Dashboard(config, config_path, host=host, port=port, user=user, password=password)
    except (ClientError, ValueError, OSError) as exc:
        click.echo(f"pointd dashboard: {exc}", err=True)
        sys.exit(EXIT_CONFIG if isinstance(exc, ValueError) else 1)
    click.echo(f"pointd dashboard: {dash.url} (Ctrl-C stops)", err=True)
    try:
        dash.serve()
    except KeyboardInterrupt:
        pass
    finally:
        dash.close()


@cli.command(name="check-config")
@click.argument("path", required=False, type=click.Path(dir_okay=False))
@click.option("--no-devices", is_flag=True, help="Do not construct the devices.")
def check_config(path: str | None, no_devices: bool) -> None:
    """Validate a config file.

    Default: the one `run` would read; exit 2 naming the key and the reason."""
    path = _config_path(path)
    config, _ = _load(path, devices=not no_devices)
    click.echo(
        f"{path}: ok (node {config.node}, {config.tick_hz:g} Hz, "
        f"users: {', '.join(config.user_names) or '-'}, "
        f"robots: {', '.join(config.robot_names) or '-'})"
    )
    for u in config.engine.users:  # the body each user's rays come from (height derives it)
        b = u.body
        how = "stored calibration" if u.name in config.calibrated else "config"
        click.echo(
            f"  {u.name}: shoulder height {b.shoulder_height:.3f} m, shoulder-to-eye "
            f"{b.shoulder_to_eye:.3f} m, arm {b.arm_length:.3f} m, shoulder offset "
            f"{b.shoulder_offset:.3f} m, {b.handedness}-handed ({how})"
        )


# -- pointd init ------------------------------------------------------------------------------

ROBOT_CHOICES = ("sim", "crazyflie", "mavlink", "bebop")
WEARABLE_CHOICES = ("sim", "metawear", "myo")
#: What each robot kind's table needs besides name and kind (a starting point to edit).
ROBOT_TEMPLATES = {
    "sim": "",
    "crazyflie": 'uri = "radio://0/80/2M/E7E7E7E7E7"   # cflib URI (Crazyradio channel/rate/address)\n',
    "mavlink": 'uri = "udpin:0.0.0.0:14550"          # or a serial device "/dev/ttyACM0:57600"\n',
    "bebop": 'uri = "192.168.42.1"                 # the Bebop\'s own Wi-Fi access point\n',
}


def detect_hardware(sys_root: Path = Path("/sys"), dev_root: Path = Path("/dev")) -> dict:
    """What is plugged in: a Crazyradio (USB 1915:7777, systemd/99-crazyradio.rules), a
    Bluetooth adapter (/sys/class/bluetooth/hci*), a serial autopilot (/dev/ttyACM*)."""
    radio = False
    for dev in (sys_root / "bus" / "usb" / "devices").glob("*"):
        try:
            ids = ((dev / "idVendor").read_text().strip(), (dev / "idProduct").read_text().strip())
        except OSError:
            continue
        radio = radio or ids == ("1915", "7777")
    return {
        "crazyradio": radio,
        "bluetooth": any((sys_root / "class" / "bluetooth").glob("hci*")),
        "serial": sorted(str(p) for p in dev_root.glob("ttyACM*")),
    }


def init_config(robot: str, wearable: str, user: str = "alice", address: str | None = None) -> str:
    """A config for one person and one robot, which `check-config` accepts as it is."""
    imu = {"sim": 'kind = "sim"\narm = "right"\ntarget = [2.0, 0.0, 0.0]\n'}.get(wearable)
    if imu is None:
        where = f'address = "{address}"' if address else f'device_name = "{wearable.capitalize()}"'
        imu = (
            f'kind = "{wearable}"\n{where}   # pointd scan lists the addresses\n'
            f'transport = "bluez"              # or "bumble:usb:0" for a USB dongle\narm = "right"\n'
        )
    frame = "frame = { x = 2.0, y = 0.0, z = 0.0, yaw_deg = 0.0 }   # robot 2 m ahead; omit to localize\n"
    return (
        "# pointd config written by `pointd init`; every key is explained in config/pointd.toml.\n"
        "# Check it with: pointd check-config FILE\n\n"
        'tick_hz = 50\non_stop = "land"\n\n'
        "[safety]\ngeofence_min = [-5.0, -5.0, 0.3]\ngeofence_max = [5.0, 5.0, 2.5]\n"
        "max_speed = 1.0\n\n"
        f'[[users]]\nname = "{user}"\n[users.imu]\n{imu}\n'
        f'[[robots]]\nname = "{robot}1"\nkind = "{robot}"\n{ROBOT_TEMPLATES[robot]}'
        f"takeoff_height = 1.0\n{frame}"
    )


@cli.command()
@click.option(
    "--output",
    "-o",
    default=None,
    type=click.Path(dir_okay=False),
    help="Where to write (default: ~/.config/pointd/pointd.toml; /etc/pointd/pointd.toml as root).",
)
@click.option("--robot", type=click.Choice(ROBOT_CHOICES), default=None, help="Robot kind.")
@click.option(
    "--wearable", type=click.Choice(WEARABLE_CHOICES), default=None, help="Wearable kind."
)
@click.option("--address", default=None, help="The wearable's BLE address (pointd scan).")
@click.option("--user", default="alice", show_default=True, help="The person's name.")
@click.option("--force", is_flag=True, help="Overwrite an existing file.")
@click.option("--yes", "-y", is_flag=True, help="Ask nothing: take what was detected.")
def init(
    output: str | None,
    robot: str | None,
    wearable: str | None,
    address: str | None,
    user: str,
    force: bool,
    yes: bool,
) -> None:
    """Write a starting config.

    From what is plugged in; asks when run in a terminal."""
    from pointd.runtime.config import parse_config

    found = detect_hardware()
    guess_robot = "crazyflie" if found["crazyradio"] else "mavlink" if found["serial"] else "sim"
    guess_wearable = "metawear" if found["bluetooth"] else "sim"
    ask = not yes and sys.stdin.isatty()
    if ask:
        click.echo(
            f"found: Crazyradio {'yes' if found['crazyradio'] else 'no'}, Bluetooth "
            f"{'yes' if found['bluetooth'] else 'no'}, serial {', '.join(found['serial']) or 'none'}"
        )
    if robot is None:
        robot = guess_robot
        if ask:
            robot = click.prompt("robot kind", type=click.Choice(ROBOT_CHOICES), default=robot)
    if wearable is None:
        wearable = guess_wearable
        if ask:
            wearable = click.prompt(
                "wearable kind", type=click.Choice(WEARABLE_CHOICES), default=wearable
            )
    if ask and wearable != "sim" and address is None:
        address = click.prompt("wearable address (empty: by name)", default="", show_default=False)
    text = init_config(robot, wearable, user, address or None)
    import tomllib

    try:
        parse_config(tomllib.loads(text))
    except (ConfigError, tomllib.TOMLDecodeError) as exc:  # e.g. a bad --user name
        click.echo(f"pointd init: {exc}", err=True)
        sys.exit(EXIT_CONFIG)
    if output is None:
        output = str(default_configs()[0 if os.geteuid() == 0 else 1])
    path = Path(output)
    if path.exists() and not force:
        click.echo(f"pointd init: {path} exists; not overwriting it (--force to replace)", err=True)
        sys.exit(EXIT_CONFIG)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        click.echo(f"pointd init: cannot write {path}: {exc.strerror or exc}", err=True)
        sys.exit(EXIT_FAILED)
    click.echo(
        f"wrote {path} ({robot} robot, {wearable} wearable); next: pointd check-config {path}"
    )


def main() -> None:
    """Console entry point: a Ctrl-C ends with exit 130 and no traceback."""
    try:
        cli()
    except KeyboardInterrupt:
        click.echo("pointd: interrupted", err=True)
        sys.exit(130)
