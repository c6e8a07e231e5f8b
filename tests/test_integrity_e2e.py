"""`pointd run` as a process, in its default security mode, against pointctl as a process.

Covers what only shows between processes: a stopped (SIGSTOP) daemon and --timeout, logs and
stop without systemd, the audit trail, a second daemon on the same socket, a recording cut by
SIGKILL, and a reader attacking every key (benchmarks.attack).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.test_bus import free_port

REPO = Path(__file__).resolve().parents[1]
NODE = "e2e"


@dataclass
class Proc:
    proc: subprocess.Popen
    tcp: str
    sock: Path
    log: Path
    env: dict[str, str]
    rec: Path

    def text(self) -> str:
        return self.log.read_text()

    def pointctl(self, *argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
        code = "from pointd.cli.pointctl import main; main()"
        return subprocess.run(
            [sys.executable, "-c", code, *argv],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=self.env,
            cwd=REPO,
        )


def start_daemon(tmp: Path, *, record: bool = False, name: str = "d") -> Proc:
    """`pointd run` on config/sim.toml with the default [bus.security], its socket under
    tmp/rt (RUNTIME_DIRECTORY), a free TCP port, recording into tmp/rec if `record`."""
    tcp = f"tcp/127.0.0.1:{free_port()}"
    text = (REPO / "config" / "sim.toml").read_text()
    text = text.replace('listen = ["tcp/127.0.0.1:7448"]', f'listen = ["{tcp}"]')
    if record:
        text = text.replace(
            "[recording]\nenabled = false", f'[recording]\nenabled = true\ndir = "{tmp}/rec"'
        )
    cfg = tmp / f"{name}.toml"
    cfg.write_text(f'node = "{NODE}"\n' + text)
    env = {**os.environ, "PYTHONPATH": str(REPO), "RUNTIME_DIRECTORY": str(tmp / "rt")}
    env.pop("POINTD_CONNECT", None)
    env.pop("INVOCATION_ID", None)
    log = tmp / f"{name}.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pointd", "run", "--config", str(cfg)],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        cwd=tmp,
        env=env,
    )
    return Proc(proc, tcp, tmp / "rt" / "pointd.sock", log, env, tmp / "rec")


def wait_running(d: Proc, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while "running:" not in d.text() or not d.sock.exists():
        assert d.proc.poll() is None, f"daemon exited early:\n{d.text()}"
        assert time.monotonic() < deadline, f"daemon did not start:\n{d.text()}"
        time.sleep(0.05)


def stop(d: Proc) -> None:
    if d.proc.poll() is None:
        os.kill(d.proc.pid, signal.SIGCONT)
        d.proc.send_signal(signal.SIGTERM)
        try:
            d.proc.wait(15)
        except subprocess.TimeoutExpired:
            d.proc.kill()
            d.proc.wait(5)


@pytest.fixture
def daemon(tmp_path) -> Iterator[Proc]:
    d = start_daemon(tmp_path)
    try:
        wait_running(d)
        yield d
    finally:
        stop(d)


# -- issue 19 item 7: a stopped daemon is "unknown" within --timeout ----------------------


def test_a_sigstopped_daemon_is_unknown_within_the_timeout(daemon):
    assert daemon.pointctl("status").returncode == 0
    os.kill(daemon.proc.pid, signal.SIGSTOP)
    try:
        for argv in (["status"], ["takeoff", "sim1"], ["estop"], ["watch", "--count", "1"]):
            t0 = time.monotonic()
            r = daemon.pointctl("--timeout", "0.5", *argv)
            took = time.monotonic() - t0
            assert r.returncode == 4 and "unknown" in r.stderr, (argv, r.stderr)
            assert "Traceback" not in r.stderr
            # python + zenoh start-up is most of it; Zenoh's own open timeout was 10 s
            assert took < 8.0, (argv, took)
    finally:
        os.kill(daemon.proc.pid, signal.SIGCONT)
    assert daemon.pointctl("status").returncode == 0


# -- issue 19 item 11: logs and stop without systemd; the audit trail ---------------------


def test_logs_audit_trail_and_stop_without_systemd(daemon):
    r = daemon.pointctl("--timeout", "3", "takeoff", "sim1")
    assert r.returncode == 0 and "takeoff: ok" in r.stdout, r.stderr
    r = daemon.pointctl("--timeout", "3", "estop", "sim2")
    assert r.returncode == 0 and f"estop {NODE}: ok" in r.stdout, r.stdout + r.stderr
    r = daemon.pointctl("logs", "-n", "200")
    assert r.returncode == 0, r.stderr
    assert "No journal files" not in r.stdout + r.stderr
    assert "running:" in r.stdout  # the daemon's start-up line
    assert "command takeoff from " in r.stdout and ": ok" in r.stdout
    assert "WARNING" in r.stdout and "EMERGENCY STOP: stopped sim2" in r.stdout
    # wait for sim1 to be in the air, then stop over the bus
    deadline = time.monotonic() + 20
    while "flying" not in daemon.pointctl("status").stdout:
        assert time.monotonic() < deadline, "sim1 never flew"
        time.sleep(0.2)
    r = daemon.pointctl("--timeout", "3", "stop")
    assert r.returncode == 0, r.stderr
    assert daemon.proc.wait(20) == 0
    log = daemon.text()
    assert "stopping with robots in the air: sim1" in log
    assert "left in the air: sim1" in log  # on_stop = hover in sim.toml


# -- issue 19 item 12: a second daemon says who is running ---------------------------------


def test_a_second_daemon_says_already_running_with_the_pid(daemon, tmp_path):
    second = start_daemon(tmp_path, name="second")
    try:
        assert second.proc.wait(60) != 0
    finally:
        stop(second)
    text = second.text()
    assert f"already running (pid {daemon.proc.pid})" in text, text
    assert "EAGAIN" not in text and "Traceback" not in text
    assert daemon.pointctl("status").returncode == 0  # the first one is untouched


# -- issue 18 item 9: a recording cut by SIGKILL --------------------------------------------


def test_a_recording_cut_by_sigkill_is_recovered_for_standard_readers(tmp_path):
    from mcap.reader import make_reader

    d = start_daemon(tmp_path, record=True)
    try:
        wait_running(d)
        deadline = time.monotonic() + 30
        while (
            not list(d.rec.glob("*.mcap")) or list(d.rec.glob("*.mcap"))[0].stat().st_size < 50_000
        ):
            assert time.monotonic() < deadline, "nothing recorded"
            time.sleep(0.1)
        time.sleep(1.5)  # past one flush window
        d.proc.kill()
        d.proc.wait(10)
    finally:
        stop(d)
    [killed] = d.rec.glob("*.mcap")
    with killed.open("rb") as fh, pytest.raises(Exception):  # noqa: B017 - any reader error
        sum(1 for _ in make_reader(fh).iter_messages())
    # the next start names it
    again = start_daemon(tmp_path, record=True, name="again")
    try:
        wait_running(again)
        assert "left unfinished" in again.text() and f"pointd recover {killed}" in again.text()
    finally:
        stop(again)
    r = subprocess.run(
        [sys.executable, "-m", "pointd", "recover", str(killed)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    fixed = killed.with_name(killed.stem + ".recovered.mcap")
    with fixed.open("rb") as fh:
        reader = make_reader(fh)
        topics = {}
        for _, channel, _ in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    assert topics.get("/tick", 0) > 50 and topics.get("/imu/alice/sample", 0) > 50, topics
    assert f"{sum(topics.values())} messages" in r.stdout


# -- issue 18, done-when: a reader attacking every key changes nothing ----------------------


def test_a_reader_attacking_every_key_changes_nothing_an_operator_sees(daemon, tmp_path):
    from benchmarks.attack import run
    from pointd.runtime.security import local_endpoint

    result = run(daemon.tcp, local_endpoint(daemon.sock), NODE)
    assert result["changed"] == [], result
    assert result["during"]["nodes"] == [NODE]
    assert result["during"]["signed_states"] > 10
