"""Where a benchmark's daemon process spends its CPU: py-spy samples by part, CPU per thread.

`Profiler(seconds)` attaches py-spy (a sampling profiler; it reads the interpreter's memory
from outside, so the profiled process runs at full speed, unlike cProfile's per-call hooks)
to this process for `seconds`, sampling the thread that holds the GIL (a thread blocked in
a socket read or a lock wait is not working, whatever its stack says), and sorts each sampled stack into the part of pointd that owns
its innermost project frame: a json.dumps called from the recorder counts as recording, a
numpy call from the core as engine. `thread_cpu()` reads each thread's CPU time from /proc, so
native threads that py-spy cannot see (Zenoh's, the Foxglove server's) are counted too.
"""

from __future__ import annotations

import collections
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: Parts of the daemon, first match wins, by a substring of the frame ("func (file:line)").
PARTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("simulators (not the daemon's)", ("pointd/sim/", "benchmarks/_loop_cost.py")),
    ("devices", ("benchmarks/_remote_sim.py", "drivers/", "pointd/sim/", "cflib/", "pymavlink/",
                 "bleak/", "bumble/", "tests/peers/")),
    ("engine", ("pointd/core/",)),
    ("runtime: bus", ("pointd/runtime/bus.py", "pointd/runtime/wire.py", "cryptography/")),
    ("runtime: live view", ("pointd/record/live.py", "pointd/record/wsproxy.py")),
    ("runtime: recording", ("pointd/record/", "foxglove/", "mcap/")),
    ("runtime: tick + dispatch", ("pointd/runtime/",)),
    ("runtime: event loop", ("asyncio/", "selectors.py")),
    ("benchmark probes", ("benchmarks/",)),
)  # fmt: skip
RATE_HZ = 250


def part_of(frames: list[str]) -> str:
    """The part owning a stack (innermost frame first that matches one)."""
    for frame in reversed(frames):
        for part, keys in PARTS:
            if any(k in frame for k in keys):
                return part
    return "other"


def summarize(raw: str, seconds: float, rate_hz: float = RATE_HZ, top: int = 12) -> dict:
    """Cores and share per part, and the hottest innermost frames, from py-spy's raw output."""
    parts: collections.Counter[str] = collections.Counter()
    leaves: collections.Counter[tuple[str, str]] = collections.Counter()
    for line in raw.splitlines():
        stack, _, n = line.rstrip().rpartition(" ")
        if not stack or not n.isdigit():
            continue
        frames = stack.split(";")
        part = part_of(frames)
        parts[part] += int(n)
        leaves[(part, frames[-1])] += int(n)
    total = sum(parts.values()) or 1
    return {
        "tool": f"py-spy record --gil --rate {rate_hz:g} --nonblocking (the thread holding the GIL)",
        "samples": total,
        "parts": {
            p: {"share": round(n / total, 3), "cores": round(n / rate_hz / seconds, 3)}
            for p, n in parts.most_common()
        },
        "hottest": [
            {"part": p, "frame": f, "share": round(n / total, 3)}
            for (p, f), n in leaves.most_common(top)
        ],
    }


class Profiler:
    """py-spy attached to this process for `seconds`; `result()` waits and summarizes."""

    def __init__(self, seconds: float, pid: int | None = None, rate_hz: float = RATE_HZ) -> None:
        exe = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
        self.seconds, self.rate_hz = seconds, rate_hz
        self.out = Path(tempfile.mkdtemp(prefix="pointd-prof-")) / "raw.txt"
        self.proc = subprocess.Popen(
            [exe, "record", "--pid", str(pid or os.getpid()), "--duration", str(int(seconds)),
             "--rate", str(int(rate_hz)), "--nonblocking", "--gil", "--format", "raw",
             "--output", str(self.out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip

    def result(self) -> dict:
        """The summary (or {"error": why} when py-spy could not attach)."""
        _, err = self.proc.communicate(timeout=self.seconds + 60)
        if self.proc.returncode != 0 or not self.out.exists():
            return {"error": f"py-spy failed: {err.strip().splitlines()[-1:] or ['?']}"}
        self.raw = self.out.read_text()
        return summarize(self.raw, int(self.seconds), self.rate_hz)


def thread_cpu(pid: int | None = None) -> dict[str, float]:
    """CPU seconds (user + system) per thread name of a process, threads of one name summed.

    In this process a Python thread is named by its `threading` name (less a trailing
    number: cflib's many "Thread-N" are summed), a native one (Zenoh's, Foxglove's) by its
    kernel name."""
    import threading

    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = collections.defaultdict(float)
    named = {}
    if pid is None:
        named = {t.native_id: t.name for t in threading.enumerate()}
    base = Path(f"/proc/{pid or os.getpid()}/task")
    for task in base.iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue  # the thread ended meanwhile
        name = named.get(int(task.name)) or stat[stat.index("(") + 1 : stat.rindex(")")]
        name = name.split(" (")[0]
        fields = stat.rpartition(")")[2].split()
        out[name.rstrip("0123456789-_ ") or name] += (int(fields[11]) + int(fields[12])) / tick
    return dict(out)
