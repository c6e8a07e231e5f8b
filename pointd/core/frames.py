"""The frame T_hr without localization from motion: predefined heading (4.3), global frame (4.1).

Both give the same `Frame` (x, y, z, yaw: p_H = Rz(yaw) p_R + t) the engine uses.

* Predefined heading: the robot starts in front of the user facing away from them, so its
  heading in {H} is the bearing from the user to it. One pointing gesture at the robot gives
  where it is: the ray meets the horizontal plane at the robot's own height (from its
  odometry; the floor for a landed robot). Errors: how well the robot was placed facing away,
  and the pointing ray's own error at that distance.
* Global frame: the robot's poses come from a shared world frame {W} (motion capture, RTK
  GNSS, UWB: its odometry frame is {W}) and so does the user's pose T_wh (a tracker, a
  phone's AR pose, or a fixed place in {W}): T_hr = T_wh^-1 (eq. 4.1 with T_wr = I). No
  localization step at all; the error is the trackers'.
"""

from __future__ import annotations

import math

import numpy as np

from pointd.core.geometry import rot_z, wrap_angle
from pointd.core.pointing import Ray
from pointd.core.surfaces import HorizontalPlane

Frame = tuple[float, float, float, float]
LOCALIZATION_METHODS = ("motion", "heading", "global")


def frame_from_heading(ray: Ray, robot_r: np.ndarray, robot_yaw_r: float) -> Frame | None:
    """T_hr from one ray at a robot that faces away from the user; None if the ray misses its
    height (pointing above a landed robot, or below a hovering one from above)."""
    p_r = np.asarray(robot_r, dtype=float)
    hit = HorizontalPlane(float(p_r[2])).intersect(ray)
    if hit is None or math.hypot(hit[0], hit[1]) < 0.3:
        return None  # behind the user, or (nearly) on top of them: no bearing
    yaw = float(wrap_angle(math.atan2(hit[1], hit[0]) - robot_yaw_r))
    t = hit - rot_z(yaw) @ p_r
    return (float(t[0]), float(t[1]), 0.0, yaw)


def frame_from_world(user_w: Frame) -> Frame:
    """T_hr for a robot whose odometry frame is {W}, given the user's pose T_wh in {W}."""
    return invert(user_w)


def compose(a: Frame, b: Frame) -> Frame:
    """The frame of applying `b` then `a` (p -> a(b(p)))."""
    ta = np.array(a[:3], dtype=float)
    tb = np.array(b[:3], dtype=float)
    t = rot_z(a[3]) @ tb + ta
    return (float(t[0]), float(t[1]), float(t[2]), float(wrap_angle(a[3] + b[3])))


def invert(a: Frame) -> Frame:
    """The inverse frame."""
    t = -(rot_z(-a[3]) @ np.array(a[:3], dtype=float))
    return (float(t[0]), float(t[1]), float(t[2]), float(wrap_angle(-a[3])))
