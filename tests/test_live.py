"""The live view: scene geometry, and a WebSocket client on loopback against the live server."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import tomllib
from pathlib import Path

import numpy as np
import pytest
import websockets
from hypothesis import given, settings
from hypothesis import strategies as st

from pointd.core.interaction import to_h
from pointd.record.live import LiveSettings, LiveView, live_observer
from pointd.record.recorder import Recorder, read_recording
from pointd.record.scene import (
    Cylinder,
    Line,
    SceneBuilder,
    Sphere,
    Triangles,
    box_edges,
    cylinder_mesh,
    hplane_mesh,
    sphere_mesh,
    surface_entity,
    to_scene_update,
)
from pointd.runtime.config import parse_config
from pointd.runtime.daemon import Supervisor
from tests.test_recorder import record_sim, sim_toml

coord = st.floats(-5, 5, allow_nan=False)
positive = st.floats(0.2, 5, allow_nan=False)

# ----------------------------------------------------------------------------- scene geometry


@given(coord, coord, positive, st.floats(0, 1), st.floats(1.2, 3), st.integers(3, 64))
def test_cylinder_mesh_lies_on_the_cylinder(
    ax: float, ay: float, r: float, z0: float, z1: float, n: int
) -> None:
    pts = np.asarray(cylinder_mesh((ax, ay), r, z0, z1, segments=n))
    assert len(pts) == 6 * n  # two triangles per quad, one row (a straight side)
    assert np.allclose(np.hypot(pts[:, 0] - ax, pts[:, 1] - ay), r)
    assert pts[:, 2].min() == pytest.approx(z0) and pts[:, 2].max() == pytest.approx(z1)


@given(coord, coord, coord, positive)
def test_sphere_and_plane_meshes(cx: float, cy: float, cz: float, r: float) -> None:
    pts = np.asarray(sphere_mesh((cx, cy, cz), r))
    assert np.allclose(np.linalg.norm(pts - [cx, cy, cz], axis=1), r)
    plane = np.asarray(hplane_mesh((cx, cy), r, cz))
    assert np.allclose(plane[:, 2], cz)
    assert np.abs(plane[:, 0] - cx).max() == pytest.approx(r)


@given(st.tuples(coord, coord, coord), st.tuples(positive, positive, positive))
def test_box_edges_are_the_twelve_axis_aligned_edges(lo: tuple, size: tuple) -> None:
    hi = tuple(a + b for a, b in zip(lo, size, strict=True))
    pts = np.asarray(box_edges(lo, hi)).reshape(-1, 2, 3)
    assert len(pts) == 12
    lengths = sorted(np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1))
    assert np.allclose(lengths, sorted([size[0]] * 4 + [size[1]] * 4 + [size[2]] * 4))


@given(coord, coord, st.floats(0.1, 2.4))
def test_the_drawn_surface_passes_through_the_target(x: float, y: float, z: float) -> None:
    eyes = (0.0, 0.0, 1.7)
    if math.hypot(x, y) < 0.1:
        return
    cyl = surface_entity("u", "cylinder", eyes, (x, y, z), 2.5, 4.0)
    (tri,) = cyl.primitives
    pts = np.asarray(tri.points)
    assert np.allclose(np.hypot(pts[:, 0], pts[:, 1]), math.hypot(x, y))
    plane = surface_entity("u", "hplane", eyes, (x, y, z), 2.5, 4.0)
    assert np.allclose(np.asarray(plane.primitives[0].points)[:, 2], z)


def _snapshot(frame: tuple, pose: tuple, state: str = "following") -> dict:
    return {
        "t": 1.0,
        "users": {
            "alice": {
                "ray": {"origin": [0.0, 0.0, 1.7], "direction": [1.0, 0.0, 0.0]},
                "target": [2.0, 0.0, 1.7],
                "workspace": "cylinder",
                "state": state,
            }
        },
        "robots": {
            "cf1": {
                "pose": {"t": 1.0, "position": list(pose), "yaw": 0.0},
                "state": state,
                "owner": "alice",
                "frame": {"user": "alice", "T_hr": list(frame)},
            }
        },
        "localization": {},
    }


@settings(max_examples=50)
@given(st.tuples(coord, coord, coord, st.floats(-math.pi, math.pi)), st.tuples(coord, coord, coord))
def test_robot_is_drawn_where_the_frame_maps_its_pose(frame: tuple, pose: tuple) -> None:
    ents = {e.id: e for e in SceneBuilder().update(1.0, _snapshot(frame, pose))}
    body = next(p for p in ents["robot/cf1"].primitives if isinstance(p, Cylinder))
    want = to_h(frame, np.asarray(pose))
    assert np.allclose(body.base[:2], want[:2])
    assert body.base[2] + 0.03 == pytest.approx(want[2])


def test_scene_has_every_part_and_keeps_a_bounded_trail() -> None:
    from pointd.core.engine import SafetyConfig

    builder = SceneBuilder(SafetyConfig(), trail_s=1.0)
    builder.set_markers({"T1": (2.0, 1.0, 0.7)})
    for k in range(200):
        t = k / 50
        ents = builder.update(t, _snapshot((0, 0, 0, 0), (2.0, 0.02 * k, 1.0)))
    ids = {e.id for e in ents}
    for ident in (
        "user/alice",
        "ray/alice",
        "surface/alice",
        "robot/cf1",
        "trail/cf1",
        "geofence",
        "keepout",
        "marker/T1",
    ):
        assert ident in ids, ident
    trail = next(e for e in ents if e.id == "trail/cf1").primitives[0]
    assert isinstance(trail, Line)
    assert len(trail.points) == 51  # one second at 50 Hz, both ends included
    assert trail.points[-1][1] == pytest.approx(0.02 * 199)
    surface = next(e for e in ents if e.id == "surface/alice").primitives[0]
    assert isinstance(surface, Triangles)
    encoded = to_scene_update(ents, 1.0).encode()
    assert b"surface/alice" in encoded and b"trail/cf1" in encoded


def test_localization_draws_rays_and_the_estimated_track() -> None:
    builder = SceneBuilder()
    for k in range(20):
        snap = _snapshot((1.0, 0.0, 0.0, 0.0), (1.0, 0.1 * k, 1.0), state="localizing")
        snap["robots"]["cf1"]["frame"] = None
        snap["localization"] = {
            "cf1": {
                "user": "alice",
                "residual_deg": 3.0,
                "estimate": [1.0, 0.0, 0.0, 0.0],
                "good_enough": True,
            }
        }
        ents = {e.id: e for e in builder.update(k / 50, snap)}
    loc = ents["loc/cf1"].primitives
    rays = next(p for p in loc if isinstance(p, Line) and p.kind == "list")
    assert len(rays.points) == 2 * 20
    est = next(p for p in loc if isinstance(p, Sphere))
    assert est.center == pytest.approx((2.0, 1.9, 1.0))
    assert "robot/cf1" not in ents  # no frame yet: the robot itself is not drawn


# ----------------------------------------------------------------------------- the server


def test_live_settings_validate_their_keys() -> None:
    s = LiveSettings.from_table({"enabled": True, "port": 0, "scene_hz": 5})
    assert (s.enabled, s.host, s.port, s.scene_hz) == (True, "127.0.0.1", 0, 5.0)
    assert LiveSettings.from_table(None) == LiveSettings()
    for bad, key in (
        ({"port": 70000}, "live.port"),
        ({"scene_hz": 0}, "live.scene_hz"),
        ({"colour": 1}, "live.colour"),
    ):
        with pytest.raises(ValueError, match=key):
            LiveSettings.from_table(bad)


class _Client:
    """A minimal Foxglove WebSocket client: channels, subscriptions, message arrival times."""

    def __init__(self, ws: websockets.ClientConnection) -> None:
        self.ws = ws
        self.channels: dict[str, dict] = {}
        self.subs: dict[int, str] = {}
        self.arrivals: dict[str, list[tuple[float, bytes]]] = {}

    async def pump(self, seconds: float) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while (left := end - loop.time()) > 0:
            try:
                msg = await asyncio.wait_for(self.ws.recv(), left)
            except TimeoutError:
                return
            if isinstance(msg, str):
                data = json.loads(msg)
                if data["op"] == "advertise":
                    for ch in data["channels"]:
                        self.channels[ch["topic"]] = ch
            elif msg[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                sub, _ns = struct.unpack_from("<IQ", msg, 1)
                self.arrivals.setdefault(self.subs[sub], []).append((loop.time(), msg[13:]))

    async def subscribe(self, topics: list[str]) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            self.subs[i] = topic
            subs.append({"id": i, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def rate(self, topic: str) -> float:
        times = [t for t, _ in self.arrivals.get(topic, [])]
        return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 else 0.0


async def _serve_sim(view_for: object, tmp_path: Path, body: object) -> None:
    """Run the simulated daemon with the observers from `view_for(config)`, then `body()`."""
    config = parse_config(tomllib.loads(sim_toml(tmp_path)))
    observers = view_for(config)
    sup = Supervisor(config, observers=observers)
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:
        await body(observers)
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 10) == 0


async def test_live_server_advertises_the_channels_and_sends_at_their_rates(tmp_path: Path) -> None:
    def views(config: object) -> list:
        return [live_observer(config, None, port=0)]

    async def body(observers: list) -> None:
        view = observers[0]
        await asyncio.sleep(0.5)  # let the daemon create its channels
        async with websockets.connect(view.url, subprotocols=["foxglove.sdk.v1"]) as ws:
            client = _Client(ws)
            await client.pump(0.3)
            for topic in (
                "/tick",
                "/scene",
                "/log",
                "/user/alice/ray",
                "/robot/sim1/state",
                "/robot/sim1/pose",
                "/imu/alice/sample",
                "/state",
            ):
                assert topic in client.channels, topic
            assert client.channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
            assert client.channels["/tick"]["metadata"]["rate_hz"] == "50"
            assert client.channels["/scene"]["metadata"]["rate_hz"] == "10"
            await client.subscribe(["/tick", "/scene", "/user/alice/ray"])
            await client.pump(2.0)
        # the advertised rates, with room for a loaded 2-core machine
        assert client.rate("/tick") == pytest.approx(50.0, rel=0.2)
        assert client.rate("/user/alice/ray") == pytest.approx(50.0, rel=0.2)
        assert client.rate("/scene") == pytest.approx(10.0, rel=0.25)
        ray = json.loads(client.arrivals["/user/alice/ray"][-1][1])
        assert ray["origin"] is not None and len(ray["direction"]) == 3
        assert b"robot/sim1" in client.arrivals["/scene"][-1][1]

    await _serve_sim(views, tmp_path, body)


async def test_live_view_shares_the_recorders_messages(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"

    def views(config: object) -> list:
        rec = Recorder(path, engine_config=config.engine)
        return [rec, LiveView(telemetry=rec, port=0)]

    async def body(observers: list) -> None:
        await asyncio.sleep(0.3)
        async with websockets.connect(observers[1].url, subprotocols=["foxglove.sdk.v1"]) as ws:
            client = _Client(ws)
            await client.pump(0.3)
            await client.subscribe(["/tick"])
            await client.pump(1.0)
        live = [json.loads(p)["t"] for _, p in client.arrivals["/tick"]]
        assert len(live) > 30
        observers[0].flush()
        recorded = {m.t for m in read_recording(path).iter(["/tick"])}
        assert set(live) <= recorded  # the very messages of the file

    await _serve_sim(views, tmp_path, body)


def _layout_topics(layout: dict) -> set[str]:
    """Every topic the layout's panels read."""
    topics: set[str] = set()
    for panel in layout["configById"].values():
        topics.update(panel.get("topics", {}))
        for key in ("topicToRender", "topicPath"):
            if panel.get(key):
                topics.add(panel[key].split(".")[0])
        for path in panel.get("paths", []):
            topics.add(path["value"].split(".")[0])
    return topics


def test_the_foxglove_layout_reads_channels_a_simulated_session_has(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from pointd.cli.main import cli

    # the layout `pointd layout --scenario study3d` writes for the session's own names
    layout = json.loads(CliRunner().invoke(cli, ["layout", "--scenario", "study3d"]).output)
    wanted = _layout_topics(layout)
    assert {"/scene", "/log", "/state"} <= wanted
    _, rec = record_sim(tmp_path / "layout.mcap", seconds=3.0)
    missing = wanted - set(rec.topics())
    assert not missing, missing
    panels = {key.split("!")[0] for key in layout["configById"]}
    assert {"3D", "Log", "Plot"} <= panels
    assert layout["configById"]["3D!pointd-scene"]["followTf"] == "H"


def test_a_surface_that_stays_put_is_one_cached_mesh_and_encoding() -> None:
    """Steering on one cylinder draws the same mesh every scene update: it is built and
    encoded once (a thousand points per user, ten times a second, were rebuilt each time)."""
    eyes = (0.0, 0.0, 1.7)
    a = surface_entity("u", "cylinder", eyes, (2.0, 0.0, 1.0), 2.5, 4.0)
    b = surface_entity("u", "cylinder", eyes, (0.0, 2.0 + 1e-9, 1.4), 2.5, 4.0)
    assert a.primitives[0].points is b.primitives[0].points
    first = to_scene_update([a], 1.0)
    second = to_scene_update([b], 1.0)
    assert first.encode() == second.encode()
    c = surface_entity("u", "cylinder", eyes, (3.0, 0.0, 1.0), 2.5, 4.0)  # another radius
    assert np.allclose(np.hypot(*np.asarray(c.primitives[0].points)[:, :2].T), 3.0)
    assert to_scene_update([c], 1.0).encode() != first.encode()
