"""pointd.client against a real daemon (`pointd run --config` of config/sim.toml on loopback).

The daemon runs as a subprocess; the client finds it by liveliness, decodes typed state and
events, commands over the local socket (which may command) and gets the daemon's true reply,
and over plain TCP (which may not) gets NoAnswer, not a fake success.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pointd.client import AsyncClient, Client, NoAnswer, NotRunning, TooLarge
from pointd.client.types import SchemaMismatch, State
from pointd.runtime.wire import MAX_COMMAND_BYTES
from tests.test_bus_schema import free_port, sim_config, wait_for

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("client")
    port = free_port()
    cfg = sim_config(tmp, port)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pointd", "run", "--config", str(cfg)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    endpoint = f"tcp/127.0.0.1:{port}"

    def up() -> bool:
        try:
            with Client(endpoint) as c:
                return bool(c.nodes())
        except NotRunning:
            return False

    try:
        wait_for(up, 60, "pointd run to come up")
        yield cfg, endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_nodes_state_and_a_true_command_reply(daemon):
    cfg, _ = daemon
    with Client.from_config(cfg) as c:
        assert c.endpoint.startswith("unixsock-stream/")
        node = c.node()
        s = c.state(timeout_s=5.0)
        assert isinstance(s, State) and s.node == node
        assert set(s.robots) == {"sim1", "sim2"} and s.robots["sim1"].flight_state == "landed"
        assert s.robots["sim2"].position_h is not None  # a frame is configured
        events = []
        sub = c.on_event(events.append)
        reply = c.command("takeoff", {"robot": "sim2"})
        assert reply.ok and reply.result["robot"] == "sim2"
        again = c.command("takeoff", {"robot": "sim2"})  # no longer landed: the daemon refuses
        assert not again.ok and "not landed" in again.error
        wait_for(
            lambda: c.state(5.0).robots["sim2"].flight_state != "landed", 20, "sim2 to take off"
        )
        wait_for(lambda: any(e.kind == "command" for e in events), 10, "the command event")
        sub.close()
        assert c.command("estop").ok


def test_oversized_arguments_are_refused_before_sending(daemon):
    """The daemon's session drops a command over its limit unanswered: the client says so at
    once instead of waiting for the deadline."""
    cfg, _ = daemon
    with Client.from_config(cfg) as c:
        big = {"robot": "sim1", "pad": "x" * (MAX_COMMAND_BYTES + 1)}
        t0 = time.monotonic()
        for send in (c.command, c.command_every):
            with pytest.raises(TooLarge, match=f"the daemon takes at most {MAX_COMMAND_BYTES}"):
                send("takeoff", big, deadline_s=5.0)
        assert time.monotonic() - t0 < 4.0  # not one deadline passed
        assert TooLarge("x").exit_code == 2


def test_tcp_reads_but_cannot_command(daemon):
    _, endpoint = daemon
    with Client(endpoint) as c:
        assert c.state(5.0).robots
        with pytest.raises(NoAnswer, match="did not answer 'estop'"):
            c.command("estop", deadline_s=1.0)


def test_nothing_listening_is_not_running():
    with pytest.raises(NotRunning, match="no pointd reachable"):
        Client(f"tcp/127.0.0.1:{free_port()}")


def test_another_major_version_is_refused():
    with pytest.raises(SchemaMismatch, match="upgrade"):
        State.from_json("n", {"schema": 99, "t": 0, "users": {}, "robots": {}, "localization": {}})


async def test_async_client_streams(daemon):
    _, endpoint = daemon
    async with await AsyncClient.open(endpoint) as c:
        assert await c.nodes()
        got = []
        async for s in c.states():
            got.append(s)
            if len(got) == 3:
                break
        assert got[2].t > got[0].t


def test_the_example_subscriber_prints_positions(daemon):
    _, endpoint = daemon
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, str(REPO / "examples" / "subscriber.py"), endpoint, "2"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert any(line.startswith("sim1=(") and "sim2=(" in line for line in lines), out.stdout
    assert time.monotonic() - t0 < 60
