"""Faults of the daemon itself: SIGKILL and restart mid-flight, a stalled process, a full disk.

Each test runs `pointd run --config` as a subprocess (the real CLI, the MAVLink driver and the
MCAP recorder) against the emulated MAVLink vehicle of tests/peers in this process, and
plays systemd where it matters (NOTIFY_SOCKET, the watchdog, the restart). In-process
watchdog and recorder faults are covered by test_sdnotify.py and test_recorder.py; these
add the whole-process versions.
"""

from __future__ import annotations

import os
import resource
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from pointd.record.recorder import read_recording
from tests.peers.mavlink_vehicle import MavlinkVehicle

REPO = Path(__file__).resolve().parents[1]

DRIVER = (
    "heartbeat_timeout = 1.6\nstale_timeout = 0.3\nconnect_timeout = 2.0\nack_timeout = 0.2\n"
    "command_retries = 2\ntakeoff_timeout = 5.0\nreconnect_max_s = 0.5\n"
)


def _config(tmp_path: Path, uri: str, rec_dir: Path, flush_s: float = 0.2) -> Path:
    text = f"""node = "faults"
on_stop = "hover"

[bus]
enabled = false

[recording]
dir = "{rec_dir}"
flush_s = {flush_s}

[[users]]
name = "alice"
[users.imu]
kind = "sim"

[[robots]]
name = "m1"
kind = "mavlink"
uri = "{uri}"
{DRIVER}[robots.frame]
x = 2.0
"""
    path = tmp_path / "pointd.toml"
    path.write_text(text)
    return path


def _flying_vehicle() -> MavlinkVehicle:
    """An ArduPilot vehicle already hovering 1.2 m up in GUIDED (its last GCS just died)."""
    v = MavlinkVehicle("ardupilot", gcs_timeout=10.0)
    v.armed = True
    v.mode = "GUIDED"
    v.landed_state = mav2.MAV_LANDED_STATE_IN_AIR
    v.position = [0.0, 0.0, -1.2]
    v.target = [0.0, 0.0, -1.2]
    v._last_gcs_hb = time.monotonic()
    return v.start()


def _daemon(config: Path, env: dict | None = None, **kw) -> subprocess.Popen:
    full = {k: v for k, v in os.environ.items() if not k.startswith(("NOTIFY_", "WATCHDOG_"))}
    full.update({"PYTHONUNBUFFERED": "1", **(env or {})})
    return subprocess.Popen(
        [sys.executable, "-m", "pointd", "--log-level", "info", "run", "--config", str(config)],
        cwd=REPO,
        env=full,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


def _wait(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _takeoffs(v: MavlinkVehicle) -> int:
    return sum(1 for cmd, _ in v.commands if cmd == mav2.MAV_CMD_NAV_TAKEOFF)


def _terminate(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    return out


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)


# ----------------------------------------------------------------------------- SIGKILL


@pytest.mark.timeout(90)
def test_sigkill_mid_flight_then_restart_takes_the_vehicle_over_in_hover(tmp_path: Path):
    vehicle = _flying_vehicle()
    procs: list[subprocess.Popen] = []
    try:
        first_dir, second_dir = tmp_path / "rec1", tmp_path / "rec2"
        procs.append(_daemon(_config(tmp_path, vehicle.uri, first_dir)))
        _wait(lambda: vehicle.setpoints_received > 20, 20, "the first daemon streaming")
        procs[0].send_signal(signal.SIGKILL)  # no shutdown, no hover/land: just gone
        procs[0].wait(timeout=10)
        killed_at = vehicle.setpoints_received
        time.sleep(0.5)
        assert vehicle.setpoints_received == killed_at  # nobody controls it now
        assert vehicle.armed and -vehicle.position[2] > 1.1  # still in the air
        # systemd restarts the daemon: it must find the vehicle airborne
        procs.append(_daemon(_config(tmp_path, vehicle.uri, second_dir)))
        _wait(lambda: vehicle.setpoints_received > killed_at + 20, 20, "the restart streaming")
        time.sleep(0.5)
        assert _takeoffs(vehicle) == 0  # never a takeoff: neither daemon assumed it landed
        assert vehicle.armed and vehicle.mode == "GUIDED"
        assert abs(-vehicle.position[2] - 1.2) < 0.1  # held where it was
        out = _terminate(procs[1])
        assert abs(-vehicle.position[2] - 1.2) < 0.1  # on_stop = hover: still up
    finally:
        for p in procs:
            _kill(p)
        vehicle.stop()
    assert "Traceback" not in out
    rec = read_recording(next(second_dir.glob("*.mcap")))
    events = [m.data for m in rec.messages if m.topic == "/events"]
    adopted = [e for e in events if e["kind"] == "airborne"]
    assert adopted and adopted[0]["data"]["adopted"] is True
    actions = [m.data["action"] for m in rec.messages if m.topic == "/actions"]
    assert "Hover" in actions and "Takeoff" not in actions
    assert not [e for e in events if e["kind"] == "action_failed"]
    killed = read_recording(next(first_dir.glob("*.mcap")))  # cut short by SIGKILL, readable
    assert any(m.topic == "/events" and m.data["kind"] == "airborne" for m in killed.messages)


# ----------------------------------------------------------------------------- watchdog


class _NotifySocket:
    """systemd's side of NOTIFY_SOCKET: a datagram socket in tmp_path."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.02)

    def drain(self) -> list[tuple[float, str]]:
        out = []
        while True:
            try:
                out.append((time.monotonic(), self.sock.recv(4096).decode()))
            except (TimeoutError, BlockingIOError):
                return out

    def close(self) -> None:
        self.sock.close()


@pytest.mark.timeout(90)
def test_a_stalled_daemon_stops_pinging_the_watchdog_and_is_restarted(tmp_path: Path):
    """systemd with WatchdogSec: no WATCHDOG=1 within the period -> kill and restart."""
    vehicle = MavlinkVehicle("ardupilot").start()
    notify = _NotifySocket(tmp_path / "notify.sock")
    env = {"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "300000"}
    cfg = _config(tmp_path, vehicle.uri, tmp_path / "rec")
    procs = [_daemon(cfg, env)]
    try:
        msgs: list[tuple[float, str]] = []
        _wait(lambda: msgs.extend(notify.drain()) or any("READY=1" in m for _, m in msgs), 20, "up")
        time.sleep(0.5)
        msgs.extend(notify.drain())
        pings = [t for t, m in msgs if m == "WATCHDOG=1"]
        assert len(pings) >= 3  # pinging at about half the watchdog period while it ticks
        procs[0].send_signal(signal.SIGSTOP)  # the loop stalls (the whole process here)
        stalled_at = time.monotonic()
        restarted = False
        while time.monotonic() - stalled_at < 3.0:  # the watchdog: 300 ms without a ping
            got = notify.drain()
            msgs.extend(got)
            last = max([t for t, m in msgs if m == "WATCHDOG=1"], default=stalled_at)
            if time.monotonic() - max(last, stalled_at) > 0.3:
                assert not [t for t, m in got if t > stalled_at + 0.05]  # silent while stalled
                procs[0].send_signal(signal.SIGABRT)  # WatchdogSignal=SIGABRT
                procs[0].send_signal(signal.SIGCONT)
                procs[0].wait(timeout=10)
                assert procs[0].returncode != 0  # a failure: Restart=on-failure applies
                procs.append(_daemon(cfg, env))
                restarted = True
                break
        assert restarted, "the watchdog never noticed"
        new: list[tuple[float, str]] = []
        _wait(
            lambda: new.extend(notify.drain()) or sum(m == "WATCHDOG=1" for _, m in new) >= 2,
            20,
            "the restarted daemon pinging",
        )
        assert any("READY=1" in m for _, m in new)
        _terminate(procs[1])
    finally:
        for p in procs:
            _kill(p)
        notify.close()
        vehicle.stop()


# ----------------------------------------------------------------------------- disk


def _limit_file_size(limit: int) -> Callable[[], None]:
    def preexec() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


@pytest.mark.timeout(90)
@pytest.mark.parametrize("fault", ["disk_full", "unwritable"])
def test_recording_failure_is_reported_and_the_flight_goes_on(tmp_path: Path, fault: str):
    vehicle = _flying_vehicle()
    rec_dir = tmp_path / "rec"
    kw = {}
    if fault == "disk_full":
        kw["preexec_fn"] = _limit_file_size(64 * 1024)  # the recording outgrows it in ~1 s
    else:
        blocker = tmp_path / "a-file"
        blocker.write_text("a file where the recordings folder should be")
        rec_dir = blocker / "rec"  # (root ignores permission bits: a file blocks for real)
    proc = _daemon(_config(tmp_path, vehicle.uri, rec_dir), **kw)
    try:
        _wait(lambda: vehicle.setpoints_received > 20, 20, "streaming")
        time.sleep(2.0)
        before = vehicle.setpoints_received
        time.sleep(1.0)
        assert vehicle.setpoints_received - before > 25  # still in control after the failure
        assert proc.poll() is None
        out = _terminate(proc)
    finally:
        _kill(proc)
        vehicle.stop()
    failed = [ln for ln in out.splitlines() if "recording failed" in ln]
    assert failed and "ERROR" in failed[0]
    if fault == "disk_full":  # foxglove reports the EFBIG as an MCAP I/O error
        assert "flush" in failed[0] or "write" in failed[0]
        assert sum(f.stat().st_size for f in rec_dir.glob("*.mcap")) <= 64 * 1024
    else:
        assert "open" in failed[0]
    assert "Traceback" not in out
    assert _takeoffs(vehicle) == 0
