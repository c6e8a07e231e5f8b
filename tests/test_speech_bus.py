"""`pointctl say` against `pointd run` (sim devices) over Zenoh on loopback, the daemon of
tests/test_pointctl.py (its own instance for this module): spoken commands select and land a
robot, take the pointing of the moment, and unknown phrases are refused with what was
understood and exit code 1."""

from __future__ import annotations

import json
import time

import pytest

from tests.peers import pointing_person
from tests.test_pointctl import pointctl, run_sim_daemon


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """The simulated daemon with its person pointing at the floor under sim1."""
    yield from run_sim_daemon(tmp_path_factory, pointing_person)


def _robot_state(endpoint: str, robot: str) -> str:
    r = pointctl("--connect", endpoint, "status", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["result"]["snapshot"]["robots"][robot]["state"]


def _wait_state(endpoint: str, robot: str, states: set[str], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while (state := _robot_state(endpoint, robot)) not in states:
        assert time.monotonic() < deadline, f"{robot} stayed {state}, expected {states}"
        time.sleep(0.2)


def test_unknown_phrase_is_refused_with_what_was_understood(daemon):  # noqa: F811
    _, endpoint, _ = daemon
    r = pointctl("--connect", endpoint, "say", "You", "and", "another", "banana")
    assert r.returncode == 1
    assert "understood 'you and another', then expected a whole number" in r.stderr
    assert "Traceback" not in r.stderr


def test_say_selects_by_number_and_by_pointing_then_lands(daemon):  # noqa: F811
    _, endpoint, _ = daemon
    assert pointctl("--connect", endpoint, "takeoff", "sim1").returncode == 0
    _wait_state(endpoint, "sim1", {"autonomous"})
    # sim.toml's person points at the floor under sim1: hovering 1 m up, it is outside the cone
    r = pointctl("--connect", endpoint, "--timeout", "5", "say", "You!")
    assert r.returncode == 1 and "no robot within 20 deg" in r.stderr and "nearest sim1" in r.stderr
    r = pointctl("--connect", endpoint, "--timeout", "5", "say", "Number 1!")
    assert r.returncode == 0, r.stderr
    assert '"selected": ["sim1"]' in r.stdout
    r = pointctl("--connect", endpoint, "say", "Land!", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["result"]["landing"] == ["sim1"]
    _wait_state(endpoint, "sim1", {"landing", "landed"})
    assert _robot_state(endpoint, "sim2") == "landed"  # the other robot was never told anything
