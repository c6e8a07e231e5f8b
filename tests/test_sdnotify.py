"""The notify protocol on a real datagram socket (filesystem and abstract namespace)."""

from __future__ import annotations

import os
import socket

import pytest

from pointd.runtime.sdnotify import Notifier


def _receiver(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(1.0)
    return sock


def _drain(sock: socket.socket) -> list[str]:
    out = []
    sock.settimeout(0.05)
    try:
        while True:
            out.append(sock.recv(4096).decode())
    except TimeoutError:
        return out


@pytest.fixture
def receiver(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = _receiver(path)
    yield path, sock
    sock.close()


def test_ready_status_stopping(receiver):
    path, sock = receiver
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("2 users,\n1 robot")
    msg = sock.recv(4096).decode().split("\n")
    assert msg[0] == "READY=1"
    assert f"MAINPID={os.getpid()}" in msg
    assert "STATUS=2 users, 1 robot" in msg
    assert n.status("engaged: none")
    assert sock.recv(4096) == b"STATUS=engaged: none"
    assert not n.status("engaged:   none")  # unchanged after whitespace folding: not resent
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()


def test_watchdog_rate_follows_watchdog_usec(receiver):
    path, sock = receiver
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    assert n.watchdog_interval == pytest.approx(0.1)
    sent = [t / 100 for t in range(100) if n.tick(t / 100)]  # 1 s of 100 Hz ticks
    assert sent[0] == 0.0
    assert len(sent) == 10
    assert _drain(sock) == ["WATCHDOG=1"] * 10


def test_watchdog_for_another_pid_is_ignored(receiver):
    path, _ = receiver
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000", "WATCHDOG_PID": "1"})
    assert n.watchdog_interval is None
    assert not n.tick(0.0)


def test_abstract_namespace_socket():
    name = f"pointd-test-{os.getpid()}"
    sock = _receiver(b"\0" + name.encode())
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.notify("READY=1")
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_no_socket_is_a_noop_and_dead_socket_never_raises(tmp_path):
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.tick(0.0)
    dead = Notifier({"NOTIFY_SOCKET": str(tmp_path / "missing.sock"), "WATCHDOG_USEC": "1000"})
    assert not dead.ready()
    assert not dead.tick(1.0)
    assert dead.sent == 0


class _Listener:
    """Collects (monotonic time, datagram) from a notify socket on a thread."""

    def __init__(self, sock: socket.socket) -> None:
        import threading

        self.sock = sock
        self.got: list[tuple[float, str]] = []
        self.sock.settimeout(0.05)
        self._run = True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        import time

        while self._run:
            try:
                self.got.append((time.monotonic(), self.sock.recv(4096).decode()))
            except TimeoutError:
                continue
            except OSError:
                return

    def stop(self) -> None:
        self._run = False
        self._thread.join()


async def test_supervisor_pings_only_while_the_tick_runs(receiver):
    import asyncio
    import time

    from tests.test_daemon import make_supervisor

    path, sock = receiver
    listener = _Listener(sock)
    stalled: list[float] = []

    def on_tick(t, engine):
        if 0.3 < t - start < 0.35 and not stalled:  # block the event loop once, for 0.4 s
            stalled.append(time.monotonic())
            time.sleep(0.4)
            stalled.append(time.monotonic())

    class Stamped(Notifier):
        """The real notifier, also noting when each datagram was sent."""

        sent_at: list[tuple[float, str]] = []

        def notify(self, *lines: str) -> bool:
            self.sent_at.append((time.monotonic(), lines[0]))
            return super().notify(*lines)

    notifier = Stamped({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    sup = make_supervisor(notifier=notifier, on_tick=on_tick)
    stop = asyncio.Event()
    start = time.monotonic()
    asyncio.get_running_loop().call_later(0.9, stop.set)
    assert await sup.run(stop) == 0
    await asyncio.sleep(0.1)
    listener.stop()
    msgs = [m for _, m in listener.got]
    assert msgs[0].startswith("READY=1\n") and "STATUS=1 users, 1 robots" in msgs[0]
    assert msgs[-1].startswith("STOPPING=1")
    received = msgs.count("WATCHDOG=1")
    pings = [t for t, m in notifier.sent_at if m == "WATCHDOG=1"]
    assert received == len(pings)  # every ping really went over the socket
    assert 7 <= len(pings) <= 18  # every 50-60 ms (tick-quantized) over 0.9 s minus the stall
    inside = [t for t in pings if stalled[0] < t < stalled[1]]
    assert inside == []  # no ping while the loop was stalled
    gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    assert max(gaps) >= 0.39
    stop_t = next(t for t, m in notifier.sent_at if m.startswith("STOPPING=1"))
    assert all(t <= stop_t for t in pings)  # nothing after STOPPING


async def test_failing_tick_stops_the_watchdog(receiver):
    import asyncio

    from pointd.core.engine import Engine
    from tests.test_daemon import make_supervisor

    class Broken(Engine):
        def tick(self, t):
            raise RuntimeError("stuck state machine")

    path, sock = receiver
    sup = make_supervisor(
        engine_cls=Broken, notifier=Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    )
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(0.3, stop.set)
    assert await sup.run(stop) == 0
    msgs = _drain(sock)
    assert msgs[0].startswith("READY=1") and msgs[-1].startswith("STOPPING=1")
    assert "WATCHDOG=1" not in msgs  # systemd would restart this daemon
