"""`pointctl say` against `pointd run` (sim devices) over Zenoh on loopback: a spoken command
with the pointing of the moment selects and lands a robot; an unknown phrase is refused with
what was understood and exit code 1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_bus import free_port
from tests.test_pointctl import pointctl

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """`pointd run` on config/sim.toml, the simulated person pointing where sim1 will hover."""
    tmp = tmp_path_factory.mktemp("pointd-say")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    text = (REPO / "config" / "sim.toml").read_text()
    text = text.replace(
        'listen = ["tcp/127.0.0.1:7448"]',
        f'listen = ["{endpoint}"]\n[bus.security]\nenabled = false',
    )
    text = text.replace("target = [2.0, 0.5, 0.0]", "target = [2.0, 0.5, 1.0]")
    assert "target = [2.0, 0.5, 1.0]" in text
    cfg = tmp / "sim.toml"
    cfg.write_text('node = "saynode"\n' + text)
    log = (tmp / "daemon.log").open("w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pointd", "run", "--config", str(cfg)],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=tmp,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        log.seek(0)
        if "running:" in log.read():
            break
        assert proc.poll() is None, "daemon exited early"
        time.sleep(0.05)
    else:
        raise AssertionError("daemon did not start")
    yield endpoint
    proc.send_signal(signal.SIGTERM)
    proc.wait(10)
    log.close()


def _robot_state(endpoint: str, robot: str) -> str:
    r = pointctl("--connect", endpoint, "status", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["result"]["snapshot"]["robots"][robot]["state"]


def _wait_state(endpoint: str, robot: str, states: set[str], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while (state := _robot_state(endpoint, robot)) not in states:
        assert time.monotonic() < deadline, f"{robot} stayed {state}, expected {states}"
        time.sleep(0.2)


def test_unknown_phrase_is_refused_with_what_was_understood(daemon):
    r = pointctl("--connect", daemon, "say", "You", "and", "another", "banana")
    assert r.returncode == 1
    assert "understood 'you and another', then expected a whole number" in r.stderr
    assert "Traceback" not in r.stderr


def test_say_you_then_land_over_zenoh(daemon):
    r = pointctl("--connect", daemon, "takeoff", "sim1")
    assert r.returncode == 0, r.stderr
    _wait_state(daemon, "sim1", {"autonomous"})
    r = pointctl("--connect", daemon, "--timeout", "5", "say", "You!")
    assert r.returncode == 0, r.stderr
    assert '"selected": ["sim1"]' in r.stdout
    r = pointctl("--connect", daemon, "say", "Land!", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["result"]["landing"] == ["sim1"]
    _wait_state(daemon, "sim1", {"landing", "landed"})
    assert _robot_state(daemon, "sim2") == "landed"  # the other robot was never told anything
