"""`pointd sim --config` with a robot that has no `frame`: the thesis's main flow.

The simulated person stands at a placement hidden from the engine; the engine must localize
the robot from motion (pattern, following, acceptance) before the study goes on. Before this,
such a run took off and then waited out its time limit without a word.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from pointd.sim.runner import run_with_config
from tests.peers.crazyflie_peer import FakeCrazyflie

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def unframed(tmp_path):
    peer = FakeCrazyflie().start()
    text = (REPO / "config" / "crazyflie.toml").read_text().replace("udp://127.0.0.1:19850", peer.uri)
    text, n = re.subn(r"^frame = .*$", "", text, flags=re.M)
    assert n == 1
    cfg = tmp_path / "unframed.toml"
    cfg.write_text(text)
    yield cfg, peer
    peer.stop()


def test_study3d_localizes_a_robot_without_a_frame_then_flies_the_study(unframed):
    cfg, peer = unframed
    lines: list[str] = []
    res = run_with_config("study3d", str(cfg), 0, lines.append, time_limit_s=45.0)
    log = "\n".join(lines)
    assert "placement hidden from the engine" in log, log
    assert "localized cf1" in log and "after localization from motion" in log, log
    assert res["localized"]["at_s"] < res["engaged_at_s"] < 30.0, log
    assert res["localized"]["residual_deg"] < 10.0
    assert res["targets_cleared"] >= 1, log  # the study goes on in the localized frame
    snap = peer.snapshot()
    assert snap["counts"]["position_setpoints"] > 150


def test_a_given_placement_is_where_the_person_sees_the_robot(unframed):
    cfg, _ = unframed
    lines: list[str] = []
    placement = (1.5, -1.0, 0.0, math.radians(30.0))
    run_with_config("study3d", str(cfg), 0, lines.append, time_limit_s=3.0, placement=placement)
    log = "\n".join(lines)
    assert "(1.50, -1.00 m, 30 deg)" in log, log


def test_a_scenario_that_cannot_run_refuses_at_start(unframed):
    cfg, peer = unframed
    with pytest.raises(ValueError, match="needs 2 robot"):
        run_with_config("identify", str(cfg), 0, lambda line: None, time_limit_s=5.0)
    assert peer.snapshot()["counts"].get("position_setpoints", 0) == 0  # nothing flew
