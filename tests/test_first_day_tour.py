"""The first day, scripted: the README's commands and a tour of every `pointd` subcommand, as
separate processes, without a daemon, with one, and with bad input (issue 19).

Every run must keep tracebacks from the user and end with the exit code the README's table
("Exit codes of `pointd`") gives for its case; pointctl is visited read-only (its own tour is
tests/test_pointctl.py's). Nothing here needs hardware: `pointd scan` may find Bluetooth or
not, so either 0 or 1 (one line) counts.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pointd.cli.main import cli
from tests.test_pointctl import daemon  # noqa: F401 - the shared `pointd run` fixture

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SIM_TOML = (ROOT / "config" / "sim.toml").read_text()


def documented_codes() -> dict[int, str]:
    """The README's exit-code table of `pointd`: code -> meaning."""
    section = README[README.index("### Exit codes of `pointd`") :]
    rows = re.findall(r"^\|\s*(\d+)\s*\|\s*(.+?)\s*\|\s*$", section.split("\n\n", 2)[1], re.M)
    return {int(code): meaning for code, meaning in rows}


CODES = documented_codes()
OK, FAILED, BAD_INPUT = 0, 1, 2


def pointd(*argv: str, env: dict | None = None, cwd: Path | None = None, timeout: float = 120):
    """Run `pointd ARGV` as a user would; returns the CompletedProcess."""
    return subprocess.run(
        [sys.executable, "-m", "pointd", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
    )


def pointctl(*argv: str, timeout: float = 60):
    return subprocess.run(
        [sys.executable, "-c", "from pointd.cli.pointctl import main; main()", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def check(r: subprocess.CompletedProcess, want: int | set[int], *words: str) -> None:
    """No traceback, a documented exit code, the expected one, and the words said."""
    out = r.stdout + r.stderr
    where = f"{r.args[2:] if len(r.args) > 2 else r.args}: exit {r.returncode}\n{out[-2000:]}"
    assert "Traceback" not in out, where
    assert r.returncode in CODES, where
    assert r.returncode in ({want} if isinstance(want, int) else want), where
    for w in words:
        assert w in out, f"{w!r} not said by {where}"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("day1")
    bad = tmp / "ceiling.toml"
    bad.write_text(SIM_TOML.replace("takeoff_height = 1.0", "takeoff_height = 10.0", 1))
    typo = tmp / "typo.toml"
    typo.write_text(SIM_TOML.replace("max_speed = 1.0", 'max_speed = "fast"', 1))
    junk = tmp / "junk.mcap"
    junk.write_text("not a recording\n")
    rec = tmp / "landing.mcap"
    check(pointd("sim", "landing", "--record", str(rec)), OK)
    return {"tmp": tmp, "bad": bad, "typo": typo, "junk": junk, "rec": rec}


def test_the_table_is_documented() -> None:
    assert set(CODES) >= {0, 1, 2} and "bad input" in CODES[2]


def test_readme_commands_without_hardware(files: dict[str, Path]) -> None:
    """The README's own commands, in the order a new user meets them."""
    tmp = files["tmp"]
    home = {"XDG_CONFIG_HOME": str(tmp / "xdg"), "HOME": str(tmp)}
    check(pointd("sim", "study3d"), OK, "scenario study3d: completed")
    check(pointd("scan", "--timeout", "1"), {OK, FAILED})
    system = Path("/etc/pointd/pointd.toml").is_file()
    check(pointd("check-config", env=home), OK if system else BAD_INPUT)
    if not system:
        check(pointd("check-config", env=home), BAD_INPUT, "pointd init")
        check(pointd("init", "-y", env=home), OK, "wrote")
        check(pointd("check-config", env=home), OK, "ok")
    check(pointd("check-config", str(ROOT / "config" / "sim.toml")), OK, "ok")
    check(pointd("analyze", str(files["rec"]), "--out", str(tmp / "report")), OK)
    assert (tmp / "report" / "report.md").is_file()


TOUR = [
    (["-h"], OK, "Commands:"),
    (["--help"], OK, "init"),
    (["--version"], OK, "pointd, version"),
    (["bogus"], BAD_INPUT, "No such command"),
    (["--log-level", "loud", "sim"], BAD_INPUT, "'loud' is not one of"),
    (["sim", "nosuch"], BAD_INPUT, "study3d"),
    (["sim", "landing", "--json"], OK, '"completed": true'),
    (["sim", "--config", "{tmp}/missing.toml"], BAD_INPUT, "cannot read"),
    (["sim", "--config", "{bad}"], BAD_INPUT, "robots[0].takeoff_height"),
    (["sim", "landing", "--record", "{rec}"], BAD_INPUT, "not overwriting"),
    (["check-config", "{bad}"], BAD_INPUT, "geofence"),
    (["check-config", "{typo}"], BAD_INPUT, "robots[0].max_speed"),
    (["check-config", "{tmp}/missing.toml"], BAD_INPUT, "cannot read"),
    (["run", "--config", "{bad}"], BAD_INPUT, "robots[0].takeoff_height"),
    (["run", "--config", "{tmp}/missing.toml"], BAD_INPUT, "cannot read"),
    (["scan", "--transport", "blue"], BAD_INPUT, "bumble:usb:0"),
    (["scan", "--timeout", "0.5", "--transport", "bumble:tcp-client:127.0.0.1:1"], FAILED,
     "reachable"),
    (["replay", "{junk}"], BAD_INPUT, "not an MCAP"),
    (["replay", "{tmp}/missing.mcap"], BAD_INPUT, "does not exist"),
    (["replay", "{rec}", "--speed", "5"], BAD_INPUT, "--speed 1"),
    (["replay", "{rec}", "--check"], OK, "replay check passed"),
    (["analyze", "{junk}", "--out", "{tmp}/out-junk"], BAD_INPUT, "junk.mcap"),
    (["layout", "--config", "{bad}"], BAD_INPUT, "takeoff_height"),
    (["layout", "--scenario", "identify"], OK, "/robot/"),
    (["init", "-y", "-o", "{tmp}/init.toml"], OK, "wrote"),
    (["init", "-y", "-o", "{tmp}/init.toml"], BAD_INPUT, "--force"),
    (["recover", "{junk}"], BAD_INPUT, "not an MCAP"),
    (["recover", "{rec}", "-o", "{tmp}/recovered.mcap"], OK, "messages"),
    (["dashboard", "--config", "{tmp}/missing.toml"], BAD_INPUT, "cannot read"),
]  # fmt: skip


def test_every_subcommand_is_in_the_tour() -> None:
    toured = {argv[0] for argv, _, _ in TOUR if not argv[0].startswith("-")}
    assert set(cli.commands) <= toured | {"run"}


@pytest.mark.parametrize(("argv", "want", "words"), TOUR, ids=[" ".join(a) for a, _, _ in TOUR])
def test_tour_without_a_daemon(files: dict, argv: list[str], want: int, words: str) -> None:
    args = [a.format(**{k: str(v) for k, v in files.items()}) for a in argv]
    check(pointd(*args, cwd=files["tmp"]), want, words)


@pytest.mark.parametrize("name", sorted(cli.commands))
def test_every_subcommand_has_short_help(name: str) -> None:
    check(pointd(name, "-h"), OK, "Usage:")


def test_tour_with_a_daemon(files: dict[str, Path], request: pytest.FixtureRequest) -> None:
    """`pointd run` on the simulated config (test_pointctl's daemon), then what a user does
    next to it; SIGTERM ends it with exit 0."""
    proc, endpoint, _ = request.getfixturevalue("daemon")
    tmp = files["tmp"]
    r = pointctl("--connect", endpoint, "status")
    assert r.returncode == 0 and "running" in r.stdout and "Traceback" not in r.stderr
    r = pointctl("--connect", endpoint, "status", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"]
    # a second daemon on the same endpoint: one line, exit 1, the first one unharmed
    cfg = tmp / "second.toml"
    cfg.write_text(
        SIM_TOML.replace(
            'listen = ["tcp/127.0.0.1:7448"]',
            f'listen = ["{endpoint}"]\n[bus.security]\nenabled = false',
        )
    )
    check(pointd("check-config", str(cfg)), OK, "ok")
    check(pointd("run", "--config", str(cfg), cwd=tmp, timeout=60), FAILED)
    assert proc.poll() is None
    check(pointd("sim", "landing"), OK)  # a simulation next to a daemon
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == OK
    r = pointctl("--connect", endpoint, "--timeout", "2", "status")
    assert r.returncode == 3 and "Traceback" not in r.stdout + r.stderr  # README: 3 not running
