"""Property tests for the pose maths every module relies on (unit_collect.core.geometry)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from unit_collect.core import geometry as g

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 0.1)
positions = arrays(np.float64, 3, elements=st.floats(-2.0, 2.0, allow_nan=False))


def _pose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.concatenate([p, g.quat_normalize(q)])


def _same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> bool:
    return bool(np.allclose(g.canonical_quat(a), g.canonical_quat(b), atol=atol)) or bool(
        np.allclose(g.quat_to_matrix(a), g.quat_to_matrix(b), atol=atol)
    )


@settings(max_examples=60, deadline=None)
@given(quats)
def test_matrix_round_trip(q: np.ndarray) -> None:
    assert _same_rotation(g.matrix_to_quat(g.quat_to_matrix(q)), q)


@settings(max_examples=60, deadline=None)
@given(quats, quats, positions)
def test_quat_multiply_matches_matrix_product(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> None:
    ab = g.quat_multiply(g.quat_normalize(a), g.quat_normalize(b))
    np.testing.assert_allclose(g.quat_to_matrix(ab), g.quat_to_matrix(a) @ g.quat_to_matrix(b), atol=1e-9)
    np.testing.assert_allclose(g.quat_rotate(g.quat_normalize(a), v), g.quat_to_matrix(a) @ v, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(positions, quats, positions, quats)
def test_relative_pose_recovers_object(
    ps: np.ndarray, qs: np.ndarray, po: np.ndarray, qo: np.ndarray
) -> None:
    world_sensor, world_object = _pose(ps, qs), _pose(po, qo)
    rel = g.relative_pose(world_sensor, world_object)
    back = g.pose_compose(world_sensor, rel)
    np.testing.assert_allclose(back[:3], world_object[:3], atol=1e-9)
    assert _same_rotation(back[3:], world_object[3:])
    identity = g.pose_compose(world_sensor, g.pose_inverse(world_sensor))
    np.testing.assert_allclose(identity[:3], 0.0, atol=1e-9)
    assert g.quat_angle(identity[3:], np.array([0, 0, 0, 1.0])) < 1e-6


@settings(max_examples=60, deadline=None)
@given(quats, quats, st.floats(0.0, 1.0))
def test_slerp_endpoints_and_constant_speed(a: np.ndarray, b: np.ndarray, t: float) -> None:
    a, b = g.quat_normalize(a), g.quat_normalize(b)
    assert _same_rotation(g.slerp(a, b, 0.0), a, atol=1e-6)
    assert _same_rotation(g.slerp(a, b, 1.0), b, atol=1e-6)
    total = g.quat_angle(a, b)
    part = g.quat_angle(a, g.slerp(a, b, t))
    assert part == pytest.approx(t * total, abs=1e-5)


def test_slerp_takes_the_short_way() -> None:
    a = np.array([0, 0, 0, 1.0])
    b = -np.array([0, 0, np.sin(0.05), np.cos(0.05)])  # same rotation as +b, written with the other sign
    mid = g.slerp(a, b, 0.5)
    assert g.quat_angle(a, mid) == pytest.approx(0.05, abs=1e-9)


def test_interpolate_pose_is_linear_in_position() -> None:
    p0 = np.array([0, 0, 0, 0, 0, 0, 1.0])
    p1 = np.array([1.0, 2.0, -4.0, 0, 0, 0, 1.0])
    np.testing.assert_allclose(g.interpolate_pose(p0, p1, 0.25)[:3], [0.25, 0.5, -1.0])


def test_y_up_to_z_up_maps_up_axis() -> None:
    up_in_y_world = np.array([0, 1.0, 0, 0, 0, 0, 1.0])
    np.testing.assert_allclose(g.y_up_to_z_up(up_in_y_world)[:3], [0, 0, 1.0], atol=1e-12)
    forward = np.array([0, 0, 1.0, 0, 0, 0, 1.0])  # Motive's +Z (towards the viewer) becomes -Y
    np.testing.assert_allclose(g.y_up_to_z_up(forward)[:3], [0, -1.0, 0], atol=1e-12)


def test_zero_quaternion_is_an_error() -> None:
    with pytest.raises(ValueError, match="zero quaternion"):
        g.quat_normalize(np.zeros(4))


def test_wxyz_round_trip() -> None:
    q = np.array([0.1, 0.2, 0.3, 0.9])
    np.testing.assert_array_equal(g.xyzw_to_wxyz(q), [0.9, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(g.wxyz_to_xyzw(g.xyzw_to_wxyz(q)), q)
