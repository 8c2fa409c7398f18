"""Quaternion and axis-angle helpers (quaternions are wxyz, MuJoCo's convention)."""

from __future__ import annotations

import mujoco
import numpy as np


def quat_from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternion wxyz for a rotation vector (axis times angle, radians)."""
    quat_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
    angle = float(np.linalg.norm(rotvec))
    if angle > 1e-12:
        mujoco.mju_axisAngle2Quat(quat_wxyz, np.asarray(rotvec, dtype=float) / angle, angle)
    return quat_wxyz


def quat_multiply(a_wxyz: np.ndarray, b_wxyz: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a)."""
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a_wxyz, dtype=float), np.asarray(b_wxyz, dtype=float))
    return out


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion wxyz of a 3x3 rotation matrix, with w >= 0 so equal rotations compare equal."""
    quat_wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(quat_wxyz, np.asarray(rot, dtype=float).reshape(9))
    return quat_wxyz if quat_wxyz[0] >= 0 else -quat_wxyz


def matrix_from_quat(quat_wxyz: np.ndarray) -> np.ndarray:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(quat_wxyz, dtype=float))
    return rot.reshape(3, 3)


def rotation_error(a_wxyz: np.ndarray, b_wxyz: np.ndarray) -> np.ndarray:
    """Rotation vector r with quat(r) * b = a: the world-frame rotation that takes b to a."""
    diff = quat_multiply(a_wxyz, np.array([b_wxyz[0], -b_wxyz[1], -b_wxyz[2], -b_wxyz[3]]))
    if diff[0] < 0:
        diff = -diff
    rotvec = np.zeros(3)
    mujoco.mju_quat2Vel(rotvec, diff, 1.0)
    return rotvec


def tilt_from_down(quat_wxyz: np.ndarray) -> float:
    """Angle (radians) between the tool's approach axis (its local +z) and the world's -z."""
    approach = matrix_from_quat(quat_wxyz)[:, 2]
    return float(np.arccos(np.clip(-approach[2], -1.0, 1.0)))
