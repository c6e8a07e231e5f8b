"""Replay: the exact engine replay reproduces a recorded session; replay devices play it back."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pointd.cli.main import cli
from pointd.core.engine import Engine
from pointd.core.types import Led, Setpoint
from pointd.record.recorder import Recorder, Recording, read_recording
from pointd.record.replay import (
    ReplayImu,
    ReplayRobot,
    compare,
    recorded_rays,
    replay_engine,
    replay_session,
)
from pointd.runtime.devices import ImuSource, Robot
from tests.test_recorder import sim_recording  # noqa: F401 - the shared session fixture


@pytest.fixture
def recorded(request: pytest.FixtureRequest) -> tuple[dict, Recording]:
    """The shared recorded simulated session (engage, both workspaces, a cleared target)."""
    return request.getfixturevalue("sim_recording")


def test_exact_replay_reproduces_rays_and_targets(recorded: tuple[dict, Recording]) -> None:
    res, rec = recorded
    ticks = replay_engine(rec)
    assert len(ticks) == res["ticks"]
    worst = compare(rec, ticks)
    assert worst["compared"] == res["ticks"]
    assert worst["mismatched"] == 0
    assert worst["origin"] == worst["direction"] == worst["target"] == 0.0
    # the replayed engine went through the same flow, not just the same rays
    states = [tk.users["participant"]["state"] for tk in ticks]
    want = [r["state"] for r in recorded_rays(rec)["participant"]]
    assert states == want and "following" in states


def test_a_different_engine_does_not_reproduce_the_session(
    recorded: tuple[dict, Recording],
) -> None:
    _, rec = recorded
    config = rec.engine_config()
    user = config.users[0]
    body = replace(
        user.body,
        shoulder_height=user.body.shoulder_height + 0.1,
        arm_length=user.body.arm_length + 0.1,
    )
    engine = Engine(replace(config, users=(replace(user, body=body),)))
    worst = compare(rec, replay_engine(rec, engine))
    assert worst["origin"] == pytest.approx(0.1)
    assert worst["direction"] > 1e-3
    assert worst["target"] > 1e-2


def test_replay_devices_implement_the_device_protocols(recorded: tuple[dict, Recording]) -> None:
    _, rec = recorded
    assert isinstance(ReplayImu(rec, "participant"), ImuSource)
    assert isinstance(ReplayRobot(rec, "cf1"), Robot)


class _Sink:
    """Collects what a device delivers, with the loop time of each delivery."""

    def __init__(self) -> None:
        self.got: list[tuple[float, str, object]] = []

    def _add(self, kind: str, obj: object) -> None:
        self.got.append((asyncio.get_running_loop().time(), kind, obj))

    def on_sample(self, sample: object) -> None:
        self._add("sample", sample)

    def on_button(self, event: object) -> None:
        self._add("button", event)

    def on_pose(self, pose: object) -> None:
        self._add("pose", pose)

    def on_flight_state(self, state: object) -> None:
        self._add("flight_state", state)

    def on_link(self, status: object) -> None:
        self._add("link", status)

    def on_battery(self, battery: object) -> None:
        self._add("battery", battery)


def _window(rec: Recording, t0: float, t1: float) -> Recording:
    """The messages of `rec` with engine time in [t0, t1)."""
    msgs = [m for m in rec.messages if m.t is not None and t0 <= m.t < t1]
    return Recording(rec.path, msgs)


async def _play(device: object, sink: _Sink) -> None:
    task = asyncio.create_task(device.run(sink))
    await asyncio.wait_for(device.finished.wait(), 10)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def test_imu_replay_emits_recorded_samples_at_scaled_timing(
    recorded: tuple[dict, Recording],
) -> None:
    _, rec = recorded
    part = _window(rec, 4.0, 6.0)  # holds the second button press
    stamps = iter(range(10_000))
    imu = ReplayImu(part, "participant", speed=4.0, clock=lambda: float(next(stamps)))
    sink = _Sink()
    await _play(imu, sink)
    samples = [(lt, obj) for lt, kind, obj in sink.got if kind == "sample"]
    want = [m.data for m in part.iter(["/imu/participant/sample"])]
    assert [list(s.q) for _, s in samples] == [w["q"] for w in want]
    assert any(kind == "button" for _, kind, _ in sink.got)
    # re-stamped on the runtime clock, in order
    times = [obj.t for _, kind, obj in sink.got]
    assert times == sorted(times) and times[0] == 0.0
    # 2 s of recording at speed 4: about 0.5 s of playing, evenly spaced
    span = samples[-1][0] - samples[0][0]
    assert span == pytest.approx((want[-1]["t"] - want[0]["t"]) / 4.0, abs=0.06)
    assert np.median(np.diff([lt for lt, _ in samples])) == pytest.approx(0.02 / 4.0, abs=0.003)


async def test_robot_replay_emits_poses_and_accepts_commands(
    recorded: tuple[dict, Recording],
) -> None:
    _, rec = recorded
    part = _window(rec, 0.0, 1.0)
    robot = ReplayRobot(part, "cf1", speed=10.0)
    sink = _Sink()
    await _play(robot, sink)
    poses = [obj for _, kind, obj in sink.got if kind == "pose"]
    want = [m.data["position"] for m in part.iter(["/robot/cf1/pose"])]
    assert [list(p.position) for p in poses] == want
    assert "flight_state" in {kind for _, kind, _ in sink.got}
    robot.send_setpoint(Setpoint(0.0, (1.0, 2.0, 3.0)))
    await robot.set_led(Led((255, 0, 0)))
    await robot.takeoff(1.0)
    assert [verb for _, verb, _ in robot.commands] == ["setpoint", "led", "takeoff"]


async def test_replay_through_the_supervisor_feeds_the_engine_the_same_samples(
    recorded: tuple[dict, Recording], tmp_path: Path
) -> None:
    _, rec = recorded
    part = _window(rec, 0.0, 3.0)
    part.messages.insert(0, rec.first("/meta/session"))
    src = tmp_path / "part.mcap"
    _write(part, src)
    out = Recorder(tmp_path / "again.mcap", engine_config=rec.engine_config())
    assert await asyncio.wait_for(replay_session(str(src), speed=3.0, observers=[out]), 20) == 0
    again = read_recording(tmp_path / "again.mcap")
    # the replayed engine saw the recorded orientations: each of its rays is a recorded ray
    original = {tuple(r["direction"]) for r in recorded_rays(part)["participant"]}
    replayed = [r["direction"] for r in recorded_rays(again)["participant"] if r["direction"]]
    assert len(replayed) > 30
    assert all(tuple(d) in original for d in replayed)
    assert again.topics()["/imu/participant/sample"] == len(
        part.by_topic("/imu/participant/sample")
    )


def _write(rec: Recording, path: Path) -> None:
    """Write the JSON messages of `rec` to a new MCAP file on their topics."""
    import foxglove

    ctx = foxglove.Context()
    writer = foxglove.open_mcap(path, context=ctx)
    channels: dict[str, foxglove.Channel] = {}
    for m in rec.messages:
        if m.encoding != "json":
            continue
        ch = channels.get(m.topic) or channels.setdefault(
            m.topic, foxglove.Channel(m.topic, message_encoding="json", context=ctx)
        )
        ch.log(m.data, log_time=m.log_time)
    writer.close()


def test_cli_check_replays_exactly(recorded: tuple[dict, Recording]) -> None:
    _, rec = recorded
    result = CliRunner().invoke(cli, ["replay", rec.path, "--check"])
    assert result.exit_code == 0, result.output
    assert '"mismatched": 0' in result.output


def test_cli_refuses_a_bad_speed(recorded: tuple[dict, Recording]) -> None:
    result = CliRunner().invoke(cli, ["replay", recorded[1].path, "--speed", "0"])
    assert result.exit_code == 2


def _robot_states(rec: Recording, robot: str) -> list[str]:
    """The replayed engine's state of `robot` at every recorded tick."""
    out: list[str] = []
    replay_engine(rec, on_tick=lambda t, e: out.append(e.snapshot(t)["robots"][robot]["state"]))
    return out


def test_commands_are_replayed_from_their_events_when_not_tapped(tmp_path: Path) -> None:
    from pointd.sim import scenarios
    from pointd.sim.runner import run_scenario

    # the landing study's supervisor takes off by command; then localization and engagement
    sc = scenarios.with_overrides(scenarios.landing(), time_limit_s=12.0)
    run_scenario("landing", scenario=sc, record=str(tmp_path / "landing.mcap"))
    rec = read_recording(tmp_path / "landing.mcap")
    assert rec.topics()["/commands"] >= 1
    recorded = [m.data["state"] for m in rec.iter(["/robot/bebop/state"])]
    assert "taking_off" in recorded and "localizing" in recorded
    # a daemon recording has no /commands tap: the "command" events stand in for it
    as_daemon = Recording(rec.path, [m for m in rec.messages if m.topic != "/commands"])
    assert _robot_states(as_daemon, "bebop") == recorded
    worst = compare(as_daemon, replay_engine(as_daemon))
    assert worst["mismatched"] == 0 and worst["target"] == 0.0
    # and the commands matter: without them the replayed robot goes another way
    no_commands = Recording(
        rec.path,
        [
            m
            for m in as_daemon.messages
            if not (m.topic == "/events" and m.data["kind"] == "command")
        ],
    )
    assert _robot_states(no_commands, "bebop") != recorded
