"""Fiducial markers (thesis 4.2, 5.2.1): a camera on the forearm sees a robot's marker, which
identifies the robot and gives its pose, hence T_hr, at once.

Each marked robot carries a marker cube: four vertical faces with ArUco ids `base_id` ..
`base_id + 3`, face k facing the robot body's heading + k * 90 deg, centred `height_m` above
the robot's odometry position. The camera sits on the wrist, `camera_back_m` behind the
fingertip, looking along the arm (shoulder to fingertip; its image x axis horizontal, to the
right), so its pose in {H} comes from the body model and the IMU orientation. A detection is the face's pose in the camera frame (OpenCV's
convention: x right, y down, z forward; the marker's: x right, y up, z out of the face).
Then T_hr = T_hc T_cm T_mr (eq. 4.5), reduced to the engine's (x, y, z, yaw). Pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pointd.core.frames import Frame
from pointd.core.geometry import rot_z

FACES = 4


@dataclass(frozen=True)
class MarkerSpec:
    """A robot's marker cube: ids base_id..base_id+3, side `size_m`, centre `height_m` up."""

    robot: str
    base_id: int
    size_m: float = 0.08
    height_m: float = 0.05

    def face(self, marker_id: int) -> int | None:
        """Which face an id is, or None if it is not this robot's."""
        k = marker_id - self.base_id
        return k if 0 <= k < FACES else None


@dataclass(frozen=True)
class Arm:
    """Where the arm is in {H}: shoulder and fingertip."""

    shoulder: np.ndarray
    fingertip: np.ndarray


def camera_pose(arm: Arm, back_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(R_hc, p_hc): the wrist camera in {H}, looking along the arm."""
    z = np.asarray(arm.fingertip, dtype=float) - np.asarray(arm.shoulder, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:  # pointing straight up or down: any horizontal x
        x = np.array([0.0, -1.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z]), np.asarray(arm.fingertip, dtype=float) - back_m * z


def face_pose_body(spec: MarkerSpec, face: int) -> tuple[np.ndarray, np.ndarray]:
    """(R_bm, p_bm): face `face` in the robot body frame (x forward, z up)."""
    a = face * math.pi / 2.0
    out = np.array([math.cos(a), math.sin(a), 0.0])  # the face's normal, out of the cube
    up = np.array([0.0, 0.0, 1.0])
    x_m = np.cross(up, out)  # seen from outside, the marker's x is to the right
    r = np.column_stack([x_m, up, out])
    return r, out * spec.size_m / 2.0 + np.array([0.0, 0.0, spec.height_m])


def frame_from_marker(
    arm: Arm,
    spec: MarkerSpec,
    marker_id: int,
    r_cm: np.ndarray,
    t_cm: np.ndarray,
    robot_r: np.ndarray,
    robot_yaw_r: float,
    camera_back_m: float = 0.1,
) -> Frame | None:
    """T_hr from one detection of face `marker_id` of `spec`'s cube; None if not its id."""
    face = spec.face(marker_id)
    if face is None:
        return None
    r_hc, p_hc = camera_pose(arm, camera_back_m)
    r_hm = r_hc @ np.asarray(r_cm, dtype=float)
    p_hm = r_hc @ np.asarray(t_cm, dtype=float).reshape(3) + p_hc
    r_bm, p_bm = face_pose_body(spec, face)
    r_rb = rot_z(robot_yaw_r)
    r_rm = r_rb @ r_bm
    p_rm = r_rb @ p_bm + np.asarray(robot_r, dtype=float)
    r_hr = r_hm @ r_rm.T  # T_hr = T_hm T_rm^-1
    t_hr = p_hm - r_hr @ p_rm
    yaw = math.atan2(r_hr[1, 0], r_hr[0, 0])  # 4 DoF: gravity is known to both
    return (float(t_hr[0]), float(t_hr[1]), float(t_hr[2]), yaw)


def detection_from_truth(
    arm: Arm,
    spec: MarkerSpec,
    face: int,
    frame: Frame,
    robot_r: np.ndarray,
    robot_yaw_r: float,
    camera_back_m: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """(R_cm, t_cm) a camera on `arm` sees for face `face` of a robot in the true `frame`
    (for the simulator and tests: the inverse of `frame_from_marker`)."""
    r_hc, p_hc = camera_pose(arm, camera_back_m)
    r_bm, p_bm = face_pose_body(spec, face)
    r_hr = rot_z(frame[3])
    r_hm = r_hr @ rot_z(robot_yaw_r) @ r_bm
    p_hm = r_hr @ (rot_z(robot_yaw_r) @ p_bm + np.asarray(robot_r, dtype=float)) + np.array(frame[:3])
    return r_hc.T @ r_hm, r_hc.T @ (p_hm - p_hc)


def visible_face(r_cm: np.ndarray, t_cm: np.ndarray, max_angle_deg: float = 60.0) -> bool:
    """Whether a face at this pose is seen (in front of the camera, turned toward it)."""
    t = np.asarray(t_cm, dtype=float)
    if t[2] <= 0:
        return False
    normal = np.asarray(r_cm, dtype=float)[:, 2]
    cos = float(-normal @ t / np.linalg.norm(t))
    return cos >= math.cos(math.radians(max_angle_deg))

