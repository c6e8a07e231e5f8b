"""Two processes on loopback: `pointd run` (sim devices) as a subprocess, pointctl and Zenoh
clients from the test; pointctl's exit codes 0 running / 3 not running / 4 unknown."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from pointd.runtime.bus import key, zenoh_config
from tests.test_bus import free_port, query

REPO = Path(__file__).resolve().parents[1]


def pointctl(*args: str, timeout: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "from pointd.cli.pointctl import main; main()", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """`pointd run` on the simulated config, listening on a free port; SIGTERM at the end."""
    yield from run_sim_daemon(tmp_path_factory)


def run_sim_daemon(tmp_path_factory, patch=lambda text: text):
    """The `daemon` fixture's body; `patch` edits config/sim.toml's text first."""
    tmp = tmp_path_factory.mktemp("pointd")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    text = patch((REPO / "config" / "sim.toml").read_text())
    # Commands over plain TCP, as a daemon configured for network control takes them (the
    # secure default, commands only over the local socket, is covered by test_security.py).
    text = text.replace(
        'listen = ["tcp/127.0.0.1:7448"]',
        f'listen = ["{endpoint}"]\n[bus.security]\nenabled = false',
    )
    text = text.replace(
        "[recording]\nenabled = false", f'[recording]\nenabled = true\ndir = "{tmp}/rec"'
    )
    assert f"{tmp}/rec" in text
    cfg = tmp / "sim.toml"
    cfg.write_text('node = "simnode"\n' + text)
    log = (tmp / "daemon.log").open("w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pointd", "run", "--config", str(cfg)],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=tmp,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        log.seek(0)
        if "running:" in log.read():
            break
        assert proc.poll() is None, "daemon exited early"
        time.sleep(0.05)
    else:
        raise AssertionError("daemon did not start")
    yield proc, endpoint, tmp / "rec"
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    log.close()


def test_status_running_exit_0(daemon):
    _, endpoint, _ = daemon
    r = pointctl("--connect", endpoint, "status")
    assert r.returncode == 0, r.stderr
    assert "pointd simnode: running" in r.stdout
    assert "users:  alice (idle)" in r.stdout
    assert "robots: sim1 (landed, 100%), sim2 (landed, 100%)" in r.stdout
    r = pointctl("--connect", endpoint, "status", "--json")
    assert r.returncode == 0
    reply = json.loads(r.stdout)
    assert reply["ok"] and reply["result"]["daemon"]["node"] == "simnode"


def test_state_and_commands_between_processes(daemon):
    _, endpoint, _ = daemon
    s = zenoh.open(zenoh_config("client", connect=[endpoint]))
    try:
        got = []
        sub = s.declare_subscriber(
            key("simnode", "state"), lambda smp: got.append(json.loads(smp.payload.to_bytes()))
        )
        time.sleep(0.6)
        sub.undeclare()
        assert len(got) >= 6  # >= 10 Hz
        last = got[-1]
        assert set(last["robots"]) == {"sim1", "sim2"}
        assert last["robots"]["sim1"]["pose"] is not None  # sim robot telemetry flows
        assert last["users"]["alice"]["ray"] is not None  # sim person samples flow
        [bad] = query(s, key("simnode", "cmd", "takeoff"), b'{"robot": "nope"}')
        assert bad["_err"] and "unknown robot 'nope'" in bad["error"]
        [ok] = query(s, key("simnode", "cmd", "takeoff"), b'{"robot": "sim2"}')
        assert ok["ok"] and ok["result"]["robot"] == "sim2"
        deadline = time.monotonic() + 5
        flight = None
        while time.monotonic() < deadline:
            [st] = query(s, key("simnode", "cmd", "status"))
            flight = st["result"]["snapshot"]["robots"]["sim2"]["flight_state"]
            if flight == "flying":
                break
            time.sleep(0.1)
        assert flight == "flying"
    finally:
        s.close()


def test_pointctl_commands_and_refusals(daemon):
    _, endpoint, _ = daemon
    r = pointctl("--connect", endpoint, "land", "sim1")
    assert r.returncode == 1 and "land: refused" in r.stderr and "nothing to land" in r.stderr
    r = pointctl("--connect", endpoint, "workspace", "hplane", "--user", "alice")
    assert r.returncode == 1 and "user alice is not engaged" in r.stderr
    r = pointctl("--connect", endpoint, "call", "bogus")
    assert r.returncode == 1 and "unknown command 'bogus'" in r.stdout
    r = pointctl("--connect", endpoint, "--node", "other", "status")
    assert r.returncode == 3 and "'other' is not running" in r.stderr


def test_watch_renders_the_live_view(daemon):
    _, endpoint, _ = daemon
    r = pointctl("--connect", endpoint, "watch", "--count", "2")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("USERS") == 2 and "alice" in r.stdout and "sim2" in r.stdout


def test_status_not_running_exit_3():
    r = pointctl("--connect", f"tcp/127.0.0.1:{free_port()}", "status")
    assert r.returncode == 3 and "not running" in r.stderr


def test_status_reachable_without_daemon_exit_3():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    peer = zenoh.open(zenoh_config("peer", listen=[endpoint]))  # a bare router, no pointd
    try:
        r = pointctl("--connect", endpoint, "status")
    finally:
        peer.close()
    assert r.returncode == 3 and "no pointd is running" in r.stderr


def test_status_unknown_exit_4():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hung = zenoh.open(zenoh_config("peer", listen=[endpoint]))
    token = hung.liveliness().declare_token("pointd/hung/alive")  # alive, but never answers
    try:
        r = pointctl("--connect", endpoint, "--timeout", "0.5", "status")
    finally:
        token.undeclare()
        hung.close()
    assert r.returncode == 4 and "did not answer" in r.stderr


def test_invalid_config_exits_2_naming_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[robots]]\nname = "cf"\nkind = "crazyflie"\n')
    r = subprocess.run(
        [sys.executable, "-m", "pointd", "run", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=REPO,
    )
    assert r.returncode == 2 and "robots[0].uri: missing" in r.stderr


def test_sigterm_exit_0_last(daemon):
    proc, endpoint, rec_dir = daemon
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    assert pointctl("--connect", endpoint, "status").returncode == 3
    # the run was recorded (pointd.record.recorder, attached by `pointd run` when [recording] is on)
    files = list(rec_dir.glob("pointd-simnode-*.mcap"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    from pointd.record.recorder import read_recording

    topics = read_recording(str(files[0])).topics()
    assert topics.get("/tick", 0) > 100 and topics.get("/imu/alice/sample", 0) > 100
    assert topics.get("/robot/sim2/pose", 0) > 100


# -- the pointd CLI (in-process) ----------------------------------------------------------


def test_check_config_ok_and_bad(tmp_path):
    from click.testing import CliRunner

    from pointd.cli.main import cli

    runner = CliRunner()
    ok = runner.invoke(cli, ["check-config", str(REPO / "config" / "sim.toml")])
    assert ok.exit_code == 0 and "users: alice" in ok.output and "robots: sim1, sim2" in ok.output
    bad = tmp_path / "bad.toml"
    bad.write_text('tick_hz = 50\n[[users]]\nname = "a"\n[users.imu]\nkind = "sim"\narm = "up"\n')
    r = runner.invoke(cli, ["check-config", str(bad)])
    assert r.exit_code == 2 and "users[0].imu.arm: must be one of left, right" in r.output


def test_scan_prints_what_the_ble_scan_found(monkeypatch):
    from click.testing import CliRunner

    import drivers.ble.base
    from pointd.cli.main import cli

    seen = {}

    async def fake_scan(timeout=5.0, backend=None, on_progress=None):
        seen.update(timeout=timeout, backend=backend)
        on_progress(1.0, 2)
        return [
            drivers.ble.base.ScanResult("MetaWear", "C8:4B:00:00:00:01", -60, "metawear"),
            drivers.ble.base.ScanResult(None, "AA:BB:CC:DD:EE:FF", -90, None),
        ]

    monkeypatch.setattr(drivers.ble.base, "scan", fake_scan)
    r = CliRunner().invoke(cli, ["scan", "--timeout", "1.5", "--transport", "bumble:x"])
    assert r.exit_code == 0, r.output
    assert seen == {"timeout": 1.5, "backend": "bumble:x"}
    lines = r.output.strip().splitlines()
    assert lines[0].split() == ["C8:4B:00:00:00:01", "-60", "metawear", "MetaWear"]
    assert lines[1].split() == ["AA:BB:CC:DD:EE:FF", "-90", "-"]
    r = CliRunner().invoke(cli, ["scan", "--json"])
    assert json.loads(r.output)[0]["kind"] == "metawear"


def test_sim_passes_its_options_to_the_runner(monkeypatch):
    import types

    from click.testing import CliRunner

    from pointd.cli.main import cli

    calls = []
    fake = types.ModuleType("pointd.sim.runner")
    fake.run_cli = lambda *a, **kw: calls.append(a + (kw,)) or 0
    monkeypatch.setitem(sys.modules, "pointd.sim.runner", fake)
    r = CliRunner().invoke(cli, ["sim", "landing", "--json", "--seed", "7", "--record", "x.mcap"])
    assert r.exit_code == 0
    assert calls[0][:6] == ("landing", True, False, None, 7, "x.mcap")
    r = CliRunner().invoke(cli, ["sim"])
    assert calls[-1][:6] == ("study3d", False, False, None, 0, None)
    assert calls[-1][-1] == {"placement": None, "bus": False}
    r = CliRunner().invoke(cli, ["sim", "--placement", "1,2,0,90"])
    assert calls[-1][-1]["placement"] == pytest.approx((1.0, 2.0, 0.0, 1.5707963))
    r = CliRunner().invoke(cli, ["sim", "--config", "c.toml", "--bus"])
    assert calls[-1][3] == "c.toml" and calls[-1][-1]["bus"] is True


def test_pointctl_version_short_help_and_login_not_clashing_with_the_person():
    from click.testing import CliRunner

    from pointd.cli.pointctl import cli

    r = CliRunner().invoke(cli, ["--version"])
    assert r.exit_code == 0 and r.output.startswith("pointctl, version ")
    text = CliRunner().invoke(cli, ["-h"]).output
    assert "--login" in text and "\n  --user" not in text  # the login is not the person
    sub = CliRunner().invoke(cli, ["workspace", "-h"]).output
    assert "-u, --user" in sub


def test_watch_labels_frames_and_shows_uptime_not_the_monotonic_clock():
    from pointd.cli.pointctl import render_state

    text = render_state(
        {"t": 98765.4, "daemon": {"node": "lab", "uptime_s": 12.3},
         "users": {"a": {"target": [1, 2, 3]}}, "robots": {"cf1": {"pose": [1, 2, 3]}}}
    )  # fmt: skip
    assert "up 12 s" in text and "98765" not in text
    assert "target_H=(+1.00" in text and "pos_R=(+1.00" in text
