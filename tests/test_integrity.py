"""What operators see and say stays true (issue: integrity of the bus), in one process.

A real Supervisor (fake devices, real engine) with a real Bus on loopback TCP and its unix
command socket, in the default security mode; attackers are Zenoh sessions on the TCP endpoint
(readers), operators use the socket, as pointctl does. Each test names the finding it covers.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.cli.pointctl import EXIT_OK, EXIT_REFUSED, cli, format_result, render_state
from pointd.core.types import LinkState, LinkStatus
from pointd.runtime import security
from pointd.runtime.bus import Bus
from pointd.runtime.daemon import Supervisor
from pointd.runtime.devices import DeviceError
from pointd.runtime.sdnotify import Notifier
from pointd.runtime.security import SecurityConfig, client_config
from pointd.runtime.wire import CommandMeta, dumps, key
from tests.peers import wait_until
from tests.test_bus import free_port
from tests.test_daemon import FakeImu, FakeRobot, make_config

NODE = "test"


class ConnectingRobot(FakeRobot):
    """A robot whose link never gets past `connecting` (a Crazyflie still being scanned for)."""

    async def run(self, sink) -> None:
        self.sink = sink
        sink.on_link(LinkStatus(LinkState.CONNECTING, detail="radio scan"))
        sink.on_flight_state(self.flight)
        await asyncio.Event().wait()


class UnreachableRobot(FakeRobot):
    """Connected once, then the radio is gone: every command raises as a driver does."""

    async def run(self, sink) -> None:
        self.sink = sink
        sink.on_link(LinkStatus(LinkState.DISCONNECTED, detail="no ack"))
        sink.on_flight_state(self.flight)
        await asyncio.Event().wait()

    async def emergency_stop(self) -> None:
        self.calls.append(("estop",))
        raise DeviceError(f"{self.name}: not connected, cannot stop the motors")


@dataclass
class Rig:
    sup: Supervisor
    bus: Bus
    tcp: str
    local: str
    sock: Path


@pytest.fixture
async def rig(tmp_path, request) -> AsyncIterator[Rig]:
    kinds = getattr(request, "param", {"r0": FakeRobot, "r1": FakeRobot})
    enabled = True
    if "no_acl" in kinds:
        kinds = {k: v for k, v in kinds.items() if k != "no_acl"}
        enabled = False
    tcp = f"tcp/127.0.0.1:{free_port()}"
    sock = tmp_path / "rt" / "pointd.sock"
    sec = SecurityConfig(socket=str(sock), enabled=enabled)
    bus = Bus(NODE, listen=[tcp], security=sec, state_hz=20.0)
    sup = Supervisor(
        make_config(robots=len(kinds)),
        imus={"alice": FakeImu("alice")},
        robots={name: cls(name) for name, cls in kinds.items()},
        observers=[bus],
        notifier=Notifier({}),
    )
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    for _ in range(300):
        await asyncio.sleep(0.01)
        if sup.running:
            break
    local = security.local_endpoint(sock) if enabled else tcp
    yield Rig(sup, bus, tcp, local, sock)
    stop.set()
    assert await asyncio.wait_for(task, 15) == 0


def open_client(endpoint: str) -> zenoh.Session:
    return zenoh.open(client_config(endpoint))


async def pointctl(rig: Rig, *argv: str, timeout: float = 1.0) -> tuple[int, str]:
    """pointctl over the rig's command socket (or TCP without ACL); (exit code, all output)."""

    def run() -> tuple[int, str]:
        args = ["--connect", rig.local, "--timeout", str(timeout), *argv]
        r = CliRunner().invoke(cli, args)
        return r.exit_code, r.output + (
            repr(r.exception) if r.exit_code not in (0, 1, 3, 4) else ""
        )

    return await asyncio.to_thread(run)


def get(s: zenoh.Session, name: str, payload: bytes | str = b"", timeout: float = 2.0, **meta):
    """One command; the decoded reply body (with "_err")."""
    att = CommandMeta.here(meta.get("client_timeout", timeout)).encode()
    for reply in s.get(key(NODE, "cmd", name), payload=payload, attachment=att, timeout=timeout):
        sample = reply.ok if reply.ok is not None else reply.err
        body = json.loads(sample.payload.to_bytes())
        body["_err"] = reply.ok is None
        return body
    return None


# -- 1, 2: a reader cannot speak for a node; estop cannot be blocked ----------------------


async def test_a_reader_token_neither_blocks_estop_nor_shows_as_a_daemon(rig):
    evil = await asyncio.to_thread(open_client, rig.tcp)  # a read-only login
    tokens = [
        evil.liveliness().declare_token("pointd/evil/alive"),
        evil.liveliness().declare_token(key(NODE, "alive")),
    ]
    try:
        code, out = await pointctl(rig, "status")
        assert code == EXIT_OK and "several daemons" not in out, out
        code, out = await pointctl(rig, "estop")
        assert code == EXIT_OK, out
        assert f"estop {NODE}: ok" in out and "evil" not in out
        assert {c[0] for r in rig.sup.robots.values() for c in r.calls} >= {"estop"}
    finally:
        for t in tokens:
            t.undeclare()
        await asyncio.to_thread(evil.close)


@pytest.mark.parametrize("rig", [{"r0": FakeRobot, "no_acl": None}], indirect=True)
async def test_estop_without_access_control_still_stops_the_real_daemon(rig):
    """With `enabled = false` anyone may declare a token: estop goes to every queryable and
    names the node that did not answer instead of refusing."""
    evil = await asyncio.to_thread(open_client, rig.tcp)
    token = evil.liveliness().declare_token("pointd/evil/alive")
    try:
        code, out = await pointctl(rig, "estop")
    finally:
        token.undeclare()
        await asyncio.to_thread(evil.close)
    assert code == EXIT_REFUSED, out  # one node gave no answer: not "done"
    assert f"estop {NODE}: ok" in out and "estop evil: no answer" in out
    assert ("estop",) in rig.sup.robots["r0"].calls


async def test_forged_state_and_events_never_reach_an_operator(rig):
    op = await asyncio.to_thread(open_client, rig.local)
    evil = await asyncio.to_thread(open_client, rig.tcp)
    seen: list[bytes] = []
    subs = [
        op.declare_subscriber(key(NODE, k), lambda s: seen.append(s.payload.to_bytes()))
        for k in ("state", "events")
    ]
    try:
        forged_state = dumps({"t": 1.0, "robots": {"ghost": {"state": "following"}}})
        forged_event = dumps({"t": 1.0, "kind": "emergency_stop", "data": {"robot": "ghost"}})
        for _ in range(20):
            evil.put(key(NODE, "state"), forged_state)
            evil.put(key(NODE, "events"), forged_event)
            await asyncio.sleep(0.02)
        await wait_until(lambda: len(seen) > 5, 5.0, "the daemon's own state")
    finally:
        for sub in subs:
            sub.undeclare()
        await asyncio.to_thread(evil.close)
        await asyncio.to_thread(op.close)
    assert not any(b"ghost" in s for s in seen)


@pytest.mark.parametrize("rig", [{"r0": FakeRobot, "no_acl": None}], indirect=True)
async def test_watch_drops_unsigned_and_malformed_state_without_a_traceback(rig):
    """Even where the transport lets anyone publish (no access control), watch shows only
    what the daemon signed: forged, raw, list and wrongly typed samples are counted."""
    evil = await asyncio.to_thread(open_client, rig.tcp)
    stop = False

    def flood() -> None:
        junk = [
            b"\xff\xfe raw",
            b"[1, 2]",
            b'{"t": "x"}',
            dumps({"t": 1.0, "robots": {"ghost": {}}}),
        ]
        while not stop:
            for j in junk:
                evil.put(key(NODE, "state"), j)
            time.sleep(0.01)

    flooder = asyncio.create_task(asyncio.to_thread(flood))
    try:
        code, out = await pointctl(rig, "watch", "--count", "3", "--rate", "50", timeout=2.0)
    finally:
        stop = True
        await flooder
        await asyncio.to_thread(evil.close)
    assert code == EXIT_OK, out
    assert out.count("ROBOTS") == 3 and "ghost" not in out and "Traceback" not in out
    assert "samples dropped" in out


_json = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=20,
)
_state_keys = st.sampled_from(["t", "daemon", "users", "robots", "localization", "x"])


@settings(max_examples=300, deadline=None)
@given(state=st.dictionaries(_state_keys, _json, max_size=5))
def test_render_state_takes_any_json_object(state):
    assert render_state(state).startswith("pointd ")


_status_keys = st.sampled_from(["node", "pid", "users", "robots", "recording", "uptime_s", "x"])


@settings(max_examples=300, deadline=None)
@given(
    daemon=st.dictionaries(_status_keys, _json | st.fixed_dictionaries({"errors": _json})),
    snapshot=st.dictionaries(_state_keys, _json, max_size=4),
)
def test_status_text_takes_any_reply(daemon, snapshot):
    assert format_result("status", {"daemon": daemon, "snapshot": snapshot}).startswith("pointd ")


# -- 4, 6: bounded intake ----------------------------------------------------------------


async def test_a_deeply_nested_command_is_refused_and_not_executed(rig):
    s = await asyncio.to_thread(open_client, rig.local)
    try:
        nested = '{"robot": "r0", "extra": ' + "[" * 900 + "]" * 900 + "}"
        reply = await asyncio.to_thread(get, s, "takeoff", nested)
        assert reply["_err"] and "nests deeper" in reply["error"], reply
        big = b'{"robot": "r0", "pad": "' + b"x" * 60_000 + b'"}'  # one batch: not fragmented
        reply = await asyncio.to_thread(get, s, "takeoff", big)
        assert reply["_err"] and "more than the 16384 allowed" in reply["error"], reply
    finally:
        await asyncio.to_thread(s.close)
    assert not any(c[0] == "takeoff" for c in rig.sup.robots["r0"].calls)
    assert rig.sup.engine.core.robots["r0"].mode == "landed"


async def test_a_10_mb_command_is_dropped_inside_zenoh_and_every_link_stays_up(rig):
    """Past MAX_BUS_MESSAGE_BYTES Zenoh drops a command while reassembling it: the bus's
    callback never sees it (before, it was handed over whole, through shared memory), and the
    sender's link, other operators' and the fleet's are untouched."""
    attacker = await asyncio.to_thread(open_client, rig.local)
    operator = await asyncio.to_thread(open_client, rig.local)
    try:
        refused = rig.bus.commands_refused
        huge = b'{"robot": "r0", "pad": "' + b"x" * 10_000_000 + b'"}'

        def send_huge() -> list[bytes]:
            att = CommandMeta.here(3.0).encode()
            replies = attacker.get(key(NODE, "cmd", "takeoff"), payload=huge, attachment=att, timeout=3.0)
            return [(r.ok or r.err).payload.to_bytes() for r in replies]

        replies = await asyncio.to_thread(send_huge)
        # no answer from the daemon, only Zenoh's own timeout: it never reached the callback
        assert all(not r.startswith(b"{") for r in replies), replies
        assert rig.bus.commands_refused == refused
        # 64 KiB to 256 KiB: fragmented, reassembled, refused by the callback with a reason
        mid = b'{"robot": "r0", "pad": "' + b"x" * 200_000 + b'"}'
        reply = await asyncio.to_thread(get, attacker, "takeoff", mid)
        assert reply["_err"] and "more than the 16384 allowed" in reply["error"], reply
        assert rig.bus.commands_refused == refused + 1
        for s in (attacker, operator):  # the same session and another one still command
            reply = await asyncio.to_thread(get, s, "status")
            assert reply is not None and not reply["_err"], reply
            reply = await asyncio.to_thread(get, s, "estop")
            assert reply is not None and not reply["_err"], reply
    finally:
        await asyncio.to_thread(attacker.close)
        await asyncio.to_thread(operator.close)
    assert not any(c[0] == "takeoff" for c in rig.sup.robots["r0"].calls)
    assert sum(c[0] == "estop" for c in rig.sup.robots["r0"].calls) == 2


# -- 5: a command the client gave up on never runs later ----------------------------------


def late(s: zenoh.Session, name: str, payload: str):
    """A job for a thread: 0.3 s from now send `name`, waiting 1 s (the client's deadline)
    and up to 3 s for the reply."""

    def job() -> dict | None:
        time.sleep(0.3)
        return get(s, name, payload, 3.0, client_timeout=1.0)

    return job


async def test_a_command_that_expires_while_the_loop_stalls_is_dropped(rig):
    s = await asyncio.to_thread(open_client, rig.local)
    try:
        loop = asyncio.get_running_loop()
        # the client waits 1 s (its deadline); the reply may still come within 3 s
        fut = loop.run_in_executor(None, late(s, "takeoff", '{"robot": "r0"}'))
        time.sleep(2.0)  # the loop stalls for 2 s; the command arrives 0.3 s into it
        reply = await fut
        assert reply["_err"] and "expired" in reply["error"], reply
        assert "not executed" in reply["error"]
        await asyncio.sleep(0.3)  # the loop runs again: the command must not run now
        assert not any(c[0] == "takeoff" for c in rig.sup.robots["r0"].calls)
        # an estop is the exception: kept through the stall, carried out once the loop resumes
        fut = loop.run_in_executor(None, late(s, "estop", ""))
        time.sleep(2.0)
        reply = await fut
        assert reply["_err"] and "estop queued" in reply["error"], reply
        await wait_until(lambda: ("estop",) in rig.sup.robots["r0"].calls, 5.0, "late estop")
    finally:
        await asyncio.to_thread(s.close)
    assert rig.bus.commands_expired == 1


async def test_a_command_sent_past_its_deadline_is_dropped_on_arrival(rig):
    s = await asyncio.to_thread(open_client, rig.local)
    try:
        late = CommandMeta("tester", time.time() - 5.0, 1.0).encode()
        replies = list(
            s.get(key(NODE, "cmd", "takeoff"), payload='{"robot":"r0"}', attachment=late, timeout=2)
        )
        body = json.loads(replies[0].err.payload.to_bytes())
        assert "expired before it arrived" in body["error"]
    finally:
        await asyncio.to_thread(s.close)
    assert not any(c[0] == "takeoff" for c in rig.sup.robots["r0"].calls)


# -- 10: replies true of the device layer --------------------------------------------------


@pytest.mark.parametrize("rig", [{"r0": ConnectingRobot, "r1": UnreachableRobot}], indirect=True)
async def test_takeoff_while_connecting_and_estop_of_an_unreachable_robot_say_so(rig):
    code, out = await pointctl(rig, "takeoff", "r0")
    assert code == EXIT_REFUSED and "robot r0: connecting" in out, out
    code, out = await pointctl(rig, "takeoff", "r1")
    assert code == EXIT_REFUSED and "robot r1: not connected" in out, out
    assert rig.sup.engine.core.robots["r0"].mode == "landed"  # refused before the engine acted
    code, out = await pointctl(rig, "estop")
    assert code == EXIT_REFUSED, out
    assert "could not stop" in out and "r1 (not connected" in out, out
    code, out = await pointctl(rig, "estop", "--json")
    reply = json.loads(out)["replies"][NODE]
    assert reply["ok"] is False and reply["result"]["devices"]["r0"] == "done"
    assert reply["result"]["devices"]["r1"].startswith("not connected")


async def test_takeoff_reply_carries_the_device_layers_verdict(rig):
    rig.sup.robots["r1"].fail = ("takeoff",)
    code, out = await pointctl(rig, "takeoff", "r0")
    assert code == EXIT_OK and '"r0": "done"' in out, out
    code, out = await pointctl(rig, "takeoff", "r1")
    assert code == EXIT_REFUSED and "r1: refused: takeoff refused by the vehicle" in out, out


# -- 11: state at the configured rate; a failed recording in status ------------------------


def test_state_is_published_at_the_configured_rate_not_whole_ticks():
    class Pub:
        n = 0

        def put(self, data, attachment=None) -> None:
            Pub.n += 1

    bus = Bus("rate", state_hz=20.0)
    bus._session = object()  # publishing needs an open session; the publisher is a counter
    bus._state_pub = Pub()
    for k in range(50 * 10):  # 10 s of a 50 Hz tick
        bus.on_tick(k / 50.0, lambda: {"t": 0.0}, ())
    assert 199 <= Pub.n <= 201, Pub.n


class FailedRecorder:
    """An observer with the recorder's status attributes, after its file failed to open."""

    path = Path("/nonexistent/rec.mcap")
    active = False
    errors = ["open: PermissionError: [Errno 13] Permission denied"]

    def on_input(self, *a) -> None: ...
    def on_tick(self, *a) -> None: ...
    def on_events(self, *a) -> None: ...
    def close(self) -> None: ...


async def test_a_failed_recording_shows_in_status(rig):
    rig.sup.observers.append(FailedRecorder())
    code, out = await pointctl(rig, "status")
    assert code == EXIT_OK and "recording: FAILED: open: PermissionError" in out, out
    assert f"via:    {rig.local} (--connect" in out


# -- audit trail -------------------------------------------------------------------------


async def test_every_command_is_logged_with_who_what_and_result(rig, caplog):
    caplog.set_level("INFO", logger="pointd.runtime.bus")
    await pointctl(rig, "land", "r0")
    await pointctl(rig, "estop", "r1")
    lines = [(r.levelname, r.getMessage()) for r in caplog.records]
    who = CommandMeta.here(1.0).who.split(" pid ")[0]
    land = [m for lvl, m in lines if m.startswith("command land from ")]
    assert land and who in land[0] and "refused: robot r0 is landed" in land[0], lines
    assert any(lvl == "WARNING" and m.startswith("command estop from ") for lvl, m in lines)
    code, out = await pointctl(rig, "logs", "-n", "50")
    assert code == EXIT_OK and "EMERGENCY STOP: stopped r1" in out, out
