"""Time alignment of motion-capture poses to tactile frames.

Motion capture streams each rigid body at 120-360 Hz; the tactile sensor delivers frames at its own
times. For a frame captured at host time ``t`` we want the pose the bodies had at ``t``, not the pose of
whichever packet happened to arrive last. :class:`PoseBuffer` keeps a short, time-sorted history of one
rigid body's world pose; :meth:`PoseBuffer.sample` interpolates it at ``t`` (position linear, rotation
slerp, through :func:`unit_collect.core.geometry.interpolate_pose`), and :func:`align_pose` turns two such
histories into the object's pose in the sensor frame,
``T_sensor_object = inverse(T_world_sensor(t)) * T_world_object(t)``.

A pose is only trusted when it is bracketed by two tracked samples that are close in time: the result
is flagged invalid (``valid = False``) when ``t`` lies outside the buffer, when either bracketing sample
is untracked, or when the bracket spans more than ``max_gap_s``. An invalid result still carries a finite
pose (:data:`INVALID_POSE`, the identity) so that stored arrays stay finite; readers filter on the
``pose_valid`` flag.

All times are seconds on this host's wall clock (see :mod:`unit_collect.core.conventions`).
"""

from __future__ import annotations

import bisect
import threading
from typing import NamedTuple

import numpy as np

from unit_collect.core.conventions import POSE6D_DIM
from unit_collect.core.geometry import canonical_quat, interpolate_pose, relative_pose

DEFAULT_MAX_GAP_S = 0.05
DEFAULT_HORIZON_S = 10.0

#: The pose written for frames whose pose is not valid: identity, finite, recognisable.
INVALID_POSE: np.ndarray = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
INVALID_POSE.setflags(write=False)


class PoseSample(NamedTuple):
    """One mocap sample of one rigid body: host time (s), world pose ``(7,)``, tracking-valid flag."""

    t: float
    pose: np.ndarray
    valid: bool


class PoseBuffer:
    """A thread-safe, time-sorted ring buffer of one rigid body's world poses, bounded in seconds.

    Samples usually arrive in time order (one per mocap frame, from the receive thread) and are
    appended; an out-of-order sample is inserted at its place. Samples older than ``horizon_s`` before
    the newest one are dropped. Readers (the recorder's tick thread) call :meth:`sample` concurrently.
    """

    def __init__(self, name: str = "", *, horizon_s: float = DEFAULT_HORIZON_S) -> None:
        if not horizon_s > 0:
            raise ValueError(f"PoseBuffer {name!r}: horizon_s must be > 0, got {horizon_s}")
        self.name = name
        self.horizon_s = float(horizon_s)
        self._lock = threading.Lock()
        self._t: list[float] = []
        self._pose: list[np.ndarray] = []
        self._valid: list[bool] = []

    def add(self, t: float, pose: np.ndarray, valid: bool = True) -> None:
        """Insert a sample at host time ``t`` (s); ``pose`` is ``(7,)`` xyz + quaternion (xyzw).

        Raises ``ValueError`` for a pose of the wrong shape or a non-finite time; a tracked sample with
        a non-finite or zero-quaternion pose is stored as untracked (Motive sends garbage when lost).
        """
        t = float(t)
        if not np.isfinite(t):
            raise ValueError(f"PoseBuffer {self.name!r}: sample time must be finite, got {t}")
        p = np.array(pose, dtype=np.float64).reshape(-1)
        if p.shape != (POSE6D_DIM,):
            raise ValueError(f"PoseBuffer {self.name!r}: pose must have shape (7,), got {np.shape(pose)}")
        if not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
            valid = False
            p = INVALID_POSE.copy()
        with self._lock:
            i = bisect.bisect_right(self._t, t)  # == len(...) in the usual in-order case
            self._t.insert(i, t)
            self._pose.insert(i, p)
            self._valid.insert(i, bool(valid))
            cut = bisect.bisect_left(self._t, self._t[-1] - self.horizon_s)
            if cut:
                del self._t[:cut], self._pose[:cut], self._valid[:cut]

    def sample(self, t: float, *, max_gap_s: float = DEFAULT_MAX_GAP_S) -> tuple[np.ndarray, bool]:
        """The pose ``(7,)`` interpolated at host time ``t`` and whether it can be trusted.

        A sample exactly at ``t`` is returned as is. Otherwise the two samples around ``t`` are
        interpolated (position linearly, rotation by slerp). Invalid (pose = :data:`INVALID_POSE`) when
        ``t`` is outside the buffered span, a bracketing sample is untracked, or the bracket is longer
        than ``max_gap_s``.
        """
        with self._lock:
            n = len(self._t)
            i = bisect.bisect_left(self._t, t)
            if i < n and self._t[i] == t:
                return (self._pose[i].copy(), True) if self._valid[i] else (INVALID_POSE.copy(), False)
            if i == 0 or i == n:
                return INVALID_POSE.copy(), False
            t0, t1 = self._t[i - 1], self._t[i]
            if not (self._valid[i - 1] and self._valid[i]) or t1 - t0 > max_gap_s:
                return INVALID_POSE.copy(), False
            p0, p1 = self._pose[i - 1], self._pose[i]
        return interpolate_pose(p0, p1, (t - t0) / (t1 - t0)), True

    def latest(self) -> PoseSample | None:
        """The newest sample, or ``None`` when the buffer is empty."""
        with self._lock:
            if not self._t:
                return None
            return PoseSample(self._t[-1], self._pose[-1].copy(), self._valid[-1])

    def span(self) -> tuple[float, float] | None:
        """``(oldest, newest)`` sample times, or ``None`` when empty."""
        with self._lock:
            return (self._t[0], self._t[-1]) if self._t else None

    def clear(self) -> None:
        """Forget every sample (e.g. after a mocap server restart)."""
        with self._lock:
            self._t.clear()
            self._pose.clear()
            self._valid.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._t)


def align_pose(
    t: float,
    sensor_buf: PoseBuffer | None,
    object_buf: PoseBuffer,
    *,
    max_gap_s: float = DEFAULT_MAX_GAP_S,
    latency_offset_s: float = 0.0,
) -> tuple[np.ndarray, bool]:
    """The object's pose for a tactile frame captured at host time ``t`` (s), and its validity.

    Both bodies are interpolated at ``t + latency_offset_s`` (the offset corrects a constant delay
    between the sensor's timestamps and the mocap's; see docs/recording.md). With ``sensor_buf`` the
    result is ``T_sensor_object = inverse(T_world_sensor) * T_world_object`` ``(7,)``, its quaternion
    made canonical (``qw >= 0``, so a stored pose never flips sign between frames); with
    ``sensor_buf=None`` (single-rigid-body mode) it is the object's world pose ``T_world_object``.
    Valid only when every body involved is valid at that time (see :meth:`PoseBuffer.sample`).
    """
    tq = float(t) + float(latency_offset_s)
    world_object, ok_object = object_buf.sample(tq, max_gap_s=max_gap_s)
    if sensor_buf is None:
        return world_object, ok_object
    world_sensor, ok_sensor = sensor_buf.sample(tq, max_gap_s=max_gap_s)
    if not (ok_object and ok_sensor):
        return INVALID_POSE.copy(), False
    rel = relative_pose(world_sensor, world_object)
    rel[3:] = canonical_quat(rel[3:])
    return rel, True
