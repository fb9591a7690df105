"""The simulated truth: where the sensor and the object are at any time, for the simulated Mini and Motive.

Signature (the contract the simulated sensor and the simulated Motive both use)::

    Scenario(object_name: str = "ball", seed: int = 0, motion: Motion = "random",
             start_time: float = 0.0, **options)          # options: any ScenarioConfig field
    Scenario.from_config(config: ScenarioConfig) -> Scenario
    scenario.world_poses(t) -> (T_world_sensor, T_world_object)   # each (7,) for a float t, (N, 7) for (N,) t
    scenario.sensor_pose(t) -> T_world_sensor
    scenario.relative_pose(t) -> T_sensor_object
    scenario.contact(t) -> Contact(T_sensor_object, depth_mm, in_contact, anchor, cycle, motion)
    scenario.contact_window(cycle: int) -> (t_touch, t_release)

``t`` is in seconds on the same clock as ``start_time`` (the recorder uses host epoch seconds); every
method is vectorised over ``t`` and deterministic for a seed: the same ``(config, t)`` always gives the
same poses, in any order and from any process. Poses are ``(x, y, z, qx, qy, qz, qw)``: metres, scalar-
last quaternions, Z-up world (:mod:`unit_collect.core.conventions`).

Frames. The SENSOR frame has its origin at the centre of the undeformed gel surface, ``x`` along the
image columns, ``y`` along the image rows and ``z`` out of the gel towards the object (the camera looks
along ``+z``); the gel fills ``z < 0``. The OBJECT frame is the library object's frame
(:mod:`hardware.sim.objects`): origin at its tip, ``+z`` away from the gel when held level. In contact the
object's lowest point sits ``depth_mm`` below the gel surface. The sensor itself drifts slowly in the
world (a few cm and degrees over tens of seconds), so ``T_sensor_object`` is not the object's world pose.

Time line. Time is cut into cycles of ``period_s``: in each, the object comes down, stays in contact
for the middle 70 % (pressing in and out smoothly while it moves), then lifts ``lift_mm`` and travels
to the next contact; the path is continuous (no jumps for the mocap to interpolate across). Motions per
cycle: ``press`` (varying force at a random spot), ``slide`` (translate while pressed), ``twist``
(rotate about the normal), ``roll`` (roll without slipping about the object's roll radius), ``pose``
(held at a random yaw, offset and tilt, as a USB plug in a gripper: for pose learning), or ``random``
(one of press/slide/twist/roll per cycle). ``contact_fraction`` of each cycle is in contact (0.7 by
default; the rest is lift-off, travel and touch-down, frames without contact).

Two motions made for learning (docs/science.md):

- ``explore`` (pretraining, rich in contact): every cycle presses at a random spot with a random yaw and
  tilt (``press_tilt_deg``), pressing in and out between ``min_depth_mm`` and ``max_depth_mm`` while it
  slides and twists a little, with short touch-down/lift-off ramps; use it with a high
  ``contact_fraction`` (0.9) so few frames are blank.
- ``hold`` (pose learning, as on the paper's rig): the object never leaves the gel; its pose in the
  sensor frame wanders smoothly and continuously WITHIN an episode: yaw sweeps ``+-pose_yaw_deg``, tilt
  up to ``pose_tilt_deg`` about both gel axes, the contact spot slips within ``+-offset_mm`` and the
  depth varies between ``min_depth_mm`` and ``max_depth_mm`` (quasi-periodic, slowest period
  ``hold_period_s``, phases from the seed), so every frame holds another pose. The gel sticks to the
  object over the last ``hold_stick_s`` seconds (marker shear).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from hardware.sim.objects import OBJECT_NAMES, get_object, object_label
from unit_collect.core import geometry as geo

Motion = Literal["press", "roll", "slide", "twist", "random", "pose", "explore", "hold"]
CYCLE_MOTIONS: tuple[str, ...] = ("press", "slide", "twist", "roll")


class ScenarioConfig(BaseModel):
    """Everything that defines a scenario; two equal configs give identical trajectories."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    object_name: str = Field("ball", description=f"library object: {', '.join(OBJECT_NAMES)}")
    seed: int = Field(0, ge=0, description="random seed of the trajectory")
    motion: Motion = Field("random", description="press, roll, slide, twist, random or pose")
    start_time: float = Field(
        0.0,
        ge=-1e10,
        le=1e10,
        allow_inf_nan=False,
        description="time (s) at which cycle 0 starts, e.g. host epoch",
    )
    period_s: float = Field(3.0, gt=0.5, le=60.0, description="one contact cycle")
    min_depth_mm: float = Field(0.3, gt=0.0, le=2.0, description="shallowest press (varying force)")
    max_depth_mm: float = Field(1.0, gt=0.0, le=2.0, description="deepest press")
    lift_mm: float = Field(3.0, ge=0.5, le=50.0, description="height of the travel between contacts")
    contact_fraction: float = Field(
        0.7, ge=0.3, le=0.98, description="fraction of each cycle in contact (cycle motions)"
    )
    offset_mm: float = Field(3.0, ge=0.0, le=8.0, description="max |x|, |y| of the contact spot")
    slide_mm: float = Field(3.0, ge=0.0, le=6.0, description="slide length")
    twist_deg: float = Field(30.0, ge=0.0, le=90.0, description="twist amplitude")
    roll_deg: float = Field(25.0, ge=0.0, le=45.0, description="roll angle")
    pose_yaw_deg: float = Field(45.0, ge=0.0, le=180.0, description="pose/hold motion: max |yaw|")
    pose_tilt_deg: float = Field(4.0, ge=0.0, le=20.0, description="pose/hold motion: max tilt")
    press_tilt_deg: float = Field(0.0, ge=0.0, le=20.0, description="explore motion: max tilt of a press")
    hold_period_s: float = Field(8.0, gt=0.5, le=600.0, description="hold motion: slowest pose period")
    hold_stick_s: float = Field(
        0.3, ge=0.0, le=10.0, description="hold motion: the gel follows the last this many seconds"
    )
    sensor_position_m: tuple[float, float, float] = Field(
        (0.45, 0.0, 0.20), description="mean sensor position in the world"
    )
    sensor_drift_m: float = Field(0.03, ge=0.0, le=1.0, description="sensor drift amplitude")
    sensor_drift_deg: float = Field(5.0, ge=0.0, le=45.0, description="sensor drift amplitude")
    sensor_drift_period_s: float = Field(45.0, gt=1.0, description="period of the sensor drift")

    @field_validator("object_name")
    @classmethod
    def _known_object(cls, name: str) -> str:
        object_label(name)  # raises UnknownObject with the list of names
        return name


@dataclass(frozen=True)
class Contact:
    """The contact at time(s) ``t``; leading shape ``()`` for a float ``t``, ``(N,)`` for an array."""

    T_sensor_object: np.ndarray  # (..., 7) the object's pose in the sensor frame (m, xyzw)
    depth_mm: np.ndarray  # (...,) how far the object's lowest point is pressed into the gel (0: no contact)
    in_contact: np.ndarray  # (...,) bool
    anchor: np.ndarray  # (..., 7) T_sensor_object when this contact began (the gel sticks there)
    cycle: np.ndarray  # (...,) int64 cycle index
    motion: np.ndarray  # (...,) str motion of the cycle


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions ``(N, 4)`` of rotations by ``angle`` (N,) about unit ``axis`` (N, 3)."""
    half = np.asarray(angle, np.float64)[..., None] / 2.0
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=-1)


_Z = np.array([0.0, 0.0, 1.0])


class Scenario:
    """A deterministic sensor + object trajectory (see the module docstring for frames and timing)."""

    def __init__(
        self,
        object_name: str = "ball",
        seed: int = 0,
        motion: Motion = "random",
        start_time: float = 0.0,
        **options: object,
    ) -> None:
        self.config = ScenarioConfig(
            object_name=object_name, seed=seed, motion=motion, start_time=start_time, **options
        )
        obj = get_object(self.config.object_name)
        self.object = obj
        pts = obj.surface_points_mm
        self._points_mm = pts[:: max(1, len(pts) // 1500)]  # enough to find the lowest point under tilt
        self._params_cache: dict[int, dict[str, object]] = {}

    @classmethod
    def from_config(cls, config: ScenarioConfig) -> Scenario:
        """The scenario of a saved config."""
        return cls(**config.model_dump())

    def __repr__(self) -> str:
        c = self.config
        return f"Scenario({c.object_name!r}, seed={c.seed}, motion={c.motion!r}, start_time={c.start_time})"

    # --- public API -------------------------------------------------------------------------------
    def world_poses(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(T_world_sensor, T_world_object)`` at ``t``: each ``(7,)`` (float t) or ``(N, 7)``."""
        world_sensor = self.sensor_pose(t)
        return world_sensor, geo.pose_compose(world_sensor, self.relative_pose(t))

    def relative_pose(self, t: float | np.ndarray) -> np.ndarray:
        """``T_sensor_object`` at ``t``: ``(7,)`` or ``(N, 7)``."""
        return self.contact(t).T_sensor_object

    def sensor_pose(self, t: float | np.ndarray) -> np.ndarray:
        """``T_world_sensor`` at ``t``: a slow drift around ``sensor_position_m``, gel facing up."""
        c = self.config
        tau = np.asarray(t, np.float64) - c.start_time
        rng = np.random.default_rng([c.seed, 7])
        phase = rng.uniform(0.0, 2.0 * np.pi, size=6)
        ratio = np.array([1.0, 1.37, 0.81, 1.13, 0.93, 1.71])  # incommensurate: no short repeat
        w = 2.0 * np.pi / (c.sensor_drift_period_s * ratio)
        s = np.sin(tau[..., None] * w + phase)  # (..., 6)
        pos = np.asarray(c.sensor_position_m) + c.sensor_drift_m * s[..., :3] * np.array([1.0, 1.0, 0.3])
        ang = np.deg2rad(c.sensor_drift_deg) * s[..., 3:] * np.array([0.3, 0.3, 1.0])  # small tilt, yaw
        q = geo.quat_multiply(
            _axis_angle(np.broadcast_to(_Z, ang.shape), ang[..., 2]),
            geo.quat_multiply(
                _axis_angle(np.broadcast_to([1.0, 0.0, 0.0], ang.shape), ang[..., 0]),
                _axis_angle(np.broadcast_to([0.0, 1.0, 0.0], ang.shape), ang[..., 1]),
            ),
        )
        return np.concatenate([pos, q], axis=-1)

    def contact(self, t: float | np.ndarray) -> Contact:
        """The contact (relative pose, press depth, anchor pose, cycle) at ``t``."""
        c = self.config
        t_arr = np.asarray(t, np.float64)
        scalar = t_arr.ndim == 0
        tau = np.atleast_1d(t_arr).reshape(-1) - c.start_time
        k = np.floor(tau / c.period_s).astype(np.int64)
        u = tau / c.period_s - k
        approach, release = self._window_fractions()

        pose = np.empty((len(tau), 7))
        depth = np.zeros(len(tau))
        anchor = np.empty((len(tau), 7))

        if c.motion == "hold":  # always in contact: the pose is a smooth function of time
            pose = self._hold_pose(tau)
            depth = self._hold_depth(tau)
            anchor = self._hold_pose(tau - c.hold_stick_s)
            in_window = np.zeros(len(tau), bool)
        else:
            in_window = (u >= approach) & (u < release)
        if in_window.any():
            v = (u[in_window] - approach) / (release - approach)
            ramp = 0.1 if c.motion == "explore" else 0.25  # explore: short touch-down / lift-off
            d = self._depth_of(k[in_window]) * _smoothstep(v / ramp) * _smoothstep((1.0 - v) / ramp)
            if c.motion == "explore":  # press in and out (varying force) while in contact
                phase = np.array([self._params(int(ki))["wiggle_phase"] for ki in k[in_window]])
                d = d * (0.75 + 0.25 * np.sin(4.0 * np.pi * v + phase))
            pose[in_window] = self._contact_pose(k[in_window], v, d)
            depth[in_window] = d
            anchor[in_window] = self._contact_pose(k[in_window], np.zeros_like(v), np.zeros_like(v))

        travel = ~in_window if c.motion != "hold" else in_window
        if travel.any():
            # Travel spans the cycle boundary: from the end of one contact to the start of the next.
            kt, ut = k[travel], u[travel]
            before = ut < approach
            k_from = np.where(before, kt - 1, kt)
            span = approach + (1.0 - release)
            alpha = np.where(before, ut + (1.0 - release), ut - release) / span
            zeros = np.zeros(len(kt))
            p0 = self._contact_pose(k_from, np.ones(len(kt)), zeros)
            p1 = self._contact_pose(k_from + 1, zeros, zeros)
            p = geo.interpolate_pose(p0, p1, _smoothstep(alpha))
            p[:, 2] += c.lift_mm * 1e-3 * np.sin(np.pi * alpha) ** 2
            pose[travel] = p
            anchor[travel] = p

        if c.motion == "hold":
            motions = np.full(len(k), "hold")
        else:
            motions = np.array([self._params(int(ki))["motion"] for ki in k])
        out = Contact(
            T_sensor_object=pose,
            depth_mm=depth,
            in_contact=depth > 0.0,
            anchor=anchor,
            cycle=k,
            motion=motions,
        )
        if scalar:
            return Contact(*(getattr(out, f)[0] for f in out.__dataclass_fields__))
        shape = t_arr.shape
        return Contact(
            T_sensor_object=pose.reshape((*shape, 7)),
            depth_mm=depth.reshape(shape),
            in_contact=out.in_contact.reshape(shape),
            anchor=anchor.reshape((*shape, 7)),
            cycle=k.reshape(shape),
            motion=motions.reshape(shape),
        )

    def contact_window(self, cycle: int) -> tuple[float, float]:
        """``(start, end)`` times of the contact of ``cycle`` (the object touches at ``start``)."""
        c = self.config
        t0 = c.start_time + cycle * c.period_s
        if c.motion == "hold":
            return t0, t0 + c.period_s
        approach, release = self._window_fractions()
        return t0 + approach * c.period_s, t0 + release * c.period_s

    # --- internals --------------------------------------------------------------------------------
    def _window_fractions(self) -> tuple[float, float]:
        """Start and end of the contact within a cycle (fractions of ``period_s``)."""
        approach = (1.0 - self.config.contact_fraction) / 2.0
        return approach, 1.0 - approach

    def _hold_phases(self) -> np.ndarray:
        """Random phases (6 channels x 2 harmonics) of the hold motion, from the seed."""
        rng = np.random.default_rng([self.config.seed, 11])
        return rng.uniform(0.0, 2.0 * np.pi, size=(6, 2))

    def _hold_signals(self, tau: np.ndarray) -> np.ndarray:
        """(N, 6) quasi-periodic signals in [-1, 1]: yaw, tilt x, tilt y, x, y, depth. Each is a
        triangle wave of a phase that advances unevenly, so it sweeps its whole range once per
        period at a varying speed; incommensurate periods keep the channels from locking together."""
        ph = self._hold_phases()
        periods = self.config.hold_period_s * np.array([1.0, 0.71, 0.89, 1.37, 1.19, 0.53])
        w = 2.0 * np.pi / periods
        t = np.asarray(tau, np.float64)[:, None]
        theta = ph[:, 0] + w * t + 0.8 * np.sin(1.7 * w * t + ph[:, 1])
        # A triangle wave (not a sine) spends equal time at every value: poses spread evenly over the range.
        return (2.0 / np.pi) * np.arcsin(np.sin(theta))

    def _hold_depth(self, tau: np.ndarray) -> np.ndarray:
        c = self.config
        lo, hi = min(c.min_depth_mm, c.max_depth_mm), c.max_depth_mm
        return lo + (hi - lo) * (0.5 + 0.5 * self._hold_signals(tau)[:, 5])

    def _hold_pose(self, tau: np.ndarray) -> np.ndarray:
        """``T_sensor_object`` (N, 7) of the hold motion at times ``tau`` after ``start_time``."""
        c = self.config
        s = self._hold_signals(tau)
        n = len(s)
        yaw = np.deg2rad(c.pose_yaw_deg) * s[:, 0]
        tilt_v = np.deg2rad(c.pose_tilt_deg) * s[:, 1:3] / np.sqrt(2.0)  # |tilt| <= pose_tilt_deg
        tilt_angle = np.linalg.norm(tilt_v, axis=1)
        tilt_axis = np.concatenate([tilt_v, np.zeros((n, 1))], axis=1)
        tilt_axis /= np.maximum(tilt_angle, 1e-12)[:, None]
        tilt_axis[tilt_angle == 0.0] = [1.0, 0.0, 0.0]
        q = geo.quat_multiply(
            _axis_angle(tilt_axis, tilt_angle), _axis_angle(np.broadcast_to(_Z, (n, 3)), yaw)
        )
        xy = c.offset_mm * s[:, 3:5]
        return self._place(xy, q, self._hold_depth(tau))

    def _params(self, k: int) -> dict[str, object]:
        """The random parameters of cycle ``k`` (cached; from an RNG seeded by ``(seed, k)``)."""
        cached = self._params_cache.get(k)
        if cached is not None:
            return cached
        c = self.config
        rng = np.random.default_rng([c.seed, k & 0xFFFFFFFF, k >> 32 & 0xFFFFFFFF])
        motion = c.motion if c.motion != "random" else CYCLE_MOTIONS[int(rng.integers(len(CYCLE_MOTIONS)))]
        if motion == "pose":
            yaw = np.deg2rad(rng.uniform(-c.pose_yaw_deg, c.pose_yaw_deg))
            tilt_dir = rng.uniform(0.0, 2.0 * np.pi)
            tilt = np.deg2rad(c.pose_tilt_deg) * np.sqrt(rng.uniform())
        else:
            yaw = rng.uniform(-np.pi, np.pi)
            tilt_dir = rng.uniform(0.0, 2.0 * np.pi)
            tilt = np.deg2rad(c.press_tilt_deg) * np.sqrt(rng.uniform()) if motion == "explore" else 0.0
        params: dict[str, object] = {
            "motion": motion,
            "xy_mm": rng.uniform(-c.offset_mm, c.offset_mm, size=2),
            "yaw": yaw,
            "tilt": _axis_angle(np.array([[np.cos(tilt_dir), np.sin(tilt_dir), 0.0]]), np.array([tilt]))[0],
            "depth_mm": rng.uniform(min(c.min_depth_mm, c.max_depth_mm), c.max_depth_mm),
            "direction": rng.uniform(-np.pi, np.pi),
            "sign": rng.choice([-1.0, 1.0]),
            "wiggle_phase": rng.uniform(0.0, 2.0 * np.pi),
        }
        if len(self._params_cache) > 4096:
            self._params_cache.clear()
        self._params_cache[k] = params
        return params

    def _depth_of(self, ks: np.ndarray) -> np.ndarray:
        return np.array([self._params(int(k))["depth_mm"] for k in ks], np.float64)

    def _contact_pose(self, ks: np.ndarray, v: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
        """``T_sensor_object`` (N, 7) in cycles ``ks`` at contact progress ``v`` (0-1), ``depth_mm`` deep."""
        c = self.config
        n = len(ks)
        params = [self._params(int(k)) for k in ks]
        motion = np.array([p["motion"] for p in params])
        xy = np.array([p["xy_mm"] for p in params], np.float64).reshape(n, 2)
        yaw = np.array([p["yaw"] for p in params], np.float64)
        tilt = np.array([p["tilt"] for p in params], np.float64).reshape(n, 4)
        phi = np.array([p["direction"] for p in params], np.float64)
        sign = np.array([p["sign"] for p in params], np.float64)
        wiggle = np.array([p["wiggle_phase"] for p in params], np.float64)
        direction = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        m = _smoothstep((np.asarray(v, np.float64) - 0.2) / 0.6)  # the move happens while pressed

        is_slide, is_twist, is_roll, is_pose, is_explore = (
            motion == name for name in ("slide", "twist", "roll", "pose", "explore")
        )
        xy = xy + ((is_slide + 0.5 * is_explore) * c.slide_mm * m)[:, None] * direction
        yaw = yaw + (is_twist + 0.5 * is_explore) * sign * np.deg2rad(c.twist_deg) * m
        yaw = yaw + is_pose * np.deg2rad(2.0) * np.sin(2.0 * np.pi * m + wiggle)  # a hand is never still
        q = geo.quat_multiply(_axis_angle(np.broadcast_to(_Z, (n, 3)), yaw), tilt)

        # Rolling without slipping: rotate about a horizontal axis through the centre, which moves r*theta.
        theta = is_roll * np.deg2rad(c.roll_deg) * m
        axis = np.stack([-direction[:, 1], direction[:, 0], np.zeros(n)], axis=-1)
        q = geo.quat_multiply(_axis_angle(axis, theta), q)
        r_mm = self.object.roll_radius_mm
        centre_obj = np.broadcast_to([0.0, 0.0, r_mm], (n, 3))
        roll_xy = (r_mm * theta)[:, None] * direction + (centre_obj - geo.quat_rotate(q, centre_obj))[:, :2]
        xy = xy + is_roll[:, None] * roll_xy

        return self._place(xy, q, depth_mm)

    def _place(self, xy: np.ndarray, q: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
        """``T_sensor_object`` (N, 7): rotation ``q`` at ``xy`` (mm), lowest point ``depth_mm`` deep."""
        # Height: the lowest point of the (rotated) object is depth_mm below the gel surface.
        rot_z = geo.quat_to_matrix(q)[:, 2, :]  # (n, 3) third rows: z of rotated points
        # Yaw leaves the third row alone, so most samples share a few rows: evaluate each row once.
        rows, inverse = np.unique(np.round(rot_z, 12), axis=0, return_inverse=True)
        lowest = np.min(rows @ self._points_mm.T, axis=1)[inverse.reshape(-1)]
        z = -np.asarray(depth_mm, np.float64) - lowest
        pos_m = np.concatenate([xy, z[:, None]], axis=-1) * 1e-3
        return np.concatenate([pos_m, geo.canonical_quat(q)], axis=-1)
