"""The /scene messages built and encoded in a process of their own, off the daemon's loop.

Why: one scene of 10 users and 30 robots is about 4 ms of Python (entities, their trails, the
foxglove protobuf objects, the encoding) on a quiet machine and twice that on a busy one: the
longest thing on the event loop, on one tick in five. A thread would not help, since that work
holds the GIL. `SceneProcess` hands the worker the snapshot (a pickle of about 0.1 ms) and logs
the encoded `foxglove.SceneUpdate` the worker sends back, at the snapshot's log time, from a
reader on the loop. The worker keeps its own `SceneBuilder` (trails, localization rays), so the
pictures are the ones the loop would have drawn.

Frames on both pipes are a 4-byte little-endian length and a pickle: to the worker first
`(safety, bodies, trail_s)`, then `(t, ns, snapshot, setpoints, truth, markers)` per scene and
an empty frame at the end; from it `(ns, protobuf bytes)` per scene, or `(ns, error text)`
for a snapshot it could not draw (that scene is left out, with a warning, and the rest go on).
The worker ends on None or when its input closes (the daemon died).
"""

from __future__ import annotations

import asyncio
import logging
import os
import pickle
import selectors
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pointd.record.scene import SceneBuilder

log = logging.getLogger(__name__)

_LEN = struct.Struct("<I")
MAX_PENDING = 4
"""Scenes the worker may be behind before the next one is built on the loop: their snapshots
(about 12 KB each for 10 users and 30 robots) stay within the pipe's buffer, so handing one
over never waits for the worker."""
DRAIN_S = 2.0
"""How long closing waits for the scenes still in the worker (so the recording has them all)."""


class SceneProcess:
    """A worker process building the scene; `submit()` on the loop, `on_scene(ns, data)` back.

    `start(builder)` needs a running event loop; `submit` returns False when the caller must
    build this scene itself (the worker is not running, died, or is `MAX_PENDING` behind).
    """

    def __init__(self, on_scene: Callable[[int, bytes], None]) -> None:
        self.on_scene = on_scene
        self.proc: subprocess.Popen | None = None
        self.pending = 0
        self._buf = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def pid(self) -> int | None:
        """The worker's process id while it runs."""
        return None if self.proc is None else self.proc.pid

    def start(self, builder: SceneBuilder) -> None:
        """Start a worker drawing as `builder` does (its safety zones, bodies, trail length)."""
        self._loop = asyncio.get_running_loop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pointd.record.scene_worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            close_fds=True,
            start_new_session=True,  # a Ctrl-C in the daemon's terminal is the daemon's to handle
        )  # fmt: skip
        os.set_blocking(self.proc.stdout.fileno(), False)
        self._loop.add_reader(self.proc.stdout.fileno(), self._readable)
        self._send((builder.safety, builder.bodies, builder.trail_s))
        log.debug("scene worker %d started", self.proc.pid)

    def submit(
        self, t: float, ns: int, snap: Mapping, setpoints: Mapping, truth: Mapping,
        markers: Mapping,
    ) -> bool:  # fmt: skip
        """Hand one scene to the worker; False: build it yourself."""
        if self.proc is None or self.pending >= MAX_PENDING:
            return False
        try:
            self._send((t, ns, snap, dict(setpoints), dict(truth), dict(markers)))
        except (OSError, pickle.PicklingError, TypeError) as exc:
            self._lost(f"cannot hand it a scene ({type(exc).__name__}: {exc})")
            return False
        self.pending += 1
        return True

    def _send(self, obj: object) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write(_LEN.pack(len(data)) + data)
        self.proc.stdin.flush()

    def _readable(self) -> None:
        assert self.proc is not None
        try:
            chunk = os.read(self.proc.stdout.fileno(), 1 << 20)
        except BlockingIOError:
            return
        except OSError as exc:
            self._lost(f"read failed: {exc}")
            return
        if not chunk:
            self._lost("it exited")
            return
        self._buf += chunk
        self._frames()

    def _frames(self) -> None:
        while len(self._buf) >= _LEN.size:
            (n,) = _LEN.unpack_from(self._buf)
            if len(self._buf) < _LEN.size + n:
                return
            ns, data = pickle.loads(self._buf[_LEN.size : _LEN.size + n])
            del self._buf[: _LEN.size + n]
            self.pending -= 1
            if isinstance(data, str):  # the worker could not draw this one
                log.warning("scene at log time %d not drawn: %s", ns, data)
                continue
            self.on_scene(ns, data)

    def _lost(self, why: str) -> None:
        log.warning("scene worker stopped (%s); building the scene on the loop", why)
        self._stop_reading()
        proc, self.proc = self.proc, None
        if proc is not None:
            proc.kill()
            proc.wait()
        self.pending = 0

    def _stop_reading(self) -> None:
        if self.proc is not None and self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(self.proc.stdout.fileno())

    def close(self, timeout: float = DRAIN_S) -> None:
        """Log the scenes still in the worker (waiting at most `timeout`), then end it."""
        proc = self.proc
        if proc is None:
            return
        self._stop_reading()
        try:
            proc.stdin.write(_LEN.pack(0))  # an empty frame: the end
            proc.stdin.close()
        except OSError:
            pass
        with selectors.DefaultSelector() as sel:
            sel.register(proc.stdout, selectors.EVENT_READ)
            deadline = time.monotonic() + timeout
            while self.pending > 0:
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    log.warning("scene worker did not finish %d scene(s) in time", self.pending)
                    break
                try:
                    chunk = os.read(proc.stdout.fileno(), 1 << 20)
                except BlockingIOError:
                    continue
                if not chunk:
                    break
                self._buf += chunk
                self._frames()
        self.proc = None
        try:
            proc.wait(timeout=max(0.1, timeout))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _read_frame(src: IO[bytes]) -> Any:
    head = src.read(_LEN.size)
    if len(head) < _LEN.size:
        return None
    (n,) = _LEN.unpack(head)
    if n == 0:
        return None
    return pickle.loads(src.read(n))


def _yield_to_the_loop() -> None:
    """Never preempt the daemon: SCHED_BATCH (Linux) keeps a woken worker from taking the CPU
    from the loop that just woke it, and nice 5 gives it a smaller share when the CPUs are busy.

    Why: on a busy two-core machine the loop's write of a snapshot woke the worker, which then
    ran its 4 ms scene on the loop's CPU while the loop waited (handing a scene over took up
    to 10 ms)."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.nice(5)
    except OSError:
        pass


def serve(src: IO[bytes], dst: IO[bytes]) -> None:
    """The worker: read the builder, then scenes until the end; write each one encoded."""
    from pointd.record.scene import SceneBuilder, to_scene_update  # after the signals are set

    _yield_to_the_loop()
    setup = _read_frame(src)
    if setup is None:
        return
    safety, bodies, trail_s = setup
    builder = SceneBuilder(safety, bodies, trail_s)
    while (job := _read_frame(src)) is not None:
        t, ns, snap, setpoints, truth, markers = job
        builder.truth = truth
        builder.markers = markers
        try:
            out: bytes | str = to_scene_update(builder.update(t, snap, setpoints), ns / 1e9).encode()
        except Exception as exc:  # noqa: BLE001 - one bad snapshot costs its scene, not the rest
            out = f"{type(exc).__name__}: {exc}"
        data = pickle.dumps((ns, out), protocol=5)
        dst.write(_LEN.pack(len(data)) + data)
        dst.flush()


if __name__ == "__main__":
    # The worker ends when the daemon closes its input (or dies): a SIGTERM to the service's
    # whole control group, or a Ctrl-C, must not cut off the scenes the daemon still drains.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    serve(sys.stdin.buffer, sys.stdout.buffer)
