"""A walking user (thesis 4.5): frames follow the user's tracked pose, localization from motion
converges while they walk, and poses arrive over Zenoh in the documented message."""

from __future__ import annotations

import asyncio
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from drivers.user_pose import parse_pose
from pointd.core.engine import Engine
from pointd.core.frames import invert
from pointd.core.interaction import to_h
from pointd.core.settings import EngineConfig, RobotSpec, UserSpec
from pointd.core.walking import UserMotion
from pointd.runtime.config import ConfigError, parse_config
from pointd.sim.runner import run_scenario
from pointd.sim.scenarios import MODEL_BODY
from tests.peers import pointing_person, wait_until

REPO = Path(__file__).resolve().parents[1]
coord = st.floats(-5, 5)
pose = st.tuples(coord, coord, st.just(0.0), st.floats(-math.pi, math.pi))


@given(pose, pose, st.tuples(coord, coord, st.floats(0, 2)))
def test_frames_keep_robots_where_they_are_in_the_room(a, b, p_r):
    """Known frame at pose A; after the user moves to B the robot's {H} position is T_hB,w p_W."""
    frame0 = (1.0, -2.0, 0.0, 0.7)  # T_hr at pose A
    eng = Engine(EngineConfig((UserSpec("u", MODEL_BODY),), (RobotSpec("r", frame=frame0),)))
    motion = UserMotion()
    motion.step(eng.core, {"u": a})
    motion.step(eng.core, {"u": b})
    p_r = np.asarray(p_r)
    p_w = to_h(a, to_h(frame0, p_r))  # where the robot is in the room
    np.testing.assert_allclose(
        to_h(eng.core.robots["r"].frames["u"], p_r), to_h(invert(b), p_w), atol=1e-9
    )


def test_walking_scenario_localizes_while_walking():
    res = run_scenario("walking", seed=5)
    assert res["completed"], res["failure"]
    assert res["correct"]
    assert res["walked_at_identify_m"] > 1.0  # the localization ran while they walked
    assert res["walked_m"] == pytest.approx(5.0, abs=0.01)
    assert res["walked_tracked_m"] == pytest.approx(5.0, abs=0.1)
    assert res["head_error_m"] < 0.5
    assert res["steering_error_m"] < 0.8  # to a point fixed in the room, walking on


@pytest.mark.parametrize(
    ("msg", "expected"),
    [
        ({"position": [1, 2, 0], "yaw": 0.5}, (1.0, 2.0, 0.0, 0.5)),
        (
            {"position": [0, 0, 0], "orientation": [math.cos(0.3), 0, 0, math.sin(0.3)]},
            (0.0, 0.0, 0.0, 0.6),
        ),
        ({"position": [0, 0], "yaw": 0}, None),
        ({"position": [0, 0, 0], "yaw": "north"}, None),
        ({"yaw": 1.0}, None),
        ([1, 2, 3], None),
    ],
)
def test_pose_message(msg, expected):
    got = parse_pose(json.dumps(msg).encode())
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected)
    assert parse_pose(b"\xff not json") is None


def _config(extra: str, endpoint: str) -> dict:
    data = tomllib.loads(pointing_person((REPO / "config" / "sim.toml").read_text()) + extra)
    data["node"] = "walknode"
    data["bus"] = {"listen": [endpoint], "security": {"enabled": False}}
    return data


def test_tracking_section_is_validated():
    with pytest.raises(ConfigError, match=r"^tracking.users: 'bob' is not a configured user"):
        parse_config(_config('[tracking]\nusers = ["bob"]\n', "tcp/127.0.0.1:1"))


async def test_poses_over_zenoh_move_the_users_frame():
    from drivers.modalities import observers
    from pointd.runtime.bus import Bus
    from pointd.runtime.daemon import Supervisor
    from pointd.runtime.sdnotify import Notifier
    from pointd.runtime.wire import zenoh_config
    from tests.test_bus import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = parse_config(_config('[tracking]\nusers = ["alice"]\n', endpoint))
    sup = Supervisor(cfg, observers=[Bus.from_config(cfg), *observers(cfg)], notifier=Notifier(None))
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    s = None
    try:
        await wait_until(lambda: sup.running, 20, "the daemon")
        s = zenoh.open(zenoh_config("client", connect=[endpoint]))
        pub = s.declare_publisher("pointd/walknode/user/alice/pose")
        frame0 = sup.engine.core.robots["sim1"].frames["alice"]  # sim.toml: x = 2.0, y = 0.5
        snap = lambda: sup.engine.snapshot(sup.clock())  # noqa: E731
        pub.put(json.dumps({"position": [0.0, 0.0, 0.0], "yaw": 0.0}))
        motion = sup.engine.extras.walking  # a tick has taken the first pose as the reference
        await wait_until(lambda: motion.applied.get("alice") == (0.0, 0.0, 0.0, 0.0), 10, "the first pose")
        pub.put(json.dumps({"position": [1.0, 0.0, 0.0], "yaw": 0.0}))  # one metre forward
        await wait_until(lambda: snap()["frames"]["walked_m"].get("alice") == 1.0, 10, "the walk")
        frame1 = sup.engine.core.robots["sim1"].frames["alice"]
        assert frame1[0] == pytest.approx(frame0[0] - 1.0)  # sim1 is a metre closer now
        assert frame1[1] == pytest.approx(frame0[1])
        pub.put(b"garbage")
        await wait_until(lambda: sup.observers[-1].dropped == 1, 10, "the bad message counted")
    finally:
        if s is not None:
            s.close()
        stop.set()
        await asyncio.wait_for(task, 20)


def test_rays_in_the_sessions_starting_frame_matter(monkeypatch):
    """Without re-expressing the walking user's rays, the same session's frame is worse."""
    import pointd.core.walking as wk

    good = run_scenario("walking", seed=5)
    monkeypatch.setattr(wk.WalkingLocalizer, "add_ray", lambda self, t, o, d: self.inner.add_ray(t, o, d))
    monkeypatch.setattr(wk.WalkingLocalizer, "estimate", lambda self, t: self.inner.estimate(t))
    naive = run_scenario("walking", seed=5)
    assert good["completed"] and good["correct"]
    if not naive["completed"]:  # the population-chosen acceptance never takes the naive frame
        assert naive["failure"] == "localization did not converge" and naive["identified"] is None
    else:
        assert naive["head_error_m"] > good["head_error_m"] + 0.2
        assert naive["steering_error_m"] > good["steering_error_m"] + 0.2
