"""A pan-tilt laser turret on a pseudo-terminal speaking drivers/laser.py's protocol.

There is no vendor for this device: the protocol is ours (documented in drivers/laser.py)
and this peer implements the turret's side as firmware would: one reply per command, its own
mechanical range (pan +-175 deg, tilt -90..+20 deg: like most hobby pan-tilts it CAN point
above the horizon, which is why the host keeps a geofence), and a record of every position
and laser state it took, for the tests to check the beam never left the floor.
"""

from __future__ import annotations

import os
import select
import threading
import tty


class TurretPeer:
    """The turret end of a pty; `port` is the path the driver opens."""

    PAN_RANGE = 175.0
    TILT_RANGE = (-90.0, 20.0)

    def __init__(self, model: str = "pointd-turret 1") -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.model = model
        self.pan, self.tilt, self.laser = 0.0, 0.0, False
        self.history: list[tuple[float, float, bool]] = []  # after every A or L
        self.lines: list[str] = []
        self.mute = False  # True: stop answering (a hung turret)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def start(self) -> TurretPeer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _reply(self, *lines: str) -> None:
        os.write(self.master, "".join(f"{x}\n" for x in lines).encode())

    def _serve(self) -> None:
        buf = b""
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.decode("ascii", errors="replace").strip()
                if line and not self.mute:
                    self.lines.append(line)
                    self._handle(line)

    def _handle(self, line: str) -> None:
        parts = line.split()
        cmd = parts[0]
        if cmd == "H" and len(parts) == 1:
            self._reply(f"I {self.model}", "OK")
        elif cmd == "?" and len(parts) == 1:
            self._reply(f"S {self.pan:.2f} {self.tilt:.2f} {int(self.laser)}", "OK")
        elif cmd == "L" and len(parts) == 2 and parts[1] in ("0", "1"):
            self.laser = parts[1] == "1"
            self.history.append((self.pan, self.tilt, self.laser))
            self._reply("OK")
        elif cmd == "A" and len(parts) == 3:
            try:
                pan, tilt = float(parts[1]), float(parts[2])
            except ValueError:
                self._reply("ERR bad number")
                return
            if abs(pan) > self.PAN_RANGE or not self.TILT_RANGE[0] <= tilt <= self.TILT_RANGE[1]:
                self._reply("ERR out of range")
                return
            self.pan, self.tilt = pan, tilt
            self.history.append((self.pan, self.tilt, self.laser))
            self._reply("OK")
        else:
            self._reply("ERR unknown command")
