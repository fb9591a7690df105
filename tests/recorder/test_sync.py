"""Property and unit tests for pose alignment (unit_collect.core.sync)."""

from __future__ import annotations

import random
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from unit_collect.core import geometry as g
from unit_collect.core.sync import INVALID_POSE, PoseBuffer, align_pose

positions = arrays(np.float64, 3, elements=st.floats(-2.0, 2.0, allow_nan=False))
quats = arrays(np.float64, 4, elements=st.floats(-1.0, 1.0, allow_nan=False)).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
axes = arrays(np.float64, 3, elements=st.floats(-1.0, 1.0, allow_nan=False)).filter(
    lambda v: np.linalg.norm(v) > 0.1
)


def _pose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.concatenate([p, g.quat_normalize(q)])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


class _Motion:
    """Constant linear and angular velocity: the case where lerp + slerp are exact."""

    def __init__(self, p0: np.ndarray, v: np.ndarray, q0: np.ndarray, axis: np.ndarray, w: float) -> None:
        self.p0, self.v, self.q0, self.axis, self.w = p0, v, g.quat_normalize(q0), axis, w

    def __call__(self, t: float) -> np.ndarray:
        q = g.quat_multiply(_axis_angle(self.axis, self.w * t), self.q0)
        return np.concatenate([self.p0 + self.v * t, q])


def _fill(buf: PoseBuffer, motion: _Motion, times: np.ndarray) -> None:
    for t in times:
        buf.add(float(t), motion(float(t)), True)


@settings(max_examples=25, deadline=None)
@given(positions, positions, quats, axes, st.floats(-3.0, 3.0), st.floats(0.0, 1.0))
def test_interpolation_is_exact_for_constant_velocity(
    p0: np.ndarray, v: np.ndarray, q0: np.ndarray, axis: np.ndarray, w: float, frac: float
) -> None:
    motion = _Motion(p0, v, q0, axis, w)
    times = np.arange(0.0, 1.0, 1 / 120)
    buf = PoseBuffer("body")
    _fill(buf, motion, times)
    t = float(times[0] + frac * (times[-1] - times[0]))
    pose, valid = buf.sample(t)
    assert valid
    np.testing.assert_allclose(pose[:3], motion(t)[:3], atol=1e-9)
    assert g.quat_angle(pose[3:], motion(t)[3:]) < 1e-6


@settings(max_examples=25, deadline=None)
@given(positions, quats, positions, quats, positions, quats, st.floats(0.0, 0.99))
def test_align_pose_is_relative_pose_and_world_invariant(
    ps: np.ndarray,
    qs: np.ndarray,
    po: np.ndarray,
    qo: np.ndarray,
    pg: np.ndarray,
    qg: np.ndarray,
    frac: float,
) -> None:
    """The same rigid motion of the whole world leaves T_sensor_object unchanged."""
    sensor_motion = _Motion(ps, np.array([0.1, 0.0, -0.2]), qs, np.array([0.0, 0.0, 1.0]), 1.0)
    object_motion = _Motion(po, np.array([-0.05, 0.2, 0.0]), qo, np.array([1.0, 0.0, 0.0]), -2.0)
    shift = _pose(pg, qg)
    times = np.arange(0.0, 0.5, 1 / 120)
    bufs = {name: PoseBuffer(name) for name in ("s", "o", "s2", "o2")}
    for t in times:
        ws, wo = sensor_motion(float(t)), object_motion(float(t))
        bufs["s"].add(float(t), ws)
        bufs["o"].add(float(t), wo)
        bufs["s2"].add(float(t), g.pose_compose(shift, ws))
        bufs["o2"].add(float(t), g.pose_compose(shift, wo))
    t = float(frac * times[-1])
    rel, valid = align_pose(t, bufs["s"], bufs["o"])
    rel2, valid2 = align_pose(t, bufs["s2"], bufs["o2"])
    assert valid and valid2
    expected = g.relative_pose(sensor_motion(t), object_motion(t))
    np.testing.assert_allclose(rel[:3], expected[:3], atol=1e-6)
    assert g.quat_angle(rel[3:], expected[3:]) < 1e-5
    assert rel[6] >= 0.0  # canonical quaternion
    np.testing.assert_allclose(rel2[:3], rel[:3], atol=1e-6)
    assert g.quat_angle(rel2[3:], rel[3:]) < 1e-5


@settings(max_examples=20, deadline=None)
@given(st.randoms(use_true_random=False))
def test_insertion_order_does_not_matter(rnd: random.Random) -> None:
    motion = _Motion(np.zeros(3), np.array([1.0, 2.0, 3.0]), np.array([0, 0, 0, 1.0]), np.ones(3), 2.0)
    times = list(np.arange(0.0, 0.3, 1 / 120))
    in_order, shuffled = PoseBuffer("a"), PoseBuffer("b")
    _fill(in_order, motion, np.array(times))
    rnd.shuffle(times)
    _fill(shuffled, motion, np.array(times))
    for t in np.linspace(0.0, 0.29, 17):
        a, va = in_order.sample(float(t))
        b, vb = shuffled.sample(float(t))
        assert va and vb
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_sample_at_a_sample_time_returns_it() -> None:
    buf = PoseBuffer()
    pose = _pose(np.array([0.1, 0.2, 0.3]), np.array([0.1, 0.2, 0.3, 0.9]))
    buf.add(1.0, pose)
    buf.add(1.01, pose + np.array([1.0, 0, 0, 0, 0, 0, 0]))
    out, valid = buf.sample(1.0)
    assert valid
    np.testing.assert_allclose(out, pose)


def test_outside_the_buffer_is_invalid() -> None:
    buf = PoseBuffer()
    assert not buf.sample(0.0)[1]  # empty
    for t in (1.0, 1.01, 1.02):
        buf.add(t, INVALID_POSE)
    assert not buf.sample(0.99)[1]
    assert not buf.sample(1.03)[1]
    assert buf.sample(1.015)[1]


def test_untracked_bracket_is_invalid_but_neighbours_are_not() -> None:
    buf = PoseBuffer()
    pose = _pose(np.zeros(3), np.array([0, 0, 0, 1.0]))
    for i, t in enumerate(np.arange(0, 0.1, 0.01)):
        buf.add(float(t), pose, valid=(i != 5))
    assert not buf.sample(0.045)[1]
    assert not buf.sample(0.055)[1]
    assert buf.sample(0.035)[1]
    assert buf.sample(0.065)[1]
    out, valid = buf.sample(0.05)  # exactly the untracked sample
    assert not valid
    np.testing.assert_array_equal(out, INVALID_POSE)


def test_gap_longer_than_bound_is_invalid() -> None:
    buf = PoseBuffer()
    pose = _pose(np.zeros(3), np.array([0, 0, 0, 1.0]))
    buf.add(0.0, pose)
    buf.add(0.06, pose)
    assert not buf.sample(0.03)[1]
    assert buf.sample(0.03, max_gap_s=0.1)[1]


def test_garbage_poses_are_stored_untracked() -> None:
    buf = PoseBuffer()
    buf.add(0.0, np.array([np.nan, 0, 0, 0, 0, 0, 1.0]))
    buf.add(0.01, np.zeros(7))  # zero quaternion: what a lost body may carry
    latest = buf.latest()
    assert latest is not None and not latest.valid
    assert not buf.sample(0.005)[1]


def test_bad_input_is_rejected_with_the_buffer_name() -> None:
    buf = PoseBuffer("usb_plug")
    with pytest.raises(ValueError, match=r"usb_plug.*shape"):
        buf.add(0.0, np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        buf.add(float("nan"), INVALID_POSE)
    with pytest.raises(ValueError, match="horizon"):
        PoseBuffer("x", horizon_s=0)


def test_horizon_bounds_the_buffer() -> None:
    buf = PoseBuffer(horizon_s=1.0)
    for t in np.arange(0.0, 5.0, 1 / 120):
        buf.add(float(t), INVALID_POSE)
    span = buf.span()
    assert span is not None
    assert span[1] - span[0] <= 1.0
    assert len(buf) <= 121


def test_latency_offset_shifts_the_lookup_time() -> None:
    motion = _Motion(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 0, 1.0]), np.ones(3), 0.0)
    buf = PoseBuffer()
    _fill(buf, motion, np.arange(0.0, 1.0, 1 / 120))
    pose, valid = align_pose(0.5, None, buf, latency_offset_s=-0.02)
    assert valid
    assert pose[0] == pytest.approx(0.48, abs=1e-9)
    rel, valid = align_pose(0.5, buf, buf)
    assert valid
    np.testing.assert_allclose(rel, INVALID_POSE, atol=1e-9)  # a body relative to itself: identity


def test_align_pose_needs_both_bodies_valid() -> None:
    pose = _pose(np.zeros(3), np.array([0, 0, 0, 1.0]))
    sensor, obj = PoseBuffer("sensor"), PoseBuffer("object")
    for t in np.arange(0.0, 0.1, 0.01):
        sensor.add(float(t), pose, valid=False)
        obj.add(float(t), pose)
    assert align_pose(0.05, None, obj)[1]
    out, valid = align_pose(0.055, sensor, obj)
    assert not valid
    np.testing.assert_array_equal(out, INVALID_POSE)


def test_concurrent_writer_and_readers() -> None:
    motion = _Motion(np.zeros(3), np.array([0.1, 0, 0]), np.array([0, 0, 0, 1.0]), np.ones(3), 1.0)
    buf = PoseBuffer(horizon_s=0.5)
    errors: list[BaseException] = []
    done = threading.Event()

    def write() -> None:
        for t in np.arange(0.0, 3.0, 1 / 360):
            buf.add(float(t), motion(float(t)))
        done.set()

    def read() -> None:
        try:
            while not done.is_set():
                span = buf.span()
                if span:
                    pose, valid = buf.sample((span[0] + span[1]) / 2)
                    if valid and abs(pose[0] - 0.1 * (span[0] + span[1]) / 2) > 1e-3:
                        raise AssertionError(f"torn read: {pose}")
        except BaseException as e:  # pragma: no cover - only on failure
            errors.append(e)

    threads = [threading.Thread(target=write), *(threading.Thread(target=read) for _ in range(2))]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=30)
    assert not errors
    assert len(buf) <= int(0.5 * 360) + 2
