"""Rigid-body maths on numpy arrays, in the conventions of :mod:`unit_collect.core.conventions`.

Quaternions are scalar-last ``(qx, qy, qz, qw)``; poses are ``(..., 7)`` vectors
``(x, y, z, qx, qy, qz, qw)`` with positions in metres. Functions broadcast over leading axes.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``(..., 4)``; raises ``ValueError`` on a zero quaternion."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError("cannot normalise a zero quaternion")
    return q / n


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``(..., 4)`` (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``), scalar-last."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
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


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector(s) ``v`` ``(..., 3)`` by unit quaternion(s) ``q`` ``(..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` of unit quaternion(s) ``(..., 4)``."""
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) ``(..., 4)`` with ``qw >= 0`` from rotation matrices ``(..., 3, 3)``."""
    m = np.asarray(m, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        # Shepperd's method: pivot on the largest of trace and diagonal for numerical stability.
        tr = np.trace(r)
        k = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
        if k == 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            out[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
        elif k == 1:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            out[i] = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
        elif k == 2:
            s = 2.0 * np.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2])
            out[i] = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2])
            out[i] = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    out = canonical_quat(out)
    return out.reshape((*m.shape[:-2], 4))


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """The unit quaternion of the same rotation with ``qw >= 0`` (``q`` and ``-q`` are one rotation)."""
    q = quat_normalize(q)
    return np.where(q[..., 3:] < 0, -q, q)


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle in radians between unit quaternions: ``2 arccos |<a, b>|`` (sign-invariant)."""
    d = np.abs(np.sum(quat_normalize(a) * quat_normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from ``q0`` (alpha 0) to ``q1`` (alpha 1) along the shorter arc."""
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    alpha = np.asarray(alpha, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(near, alpha, np.sin(alpha * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def pose_inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse of pose(s) ``(..., 7)``: if ``pose`` is ``T_a_b`` the result is ``T_b_a``."""
    pose = np.asarray(pose, dtype=np.float64)
    q_inv = quat_conjugate(quat_normalize(pose[..., 3:]))
    return np.concatenate([-quat_rotate(q_inv, pose[..., :3]), q_inv], axis=-1)


def pose_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``T_x_z = T_x_y * T_y_z`` for poses ``a = T_x_y`` and ``b = T_y_z``, each ``(..., 7)``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    qa = quat_normalize(a[..., 3:])
    return np.concatenate(
        [a[..., :3] + quat_rotate(qa, b[..., :3]), quat_normalize(quat_multiply(qa, b[..., 3:]))], axis=-1
    )


def relative_pose(world_sensor: np.ndarray, world_object: np.ndarray) -> np.ndarray:
    """The object's pose in the sensor frame: ``inverse(T_world_sensor) * T_world_object``."""
    return pose_compose(pose_inverse(world_sensor), world_object)


def interpolate_pose(p0: np.ndarray, p1: np.ndarray, alpha: np.ndarray | float) -> np.ndarray:
    """Pose between ``p0`` and ``p1``: position linear, rotation slerp; ``alpha`` in ``[0, 1]``."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)[..., None]
    return np.concatenate(
        [p0[..., :3] + a * (p1[..., :3] - p0[..., :3]), slerp(p0[..., 3:], p1[..., 3:], alpha)], -1
    )


# Motive streams Y-up; we use Z-up. This rotation (+90 deg about X) maps a Y-up world to a Z-up one.
Y_UP_TO_Z_UP: np.ndarray = np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])


def y_up_to_z_up(pose: np.ndarray) -> np.ndarray:
    """Re-express world pose(s) ``(..., 7)`` given in a Y-up world in the Z-up world."""
    world = np.concatenate([np.zeros(3), Y_UP_TO_Z_UP])
    return pose_compose(np.broadcast_to(world, np.shape(pose)), pose)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Scalar-first order (viser, scipy's ``scalar_first``) from our scalar-last order."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Our scalar-last order from scalar-first order."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)
