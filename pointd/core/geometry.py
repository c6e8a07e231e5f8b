"""Small shared geometry helpers: rotations, quaternions, angles.

Conventions (see ARCHITECTURE.md): quaternions are (w, x, y, z) and rotate
vectors from a body frame into a world frame (``v_world = R(q) @ v_body``);
frames are right-handed with z up; angles are radians. Everything here is pure
numpy and never returns NaN for valid input.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike

log = logging.getLogger(__name__)

#: Quaternions with a norm below this are rejected as meaningless.
MIN_QUAT_NORM = 1e-6


def rot_z(yaw: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +z by `yaw` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def normalize_quats(q: ArrayLike) -> np.ndarray:
    """Validate and normalise quaternions of shape (..., 4), (w, x, y, z).

    Raises ValueError on non-finite components or a norm near zero, so a bad
    sensor reading never turns into NaN further down.
    """
    arr = np.asarray(q, dtype=float)
    if arr.shape[-1:] != (4,):
        raise ValueError(f"quaternion must have 4 components (w, x, y, z), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("quaternion has non-finite components")
    # Scale by the largest component first so huge values cannot overflow the norm.
    scale = np.max(np.abs(arr), axis=-1, keepdims=True)
    if np.any(scale < MIN_QUAT_NORM / 2):
        raise ValueError("quaternion norm is ~zero")
    scaled = arr / scale
    norm = np.linalg.norm(scaled, axis=-1, keepdims=True)
    if np.any(norm * scale < MIN_QUAT_NORM):
        raise ValueError("quaternion norm is ~zero")
    return scaled / norm


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion; vectorised over leading axes.

    The quaternion is normalised first. Raises ValueError if it is non-finite or
    has ~zero norm. Shape (4,) gives (3, 3); (N, 4) gives (N, 3, 3).
    """
    u = normalize_quats(q)
    w, x, y, z = u[..., 0], u[..., 1], u[..., 2], u[..., 3]
    out = np.empty(u.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(R: ArrayLike) -> tuple[float, float, float, float]:
    """(w, x, y, z) unit quaternion of a rotation matrix, with w >= 0.

    Raises ValueError if `R` is not a finite 3x3 proper rotation (tolerance 1e-6).
    """
    return rotation_to_quat(check_rotation(R))


def rotation_to_quat(m: np.ndarray) -> tuple[float, float, float, float]:
    """`matrix_to_quat` without the validity check, for matrices known to be rotations."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    # Shepperd's method: pick the largest of w, x, y, z to divide by.
    cands = [tr, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
        s = math.sqrt(max(tr + 1.0, 0.0)) * 2
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    elif k == 1:
        s = math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0)) * 2
        q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
    elif k == 2:
        s = math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0)) * 2
        q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
    else:
        s = math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0)) * 2
        q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
    arr = np.array(q)
    arr /= np.linalg.norm(arr)
    if arr[0] < 0:
        arr = -arr
    return (float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


def check_rotation(R: ArrayLike, tol: float = 1e-6) -> np.ndarray:
    """Return `R` as a float (3, 3) array after checking it is a proper rotation."""
    m = np.asarray(R, dtype=float)
    if m.shape != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("rotation matrix has non-finite entries")
    if not np.allclose(m @ m.T, np.eye(3), atol=tol) or np.linalg.det(m) < 0:
        raise ValueError("matrix is not a proper rotation (orthonormal, det +1)")
    return m


def angle_between(a: ArrayLike, b: ArrayLike) -> float | np.ndarray:
    """Unsigned angle in [0, pi] between vectors; vectorised over leading axes.

    Uses atan2(|a x b|, a . b), which stays accurate near 0 and pi and returns
    0 (not NaN) if either vector is zero.
    """
    va = np.asarray(a, dtype=float)
    vb = np.asarray(b, dtype=float)
    cross = np.linalg.norm(np.cross(va, vb), axis=-1)
    dot = np.sum(va * vb, axis=-1)
    ang = np.arctan2(cross, dot)
    if np.ndim(ang) == 0:
        return float(ang)
    return ang


def wrap_angle(a: float | ArrayLike) -> float | np.ndarray:
    """Wrap an angle (or array of angles) to (-pi, pi]."""
    arr = np.asarray(a, dtype=float)
    w = np.pi - np.mod(np.pi - arr, 2 * np.pi)
    if np.ndim(w) == 0:
        return float(w)
    return w


def elevation(from_point: ArrayLike, to_point: ArrayLike) -> float:
    """Elevation angle (radians, [-pi/2, pi/2]) of `to_point` seen from `from_point`.

    Zero for coincident points; +pi/2 for a point straight above.
    """
    d = np.asarray(to_point, dtype=float) - np.asarray(from_point, dtype=float)
    return float(math.atan2(d[2], math.hypot(d[0], d[1])))


def heading(v: ArrayLike) -> float:
    """Yaw (radians, about z) of the horizontal projection of `v`."""
    arr = np.asarray(v, dtype=float)
    return float(math.atan2(arr[1], arr[0]))


def unit(v: ArrayLike) -> np.ndarray:
    """`v` scaled to unit length (over the last axis); ValueError for ~zero vectors."""
    arr = np.asarray(v, dtype=float)
    n = np.linalg.norm(arr, axis=-1, keepdims=True)
    if not np.all(np.isfinite(arr)) or np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero or non-finite vector")
    return arr / n
