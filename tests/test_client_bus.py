"""pointd.client against in-process daemons' buses (pointd.runtime.bus.Bus) on loopback.

What pointctl relies on the client for: an estop to every daemon in one query that names the
daemons that did not answer, replies read within bounds (a hostile replier gets a refusal, not
a success or a traceback), the signing key fetched again when a daemon restarts, the samples
it drops counted by why, and the errors' systemctl-like status and exit code.
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

from pointd.client import AsyncClient, Client, NoAnswer, NotRunning, Refused, SeveralNodes
from pointd.core.engine import CommandError
from pointd.runtime.bus import Bus, zenoh_config
from pointd.runtime.wire import MAX_STATE_BYTES, dumps, key, versioned
from tests.peers import wait_until
from tests.test_bus import free_port


class Router:
    """A bare Zenoh router on a free loopback port: daemons and clients meet there."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = zenoh.open(zenoh_config("router", listen=[self.endpoint]))

    def bus(self, node: str, handler, loop: asyncio.AbstractEventLoop) -> Bus:
        bus = Bus(node, mode="client", connect=[self.endpoint])
        bus.open(handler, loop)
        return bus

    def peer(self) -> zenoh.Session:
        return zenoh.open(zenoh_config("client", connect=[self.endpoint]))


@pytest.fixture
def router():
    r = Router()
    yield r
    r.session.close()


def _estop_ok(name: str, args: dict) -> dict:
    if name == "status":
        return {"daemon": {"node": "a"}}
    return {"devices": {"r0": "stopped"}}


def _estop_fails(name: str, args: dict) -> dict:
    exc = CommandError("r1 did not confirm the stop")
    exc.result = {"devices": {"r1": "no answer"}}  # what the device layer says it did
    raise exc


async def test_command_every_reaches_every_daemon_and_names_the_silent(router):
    loop = asyncio.get_running_loop()
    a = router.bus("a", _estop_ok, loop)
    b = router.bus("b", _estop_fails, loop)
    silent = router.peer()  # alive (a token) but serves nothing: must be named, not skipped
    token = silent.liveliness().declare_token(key("c", "alive"))
    c = await asyncio.to_thread(Client, router.endpoint, timeout_s=1.0)
    try:
        await wait_until(lambda: c.nodes() == ["a", "b", "c"], 10, "three daemons alive")
        with pytest.raises(SeveralNodes) as err:
            await asyncio.to_thread(c.node)
        assert err.value.nodes == ["a", "b", "c"] and err.value.exit_code == 4
        replies, no_answer = await asyncio.to_thread(c.command_every, "estop", deadline_s=2.0)
        assert sorted(replies) == ["a", "b"] and no_answer == ["c"]
        assert replies["a"].ok and replies["a"].result == {"devices": {"r0": "stopped"}}
        assert not replies["b"].ok and "did not confirm" in replies["b"].error
        assert replies["b"].result == {"devices": {"r1": "no answer"}}  # kept on a refusal
        assert replies["b"].raw["ok"] is False and replies["b"].raw["node"] == "b"
        only, none = await asyncio.to_thread(c.command_every, "estop", node="a", deadline_s=2.0)
        assert list(only) == ["a"] and none == []
        again, _ = await AsyncClient(c).command_every("estop", node="a", deadline_s=2.0)
        assert again["a"].ok
    finally:
        c.close()
        token.undeclare()
        silent.close()
        a.close()
        b.close()


@pytest.mark.parametrize(
    ("reply", "error"),
    [
        (("ok", b'"' + b"x" * (MAX_STATE_BYTES + 10) + b'"'), "undecodable reply"),
        (("ok", b"[1, 2]"), "undecodable reply"),
        (("ok", b"\xff not json"), "undecodable reply"),
        (("ok", dumps({"ok": True, "result": {}}).encode()), "schema None"),
        (("ok", dumps(versioned({"result": {}})).encode()), "reply without an ok field"),
        (("err", dumps(versioned({"ok": True, "result": {}})).encode()), "no reason given"),
    ],
)
async def test_a_hostile_reply_is_a_refusal_never_a_success(router, reply, error):
    kind, payload = reply
    peer = router.peer()

    def answer(q: zenoh.Query) -> None:
        if kind == "ok":
            q.reply(q.key_expr, payload)
        else:
            q.reply_err(payload)

    qbl = peer.declare_queryable(key("h", "cmd", "**"), answer)
    token = peer.liveliness().declare_token(key("h", "alive"))
    try:
        with Client(router.endpoint) as c:
            # the token reaches the router after its declaration returns (the queryable, declared
            # first on the same session, before it): asking at once can find no daemon alive
            await wait_until(lambda: c.nodes() == ["h"], 10, "the hostile daemon alive")
            r = c.command("status", deadline_s=5.0)
            assert not r.ok and error in r.error, r
            assert r.raw["ok"] is False
    finally:
        token.undeclare()
        qbl.undeclare()
        peer.close()


async def test_a_restarted_daemon_is_read_with_its_new_key_and_forgeries_are_counted(router):
    loop = asyncio.get_running_loop()

    def handler(name: str, args: dict) -> dict:
        return {"daemon": {"node": "n"}}

    stop = threading.Event()

    def publish(bus: Bus, gen: int, until: threading.Event) -> None:
        t = 0.0
        while not until.is_set() and not stop.is_set():
            t += 1.0
            bus.on_tick(t, lambda t=t: {"t": t, "gen": gen}, [])
            until.wait(0.02)

    first, first_done = router.bus("n", handler, loop), threading.Event()
    pub1 = threading.Thread(target=publish, args=(first, 1, first_done))
    pub1.start()
    forger = router.peer()
    c = await asyncio.to_thread(Client, router.endpoint, verify=True, node="n")
    got: list[dict] = []
    sub = await asyncio.to_thread(c.on_raw, "state", lambda n, m: got.append(m))
    second = None
    try:
        await wait_until(lambda: any(m["gen"] == 1 for m in got), 10, "the first daemon's state")
        for _ in range(5):
            forger.put(key("n", "state"), dumps(versioned({"t": 0, "gen": 666})))
        await wait_until(lambda: sub.dropped.get("unsigned", 0) >= 5, 10, "forgeries counted")
        first_done.set()
        await asyncio.to_thread(pub1.join)
        first.close()
        second = router.bus("n", handler, loop)  # a restart: a new signing key
        pub2 = threading.Thread(target=publish, args=(second, 2, stop))
        pub2.start()
        await wait_until(lambda: any(m["gen"] == 2 for m in got), 20, "the restarted state")
        assert sub.dropped.get("bad signature", 0) > 0  # read only after the key was fetched
        assert not any(m["gen"] == 666 for m in got)
        assert c.dropped == sub.dropped
    finally:
        stop.set()
        first_done.set()
        sub.close()
        c.close()
        forger.close()
        for bus in (first, second):
            if bus is not None:
                bus.close()


def test_no_socket_means_not_running_never_tcp(tmp_path, monkeypatch):
    """Without `connect` the client takes the local command socket or nothing: never the
    loopback TCP port, where whoever took it first would receive the commands."""
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "empty"))
    for name in ("POINTD_SOCKET", "XDG_RUNTIME_DIR"):
        monkeypatch.delenv(name, raising=False)
    if Path("/run/pointd/pointd.sock").exists():
        pytest.skip("a system pointd runs on this machine; its socket would be found")
    with pytest.raises(NotRunning, match="no command socket") as err:
        Client()
    assert err.value.exit_code == 3 and err.value.status == "not running"
    with pytest.raises(NotRunning, match="no socket at"):
        Client(f"unixsock-stream/{tmp_path / 'none.sock'}")


def test_a_listener_that_never_answers_is_no_answer_within_the_open_timeout():
    with socket.socket() as srv:  # accepts TCP connections, never speaks Zenoh
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        endpoint = f"tcp/127.0.0.1:{srv.getsockname()[1]}"
        began = time.monotonic()
        with pytest.raises(NoAnswer, match="did not open a session within 0.5 s") as err:
            Client(endpoint, open_timeout_s=0.5)
        assert time.monotonic() - began < 15  # bounded by the open timeout, not Zenoh's own
        assert err.value.exit_code == 4 and not isinstance(err.value, Refused)
