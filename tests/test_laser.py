"""Laser-dot feedback (thesis 6.2): the aiming geometry and its geofence (property tests), the
`laser` scenario, the serial driver against a turret on a pseudo-terminal, and the daemon
drawing the simulated person's pointed floor spot through it."""

from __future__ import annotations

import asyncio
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.laser import LaserTurret
from pointd.core.laser import LaserAim, LaserFlow, TurretSpec
from pointd.core.pointing import Ray
from pointd.runtime.config import ConfigError, parse_config
from pointd.sim.modalities import _dot
from pointd.sim.runner import run_scenario
from tests.peers import pointing_person, wait_until
from tests.peers.laser_turret import TurretPeer

REPO = Path(__file__).resolve().parents[1]
SPEC = TurretSpec("t", position=(0.3, -0.2, 2.2), yaw=math.radians(30))


class Fx:
    def __init__(self):
        self.actions = []

    def act(self, a):
        self.actions.append(a)

    def event(self, t, kind, **data):
        pass


unit = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: 0.05 < np.linalg.norm(v))


@given(unit, st.floats(0.8, 2.0))
def test_a_lit_dot_is_below_the_fence_horizon_and_on_the_pointed_spot(d, eye_z):
    d = np.asarray(d) / np.linalg.norm(d)
    ray = Ray(np.array([0.0, 0.0, eye_z]), d)
    fx = Fx()
    LaserFlow((SPEC,)).step(fx, {"u": ray}, 0.0)
    (aim,) = fx.actions
    if not aim.on:
        return
    assert aim.tilt_deg <= -SPEC.min_depression_deg
    spot = ray.at((0.0 - eye_z) / d[2])  # the ray's floor spot
    dot = _dot(SPEC, aim)
    assert np.linalg.norm(dot[:2] - spot[:2]) < 0.02 * max(1.0, np.linalg.norm(spot[:2]))  # 2 dp


def test_pointing_up_or_too_far_turns_the_laser_off():
    fx = Fx()
    flow = LaserFlow((SPEC,))
    flow.step(fx, {"u": Ray(np.array([0, 0, 1.7]), np.array([0.0, 0.6, -0.8]))}, 0.0)
    flow.step(fx, {"u": Ray(np.array([0, 0, 1.7]), np.array([0.8, 0.0, 0.6]))}, 0.02)  # the sky
    flow.step(fx, {"u": Ray(np.array([0, 0, 1.7]), np.array([1.0, 0.0, -0.05]))}, 0.04)  # 34 m off
    flow.step(fx, {"u": None}, 0.06)  # stale wearable: already off, nothing new
    assert [a.on for a in fx.actions] == [True, False]


def test_laser_scenario_end_to_end():
    res = run_scenario("laser", seed=1)
    assert res["completed"], res["failure"]
    assert res["laser_on_at_sky_ticks"] == 0
    assert res["max_tilt_deg"] <= -5.0
    # the dot shows the model's estimate of the pointed spot: near it, not on it (ch. 3 bias)
    assert res["dot_error_worst_m"] < 0.5


async def test_driver_aims_the_pty_turret_and_refuses_above_the_fence():
    peer = TurretPeer().start()
    turret = LaserTurret(SPEC, peer.port)
    task = asyncio.create_task(turret.run())
    try:
        await asyncio.wait_for(turret.connected.wait(), 10)
        assert turret.model == "pointd-turret 1"
        turret.submit(LaserAim("t", 12.5, -30.25, True))
        await wait_until(lambda: peer.laser, 5, "the laser on")
        assert (peer.pan, peer.tilt) == (12.5, -30.25)
        assert await asyncio.to_thread(turret.status) == (12.5, -30.25, True)
        turret.submit(LaserAim("t", 12.5, 3.0, True))  # above the horizon: refused, laser off
        await wait_until(lambda: not peer.laser, 5, "the laser off")
        assert turret.refused == 1
        assert all(tilt <= -SPEC.min_depression_deg for _p, tilt, on in peer.history if on)
        assert "A 12.50 3.00" not in peer.lines  # it never reached the turret
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        peer.close()


async def test_driver_reconnects_to_a_turret_that_stopped_answering():
    peer = TurretPeer().start()
    turret = LaserTurret(SPEC, peer.port, timeout_s=0.2)
    task = asyncio.create_task(turret.run())
    try:
        await asyncio.wait_for(turret.connected.wait(), 10)
        peer.mute = True
        turret.submit(LaserAim("t", 1.0, -20.0, True))
        await wait_until(lambda: not turret.connected.is_set(), 5, "the driver noticing")
        peer.mute = False
        await asyncio.wait_for(turret.connected.wait(), 10)  # hello again, laser off first
        turret.submit(LaserAim("t", 2.0, -21.0, True))
        await wait_until(lambda: peer.laser and peer.pan == 2.0, 5, "the new aim")
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        peer.close()


def _config(extra: str) -> dict:
    text = pointing_person((REPO / "config" / "sim.toml").read_text())
    text = text.replace("target = [2.0, 0.5, 0.0]", "target = [3.0, -1.0, 0.0]")
    data = tomllib.loads(text + extra)
    data["bus"] = {"enabled": False}
    return data


def test_turret_config_is_validated():
    with pytest.raises(ConfigError, match=r"^turrets\[0\].port: missing"):
        parse_config(_config('[[turrets]]\nname = "t"\n'))
    with pytest.raises(ConfigError, match=r"^turrets\[0\]: .*min_depression_deg"):
        parse_config(_config('[[turrets]]\nname = "t"\nport = "/dev/x"\nmin_depression_deg = 0\n'))


async def test_daemon_draws_the_pointed_spot_on_the_floor():
    from drivers.modalities import observers
    from pointd.runtime.daemon import Supervisor
    from pointd.runtime.sdnotify import Notifier

    peer = TurretPeer().start()
    cfg = parse_config(
        _config(f'[[turrets]]\nname = "t"\nport = "{peer.port}"\nposition = [0.3, -0.2, 2.2]\n')
    )
    obs = observers(cfg)
    sup = Supervisor(cfg, observers=obs, notifier=Notifier(None))
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:
        await wait_until(lambda: peer.laser, 20, "the dot")
        await asyncio.sleep(1.0)  # the simulated arm settles on its target
        dot = _dot(cfg.engine.turrets[0], LaserAim("t", peer.pan, peer.tilt, True))
        # sim.toml's body model has no shoulder offset: the estimate is off by decimetres
        assert np.linalg.norm(dot[:2] - np.array([3.0, -1.0])) < 0.8
        assert peer.tilt <= -5.0
    finally:
        stop.set()
        await asyncio.wait_for(task, 20)
        laser_after_shutdown = peer.laser
        peer.close()
    assert laser_after_shutdown is False  # the daemon switched it off on the way out
