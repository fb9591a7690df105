"""``unit_collect.core.geometry`` against ``scipy.spatial.transform`` (Rotation, Slerp): a second opinion
from the library that does the same job (scipy is a dev dependency; the toolkit itself never imports it).

Quaternions are scalar-last (``xyzw``) in both. A quaternion and its negative are the same rotation, so
quaternions are compared through their rotation (matrices, or the angle between them).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from unit_collect.core import geometry as geo

N = 500


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(9)


def _quats(rng: np.random.Generator, n: int = N) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q[: n // 10, :3] *= 1e-9  # near identity, where the formulas change branch
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _poses(rng: np.random.Generator) -> np.ndarray:
    return np.concatenate([rng.normal(size=(N, 3)), _quats(rng)], axis=1)


def _same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(
        Rotation.from_quat(a).as_matrix(), Rotation.from_quat(b).as_matrix(), atol=atol
    )


def test_quaternion_products_rotations_and_matrices(rng: np.random.Generator) -> None:
    a, b = _quats(rng), _quats(rng)
    _same_rotation(geo.quat_multiply(a, b), (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat())
    _same_rotation(geo.quat_conjugate(a), Rotation.from_quat(a).inv().as_quat())
    v = rng.normal(size=(N, 3))
    np.testing.assert_allclose(geo.quat_rotate(a, v), Rotation.from_quat(a).apply(v), atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(a), Rotation.from_quat(a).as_matrix(), atol=1e-12)
    m = Rotation.from_quat(b).as_matrix()
    _same_rotation(geo.matrix_to_quat(m), Rotation.from_matrix(m).as_quat())
    angle = (Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude()
    np.testing.assert_allclose(geo.quat_angle(a, b), angle, atol=1e-6)  # arccos near 1 loses digits


def test_slerp_matches_scipys_slerp(rng: np.random.Generator) -> None:
    q0, q1 = _quats(rng, 200), _quats(rng, 200)
    q1[:20] = q0[:20] * -1  # the same rotation with the other sign: no motion at all
    q1[20:40] = q0[20:40] + 1e-8  # almost the same: the near-parallel branch
    for alpha in (0.0, 0.25, 0.5, 0.9, 1.0):
        ours = geo.slerp(q0, q1, alpha)
        for i in range(len(q0)):
            theirs = Slerp([0.0, 1.0], Rotation.from_quat([q0[i], q1[i]]))([alpha]).as_quat()[0]
            _same_rotation(ours[i], theirs, atol=1e-7)


def test_poses_compose_invert_and_interpolate_like_scipy(rng: np.random.Generator) -> None:
    a, b = _poses(rng), _poses(rng)
    ra, rb = Rotation.from_quat(a[:, 3:]), Rotation.from_quat(b[:, 3:])
    ab = geo.pose_compose(a, b)
    np.testing.assert_allclose(ab[:, :3], a[:, :3] + ra.apply(b[:, :3]), atol=1e-12)
    _same_rotation(ab[:, 3:], (ra * rb).as_quat())
    inv = geo.pose_inverse(a)
    np.testing.assert_allclose(inv[:, :3], -ra.inv().apply(a[:, :3]), atol=1e-12)
    _same_rotation(inv[:, 3:], ra.inv().as_quat())
    rel = geo.relative_pose(a, b)  # T_sensor_object = inverse(T_world_sensor) * T_world_object
    np.testing.assert_allclose(rel[:, :3], ra.inv().apply(b[:, :3] - a[:, :3]), atol=1e-12)
    _same_rotation(rel[:, 3:], (ra.inv() * rb).as_quat())
    mid = geo.interpolate_pose(a[:50], b[:50], 0.3)
    np.testing.assert_allclose(mid[:, :3], 0.7 * a[:50, :3] + 0.3 * b[:50, :3], atol=1e-12)
    for i in range(50):
        theirs = Slerp([0.0, 1.0], Rotation.from_quat([a[i, 3:], b[i, 3:]]))([0.3]).as_quat()[0]
        _same_rotation(mid[i, 3:], theirs, atol=1e-7)


def test_y_up_to_z_up_is_plus_90_degrees_about_x(rng: np.random.Generator) -> None:
    pose = _poses(rng)
    turn = Rotation.from_euler("x", 90, degrees=True)
    z_up = geo.y_up_to_z_up(pose)
    np.testing.assert_allclose(z_up[:, :3], turn.apply(pose[:, :3]), atol=1e-12)
    _same_rotation(z_up[:, 3:], (turn * Rotation.from_quat(pose[:, 3:])).as_quat())
    np.testing.assert_allclose(geo.y_up_to_z_up(np.array([0, 1, 0, 0, 0, 0, 1.0]))[:3], [0, 0, 1], atol=1e-12)
    # viser's scalar-first order is scipy's scalar_first (as stored: scipy keeps the sign)
    np.testing.assert_allclose(
        geo.xyzw_to_wxyz(pose[:, 3:]), Rotation.from_quat(pose[:, 3:]).as_quat(scalar_first=True), atol=1e-12
    )
    np.testing.assert_allclose(geo.wxyz_to_xyzw(geo.xyzw_to_wxyz(pose[:, 3:])), pose[:, 3:])
