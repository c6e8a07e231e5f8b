"""Rendered camera images of ArUco markers at known poses, for the marker tests.

The marker's own image comes from OpenCV (`cv2.aruco.generateImageMarker`), framed by a white
quiet zone as printed markers are; its corners are projected through a pinhole camera
(`cv2.projectPoints`) and the picture is warped onto a grey background
(`cv2.warpPerspective`). No detector code is involved, so the detector is checked against
geometry it never saw."""

from __future__ import annotations

import cv2
import numpy as np

from drivers.aruco_camera import Intrinsics, marker_corners

CAMERA = Intrinsics(fx=600.0, fy=600.0, cx=320.0, cy=240.0)
SIZE = (640, 480)


def render(
    marker_id: int,
    r_cm: np.ndarray,
    t_cm: np.ndarray,
    size_m: float,
    camera: Intrinsics = CAMERA,
    dictionary: str = "DICT_4X4_50",
) -> np.ndarray:
    """A grey 640x480 image of marker `marker_id` whose pose in the camera is (R_cm, t_cm)."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    px = 240
    inner = cv2.aruco.generateImageMarker(d, marker_id, px)
    quiet = px // 4  # white margin, a quarter of the marker on every side
    tile = np.full((px + 2 * quiet, px + 2 * quiet), 255, np.uint8)
    tile[quiet : quiet + px, quiet : quiet + px] = inner
    scale = (px + 2 * quiet) / px
    obj = marker_corners(size_m * scale)  # the printed square with its margin
    rvec, _ = cv2.Rodrigues(np.asarray(r_cm, dtype=float))
    img_pts, _ = cv2.projectPoints(obj, rvec, np.asarray(t_cm, dtype=float), camera.matrix, camera.distortion)
    n = tile.shape[0] - 0.5  # the outer edges of the edge pixels, not their centres
    src = np.float32([[-0.5, -0.5], [n, -0.5], [n, n], [-0.5, n]])
    h = cv2.getPerspectiveTransform(src, img_pts.reshape(4, 2).astype(np.float32))
    out = cv2.warpPerspective(tile, h, SIZE, flags=cv2.INTER_LINEAR, borderValue=128)
    mask = cv2.warpPerspective(np.full_like(tile, 255), h, SIZE, flags=cv2.INTER_NEAREST)
    bg = np.full((SIZE[1], SIZE[0]), 128, np.uint8)
    return np.where(mask > 0, out, bg)


def pose_facing(distance: float, yaw_deg: float = 0.0, pitch_deg: float = 0.0, x: float = 0.0, y: float = 0.0):
    """(R_cm, t_cm): a marker `distance` ahead, turned `yaw_deg` about its vertical."""
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    # marker axes in the camera: x right, y up (camera y is down), z out toward the camera
    base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return ry @ rx @ base, np.array([x, y, distance])
