"""MCAP recording: a simulated session's topics and contents, a killed daemon, write errors."""

from __future__ import annotations

import asyncio
import errno
import io
import os
import signal
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pointd.core.engine import Event
from pointd.record.recorder import (
    Recorder,
    Recording,
    engine_config_from_dict,
    engine_config_to_dict,
    read_recording,
)
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from pointd.sim import scenarios
from pointd.sim.runner import run_scenario

REPO = Path(__file__).resolve().parent.parent
#: Long enough to take off, engage by pointing and switch workspace both ways.
SHORT_S = 20.0


def record_sim(path: Path, seconds: float = SHORT_S, seed: int = 0) -> tuple[dict, Recording]:
    """Record a shortened study3d session; returns the runner's result and the recording."""
    sc = scenarios.with_overrides(scenarios.study3d(), time_limit_s=seconds)
    res = run_scenario("study3d", seed=seed, scenario=sc, record=str(path))
    return res, read_recording(path)


@pytest.fixture(scope="session")
def sim_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Recording]:
    """One recorded simulated session shared by the recorder, replay and live tests."""
    return record_sim(tmp_path_factory.mktemp("rec") / "study3d.mcap")


def sim_toml(rec_dir: Path) -> str:
    """A simulated daemon config (no bus) recording into `rec_dir`."""
    return textwrap.dedent(
        f"""
        node = "rectest"
        tick_hz = 50
        [bus]
        enabled = false
        [recording]
        enabled = true
        dir = "{rec_dir.as_posix()}"
        flush_s = 1.0
        [[users]]
        name = "alice"
        [users.imu]
        kind = "sim"
        arm = "right"
        target = [2.0, 0.5, 0.0]
        [[robots]]
        name = "sim1"
        kind = "sim"
        frame = {{ x = 2.0, y = 0.5, z = 0.0, yaw_deg = 0.0 }}
        """
    )


def test_sim_recording_has_every_topic_at_tick_rate(sim_recording: tuple[dict, Recording]) -> None:
    res, rec = sim_recording
    topics = rec.topics()
    ticks = topics["/tick"]
    assert ticks == res["ticks"]
    for topic in (
        "/imu/participant/sample",
        "/user/participant/ray",
        "/robot/cf1/pose",
        "/robot/cf1/state",
        "/sim/truth/cf1",
    ):
        assert topics[topic] == ticks, topic
    assert topics["/imu/participant/button"] >= 2  # take off, then start the interaction
    assert topics["/robot/cf1/setpoint"] > ticks // 3  # following for most of the session
    # scene and state at 10 Hz of a 50 Hz tick
    assert abs(topics["/scene"] - ticks / 5) <= 1
    assert abs(topics["/state"] - ticks / 5) <= 1
    assert not rec.truncated
    assert rec.metadata["pointd"]["scenario"] == "study3d"


def test_times_are_engine_times_and_log_times_follow_them(
    sim_recording: tuple[dict, Recording],
) -> None:
    _, rec = sim_recording
    ticks = [m.data["t"] for m in rec.iter(["/tick"])]
    assert ticks == pytest.approx([k / 50.0 for k in range(len(ticks))])
    offset = rec.session["epoch_offset"]
    for m in rec.iter(["/tick"]):
        assert m.log_time == pytest.approx((m.t + offset) * 1e9, abs=2)


def test_events_and_log_lines_describe_the_flow(sim_recording: tuple[dict, Recording]) -> None:
    _, rec = sim_recording
    kinds = [m.data["kind"] for m in rec.iter(["/events"])]
    assert "engaged" in kinds and "workspace" in kinds
    engaged = next(m for m in rec.iter(["/events"]) if m.data["kind"] == "engaged")
    assert engaged.data["data"]["robot"] == "cf1"
    logs = [m.data for m in rec.iter(["/log"])]
    assert any(b"engaged" in raw for raw in logs)  # foxglove.Log protobuf carries the text
    assert all(m.schema == "foxglove.Log" for m in rec.iter(["/log"]))


def test_rays_targets_and_states_are_consistent(sim_recording: tuple[dict, Recording]) -> None:
    _, rec = sim_recording
    rays = [m.data for m in rec.iter(["/user/participant/ray"])]
    following = [r for r in rays if r["state"] == "following" and r["target"] is not None]
    assert len(following) > 100
    on_ray = 0
    for r in following:
        d = np.asarray(r["direction"])
        assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-9)
        # the pointed target lies on the ray (except while the engine holds a previous one)
        v = np.asarray(r["target"]) - np.asarray(r["origin"])
        s = float(v @ d)
        on_ray += s > 0 and np.linalg.norm(v - s * d) < 1e-6
    assert on_ray > 0.9 * len(following)
    assert {r["workspace"] for r in following} == {"cylinder", "hplane"}


def test_ground_truth_and_estimate_agree_when_the_frame_is_known(
    sim_recording: tuple[dict, Recording],
) -> None:
    _, rec = sim_recording
    truth = {m.t: m.data["position_h"] for m in rec.iter(["/sim/truth/cf1"])}
    est = {m.t: m.data["position_h"] for m in rec.iter(["/robot/cf1/state"])}
    common = sorted(set(truth) & set(est))
    assert len(common) > 900
    # study3d knows T_hr exactly and has no odometry noise: the pose maps onto the truth
    err = max(np.linalg.norm(np.subtract(truth[t], est[t])) for t in common if est[t])
    assert err < 1e-6
    scenario = rec.first("/sim/scenario").data
    assert scenario["targets"]["T1"] == [2.2, 1.0, 0.7]
    assert scenario["order"] == ["T1", "T2", "T3", "T1"]


def test_result_and_engine_config_are_recorded(sim_recording: tuple[dict, Recording]) -> None:
    res, rec = sim_recording
    result = rec.first("/sim/result").data
    assert result["ticks"] == res["ticks"]
    assert result["targets_cleared"] == res["targets_cleared"]
    assert rec.engine_config() == scenarios.study3d().engine_config()


def test_scene_messages_are_foxglove_scene_updates(sim_recording: tuple[dict, Recording]) -> None:
    _, rec = sim_recording
    scenes = list(rec.iter(["/scene"]))
    assert all(m.schema == "foxglove.SceneUpdate" and m.encoding == "protobuf" for m in scenes)
    late = scenes[-1].data  # protobuf: entity ids appear as plain strings
    for ident in (
        b"robot/cf1",
        b"ray/participant",
        b"surface/participant",
        b"geofence",
        b"marker/T2",
    ):
        assert ident in late, ident


def test_engine_config_round_trips_through_json() -> None:
    text = (REPO / "config" / "sim.toml").read_text()
    config = parse_config(tomllib.loads(text))
    data = engine_config_to_dict(config.engine)
    assert engine_config_from_dict(data) == config.engine
    with pytest.raises(ValueError, match="engine_config"):
        engine_config_from_dict({"users": [{}], "robots": []})


def test_progress_is_reported_while_reading(sim_recording: tuple[dict, Recording]) -> None:
    seen: list[float] = []
    again = read_recording(sim_recording[1].path, progress=seen.append)
    assert len(again.messages) == len(sim_recording[1].messages)
    assert len(seen) > 10
    assert seen == sorted(seen) and seen[-1] == 1.0


def test_a_killed_daemon_loses_at_most_the_flush_period(tmp_path: Path) -> None:
    rec_dir = tmp_path / "recordings"
    cfg = tmp_path / "sim.toml"
    cfg.write_text(sim_toml(rec_dir))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-m", "pointd", "--log-level", "warning", "run", "--config", str(cfg)],
        cwd=tmp_path,
        env=env,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 30
        while not list(rec_dir.glob("*.mcap")):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no recording appeared"
            time.sleep(0.05)
        time.sleep(3.3)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    (path,) = rec_dir.glob("*.mcap")
    rec = read_recording(path)
    assert rec.truncated  # no footer: the process never closed the file
    ticks = [m.t for m in rec.iter(["/tick"])]
    assert len(ticks) > 50
    # CLOCK_MONOTONIC is shared by processes: the last tick on disk is at most ~1 s old
    assert killed_at - ticks[-1] < 1.0 + 0.3
    assert rec.topics()["/imu/alice/sample"] > 50


class _FullDisk(io.RawIOBase):
    """A seekable file that accepts `capacity` bytes, then fails like a full disk."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.size = 0
        self.pos = 0

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def write(self, b: bytes) -> int:
        if self.size + len(b) > self.capacity:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.size += len(b)
        self.pos += len(b)
        return len(b)

    def seek(self, offset: int, whence: int = 0) -> int:
        self.pos = offset if whence == 0 else self.pos + offset
        return self.pos

    def tell(self) -> int:
        return self.pos


class _Events:
    """An observer that keeps the events it is shown."""

    def __init__(self) -> None:
        self.events: list[Event] = []

    def on_input(self, t: float, kind: str, name: str, obj: object) -> None:
        """Not needed."""

    def on_tick(self, t: float, snapshot: object, actions: object) -> None:
        """Not needed."""

    def on_events(self, events: list[Event]) -> None:
        self.events.extend(events)

    def close(self) -> None:
        """Nothing to release."""


async def _run_for(sup: Supervisor, seconds: float) -> int:
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(seconds, stop.set)
    return await sup.run(stop)


async def test_disk_full_is_reported_and_the_run_goes_on(tmp_path: Path) -> None:
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    rec = Recorder(_FullDisk(4000), flush_s=0.2, engine_config=config.engine)
    seen = _Events()
    sup = Supervisor(config, observers=[rec, seen])
    assert await _run_for(sup, 1.2) == 0
    assert sup.ticks > 40  # the loop kept ticking after the recording died
    failed = [e for e in seen.events if e.kind == "recording_failed"]
    assert len(failed) == 1 and "flush" in failed[0].data["error"]
    assert rec.errors and not rec.active


async def test_unwritable_folder_is_reported_and_the_run_goes_on(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the folder should be")
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    rec = Recorder(blocker / "run.mcap", engine_config=config.engine)
    assert rec.errors and "open" in rec.errors[0]
    seen = _Events()
    sup = Supervisor(config, observers=[rec, seen])
    assert await _run_for(sup, 0.5) == 0
    assert sup.ticks > 10
    assert [e.kind for e in seen.events].count("recording_failed") == 1


def test_from_config_names_a_new_file_in_the_recording_dir(tmp_path: Path) -> None:
    config = parse_config(tomllib.loads(sim_toml(tmp_path / "deep" / "dir")))
    first = Recorder.from_config(config)
    second = Recorder.from_config(config)  # same second: must not clash
    try:
        assert first.path.parent == tmp_path / "deep" / "dir"
        assert first.path != second.path
        assert first.path.name.startswith("pointd-rectest-")
    finally:
        first.close()
        second.close()
    assert read_recording(first.path).messages == []


async def test_daemon_commands_are_recorded_before_they_run(tmp_path: Path) -> None:
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    rec = Recorder(tmp_path / "cmd.mcap", engine_config=config.engine)
    sup = Supervisor(config, observers=[rec])
    replies = []
    loop = asyncio.get_running_loop()
    loop.call_later(0.5, lambda: replies.append(sup.command("takeoff", {"robot": "sim1"})))
    assert await _run_for(sup, 1.0) == 0
    assert replies and replies[0]["ok"]
    cmds = [m.data for m in read_recording(tmp_path / "cmd.mcap").iter(["/commands"])]
    assert [(c["name"], c["args"]) for c in cmds] == [("takeoff", {"robot": "sim1"})]


def test_a_non_finite_value_is_recorded_as_null_and_the_recording_goes_on(tmp_path: Path) -> None:
    """A NaN (a device's bad float, an unknown latency) is written as null: the recording
    neither refuses the message nor stops (json.dumps(allow_nan=False) stopped it)."""
    path = tmp_path / "nan.mcap"
    rec = Recorder(path)
    rec.log("/events", 1.0, {"t": 1.0, "kind": "x", "data": {"v": float("nan"), "w": np.inf}})
    rec.log("/events", 2.0, {"t": 2.0, "kind": "y", "data": {"v": np.float64(2.5)}})
    assert rec.active and rec.errors == []
    rec.close()
    got = [m.data for m in read_recording(path).by_topic("/events")]
    assert got == [
        {"t": 1.0, "kind": "x", "data": {"v": None, "w": None}},
        {"t": 2.0, "kind": "y", "data": {"v": 2.5}},
    ]


def test_a_wide_command_is_recorded_whole_and_logged_in_brief(tmp_path: Path) -> None:
    # A 15 KB status with 7,501 numbers is within the bus's limits; formatting all of them into
    # its /log line (and copying them twice first) cost the tick ~12 ms per command.
    rec = Recorder(tmp_path / "wide.mcap")
    wide = {"name": "status", "args": {"robot": "r0", "x": [0] * 7501}}
    rec.on_events([Event(1.0, "command", wide), Event(1.0, "nan", {"v": float("nan")})])
    rec.close()
    recording = read_recording(tmp_path / "wide.mcap")
    events = [m.data for m in recording.iter(["/events"])]
    assert events[0]["data"] == wide
    assert events[1]["data"] == {"v": None}  # NaN is null, as before
    [line, _] = [m.data for m in recording.iter(["/log"])]
    assert b"robot" in line and b"r0" in line and b"..." in line and len(line) < 500, line


class _Schedule(Recorder):
    """A recorder that only notes at which ticks /state and /scene are due."""

    def __init__(self) -> None:
        super().__init__(io.BytesIO())
        self.states: list[float] = []
        self.scenes: list[float] = []

    def log(self, topic: str, t: float, msg: object) -> None:
        if topic == "/state":
            self.states.append(t)

    def log_scene(self, t: float, snap: object) -> None:
        self.scenes.append(t)


def test_state_and_scene_keep_their_rates_and_never_share_a_tick() -> None:
    """Ticks come a few tenths of a millisecond early or late and their phase slides (the
    daemon's phase lock): /state and /scene each stay at 10 Hz and half a period apart."""
    rec = _Schedule()
    rng = np.random.default_rng(0)
    t = 100.0
    for _ in range(3000):  # 60 s at 50 Hz
        t += 0.02 + 0.0002 * np.sin(t / 3.0) + rng.uniform(-0.0003, 0.0003)
        rec.on_tick(t, dict, [])
    assert not set(rec.states) & set(rec.scenes)
    assert 598 <= len(rec.states) <= 601 and 598 <= len(rec.scenes) <= 601
    gaps = np.diff(rec.states)
    assert gaps.min() > 0.079 and gaps.max() < 0.121  # never two at once, never a slot missed
