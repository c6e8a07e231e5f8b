"""The `pointd` command: run the daemon, run a simulation, scan for wearables, check a config.

`pointd run --config FILE` validates the whole file (and constructs every device) before
anything starts; an invalid file exits with status 2 and a message naming the key and the
reason. Logs go to stderr (journald takes them under systemd).
"""

from __future__ import annotations

import asyncio
import importlib
import json
import logging
import math
import sys
from typing import Any

import click

from pointd.runtime.config import Config, ConfigError, build_devices, load_config

log = logging.getLogger(__name__)

EXIT_CONFIG = 2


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
    from pointd.runtime.daemon import Supervisor

    observers: list[Any] = []
    if config.bus.enabled:
        observers.append(Bus.from_config(config))
    recorder = _recorder(config)
    if recorder is not None:
        observers.append(recorder)
    view = _live_view(config, recorder, live)
    if view is not None:
        observers.append(view)
    sup = Supervisor(config, imus=imus, robots=robots, observers=observers)
    try:
        return await sup.run()
    except Exception as exc:  # e.g. the bus endpoint is taken: fail, and let systemd retry
        log.error("pointd stopped on an error: %s: %s", type(exc).__name__, exc)
        log.debug("traceback", exc_info=True)
        return 1


def _live_view(config: Config, recorder: Any | None, live: bool) -> Any | None:
    """The live 3D view (h10) when `--live` is given or `[live] enabled = true`."""
    from pointd.record.live import LiveSettings, live_observer

    try:
        enabled = live or LiveSettings.from_config(config).enabled
        return live_observer(config, recorder) if enabled else None
    except (ValueError, RuntimeError) as exc:  # e.g. the port is taken: run without it
        log.error("live view not started: %s", exc)
        return None


# Commands whose own progress lines already tell the story: their log defaults to warnings.
QUIET_COMMANDS = frozenset({"sim", "analyze"})


@click.group()
@click.option(
    "--log-level",
    default=None,
    help="debug, info, warning (default: info; warning for sim and analyze, which print progress).",
)
@click.pass_context
def cli(ctx: click.Context, log_level: str | None) -> None:
    """pointd: command drones by pointing at where they should go."""
    if log_level is None:
        log_level = "warning" if ctx.invoked_subcommand in QUIET_COMMANDS else "info"
    _setup_logging(log_level)


@cli.command()
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False))
@click.option("--live", is_flag=True, help="Serve the live 3D view for Foxglove.")
def run(config_path: str, live: bool) -> None:
    """Run the daemon with the devices of one TOML config."""
    config, (imus, robots) = _load(config_path)
    sys.exit(asyncio.run(run_daemon(config, imus, robots, live=live)))


@cli.command()
@click.argument("scenario", default="study3d")
@click.option("--json", "json_out", is_flag=True, help="Print the metrics as JSON.")
@click.option("--realtime", is_flag=True, help="Pace at wall-clock rate (demos).")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False))
@click.option("--seed", default=0, show_default=True, type=int)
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
    bus: bool,
) -> None:
    """Run a simulated session (study3d, landing, identify, ...) and print its metrics."""
    from pointd.sim.runner import run_cli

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
    """Scan for MetaWear and Myo wearables over BLE (use the address in [users.imu])."""
    from drivers.ble.base import scan as ble_scan

    def field(r: Any, name: str) -> Any:
        return r.get(name) if isinstance(r, dict) else getattr(r, name, None)

    def progress(fraction: float, seen: int) -> None:
        if sys.stderr.isatty():
            click.echo(f"\rscanning {fraction:4.0%}  {seen} seen", err=True, nl=False)

    results = asyncio.run(ble_scan(timeout=timeout, backend=transport, on_progress=progress))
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
@click.option("--speed", default=1.0, show_default=True, type=float, help="Time scale.")
@click.option("--config", "config_path", default=None, type=click.Path(dir_okay=False))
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
    """Feed a recording back through the pipeline as devices (h10: pointd.record.replay)."""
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
    """Analyse MCAP recordings: the thesis's metrics and plots (h11: pointd.record.report)."""
    from pointd.record.report import run_cli as analyze_cli

    sys.exit(analyze_cli(recordings, out, group, subject))


@cli.command()
@click.option("--config", "config_path", required=True, type=click.Path(dir_okay=False))
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to serve (a tablet: the laptop's).")
@click.option("--port", default=8080, show_default=True, type=int)
@click.option("--user", envvar="POINTD_USER", help="Bus login to read with, if the daemon needs one.")
@click.option("--password", envvar="POINTD_PASSWORD", help="Its password (env POINTD_PASSWORD).")
def dashboard(config_path: str, host: str, port: int, user: str | None, password: str | None) -> None:
    """Serve the web dashboard of the daemon that runs FILE (a bus client; docs/bus.md)."""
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
@click.argument("path", type=click.Path(dir_okay=False))
@click.option("--no-devices", is_flag=True, help="Do not construct the devices.")
def check_config(path: str, no_devices: bool) -> None:
    """Validate a config file; exit 0 if valid, 2 with the key and reason if not."""
    config, _ = _load(path, devices=not no_devices)
    click.echo(
        f"{path}: ok (node {config.node}, {config.tick_hz:g} Hz, "
        f"users: {', '.join(config.user_names) or '-'}, "
        f"robots: {', '.join(config.robot_names) or '-'})"
    )


def main() -> None:
    """Console entry point."""
    cli()
