"""Rotation conventions used by the action contract: extrinsic x-y-z Euler angles."""

import numpy as np


def euler_xyz_matrix(rpy) -> np.ndarray:
    """Extrinsic x-y-z rotation (roll about x, then pitch about y, then yaw about z): Rz @ Ry @ Rx."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def euler_xyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Inverse of `euler_xyz_matrix` (pitch in [-pi/2, pi/2])."""
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def rotation_angle(R: np.ndarray) -> float:
    """Angle  [rad] of a rotation matrix."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def wrap_angle(a: float, period: float = 2 * np.pi) -> float:
    """`a` wrapped into [-period/2, period/2)."""
    return float((a + period / 2) % period - period / 2)
