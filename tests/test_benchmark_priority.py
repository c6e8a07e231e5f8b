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


def test_the_daemon_gets_the_units_nice_when_allowed():
    got = _in_child(
        "import os; from benchmarks._priority import as_the_unit; n = as_the_unit();"
        "print(n, os.nice(0))"
    )
    reported, actual = map(int, got.split())
    assert reported == actual  # what it reports is what the process runs at
    if os.geteuid() == 0:
        assert actual == _priority.unit_nice()
    else:
        assert actual in (os.nice(0), _priority.unit_nice())


def test_the_hostile_client_does_not_inherit_the_daemons_priority():
    if os.geteuid() != 0:
        pytest.skip("raising a priority needs root or CAP_SYS_NICE")  # not counted as a pass
    got = _in_child("import os; from benchmarks._priority import as_a_user; os.nice(-5);"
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
