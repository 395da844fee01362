"""Rigid transforms in SE(3) as 4x4 homogeneous matrices, with exp/log maps.

Twists are ordered ``xi = (v, w)``: translational part ``v`` (mm) first, rotation vector ``w``
(rad) second, so that ``exp(xi) = [[R(w), V(w) v], [0, 1]]``. All functions are pure and take
and return ``float64`` arrays.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["hat", "exp", "log", "compose", "inverse", "transform_points", "rotation_x",
           "rotation_y", "rotation_z", "from_rt"]

Mat = NDArray[np.float64]

_SMALL = 1e-8


def hat(w: ArrayLike) -> Mat:
    """The skew-symmetric matrix of ``w`` (3,), so that ``hat(w) @ x == cross(w, x)``."""
    x, y, z = np.asarray(w, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _so3_terms(theta: float) -> tuple[float, float, float]:
    """(sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3), Taylor-expanded near zero."""
    if theta < 1e-4:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    s = np.sin(theta)
    # 1 - cos t = 2 sin^2(t / 2) without the cancellation of the direct form for small t.
    return s / theta, 2.0 * np.sin(theta / 2.0) ** 2 / theta**2, (theta - s) / theta**3


def exp(xi: ArrayLike) -> Mat:
    """The transform ``exp(xi)`` for a twist ``xi = (v, w)`` (6,)."""
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape != (6,):
        raise ValueError(f"twist must have shape (6,), got {xi.shape}")
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    a, b, c = _so3_terms(theta)
    W = hat(w)
    W2 = W @ W
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * W + b * W2
    T[:3, 3] = (np.eye(3) + b * W + c * W2) @ v
    return T


def log(T: ArrayLike) -> Mat:
    """The twist ``xi = (v, w)`` (6,) with ``exp(xi) == T``; rotation angle in [0, pi]."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"transform must have shape (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(t) axis
    cos_theta = (np.trace(R) - 1.0) / 2.0
    # atan2 keeps the angle accurate near 0 and pi, where arccos loses half the digits.
    theta = float(np.arctan2(0.5 * np.linalg.norm(vee), cos_theta))
    if theta < 1e-4:
        w = 0.5 * vee
    elif cos_theta < -0.5:  # theta > 2 pi / 3
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part,
        # (R + R^T) / 2 = cos(t) I + (1 - cos(t)) k k^T, and its sign from the antisymmetric part.
        M = ((R + R.T) / 2.0 - cos_theta * np.eye(3)) / (1.0 - cos_theta)
        k = int(np.argmax(np.diag(M)))
        axis = M[:, k] / np.sqrt(max(M[k, k], _SMALL))
        axis /= np.linalg.norm(axis)
        if axis @ vee < 0:
            axis = -axis
        w = axis * theta
    else:
        w = theta / (2.0 * np.sin(theta)) * vee
    theta = float(np.linalg.norm(w))
    W = hat(w)
    if theta < 1e-4:
        V_inv = np.eye(3) - 0.5 * W + W @ W / 12.0
    else:
        # 1 - a / (2 b) = 1 - (t / 2) cot(t / 2), free of the cancellation in 1 - cos(t).
        half = theta / 2.0
        V_inv = np.eye(3) - 0.5 * W + (1.0 - half / np.tan(half)) / theta**2 * (W @ W)
    return np.concatenate([V_inv @ t, w])


def compose(*transforms: ArrayLike) -> Mat:
    """``T1 @ T2 @ ...``: the rightmost transform is applied first."""
    out = np.eye(4)
    for T in transforms:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def inverse(T: ArrayLike) -> Mat:
    """The inverse of a rigid transform (uses ``R^T``, no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def from_rt(R: ArrayLike, t: ArrayLike) -> Mat:
    """A 4x4 transform from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def transform_points(T: ArrayLike, points: ArrayLike) -> Mat:
    """Apply ``T`` (4, 4) to points (N, 3) or (3,)."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def _rotation(axis: int, angle_rad: float) -> Mat:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def rotation_x(angle_rad: float) -> Mat:
    """Right-handed rotation (3, 3) about x."""
    return _rotation(0, angle_rad)


def rotation_y(angle_rad: float) -> Mat:
    """Right-handed rotation (3, 3) about y."""
    return _rotation(1, angle_rad)


def rotation_z(angle_rad: float) -> Mat:
    """Right-handed rotation (3, 3) about z."""
    return _rotation(2, angle_rad)
