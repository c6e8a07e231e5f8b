"""Fiducial markers (thesis 4.2, 5.2.1): the frame from a detection (property test), the
detector on rendered images of markers at known poses, the capture API feeding a daemon
that selects the marked robot, and the `markers` scenario."""

from __future__ import annotations

import asyncio
import math
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.aruco_camera import Detector
from pointd.core.interaction import to_h
from pointd.core.markers import (
    Arm,
    MarkerSpec,
    detection_from_truth,
    frame_from_marker,
    visible_face,
)
from pointd.runtime.config import ConfigError, parse_config
from pointd.sim.runner import run_scenario
from tests.peers import wait_until
from tests.peers.marker_images import CAMERA, pose_facing, render

REPO = Path(__file__).resolve().parents[1]
SPEC = MarkerSpec("r", 20, size_m=0.1)


@given(
    st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-0.5, 0.5), st.floats(-math.pi, math.pi)),
    st.floats(1.0, 5.0), st.floats(-math.pi, math.pi), st.floats(0.3, 2.0), st.floats(-math.pi, math.pi),
    st.integers(0, 3),
)  # fmt: skip
def test_frame_from_an_exact_detection_is_the_true_frame(frame, dist, bearing, z, yaw_r, face):
    shoulder = np.array([0.0, -0.18, 1.42])
    target_h = np.array([dist * math.cos(bearing), dist * math.sin(bearing), z])
    arm = Arm(shoulder, shoulder + 0.7 * (target_h - shoulder) / np.linalg.norm(target_h - shoulder))
    robot_r = np.array([0.3, -0.2, z])
    r_cm, t_cm = detection_from_truth(arm, SPEC, face, frame, robot_r, yaw_r)
    est = frame_from_marker(arm, SPEC, SPEC.base_id + face, r_cm, t_cm, robot_r, yaw_r)
    np.testing.assert_allclose(to_h(est, robot_r), to_h(frame, robot_r), atol=1e-6)
    assert math.isclose(math.cos(est[3] - frame[3]), 1.0, abs_tol=1e-9)
    assert frame_from_marker(arm, SPEC, 99, r_cm, t_cm, robot_r, yaw_r) is None  # not its id


@settings(max_examples=25, deadline=None)
@given(st.floats(0.6, 2.5), st.floats(-50, 50), st.floats(-30, 30), st.integers(0, 49))
def test_detector_recovers_rendered_poses(distance, yaw_deg, pitch_deg, marker_id):
    r_true, t_true = pose_facing(distance, yaw_deg, pitch_deg)
    image = render(marker_id, r_true, t_true, 0.1)
    found = Detector(CAMERA, 0.1).detect(image)
    assert [f[0] for f in found] == [marker_id]
    _, r, t = found[0]
    # depth from a square of f*s/z pixels: 1 px of corner error is z^2 / (f s) of depth
    assert np.linalg.norm(t - t_true) < distance**2 * 1.0 / (CAMERA.fx * 0.1) + 0.005
    angle = math.degrees(math.acos(min(1.0, (np.trace(r.T @ r_true) - 1) / 2)))
    tilt = math.degrees(math.acos(abs(math.cos(math.radians(yaw_deg)) * math.cos(math.radians(pitch_deg)))))
    if tilt >= 20.0:  # a nearly frontal square is the planar-pose ambiguity's case: the
        assert angle < 5.0  # tilt's sign is ill-determined there, position is not


def test_detector_sees_nothing_in_an_empty_image_and_faces_turned_away_are_hidden():
    assert Detector(CAMERA, 0.1).detect(np.full((480, 640), 128, np.uint8)) == []
    r, t = pose_facing(1.0, 100.0)  # turned past edge-on
    assert not visible_face(r, t)


def test_camera_config_is_validated():
    data = tomllib.loads((REPO / "config" / "sim.toml").read_text())
    data["camera"] = {"source": 0, "fx": 600, "fy": 600, "cx": 320, "markers": {"sim1": 0}}
    with pytest.raises(ConfigError, match=r"^camera.cy: missing"):
        parse_config(data)
    data["camera"]["cy"] = 240
    data["camera"]["markers"] = {"sim1": 0, "sim2": 2}
    with pytest.raises(ConfigError, match=r"keep bases 4 apart"):
        parse_config(data)
    data["camera"]["markers"] = {"nosuch": 0}
    with pytest.raises(ConfigError, match=r"^camera.markers.nosuch: unknown key"):
        parse_config(data)


def test_markers_scenario_end_to_end():
    res = run_scenario("markers", seed=2)
    assert res["completed"], res["failure"]
    assert res["correct"] and res["how"] == "marker"
    assert res["time_to_select_s"] < 1.0  # instant, next to 4+ s of localization from motion
    assert res["robot_error_m"] < 0.3


async def test_capture_api_frames_select_the_marked_robot(tmp_path):
    """Rendered frames written as an image sequence, read back through cv2.VideoCapture by the
    daemon's camera observer: the robot whose cube is in view is selected and engaged."""
    from drivers.modalities import observers
    from pointd.runtime.daemon import Supervisor
    from pointd.runtime.sdnotify import Notifier

    data = tomllib.loads((REPO / "config" / "sim.toml").read_text())
    data["bus"] = {"enabled": False}
    data["users"][0]["imu"]["target"] = [2.0, -1.0, 1.0]  # the person points at sim2 (hovering)
    for r in data["robots"]:
        r.pop("frame")  # unknown frames: only the marker can tell
    data["camera"] = {"source": str(tmp_path / "f%03d.png"), "fx": 600.0, "fy": 600.0,
                      "cx": 320.0, "cy": 240.0, "marker_size_m": 0.1, "max_fps": 10.0,
                      "markers": {"sim1": 0, "sim2": 8}}  # fmt: skip
    r_cm, t_cm = pose_facing(1.8, 20.0)
    for i in range(300):  # 30 s at 10 fps: face 1 of sim2's cube (id 9), steady
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), render(9, r_cm, t_cm, 0.1))
    cfg = parse_config(data)
    sup = Supervisor(cfg, observers=observers(cfg), notifier=Notifier(None))
    stop = asyncio.Event()
    task = asyncio.create_task(sup.run(stop))
    try:
        await wait_until(lambda: sup.running, 20, "the daemon")
        sup.command("takeoff", {"robot": "sim2"})
        snap = lambda: sup.engine.snapshot(sup.clock())  # noqa: E731
        await wait_until(lambda: snap()["robots"]["sim2"]["state"] == "following", 30, "sim2 engaged")
        assert snap()["users"]["alice"]["engaged_robot"] == "sim2"
        assert snap()["robots"]["sim1"]["frame"] is None  # never seen, never guessed
        assert sup.observers[0].detections > 3
    finally:
        stop.set()
        await asyncio.wait_for(task, 20)
