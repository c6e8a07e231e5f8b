"""A pan-tilt laser turret on a serial port (thesis 6.2): the pointed floor spot as a dot.

Protocol (ASCII lines, ``\\n``-terminated, 115200 8N1 by default; a hobby pan-tilt with two
servos, a laser diode and a microcontroller implements it in a few dozen lines):

  host -> turret                         turret -> host
  ``H``             hello                ``I <model> <version>`` then ``OK``
  ``A <pan> <tilt>`` aim, degrees with   ``OK``, or ``ERR <reason>`` (e.g. out of its range)
                    two decimals
  ``L 1`` / ``L 0`` laser on / off       ``OK``
  ``?``             status               ``S <pan> <tilt> <0|1>`` then ``OK``

Pan is counter-clockwise seen from above from the turret's zero, tilt positive up (0 is
the horizon); a floor dot always has a negative tilt. The turret answers every command
before the next is sent. Geofence, twice: the core never asks for a dot less than
`min_depression_deg` below the horizon (pointd.core.laser), and this driver refuses such an
aim again (laser off instead), so a bug upstream cannot sweep a beam across eyes. Aims are
latest-wins: while the turret is busy only the newest one waits.

`LaserTurrets` is the daemon observer: `start(supervisor)` registers it as the carrier of
`LaserAim` and keeps one connection per turret (reconnecting with backoff); `close()` turns
the lasers off. Needs only pyserial (a core dependency).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Mapping
from typing import Any

import serial

from pointd.core.laser import LaserAim, TurretSpec

log = logging.getLogger(__name__)

RECONNECT_S = (0.5, 1.0, 2.0, 5.0)


class TurretError(RuntimeError):
    """The turret refused a command or does not speak the protocol."""


class LaserTurret:
    """One turret on `port` (a device path or a pyserial URL)."""

    def __init__(self, spec: TurretSpec, port: str, baudrate: int = 115200, timeout_s: float = 0.5) -> None:
        self.spec = spec
        self.port, self.baudrate, self.timeout_s = port, baudrate, timeout_s
        self._ser: serial.SerialBase | None = None
        self._latest: LaserAim | None = None
        self._wake = asyncio.Event()
        self.model: str | None = None
        self.sent: list[LaserAim] = []  # what reached the turret and was acknowledged
        self.refused = 0  # aims this driver refused (outside the geofence)
        self.connected = asyncio.Event()
        self._lock = threading.Lock()  # one transaction at a time, also from close()

    # -- blocking serial I/O, run in a thread ------------------------------------------------

    def _open(self) -> None:
        self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=self.timeout_s)
        self._ser.reset_input_buffer()

    def _close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    def _transact(self, line: str) -> list[str]:
        """Send one command; the reply lines before OK. TurretError on ERR or silence."""
        with self._lock:
            return self._transact_locked(line)

    def _transact_locked(self, line: str) -> list[str]:
        if self._ser is None:
            raise TurretError("not connected")
        self._ser.write((line + "\n").encode("ascii"))
        self._ser.flush()
        out = []
        while True:
            raw = self._ser.readline()
            if not raw.endswith(b"\n"):
                raise TurretError(f"no answer to {line!r} within {self.timeout_s} s")
            reply = raw.decode("ascii", errors="replace").strip()
            if reply == "OK":
                return out
            if reply.startswith("ERR"):
                raise TurretError(f"turret refused {line!r}: {reply[3:].strip() or 'no reason'}")
            out.append(reply)

    def _hello(self) -> None:
        lines = self._transact("H")
        if not lines or not lines[0].startswith("I "):
            raise TurretError(f"not a pointd turret (hello answered {lines!r})")
        self.model = lines[0][2:]
        self._transact("L 0")

    def _apply(self, aim: LaserAim, was_on: bool) -> None:
        if aim.on:
            self._transact(f"A {aim.pan_deg:.2f} {aim.tilt_deg:.2f}")
            if not was_on:
                self._transact("L 1")
        elif was_on:
            self._transact("L 0")

    def status(self) -> tuple[float, float, bool]:
        """The turret's own report (pan, tilt, laser): blocking, for tests and tools."""
        line = self._transact("?")[0].split()
        return float(line[1]), float(line[2]), line[3] == "1"

    # -- async side -----------------------------------------------------------------------

    def safe(self, aim: LaserAim) -> bool:
        """The driver's own geofence check of an aim (laser-on aims only)."""
        if not aim.on:
            return True
        return (
            aim.tilt_deg <= -self.spec.min_depression_deg
            and abs(aim.pan_deg) <= self.spec.pan_limit_deg
            and aim.tilt_deg >= -90.0
        )

    def submit(self, aim: LaserAim) -> None:
        """Queue `aim` (latest wins); an aim outside the geofence becomes laser off."""
        if not self.safe(aim):
            self.refused += 1
            log.warning("laser %s: refusing %s (outside the geofence); laser off", self.spec.name, aim)
            aim = LaserAim(aim.turret, aim.pan_deg, aim.tilt_deg, False)
        self._latest = aim
        self._wake.set()

    async def run(self) -> None:
        """Connect, say hello, then carry out the newest aim whenever there is one; forever."""
        attempt = 0
        while True:
            on = False
            try:
                await asyncio.to_thread(self._open)
                await asyncio.to_thread(self._hello)
                log.info("laser %s: %s on %s", self.spec.name, self.model, self.port)
                self.connected.set()
                attempt = 0
                while True:
                    await self._wake.wait()
                    self._wake.clear()
                    aim, self._latest = self._latest, None
                    if aim is None:
                        continue
                    await asyncio.to_thread(self._apply, aim, on)
                    on = aim.on
                    self.sent.append(aim)
            except asyncio.CancelledError:
                raise
            except (OSError, serial.SerialException, TurretError) as exc:
                self.connected.clear()
                delay = RECONNECT_S[min(attempt, len(RECONNECT_S) - 1)]
                attempt += 1
                log.warning("laser %s on %s: %s; retrying in %.1f s", self.spec.name, self.port, exc, delay)
                await asyncio.to_thread(self._close)
                await asyncio.sleep(delay)

    def off(self) -> None:
        """Laser off now, blocking (best effort: at shutdown)."""
        if self._ser is not None:
            try:
                self._transact("L 0")
            except (OSError, serial.SerialException, TurretError) as exc:
                log.warning("laser %s: could not switch off: %s", self.spec.name, exc)


class LaserTurrets:
    """The daemon observer for every `[[turrets]]` entry (see module docstring)."""

    def __init__(self, turrets: Mapping[str, LaserTurret]) -> None:
        self.turrets = dict(turrets)
        self._tasks: list[asyncio.Task] = []

    @classmethod
    def from_config(cls, specs: tuple[TurretSpec, ...], raw: Mapping[str, Any]) -> LaserTurrets:
        """From the engine's turret specs and the raw `[[turrets]]` tables (port, baudrate)."""
        tables = {str(t["name"]): t for t in raw.get("turrets", [])}
        return cls(
            {
                s.name: LaserTurret(s, str(tables[s.name]["port"]), int(tables[s.name].get("baudrate", 115200)))
                for s in specs
            }
        )

    async def start(self, supervisor: Any) -> None:
        """Register as the carrier of LaserAim and connect every turret."""
        supervisor.extra_actions[LaserAim] = self.submit
        for name, t in self.turrets.items():
            self._tasks.append(asyncio.create_task(t.run(), name=f"laser:{name}"))

    def submit(self, aim: LaserAim) -> None:
        """Hand `aim` to its turret (unknown names are dropped)."""
        t = self.turrets.get(aim.turret)
        if t is not None:
            t.submit(aim)

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Not used."""

    def on_tick(self, t: float, snapshot: Any, actions: Any) -> None:
        """Not used: aims reach `submit` through the supervisor's dispatch."""

    def on_events(self, events: Any) -> None:
        """Not used."""

    def close(self) -> None:
        """Lasers off, connections stopped."""
        for task in self._tasks:
            task.cancel()
        for t in self.turrets.values():
            t.off()
