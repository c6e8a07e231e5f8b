"""The benchmarks' CPU priorities: the daemon at its unit's Nice=, hardware stand-ins below it,
and the fleet benchmark's timing of the simulators it takes out of the daemon's CPU."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from benchmarks import _priority
from benchmarks.fleet import SimClock

ROOT = Path(__file__).resolve().parents[1]


def _in_child(code: str) -> str:
    """Run `code` in a fresh interpreter (priorities are per process) and return its stdout."""
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    return out.stdout.strip()


def _may_raise_priority() -> bool:
    """Whether a process here may lower its niceness (root with CAP_SYS_NICE, or the cap)."""
    code = "import os\ntry:\n    os.nice(-1)\n    print('yes')\nexcept OSError:\n    print('no')"
    return _in_child(code) == "yes"


def test_unit_nice_is_read_from_the_unit(tmp_path):
    assert _priority.unit_nice() == -5  # systemd/pointd.service
    unit = tmp_path / "x.service"
    unit.write_text("[Service]\nExecStart=/bin/true\n")
    assert _priority.unit_nice(unit) == 0
    unit.write_text("[Service]\nNice=7\n# Nice=-20 in a comment is not the setting\n")
    assert _priority.unit_nice(unit) == 7


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="SCHED_BATCH is Linux's")
def test_a_hardware_stand_in_runs_batch_at_nice_10():
    got = _in_child(
        "import os; from benchmarks._priority import as_hardware; as_hardware();"
        "print(os.sched_getscheduler(0) == os.SCHED_BATCH, os.nice(0))"
    )
    assert got == f"True {_priority.HARDWARE_NICE}"


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux's scheduler calls")
def test_the_controls_run_a_stand_in_as_a_user_or_as_it_is():
    code = ("import os; os.nice(3); os.environ['POINTD_BENCH_STAND_INS'] = {mode!r};"
            "from benchmarks._priority import as_hardware; as_hardware();"
            "print(os.sched_getscheduler(0) == os.SCHED_OTHER, os.nice(0))")  # fmt: skip
    assert _in_child(code.format(mode="inherit")) == "True 3"
    want = "True 0" if _may_raise_priority() else "True 3"  # from 3 down to 0 needs privilege
    assert _in_child(code.format(mode="user")) == want


def test_the_daemon_gets_the_units_nice_when_allowed():
    got = _in_child(
        "import os; from benchmarks._priority import as_the_unit; n = as_the_unit();"
        "print(n, os.nice(0))"
    )
    reported, actual = map(int, got.split())
    assert reported == actual  # what it reports is what the process runs at
    assert actual == (_priority.unit_nice() if _may_raise_priority() else os.nice(0))


def test_the_hostile_client_does_not_inherit_the_daemons_priority():
    if not _may_raise_priority():
        pytest.skip("starting the child at nice -5 needs CAP_SYS_NICE")
    got = _in_child("import os; from benchmarks._priority import as_a_user; os.nice(-5 - os.nice(0));"
                    "a = os.nice(0); as_a_user(); print(a, os.nice(0))")
    assert got == "-5 0"


def _burn(seconds: float) -> int:
    end = time.thread_time() + seconds
    n = 0
    while time.thread_time() < end:
        n += 1
    return n


def test_simclock_times_only_the_models_steps():
    person = SimpleNamespace(step=lambda t, seen: _burn(0.02) and ("sample", t))
    robot = SimpleNamespace(step=lambda t: _burn(0.03) and ("pose", t))
    remote = SimpleNamespace(robot=SimpleNamespace(step=None))  # not a model: left alone
    sup = SimpleNamespace(imus={"u": SimpleNamespace(person=person)},
                          robots={"r": SimpleNamespace(robot=robot), "x": remote})  # fmt: skip
    clock = SimClock.wrap(sup)
    assert person.step(1.0, None) == ("sample", 1.0)
    assert robot.step(2.0) == ("pose", 2.0)
    assert 0.05 <= clock.seconds < 0.5
    before = clock.seconds
    _burn(0.02)  # the daemon's own work is not the simulators'
    assert clock.seconds == before
    assert remote.robot.step is None


def test_the_loop_benchmark_says_why_a_user_lost_their_robot():
    from benchmarks import loop
    from pointd.core.engine import Event

    probe = loop.Probe({}, engine=None)
    probe.on_events([Event(1.0, "hold", {"user": "u0", "reason": "imu stale"})])
    assert probe.releases == []  # not measuring yet
    probe.measuring = True
    probe.on_events([
        Event(2.0, "hold", {"user": "u1", "robot": "r1", "reason": "imu stale"}),
        Event(2.0, "released", {"user": "u2", "robot": "r2", "reason": "robot link lost"}),
        Event(2.0, "imu_fresh", {"user": "u1"}),
        Event(2.0, "hold", {"robot": "r3", "reason": "link"}),  # a robot's, not a user's
    ])  # fmt: skip
    assert [(e["user"], e["reason"]) for e in probe.releases] == [
        ("u1", "imu stale"), ("u2", "robot link lost")]  # fmt: skip
    r = {"jitter_ms": {"p99": 1.0}, "users": 3, "releases": probe.releases,
         "users_at_end": {"u0": ("following", "r0"), "u1": ("ready", None),
                          "u2": ("ready", None)},
         "sample_to_setpoint_ms": {"p99": 1.0}, "hostile": None}  # fmt: skip
    (_, measured, met), *_ = [t for t in loop._targets("1x1", r) if "engaged" in t[0]]
    assert not met
    assert measured == "1 of 3; released: 1 x imu stale, 1 x robot link lost"


def test_the_machines_busy_and_stolen_shares():
    from benchmarks.loop import machine_cpu, machine_share

    a = [10, 0, 5, 100, 0, 0, 0, 0, 0, 0]
    b = [110, 0, 55, 900, 0, 0, 0, 50, 0, 0]  # 100 user, 50 system, 800 idle, 50 stolen
    assert machine_share(a, b) == {"busy_pct": 15.0, "steal_pct": 5.0}
    now = machine_cpu()
    assert len(now) >= 8 and all(x >= 0 for x in now)
    assert machine_share(now, now) == {"busy_pct": 0.0, "steal_pct": 0.0}
