"""A field user's first day (issue 19): each finding as a test that fails on the old code."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pointd.cli.main import cli
from pointd.core.actions import Takeoff
from pointd.core.engine import CommandError, Engine, EngineConfig, RobotSpec, UserSpec
from pointd.core.pointing import BodyModel
from pointd.core.types import ButtonEvent, Sample
from pointd.record import analysis
from pointd.runtime.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]
SIM_TOML = ROOT / "config" / "sim.toml"


# -- 1. `pointd analyze` of a `pointd sim --config ... --record` recording ---------------------


def test_config_sim_recording_carries_targets_and_truth(tmp_path: Path) -> None:
    from pointd.sim.runner import run_with_config

    out = tmp_path / "cfg.mcap"
    run_with_config(
        "study3d", str(SIM_TOML), 0, lambda _line: None, time_limit_s=2.0, record=str(out)
    )
    data = analysis.load_session(out)
    assert set(data.targets) >= {"T1", "T2", "T3"}
    assert data.order[:3] == ("T1", "T2", "T3")
    assert data.tracks and all(t.source == "truth" for t in data.tracks.values())
    analysis.analyze_session(data)  # no KeyError


def test_clears_of_unrecorded_targets_are_no_crash() -> None:
    t = np.linspace(0.0, 10.0, 51)
    track = analysis.Track(t, np.zeros((51, 3)), "truth")
    data = analysis.SessionData(
        path="x.mcap",
        info={"task_hint": "study3d"},
        tracks={"cf1": track},
        events=[{"t": 1.0, "kind": "engaged", "data": {"robot": "cf1"}}],
        order=("T1", "T2"),
        result={"cleared": [{"target": "T1", "t": 2.0}, {"target": "T2", "t": 6.0}]},
    )
    res = analysis.analyze_session(data)
    assert res.segments == [] and "T1" in res.segmentation


# -- 2. heights, speeds and positions against the geofence and the vehicle ---------------------


def _write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


ROBOT_CF = """
[[robots]]
name = "cf1"
kind = "crazyflie"
uri = "radio://0/80/2M"
"""


@pytest.mark.parametrize(
    ("extra", "key", "words"),
    [
        ("[safety]\ngeofence_max = [5.0, 5.0, 2.5]\n" + ROBOT_CF + "takeoff_height = 10.0\n",
         "robots[0].takeoff_height", "geofence"),
        (ROBOT_CF + "takeoff_height = 2.2\nmax_height = 2.0\n",
         "robots[0].takeoff_height", "ceiling"),
        (ROBOT_CF + "frame = { x = 9.0, y = 0.0 }\n", "robots[0].frame", "outside the geofence"),
        (ROBOT_CF + "frame = { x = 0.5, y = 0.0 }\n", "robots[0].frame", "keep_out"),
        (ROBOT_CF + "frame = { x = 2.0, y = 0.0, z = 2.0 }\n", "robots[0].takeoff_height", "3 m"),
        (ROBOT_CF + "max_speed = -4.0\n", "robots[0].max_speed", "> 0"),
        ("[interaction]\nground_follow_height = 3.0\n", "interaction.ground_follow_height",
         "geofence"),
    ],
)  # fmt: skip
def test_check_config_refuses_what_the_fence_or_vehicle_forbids(
    tmp_path: Path, extra: str, key: str, words: str
) -> None:
    path = _write(tmp_path, extra)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value).startswith(key + ":") and words in str(err.value)
    res = CliRunner().invoke(cli, ["check-config", "--no-devices", str(path)])
    assert res.exit_code == 2 and key in res.output and "Traceback" not in res.output


def test_takeoff_above_the_ceiling_is_refused_at_run_time() -> None:
    """A robot whose frame, learnt at run time, puts its hover point above the fence."""
    body = BodyModel()
    cfg = EngineConfig(
        (UserSpec("u", body),),
        (RobotSpec("r", takeoff_height=1.0, frame=(2.0, 0.0, 2.0, 0.0)),),
    )
    engine = Engine(cfg)
    with pytest.raises(CommandError, match="geofence"):
        engine.command("takeoff", {"robot": "r"}, 0.0)
    assert not [a for a in engine.tick(0.02) if isinstance(a, Takeoff)]
    # the wearable's button does not fly it either
    engine.on_sample("u", Sample(0.03, (1.0, 0.0, 0.0, 0.0)))
    engine.on_button("u", ButtonEvent(0.03, True, 0))
    assert not [a for a in engine.tick(0.04) if isinstance(a, Takeoff)]
    kinds = [e.kind for e in engine.drain_events()]
    assert "takeoff_refused" in kinds and "refused" in kinds


# -- 3. Bluetooth failures: one line that says what is missing and what to do ------------------


def test_scan_without_bluetooth_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    import drivers.ble.base as base

    async def no_dbus(**_kw: object) -> list:
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setattr(base, "scan", no_dbus)
    res = CliRunner().invoke(cli, ["scan", "--timeout", "0.1"])
    assert res.exit_code == 1 and "Traceback" not in res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "systemctl start bluetooth" in lines[0]


def test_scan_bad_transport_is_a_usage_error() -> None:
    res = CliRunner().invoke(cli, ["scan", "--timeout", "0.1", "--transport", "blue"])
    assert res.exit_code == 2 and "bumble:usb:0" in res.output and "Traceback" not in res.output


def test_scan_unreachable_bumble_transport_is_one_line() -> None:
    res = CliRunner().invoke(
        cli, ["scan", "--timeout", "0.5", "--transport", "bumble:tcp-client:127.0.0.1:1"]
    )
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1 and "reachable" in res.output


def test_usb_error_names_the_dongle_and_the_fix() -> None:
    from drivers.ble.hints import ble_problem

    class USBErrorAccess(Exception):
        pass

    line = ble_problem(USBErrorAccess("LIBUSB_ERROR_ACCESS [-3]"), "bumble:usb:0")
    assert "bumble:usb:0" in line and "udev" in line


async def test_wearable_retry_says_what_is_missing() -> None:
    """The daemon's wearable keeps retrying, but each failure names the fix."""
    import asyncio

    from drivers.ble.metawear import create_imu
    from tests.peers import wait_until

    imu = create_imu(
        {"name": "alice", "kind": "metawear", "address": "C0:FF:EE:00:00:01",
         "transport": "bumble:tcp-client:127.0.0.1:1"}
    )  # fmt: skip
    details: list[str] = []

    class Sink:
        def on_sample(self, *_a: object) -> None: ...
        def on_button(self, *_a: object) -> None: ...
        def on_battery(self, *_a: object) -> None: ...
        def on_link(self, status: object) -> None:
            details.append(str(getattr(status, "detail", "")))

    task = asyncio.create_task(imu.run(Sink()))
    try:
        await wait_until(lambda: any("reachable" in d for d in details), 20.0, "a hint")
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


# -- 10. config errors keep the key path, generic typos are ours, "did you mean" ----------------


SIM_ROBOT = '[[robots]]\nname = "sim1"\nkind = "sim"\n'
CF_ROBOT = '[[robots]]\nname = "cf"\nkind = "crazyflie"\nuri = "radio://0/80/2M"\n'


@pytest.mark.parametrize(
    ("text", "start", "words"),
    [
        (SIM_ROBOT + 'odometry_sigma = "fast"\n', "robots[0].odometry_sigma:", "'fast'"),
        (SIM_ROBOT + "takeof_height = 1.0\n", "robots[0].takeof_height:", "did you mean takeoff_height?"),
        (CF_ROBOT + "takeof_height = 1.0\n", "robots[0].takeof_height:", "did you mean takeoff_height?"),
        (CF_ROBOT + "max_sped = 1.0\n", "robots[0].max_sped:", "did you mean max_speed?"),
        ("tick_hx = 5\n", "tick_hx:", "did you mean tick_hz?"),
        ("[safety]\ngeofence_mx = [1.0, 1.0, 2.0]\n", "safety.geofence_mx:", "did you mean geofence_max?"),
    ],
)  # fmt: skip
def test_config_errors_name_the_key_and_suggest(
    tmp_path: Path, text: str, start: str, words: str
) -> None:
    from pointd.runtime.config import build_devices

    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        build_devices(load_config(path))
    msg = str(err.value)
    assert msg.startswith(start) and words in msg, msg
    assert "driver refused the table" not in msg


# -- 8 and 16. replay: exact or refused, non-MCAP input, --check counts and verdict ------------


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from pointd.sim import scenarios
    from pointd.sim.runner import run_scenario

    path = tmp_path_factory.mktemp("rec") / "s.mcap"
    sc = scenarios.with_overrides(scenarios.study3d(), time_limit_s=6.0)
    run_scenario("study3d", scenario=sc, record=str(path))
    return path


def test_replay_at_another_speed_is_refused(short_recording: Path) -> None:
    res = CliRunner().invoke(cli, ["replay", str(short_recording), "--speed", "5"])
    assert res.exit_code == 2 and "--speed 1" in res.output and "Traceback" not in res.output


def test_replay_of_a_non_mcap_file_fails(tmp_path: Path) -> None:
    junk = _write(tmp_path, "not a recording\n", "junk.mcap")
    for extra in ([], ["--check"]):
        res = CliRunner().invoke(cli, ["replay", str(junk), *extra])
        assert res.exit_code == 2 and "not an MCAP" in res.output, res.output


def test_replay_check_prints_integer_counts_and_a_verdict(short_recording: Path) -> None:
    import json

    res = CliRunner().invoke(cli, ["replay", str(short_recording), "--check"])
    assert res.exit_code == 0, res.output
    body = res.output[res.output.index("{") : res.output.rindex("}") + 1]
    counts = json.loads(body)
    assert isinstance(counts["compared"], int) and isinstance(counts["mismatched"], int)
    assert "replay check passed" in res.output


# -- 13. battery: warn, refuse take-off, land at critical, per robot ---------------------------


def test_battery_low_warns_refuses_takeoff_and_critical_lands() -> None:
    from pointd.core.actions import Land
    from pointd.core.types import Battery
    from tests.test_interaction import FRAME, World, airborne_world

    w = World({"cf1": FRAME})
    w.engine.on_robot_battery("cf1", Battery(0.2))
    with pytest.raises(CommandError, match="battery at 20%"):
        w.engine.command("takeoff", {"robot": "cf1"}, w.t)
    w.step(None)
    assert [e.kind for e in w.events].count("battery_low") == 1
    w.run(0.5, None)
    assert [e.kind for e in w.events].count("battery_low") == 1  # once, not every tick
    w = airborne_world()
    assert w.state()["robots"]["cf1"]["state"] == "autonomous"
    w.engine.on_robot_battery("cf1", Battery(0.05))
    w.run(0.2, lambda w: w.robot_h("cf1"))
    assert w.of(Land) and "battery_critical" in [e.kind for e in w.events]
    # a wearable running low is announced too
    w.engine.on_imu_battery("alice", Battery(0.03))
    w.run(0.1, lambda w: w.robot_h("cf1"))
    assert any(e.kind == "battery_low" and e.data.get("user") == "alice" for e in w.events)


def test_battery_limits_are_configured_per_robot(tmp_path: Path) -> None:
    from pointd.runtime.config import build_devices

    text = SIM_ROBOT + "battery = { warn = 0.5, min_takeoff = 0.4, land = 0.2 }\n"
    config = load_config(_write(tmp_path, text))
    assert config.engine.robots[0].battery.min_takeoff == 0.4
    build_devices(config)  # the driver is not handed the runtime's battery table
    bad = SIM_ROBOT + "battery = { warn = 0.2, min_takeoff = 0.4 }\n"
    with pytest.raises(ConfigError, match=r"^robots\[0\]\.battery\.min_takeoff"):
        load_config(_write(tmp_path, bad, "bad.toml"))


# -- 5. emergency stop reset per robot, refused while airborne ----------------------------------


def test_reset_clears_one_robots_emergency_stop_on_the_ground_only() -> None:
    from pointd.core.actions import ResetEmergency
    from pointd.core.types import FlightState
    from tests.test_interaction import FRAME, World

    other = (FRAME[0], FRAME[1] + 2.0, FRAME[2], FRAME[3])
    w = World({"cf1": FRAME, "cf2": other})
    w.click()
    w.run(2.0, None)
    assert {r["state"] for r in w.state()["robots"].values()} == {"autonomous"}
    w.engine.command("estop", {}, w.t)
    w.step(None)
    with pytest.raises(CommandError, match="in the air"):  # still falling
        w.flight["cf1"] = FlightState.EMERGENCY
        w.engine.command("reset", {"robot": "cf1"}, w.t)
    w.run(3.0, None)  # both on the ground now
    for name in ("cf1", "cf2"):
        w.flight[name] = FlightState.EMERGENCY
    w.step(None)
    reply = w.engine.command("reset", {"robot": "cf1"}, w.t)
    assert reply["ok"] and reply["state"] == "landed"
    w.step(None)
    assert [a for a in w.actions if isinstance(a, ResetEmergency)] == [ResetEmergency("cf1")]
    states = {n: r["state"] for n, r in w.state()["robots"].items()}
    assert states == {"cf1": "landed", "cf2": "emergency"}
    # the vehicle still says emergency (e.g. a locked Crazyflie): no take-off yet
    with pytest.raises(CommandError, match="still reports an emergency stop"):
        w.engine.command("takeoff", {"robot": "cf1"}, w.t)
    w.flight["cf1"] = FlightState.LANDED
    w.step(None)
    w.engine.command("takeoff", {"robot": "cf1"}, w.t)
    with pytest.raises(CommandError, match="reset clears an emergency stop"):
        w.engine.command("reset", {"robot": "cf1"}, w.t)


async def test_sim_vehicle_recovers_only_on_the_ground() -> None:
    from pointd.core.types import FlightState
    from pointd.runtime.devices import DeviceError
    from pointd.sim.devices import create_robot

    now = [0.0]
    dev = create_robot({"name": "s", "kind": "sim"}, clock=lambda: now[0])

    def fly(seconds: float) -> None:
        for _ in range(int(seconds / 0.02)):
            now[0] += 0.02
            dev.robot.step(now[0])

    dev.robot.takeoff(now[0], 1.0)
    fly(4.0)
    assert dev.robot.true_position[2] > 0.5
    await dev.emergency_stop()
    with pytest.raises(DeviceError):
        await dev.reset_emergency()  # still falling
    fly(3.0)
    await dev.reset_emergency()
    assert dev.robot.flight_state == FlightState.LANDED


# -- 14 and 15. the `pointd` command itself -----------------------------------------------------


def _all_commands() -> list[list[str]]:
    return [[]] + [[name] for name in cli.commands]


def test_version_and_short_help() -> None:
    from importlib.metadata import version

    res = CliRunner().invoke(cli, ["--version"])
    assert res.exit_code == 0 and version("pointd") in res.output
    for cmd in _all_commands():
        res = CliRunner().invoke(cli, [*cmd, "-h"])
        assert res.exit_code == 0 and "Usage:" in res.output, cmd


def test_help_has_no_internal_tags_and_documents_config_and_scenarios() -> None:
    import re

    from pointd.sim.scenarios import SCENARIOS

    for cmd in _all_commands():
        text = CliRunner().invoke(cli, [*cmd, "--help"]).output
        prose = re.sub(r"\[ARGS\]\.\.\.|RECORDINGS\.\.\.", "", text)  # click's nargs marks
        assert not re.search(r"\(h\d+", text) and "..." not in prose, cmd
    for cmd in ("sim", "replay", "run"):
        text = CliRunner().invoke(cli, [cmd, "--help"]).output
        assert re.search(r"--config FILE\s+\S", text), cmd
    sim_help = CliRunner().invoke(cli, ["sim", "--help"]).output
    assert all(name in sim_help for name in SCENARIOS)
    assert "_POINTD_COMPLETE" in CliRunner().invoke(cli, ["--help"]).output


def test_log_level_is_validated() -> None:
    res = CliRunner().invoke(cli, ["--log-level", "loud", "check-config", str(SIM_TOML)])
    assert res.exit_code == 2 and "debug" in res.output and "Traceback" not in res.output


def test_default_config_path_system_then_user(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import pointd.cli.main as main

    env = {"HOME": "/home/x"}
    assert main.default_configs(env) == [
        Path("/etc/pointd/pointd.toml"),
        Path("/home/x/.config/pointd/pointd.toml"),
    ]
    assert main.default_configs({"XDG_CONFIG_HOME": "/c"})[1] == Path("/c/pointd/pointd.toml")
    system, user = tmp_path / "etc.toml", tmp_path / "user.toml"
    monkeypatch.setattr(main, "default_configs", lambda env=None: [system, user])
    res = CliRunner().invoke(cli, ["check-config", "--no-devices"])
    assert res.exit_code == 2 and "pointd init" in res.output and str(system) in res.output
    user.write_text(SIM_TOML.read_text())
    res = CliRunner().invoke(cli, ["check-config", "--no-devices"])
    assert res.exit_code == 0 and str(user) in res.output
    system.write_text(SIM_TOML.read_text())
    res = CliRunner().invoke(cli, ["check-config", "--no-devices"])
    assert res.exit_code == 0 and str(system) in res.output


def test_init_writes_a_config_check_config_accepts(tmp_path: Path) -> None:
    from pointd.cli.main import ROBOT_CHOICES, WEARABLE_CHOICES

    for robot in ROBOT_CHOICES:
        for wearable in WEARABLE_CHOICES:
            out = tmp_path / f"{robot}-{wearable}.toml"
            args = ["init", "-y", "--robot", robot, "--wearable", wearable, "-o", str(out)]
            res = CliRunner().invoke(cli, args)
            assert res.exit_code == 0, res.output
            assert CliRunner().invoke(cli, ["check-config", str(out)]).exit_code == 0, out
    res = CliRunner().invoke(cli, ["init", "-y", "-o", str(out)])
    assert res.exit_code == 2 and "--force" in res.output
    res = CliRunner().invoke(cli, ["init", "-y", "-o", str(out), "--user", "bad name"])
    assert res.exit_code == 2 and "users[0].name" in res.output


def test_init_detects_what_is_plugged_in(tmp_path: Path) -> None:
    from pointd.cli.main import detect_hardware

    usb = tmp_path / "sys" / "bus" / "usb" / "devices" / "1-2"
    usb.mkdir(parents=True)
    (usb / "idVendor").write_text("1915\n")
    (usb / "idProduct").write_text("7777\n")
    (tmp_path / "sys" / "class" / "bluetooth" / "hci0").mkdir(parents=True)
    (tmp_path / "dev").mkdir()
    (tmp_path / "dev" / "ttyACM0").write_text("")
    found = detect_hardware(tmp_path / "sys", tmp_path / "dev")
    assert found == {
        "crazyradio": True,
        "bluetooth": True,
        "serial": [str(tmp_path / "dev" / "ttyACM0")],
    }
    assert detect_hardware(tmp_path / "none", tmp_path / "none") == {
        "crazyradio": False, "bluetooth": False, "serial": []
    }  # fmt: skip


def test_sim_progress_is_printed_once_and_json_floats_are_short(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging
    import re

    from pointd.sim.runner import run_scenario

    lines: list[str] = []
    with caplog.at_level(logging.INFO):
        run_scenario("landing", progress=lines.append)
    logged = {r.getMessage() for r in caplog.records if r.levelno >= logging.INFO}
    assert lines and not logged & set(lines)
    countdown = [ln for ln in lines if "countdown" in ln]
    assert countdown and all(
        re.search(r"landing countdown (started|\d/3|cancelled)", ln) for ln in countdown
    )
    res = CliRunner().invoke(cli, ["sim", "landing", "--json"])
    body = res.output[res.output.index("\n{") :]
    assert '"summary"' in body and not re.search(r"\d\.\d{5,}", body)


def test_countdown_wording_is_the_same_in_study3d() -> None:
    import re

    from pointd.sim.runner import run_scenario

    lines: list[str] = []
    run_scenario("study3d", progress=lines.append)
    countdown = [ln for ln in lines if "countdown" in ln]
    assert countdown and all(
        re.search(r"landing countdown (started|\d/3|cancelled)", ln) for ln in countdown
    )


# -- 4. the live view: both subprotocols, real schemas, the address, a layout by name ----------


async def test_live_view_serves_both_subprotocols_with_a_schema_per_channel() -> None:
    import asyncio
    import json

    import websockets

    from pointd.record.live import LiveView

    view = LiveView(port=0)
    try:
        for topic in ("/tick", "/user/alice/ray", "/robot/cf1/state", "/events", "/custom/x"):
            view.telemetry.log(topic, 0.0, {"t": 0.0})
        for proto in ("foxglove.websocket.v1", "foxglove.sdk.v1"):
            async with websockets.connect(view.url, subprotocols=[proto]) as ws:
                assert ws.subprotocol == proto
                channels: dict[str, dict] = {}
                while len(channels) < 6:  # ours and /meta/session
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    if msg["op"] == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                names = {c["schemaName"] for c in channels.values()}
                assert len(names) == 6, names  # one schema per channel, none shared or empty
                for ch in channels.values():
                    assert ch["schemaEncoding"] == "jsonschema"
                    schema = json.loads(ch["schema"])
                    assert schema["type"] == "object" and "t" in schema["properties"]
                ray = json.loads(channels["/user/alice/ray"]["schema"])
                assert {"origin", "direction", "target"} <= set(ray["properties"])
                # and data flows through the relay
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": 1, "channelId": channels["/tick"]["id"]}]}))  # fmt: skip
                view.telemetry.log("/tick", 0.1, {"t": 0.1})
                while True:
                    frame = await asyncio.wait_for(ws.recv(), 10)
                    if isinstance(frame, bytes) and frame[0] == 1:
                        assert json.loads(frame[13:])["t"] == 0.1
                        break
    finally:
        view.close()


def test_live_view_on_a_taken_port_is_one_line() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        res = CliRunner().invoke(cli, ["sim", "landing", "--live", "--port", str(port)])
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert f"port {port}" in res.output and "--port" in res.output


def test_live_view_prints_its_address(capsys: pytest.CaptureFixture) -> None:
    from pointd.sim import scenarios
    from pointd.sim.runner import run_scenario

    lines: list[str] = []
    sc = scenarios.with_overrides(scenarios.landing(), time_limit_s=0.2)
    run_scenario("landing", scenario=sc, progress=lines.append, live_port=0)
    assert any(
        ln.startswith("live view: ws://127.0.0.1:") and "pointd layout" in ln for ln in lines
    )


def test_layout_follows_the_configured_names(tmp_path: Path) -> None:
    import json

    text = SIM_TOML.read_text().replace('"alice"', '"zoe"').replace('"sim2"', '"bob2"')
    path = _write(tmp_path, text)
    res = CliRunner().invoke(cli, ["layout", "--config", str(path)])
    assert res.exit_code == 0
    doc = json.loads(res.output)
    paths = [p["value"] for p in doc["configById"]["Plot!pointd-target"]["paths"]]
    assert any(p.startswith("/user/zoe/") for p in paths)
    assert any(p.startswith("/robot/bob2/") for p in paths) and not any("cf1" in p for p in paths)
    # the shipped layout is the one for config/sim.toml
    shipped = json.loads((ROOT / "config" / "foxglove-layout.json").read_text())
    fresh = CliRunner().invoke(cli, ["layout", "--config", str(SIM_TOML)])
    assert shipped == json.loads(fresh.output)
