"""The Zenoh bus on loopback: state rate, events, liveliness, commands and their errors."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.engine import CommandError
from pointd.runtime.bus import Bus, dumps, key, parse_args, zenoh_config
from pointd.runtime.daemon import Supervisor
from pointd.runtime.sdnotify import Notifier
from pointd.runtime.wire import MAX_BUS_MESSAGE_BYTES, limit_intake
from tests.test_daemon import FakeImu, FakeRobot, make_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config("client", connect=[endpoint]))


def query(s: zenoh.Session, keyexpr: str, payload: str | bytes | None = None) -> list[dict]:
    """Blocking get (run it off the event loop); returns decoded replies, errors included."""
    out = []
    kw = {} if payload is None else {"payload": payload}
    for reply in s.get(keyexpr, timeout=2.0, **kw):
        sample = reply.ok if reply.ok is not None else reply.err
        body = json.loads(sample.payload.to_bytes())
        body["_err"] = reply.ok is None
        out.append(body)
    return out


@pytest.fixture
async def daemon():
    """A Supervisor with the bus on a free loopback port, running in this event loop."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = make_config(robots=2)
    bus = Bus("test", listen=[endpoint], state_hz=20.0)
    sup = Supervisor(
        cfg,
        imus={"alice": FakeImu("alice")},
        robots={"r0": FakeRobot("r0"), "r1": FakeRobot("r1")},
        observers=[bus],
        notifier=Notifier({}),
    )
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    for _ in range(100):
        await asyncio.sleep(0.01)
        if sup.running:
            break
    sess = await asyncio.to_thread(client, endpoint)
    yield sup, bus, sess, endpoint
    await asyncio.to_thread(sess.close)
    stop.set()
    assert await asyncio.wait_for(task, 10) == 0


async def test_state_is_published_at_least_10_hz_with_snapshot(daemon):
    sup, bus, sess, _ = daemon
    got: list[tuple[float, dict]] = []
    sub = sess.declare_subscriber(
        key("test", "state"),
        lambda s: got.append((time.monotonic(), json.loads(s.payload.to_bytes()))),
    )
    await asyncio.sleep(1.0)
    sub.undeclare()
    assert len(got) >= 15, len(got)  # 20 Hz configured, >= 10 Hz required
    times = [t for t, _ in got]
    assert max(b - a for a, b in zip(times, times[1:], strict=False)) < 0.15
    state = got[-1][1]
    assert set(state["users"]) == {"alice"} and set(state["robots"]) == {"r0", "r1"}
    assert state["users"]["alice"]["ray"] is not None
    assert state["daemon"]["node"] == "test" and state["daemon"]["ticks"] > 0


async def test_liveliness_token_and_status(daemon):
    _, _, sess, _ = daemon

    def alive():
        return [str(r.ok.key_expr) for r in sess.liveliness().get("pointd/*/alive", timeout=1.0)]

    assert await asyncio.to_thread(alive) == ["pointd/test/alive"]
    [reply] = await asyncio.to_thread(query, sess, key("test", "cmd", "status"))
    assert reply["ok"] is True and not reply["_err"]
    assert reply["result"]["daemon"]["users"] == ["alice"]
    assert reply["result"]["daemon"]["robots"] == ["r0", "r1"]


async def test_commands_act_and_emit_events(daemon):
    sup, _, sess, _ = daemon
    events: list[dict] = []
    sub = sess.declare_subscriber(
        key("test", "events"), lambda s: events.append(json.loads(s.payload.to_bytes()))
    )
    await asyncio.sleep(0.1)
    [reply] = await asyncio.to_thread(
        query, sess, key("test", "cmd", "takeoff"), json.dumps({"robot": "r1"})
    )
    assert reply["ok"] and reply["result"]["robot"] == "r1"
    await asyncio.sleep(0.3)
    sub.undeclare()
    assert sup.robots["r1"].calls[0] == ("takeoff", 1.0)
    assert not any(c[0] == "takeoff" for c in sup.robots["r0"].calls)
    cmd_events = [e for e in events if e["kind"] == "command"]
    assert cmd_events and cmd_events[0]["data"]["name"] == "takeoff"


@pytest.mark.parametrize(
    ("name", "payload", "why"),
    [
        ("fly_away", None, "unknown command 'fly_away'"),
        ("takeoff", b"{not json", "payload is not valid JSON"),
        ("takeoff", b"[1, 2]", "payload must be a JSON object"),
        ("takeoff", b'{"robot": "zeppelin"}', "unknown robot 'zeppelin'"),
        ("takeoff", b"", "argument 'robot' is required"),
        ("workspace", b'{"surface": 3}', "argument 'surface' (string) is required"),
    ],
)
async def test_bad_commands_get_error_replies_and_the_daemon_survives(daemon, name, payload, why):
    sup, _, sess, _ = daemon
    ticks = sup.ticks
    [reply] = await asyncio.to_thread(query, sess, key("test", "cmd", name), payload)
    assert reply["_err"] and reply["ok"] is False
    assert why in reply["error"], reply["error"]
    [status] = await asyncio.to_thread(query, sess, key("test", "cmd", "status"))
    assert status["ok"]
    await asyncio.sleep(0.05)
    assert sup.running and sup.ticks > ticks


async def test_nested_key_under_cmd_is_refused(daemon):
    _, _, sess, _ = daemon
    [reply] = await asyncio.to_thread(query, sess, key("test", "cmd", "status", "extra"))
    assert reply["_err"] and "unknown command 'status/extra'" in reply["error"]


def test_parse_args_and_dumps():
    assert parse_args(None) == {} and parse_args(b"") == {}
    assert parse_args(b'{"a": 1}') == {"a": 1}
    with pytest.raises(CommandError):
        parse_args(b"\xff\xfe")
    import numpy as np

    text = dumps({"v": np.array([1.0, 2.0]), "x": np.float64(0.5), "bad": float("nan")})
    assert json.loads(text) == {"v": [1.0, 2.0], "x": 0.5, "bad": None}


async def test_a_crashing_command_handler_is_an_error_reply_not_a_crash():
    from pointd.core.engine import Engine

    class Buggy(Engine):
        def command(self, name, args, t):
            if name == "land":
                raise KeyError("oops")
            return super().command(name, args, t)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = make_config()
    sup = Supervisor(
        cfg,
        imus={"alice": FakeImu("alice")},
        robots={"r0": FakeRobot("r0")},
        engine=Buggy(cfg.engine),
        observers=[Bus("test", listen=[endpoint])],
        notifier=Notifier({}),
    )
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await asyncio.sleep(0.1)
    sess = await asyncio.to_thread(client, endpoint)
    try:
        [reply] = await asyncio.to_thread(query, sess, key("test", "cmd", "land"))
        assert reply["_err"] and reply["error"] == "land failed: KeyError: 'oops'"
        [status] = await asyncio.to_thread(query, sess, key("test", "cmd", "status"))
        assert status["ok"] and sup.running
    finally:
        await asyncio.to_thread(sess.close)
        stop.set()
    assert await asyncio.wait_for(task, 10) == 0


@settings(max_examples=500, deadline=None)
@given(payload=st.one_of(st.binary(max_size=64), st.text(max_size=64).map(str.encode)))
def test_fuzzed_payloads_only_raise_command_error(payload):
    try:
        args = parse_args(payload)
    except CommandError as exc:
        assert str(exc)
    else:
        assert isinstance(args, dict)


async def test_bus_lays_its_settings_over_a_zenoh_config_file(tmp_path):
    # The file carries settings pointd does not manage (here a metadata tag); pointd's own
    # mode and endpoints still apply on top of it.
    base = tmp_path / "zenoh.json5"
    base.write_text('{ mode: "client", metadata: { name: "pointd-test" } }')
    cfg = zenoh_config("peer", listen=["tcp/127.0.0.1:0"], base_file=str(base))
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("metadata")) == {"name": "pointd-test"}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus("zfile", listen=[endpoint], zenoh_file=str(base))
    bus.open(lambda name, args: {"name": name}, asyncio.get_running_loop())
    try:
        sess = await asyncio.to_thread(client, endpoint)
        [reply] = await asyncio.to_thread(query, sess, key("zfile", "cmd", "status"))
        assert reply == {"schema": 1, "ok": True, "result": {"name": "status"}, "_err": False}
        await asyncio.to_thread(sess.close)
    finally:
        bus.close()


def test_the_intake_cap_applies_unless_the_config_file_sets_its_own(tmp_path):
    # The daemon's session reassembles at most MAX_BUS_MESSAGE_BYTES and takes nothing through
    # shared memory (which would hand it a 10 MB command past that cap); a value in the
    # operator's own Zenoh file is theirs to choose.
    capped = limit_intake(zenoh_config("peer"), MAX_BUS_MESSAGE_BYTES)
    assert json.loads(capped.get_json("transport/link/rx/max_message_size")) == MAX_BUS_MESSAGE_BYTES
    assert json.loads(capped.get_json("transport/shared_memory/enabled")) is False
    base = tmp_path / "zenoh.json5"
    base.write_text(
        "{ transport: { link: { rx: { max_message_size: 4194304 } }, shared_memory: { enabled: false } } }"
    )
    own = limit_intake(zenoh_config("peer", base_file=str(base)), MAX_BUS_MESSAGE_BYTES)
    assert json.loads(own.get_json("transport/link/rx/max_message_size")) == 4194304
