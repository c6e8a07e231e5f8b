"""The daemon's /scene built in a worker process: the same pictures as on the loop, none lost,
and a worker that dies is replaced by the loop without stopping the recording."""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import tomllib
from pathlib import Path

import pytest

from pointd.record.recorder import Recorder, read_recording
from pointd.record.scene import SceneBuilder
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from tests.peers import wait_until
from tests.test_recorder import sim_toml

EPOCH = 1.7e9  # one epoch offset for both recorders, so their scenes are byte for byte alike


class _CountingBuilder(SceneBuilder):
    """A scene builder that counts the scenes it builds in this process."""

    built = 0

    def update(self, t, snapshot, setpoints=None):  # noqa: ANN001, ANN201 - as SceneBuilder
        type(self).built += 1
        return super().update(t, snapshot, setpoints)


def _scenes(path: Path) -> list[tuple[int, bytes]]:
    return [(m.log_time, m.data) for m in read_recording(path).iter(["/scene"])]


async def _run(sup: Supervisor, until) -> None:  # noqa: ANN001 - a condition
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    await wait_until(until, timeout=30.0)
    stop.set()
    assert await task == 0


async def test_the_worker_draws_what_the_loop_would_and_the_file_has_every_scene(
    tmp_path: Path,
) -> None:
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    inline = Recorder(tmp_path / "inline.mcap", engine_config=config.engine)
    worker = Recorder(tmp_path / "worker.mcap", engine_config=config.engine, scene_process=True)
    for rec in (inline, worker):
        rec.epoch_offset = EPOCH
    _CountingBuilder.built = 0
    worker.scene = _CountingBuilder.from_engine_config(config.engine)
    sup = Supervisor(config, observers=[inline, worker])
    await _run(sup, lambda: inline.messages > 0 and sup.ticks >= 75)  # 1.5 s: 15 scenes
    assert worker.scene_worker_pid is None  # ended with the recording
    ours, theirs = _scenes(tmp_path / "inline.mcap"), _scenes(tmp_path / "worker.mcap")
    assert len(ours) >= 10
    assert theirs == ours  # every scene, at its log time, the same bytes
    assert b"robot/sim1" in theirs[-1][1]
    assert _CountingBuilder.built == 0  # none of them was built on the loop


async def test_a_worker_that_dies_is_replaced_by_the_loop(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    rec = Recorder(tmp_path / "run.mcap", engine_config=config.engine, scene_process=True)
    sup = Supervisor(config, observers=[rec])
    killed: list[int] = []
    count = {"scenes": 0}
    deliver = rec._log_scene_bytes

    def counting(ns: int, data: bytes) -> None:
        count["scenes"] += 1
        deliver(ns, data)

    rec._log_scene_bytes = counting  # type: ignore[method-assign]

    def kill_then_ten_more() -> bool:
        if not killed and count["scenes"] >= 3 and rec.scene_worker_pid is not None:
            killed.append(count["scenes"])
            os.kill(rec.scene_worker_pid, signal.SIGKILL)
        return bool(killed) and count["scenes"] >= killed[0] + 10

    with caplog.at_level(logging.WARNING, logger="pointd.record.scene_worker"):
        await _run(sup, kill_then_ten_more)
    assert "building the scene on the loop" in caplog.text
    assert not rec.errors  # the recording went on
    scenes = _scenes(tmp_path / "run.mcap")
    assert len(scenes) == count["scenes"] >= killed[0] + 10


async def test_a_sigterm_to_the_service_leaves_the_worker_to_the_daemon(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """systemd stops a service by sending SIGTERM to each of its processes: the worker waits for
    the daemon to close it, so the daemon's last scenes still reach the file."""
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    rec = Recorder(tmp_path / "run.mcap", engine_config=config.engine, scene_process=True)
    sup = Supervisor(config, observers=[rec])
    sent: list[int] = []
    drawn: list[int] = []
    deliver = rec._log_scene_bytes

    def counting(ns: int, data: bytes) -> None:
        drawn.append(ns)
        deliver(ns, data)

    rec._log_scene_bytes = counting  # type: ignore[method-assign]

    def terminated_then_five_more() -> bool:  # once the worker runs: it has drawn a scene
        if not sent and drawn and rec.scene_worker_pid is not None:
            sent.append(sup.ticks)
            os.kill(rec.scene_worker_pid, signal.SIGTERM)
        return bool(sent) and sup.ticks >= sent[0] + 25

    with caplog.at_level(logging.WARNING, logger="pointd.record.scene_worker"):
        await _run(sup, terminated_then_five_more)
    assert "scene worker stopped" not in caplog.text
    assert not rec.errors
    scenes = _scenes(tmp_path / "run.mcap")
    ticks = len(list(read_recording(tmp_path / "run.mcap").iter(["/tick"])))
    assert abs(len(scenes) - ticks / 5) <= 1  # every scene of the run, at 10 Hz of 50
