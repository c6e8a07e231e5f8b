"""The systemd notify protocol, written directly on the NOTIFY_SOCKET datagram socket.

Why not a library: the protocol is one datagram of newline-separated `KEY=VALUE` lines, and
owning it lets the watchdog be driven from the 50 Hz tick itself (`Notifier.tick`), so a stalled
event loop stops the pings and systemd restarts the daemon. Abstract-namespace sockets
(`@name`) are supported. Without NOTIFY_SOCKET every call is a cheap no-op, so the daemon
behaves the same when started by hand.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


def _address(path: str) -> str | bytes:
    """Map a NOTIFY_SOCKET value to a socket address ('@' means the abstract namespace)."""
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


class Notifier:
    """Sends READY/STATUS/WATCHDOG/STOPPING to systemd; a no-op when not under systemd."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.socket_path: str | None = env.get("NOTIFY_SOCKET") or None
        self.watchdog_interval: float | None = None
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                value = int(usec)
            except ValueError:
                log.warning("ignoring bad WATCHDOG_USEC=%r", usec)
            else:
                if value > 0:
                    self.watchdog_interval = value / 2e6  # ping at half the timeout
        self._sock: socket.socket | None = None
        self._last_ping: float | None = None
        self._last_status: str | None = None
        self._failed = False
        self.sent = 0

    @property
    def enabled(self) -> bool:
        """True when a notify socket is configured."""
        return self.socket_path is not None

    def notify(self, *lines: str) -> bool:
        """Send one datagram with the given `KEY=VALUE` lines; never raises."""
        if self.socket_path is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(lines).encode(), _address(self.socket_path))
        except OSError as exc:
            if not self._failed:
                log.warning("systemd notify to %s failed: %s", self.socket_path, exc)
                self._failed = True
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (after devices are started), optionally with a status line."""
        lines = ["READY=1", f"MAINPID={os.getpid()}"]
        if status is not None:
            lines.append(f"STATUS={_one_line(status)}")
            self._last_status = _one_line(status)
        return self.notify(*lines)

    def status(self, text: str) -> bool:
        """STATUS=<one line>, sent only when it changed."""
        line = _one_line(text)
        if line == self._last_status:
            return False
        self._last_status = line
        return self.notify(f"STATUS={line}")

    def tick(self, t: float) -> bool:
        """Call from every successful tick: sends WATCHDOG=1 when half the timeout elapsed."""
        if self.watchdog_interval is None or self.socket_path is None:
            return False
        if self._last_ping is not None and t - self._last_ping < self.watchdog_interval:
            return False
        self._last_ping = t
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1 at the start of a clean shutdown."""
        lines = ["STOPPING=1"]
        if status is not None:
            lines.append(f"STATUS={_one_line(status)}")
        return self.notify(*lines)

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())
