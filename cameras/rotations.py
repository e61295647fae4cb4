"""Rotation helpers in float64: unit quaternions (scalar last, ``(x, y, z, w)``) and axis-angle.

All functions are vectorised over leading dimensions. Quaternions follow the Hamilton
convention, so ``quat_to_matrix(q) @ v`` rotates ``v`` by ``q``, matching
:class:`scipy.spatial.transform.Rotation` with scalar-last input.
"""

from __future__ import annotations

import numpy as np

from ._checks import as_points

__all__ = [
    "quat_normalize",
    "quat_multiply",
    "quat_conjugate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_slerp",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
]


def quat_normalize(q) -> np.ndarray:
    """Unit quaternions ``(..., 4)``, sign fixed so that ``w >= 0``."""
    q = as_points(q, name="q", last=4)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_conjugate(q) -> np.ndarray:
    """The inverse rotation of unit quaternions ``(..., 4)``."""
    q = as_points(q, name="q", last=4)
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``), shapes broadcast."""
    a = as_points(a, name="a", last=4)
    b = as_points(b, name="b", last=4)
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (normalised first)."""
    q = as_points(q, name="q", last=4)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` (``w >= 0``) of rotation matrices ``(..., 3, 3)``.

    Uses the numerically stable branch on the largest of ``w, x, y, z`` (Shepperd 1978).
    """
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], tr], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    # branch w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    qw = np.stack(
        [(m[..., 2, 1] - m[..., 1, 2]) / s, (m[..., 0, 2] - m[..., 2, 0]) / s,
         (m[..., 1, 0] - m[..., 0, 1]) / s, 0.25 * s], axis=-1)
    sx = np.sqrt(np.maximum(1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 1e-300)) * 2.0
    qx = np.stack(
        [0.25 * sx, (m[..., 0, 1] + m[..., 1, 0]) / sx, (m[..., 0, 2] + m[..., 2, 0]) / sx,
         (m[..., 2, 1] - m[..., 1, 2]) / sx], axis=-1)
    sy = np.sqrt(np.maximum(1.0 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2], 1e-300)) * 2.0
    qy = np.stack(
        [(m[..., 0, 1] + m[..., 1, 0]) / sy, 0.25 * sy, (m[..., 1, 2] + m[..., 2, 1]) / sy,
         (m[..., 0, 2] - m[..., 2, 0]) / sy], axis=-1)
    sz = np.sqrt(np.maximum(1.0 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1], 1e-300)) * 2.0
    qz = np.stack(
        [(m[..., 0, 2] + m[..., 2, 0]) / sz, (m[..., 1, 2] + m[..., 2, 1]) / sz, 0.25 * sz,
         (m[..., 1, 0] - m[..., 0, 1]) / sz], axis=-1)
    q = np.where((k == 3)[..., None], qw, np.where((k == 0)[..., None], qx,
                 np.where((k == 1)[..., None], qy, qz)))
    return quat_normalize(q)


def quat_slerp(q0, q1, t) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions; ``t`` in [0, 1] broadcasts.

    Takes the short arc and keeps unit norm; falls back to normalised linear interpolation
    where the two rotations are nearly equal.
    """
    q0 = as_points(q0, name="q0", last=4)
    q1 = as_points(q1, name="q1", last=4)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_to_matrix(rvec) -> np.ndarray:
    """Rodrigues' formula: rotation vectors ``(..., 3)`` (radians) to matrices ``(..., 3, 3)``.

    ``R = I + sin(t)/t [r]x + (1 - cos(t))/t^2 [r]x^2`` with ``t = |r|``, using Taylor
    coefficients for ``t < 1e-4`` so tiny rotations stay exact.
    """
    r = as_points(rvec, name="rvec")
    t2 = np.sum(r * r, axis=-1)
    t = np.sqrt(t2)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(r.shape[:-1] + (3, 3))
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def matrix_to_axis_angle(m) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (radians, angle in [0, pi]) of matrices ``(..., 3, 3)``."""
    q = matrix_to_quat(m)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return v * scale[..., None]
