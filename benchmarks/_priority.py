"""CPU priorities for benchmark processes: the daemon as its unit runs it, stand-ins below it.

Why: a benchmark that simulates hardware on the machine under test lets the simulators take
the CPU from the daemon, which real wearables and drones never do. On a two-core machine a
UDP datagram from the daemon to a simulator process woke the simulator, which preempted the
daemon on its own CPU: callbacks of 0.4 ms CPU took 2-3 ms of wall time and the tick came
late. So the stand-ins for hardware (simulated devices, protocol peers) run at SCHED_BATCH
(Linux: a woken task does not preempt the one that woke it) and nice 10, and the daemon under
test at the niceness its systemd unit gives it (`Nice=` in systemd/pointd.service), when this
process may raise its priority (root or CAP_SYS_NICE); `unit_nice()` says what it got.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "pointd.service"
HARDWARE_NICE = 10
#: How the stand-ins run (the benchmarks' `--stand-ins`): "hardware" (the default, as above),
#: "user" (nice 0, the normal policy: like a dashboard on the same laptop that the daemon's
#: messages wake) or "inherit" (the daemon's own priority). The last two are the controls that
#: show what the stand-ins' priority changes.
STAND_INS_ENV = "POINTD_BENCH_STAND_INS"
STAND_INS = {
    "hardware": f"at nice {HARDWARE_NICE}, SCHED_BATCH",
    "user": "at nice 0",
    "inherit": "at the daemon's priority",
}


def unit_nice(unit: Path = UNIT) -> int:
    """The `Nice=` of the daemon's systemd unit (0 when it sets none)."""
    m = re.search(r"^Nice=(-?\d+)\s*$", unit.read_text(), re.MULTILINE)
    return int(m.group(1)) if m else 0


def as_the_unit() -> int:
    """Run this process at the unit's niceness if allowed; returns the niceness it runs at."""
    want = unit_nice()
    now = os.nice(0)
    try:
        return os.nice(want - now)
    except OSError:  # not allowed to raise priority: measured as it is, and reported so
        return now


def as_a_user() -> None:
    """Run this process (an attacker, a client) at nice 0, whatever it inherited (from below
    0 always; from above 0 only when allowed to raise its priority)."""
    try:
        os.nice(-os.nice(0))
    except OSError:
        pass


def as_hardware() -> None:
    """Run this process (a stand-in for hardware) so it never preempts the daemon."""
    mode = os.environ.get(STAND_INS_ENV, "hardware")
    if mode == "inherit":
        return
    if mode == "user":
        as_a_user()
        return
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.nice(HARDWARE_NICE - os.nice(0))
    except OSError:
        pass
