"""The bus is a public API: live messages match schemas/, docs/bus.md names every key.

A simulated session (`pointd sim study3d --config` with the bus on) publishes state and
events; a client subscribes and sends commands; every message must validate against the JSON
Schema of its kind. The schemas forbid unknown properties, so a message that changes shape
without a schema change fails here.
"""

from __future__ import annotations

import ast
import copy
import json
import re
import socket
import threading
import time
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator, ValidationError
from referencing import Registry, Resource

from pointd.client import Client
from pointd.core.engine import COMMANDS
from pointd.runtime.wire import DAEMON_COMMANDS, SCHEMA_VERSION
from pointd.sim.runner import run_with_config

REPO = Path(__file__).resolve().parents[1]
SCHEMAS = {
    p.name.split(".")[0]: json.loads(p.read_text())
    for p in (REPO / "schemas").glob("*.schema.json")
}
REGISTRY = Registry().with_resources(
    (s["$id"], Resource.from_contents(s)) for s in SCHEMAS.values()
)


def validator(kind: str) -> Draft202012Validator:
    return Draft202012Validator(SCHEMAS[kind], registry=REGISTRY)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_config(tmp: Path, port: int, security: str = "") -> Path:
    """config/sim.toml on a free port, its command socket in `tmp` (plus any `security` keys)."""
    text = (REPO / "config" / "sim.toml").read_text()
    assert "tcp/127.0.0.1:7448" in text
    cfg = tmp / "sim.toml"
    text = text.replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{port}")
    cfg.write_text(f'{text}\n[bus.security]\nsocket = "{tmp / "pointd.sock"}"\n{security}')
    return cfg


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """Messages of one simulated session: raw states, events and command replies."""
    port = free_port()
    cfg = sim_config(tmp_path_factory.mktemp("bus"), port)
    result: dict = {}
    runner = threading.Thread(
        target=lambda: result.update(
            run_with_config("study3d", str(cfg), 0, lambda line: None, time_limit_s=14.0, bus=True)
        ),
        daemon=True,
    )
    runner.start()
    client = None
    deadline = time.monotonic() + 30
    while client is None:
        try:
            client = Client.from_config(cfg, timeout_s=1.0)  # the local socket: may command
            if not client.nodes():
                client.close()
                client = None
        except Exception:
            client = None
        if client is None:
            assert time.monotonic() < deadline, "the simulated session never came up on the bus"
            time.sleep(0.2)
    states: list[dict] = []
    events: list[dict] = []
    client.on_raw("state", lambda node, m: states.append(m))
    client.on_raw("events", lambda node, m: events.append(m))
    wait_for(lambda: any(e["kind"] == "engaged" for e in events), 30, "the person to engage sim1")
    replies = {}
    for name, args in [
        ("status", {}),
        ("takeoff", {"robot": "sim2"}),  # already flying: refused
        ("fly_away", {}),
        ("estop", {}),
    ]:
        replies[name] = client.command(name, args, deadline_s=5.0).raw
    wait_for(lambda: any(e["kind"] == "emergency_stop" for e in events), 10, "the estop events")
    client.close()
    runner.join(60)
    return {"states": states, "events": events, "replies": replies}


def test_every_state_matches_the_schema(session):
    assert len(session["states"]) > 20
    v = validator("state")
    for msg in session["states"]:
        v.validate(msg)
    assert all(m["schema"] == SCHEMA_VERSION for m in session["states"])


def test_every_event_matches_the_schema_and_its_kind_is_described(session):
    v = validator("event")
    described = set(SCHEMAS["event"]["$defs"]["data"])
    seen = set()
    for msg in session["events"]:
        v.validate(msg)
        seen.add(msg["kind"])
    assert {"engaged", "command", "emergency_stop", "robot_state"} <= seen
    assert seen <= described, f"event kinds without a data schema: {sorted(seen - described)}"


def test_every_reply_matches_the_schema(session):
    v = validator("reply")
    r = session["replies"]
    for msg in r.values():
        v.validate(msg)
    assert r["status"]["ok"] and set(r["status"]["result"]["snapshot"]["robots"]) == {
        "sim1",
        "sim2",
    }
    assert not r["takeoff"]["ok"] and "not landed" in r["takeoff"]["error"]
    assert not r["fly_away"]["ok"] and "unknown command" in r["fly_away"]["error"]
    assert r["estop"]["ok"] and r["estop"]["result"]["robots"] == ["sim1", "sim2"]


def test_a_message_that_changes_shape_fails(session):
    """The schemas are strict: a new, renamed or retyped field is a schema change."""
    state = copy.deepcopy(session["states"][-1])
    robot = next(iter(state["robots"].values()))
    robot["altitude"] = 1.0
    with pytest.raises(ValidationError, match="altitude"):
        validator("state").validate(state)
    del robot["altitude"]
    robot["flight"] = robot.pop("flight_state")
    with pytest.raises(ValidationError):
        validator("state").validate(state)
    event = copy.deepcopy(next(e for e in session["events"] if e["kind"] == "engaged"))
    event["data"]["position"] = "here"
    with pytest.raises(ValidationError):
        validator("event").validate(event)
    with pytest.raises(ValidationError):
        validator("reply").validate({**session["replies"]["status"], "schema": SCHEMA_VERSION + 1})


# -- docs/bus.md lists every key ------------------------------------------------------------


def published_keys() -> set[str]:
    """Every key the code builds with wire.key(node, ...) or spells as 'pointd/*/...'.

    A variable part becomes `<its name>` (key(node, "user", user, "pose") is
    pointd/<node>/user/<user>/pose); wildcard patterns and keys whose first part is a variable
    are uses of keys found elsewhere; commands come from the command tables.
    """
    keys = set()
    for top in ("pointd", "drivers"):
        for path in (REPO / top).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "key":
                    parts = []
                    for a in node.args[1:]:
                        if isinstance(a, ast.Constant) and isinstance(a.value, str):
                            parts.append(a.value)
                        elif isinstance(a, ast.Name):
                            parts.append(f"<{a.id}>")
                        else:
                            parts.append(None)
                    if (
                        parts
                        and None not in parts
                        and not parts[0].startswith("<")
                        and parts[0] != "cmd"
                        and not {"*", "**"} & set(parts)
                    ):
                        keys.add("pointd/<node>/" + "/".join(parts))
                elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                    if re.fullmatch(r"pointd/\*/[a-z_/*]+", node.value):
                        keys.add(node.value.replace("pointd/*/", "pointd/<node>/"))
    keys |= {f"pointd/<node>/cmd/{name}" for name in (*COMMANDS, *DAEMON_COMMANDS)}
    return keys


def test_docs_list_every_key():
    doc = (REPO / "docs" / "bus.md").read_text()
    keys = published_keys()
    assert {
        "pointd/<node>/state",
        "pointd/<node>/events",
        "pointd/<node>/alive",
        "pointd/<node>/cmd/estop",
    } <= keys
    missing = sorted(k for k in keys if f"`{k}`" not in doc)
    assert missing == [], f"docs/bus.md does not list: {missing}"
    for name in SCHEMAS:
        assert f"schemas/{name}.schema.json" in doc
