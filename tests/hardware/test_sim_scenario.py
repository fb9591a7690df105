"""The simulation scenario: deterministic, vectorised, continuous, and consistent between its outputs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from hardware.sim import OBJECT_NAMES, Scenario, UnknownObject, get_object
from hardware.sim.render import height_map
from unit_collect.core import geometry as geo

T0 = 1_767_225_600.0


def test_deterministic_for_a_seed_and_order_independent() -> None:
    t = T0 + np.linspace(0, 20, 400)
    a = Scenario("usb_plug", seed=3, motion="random", start_time=T0)
    b = Scenario("usb_plug", seed=3, motion="random", start_time=T0)
    ws_a, wo_a = a.world_poses(t)
    ws_b, wo_b = b.world_poses(t[::-1])  # another order, another instance
    assert np.array_equal(ws_a, ws_b[::-1]) and np.array_equal(wo_a, wo_b[::-1])
    other = Scenario("usb_plug", seed=4, motion="random", start_time=T0).relative_pose(t)
    assert np.abs(other - a.relative_pose(t)).max() > 1e-3


def test_vectorised_equals_scalar_and_shapes() -> None:
    s = Scenario("ball", seed=1, start_time=T0)
    t = T0 + np.array([0.1, 1.0, 2.2, 5.5])
    ws, wo = s.world_poses(t)
    assert ws.shape == (4, 7) and wo.shape == (4, 7)
    for i, ti in enumerate(t):
        ws_i, wo_i = s.world_poses(float(ti))
        assert ws_i.shape == (7,) and np.allclose(ws_i, ws[i]) and np.allclose(wo_i, wo[i])
    c = s.contact(t.reshape(2, 2))
    assert c.T_sensor_object.shape == (2, 2, 7) and c.depth_mm.shape == (2, 2) and c.motion.shape == (2, 2)


def test_relative_pose_is_inverse_sensor_times_object_and_sensor_moves() -> None:
    s = Scenario("nut", seed=2, motion="slide", start_time=T0)
    t = T0 + np.linspace(0, 60, 200)
    ws, wo = s.world_poses(t)
    assert np.allclose(geo.relative_pose(ws, wo), s.relative_pose(t), atol=1e-9)
    assert np.ptp(ws[:, :3], axis=0).max() > 0.01  # the sensor drifts centimetres in a minute
    assert np.allclose(np.linalg.norm(ws[:, 3:], axis=1), 1.0)


@pytest.mark.parametrize("motion", ["press", "roll", "slide", "twist", "random", "pose"])
def test_path_is_continuous_at_mocap_rate(motion: str) -> None:
    s = Scenario("allen_key", seed=5, motion=motion, start_time=T0)
    t = T0 + np.arange(0, 12, 1 / 360)  # 360 Hz, the fastest Motive rate
    _, wo = s.world_poses(t)
    step = np.linalg.norm(np.diff(wo[:, :3], axis=0), axis=1)
    assert step.max() < 2e-4  # < 0.2 mm per 2.8 ms: no jumps between cycles
    angle = geo.quat_angle(wo[1:, 3:], wo[:-1, 3:])
    assert angle.max() < np.deg2rad(1.0)
    c = s.contact(t)
    assert 0.0 < c.in_contact.mean() < 1.0 and c.depth_mm.max() <= 1.0 + 1e-9


def test_motions_do_what_they_say() -> None:
    def during_contact(motion: str, cycle: int = 0) -> np.ndarray:
        s = Scenario("usb_plug", seed=8, motion=motion, start_time=T0)
        start, end = s.contact_window(cycle)
        return s.contact(np.linspace(start, end, 50)).T_sensor_object

    slide = during_contact("slide")
    assert np.linalg.norm(slide[-1, :2] - slide[0, :2]) == pytest.approx(3e-3, rel=1e-6)
    twist = during_contact("twist")
    assert geo.quat_angle(twist[0, 3:], twist[-1, 3:]) == pytest.approx(np.deg2rad(30), rel=1e-6)
    press = during_contact("press")
    assert np.ptp(press[:, :2], axis=0).max() < 1e-9
    # Pose motion: each contact holds the plug at another yaw/offset/tilt.
    s = Scenario("usb_plug", seed=8, motion="pose", start_time=T0)
    held = np.array([s.relative_pose(np.mean(s.contact_window(k))) for k in range(8)])
    yaw_spread = geo.quat_angle(held[:, 3:], held[:1, 3:])
    assert np.ptp(held[:, :2], axis=0).min() > 1e-3 and yaw_spread.max() > np.deg2rad(20)


@settings(max_examples=25, deadline=None)
@given(
    name=st.sampled_from(OBJECT_NAMES),
    seed=st.integers(0, 10_000),
    motion=st.sampled_from(["press", "roll", "slide", "twist", "pose"]),
    u=st.floats(0.3, 0.7),
)
def test_lowest_point_is_pressed_depth_mm_into_the_gel(name: str, seed: int, motion: str, u: float) -> None:
    s = Scenario(name, seed=seed, motion=motion, start_time=T0)
    start, end = s.contact_window(0)
    c = s.contact(start + u * (end - start))
    # Ray-cast the posed object on a fine grid: its lowest point is depth_mm below the gel surface
    # (or outside the field of view, then higher).
    lowest = height_map(get_object(name), c.T_sensor_object, (480, 640)).min()
    # The renderer interpolates the height map bilinearly across an object's steep walls; when a box
    # (usb_plug, nut, screw) rolls, those sub-pixel slopes reach up to ~0.06 mm below the surface points
    # the scenario places by. Measured over 240 roll contacts; 0.08 mm is under 1/10 of the deepest press.
    assert lowest >= -c.depth_mm - 0.08


def test_bad_config_is_refused() -> None:
    with pytest.raises(UnknownObject, match="known objects"):
        Scenario("teapot")
    with pytest.raises(ValidationError, match="motion"):
        Scenario("ball", motion="wobble")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="max_depth_mm"):
        Scenario("ball", max_depth_mm=5.0)


def test_hold_stays_in_contact_and_sweeps_its_ranges_within_an_episode() -> None:
    s = Scenario("usb_plug", seed=4, motion="hold", start_time=T0, pose_yaw_deg=90.0, pose_tilt_deg=5.0)
    t = T0 + np.arange(0, 12, 1 / 360)
    c = s.contact(t)
    assert c.in_contact.all() and (c.motion == "hold").all()
    lo, hi = s.config.min_depth_mm, s.config.max_depth_mm
    assert c.depth_mm.min() >= lo - 1e-9 and c.depth_mm.max() <= hi + 1e-9
    _, wo = s.world_poses(t)
    assert np.linalg.norm(np.diff(wo[:, :3], axis=0), axis=1).max() < 2e-4  # continuous at 360 Hz
    assert geo.quat_angle(wo[1:, 3:], wo[:-1, 3:]).max() < np.deg2rad(1.0)
    # Within ONE 4 s episode at 10 Hz the yaw covers most of +-90 deg, and no two frames share a pose.
    rel = s.relative_pose(T0 + np.arange(40) / 10)
    yaw = np.degrees(2 * np.arctan2(rel[:, 5], rel[:, 6]))
    assert np.ptp(yaw) > 90.0 and np.abs(yaw).max() <= 90.0 + 6.0  # tilt adds a little
    assert geo.quat_angle(rel[1:, 3:], rel[:-1, 3:]).min() > np.deg2rad(0.1)
    assert np.ptp(rel[:, :2], axis=0).min() > 1e-3  # the contact spot slips millimetres
    # The gel follows the object over the last hold_stick_s: the anchor is the pose that long ago.
    assert np.allclose(c.anchor[-1], s.relative_pose(t[-1] - s.config.hold_stick_s))
    assert s.contact_window(0) == (T0, T0 + s.config.period_s)


def test_explore_is_rich_in_contact_at_varied_spots_depths_and_tilts() -> None:
    s = Scenario("ball", seed=2, motion="explore", start_time=T0, contact_fraction=0.9, press_tilt_deg=10.0)
    t = T0 + np.arange(0, 60, 0.1)
    c = s.contact(t)
    assert 0.88 <= c.in_contact.mean() <= 0.92  # contact_fraction of every cycle
    touching = c.depth_mm[c.in_contact]
    assert np.quantile(touching, 0.1) > 0.1 and touching.max() > 0.8
    assert np.ptp(c.T_sensor_object[c.in_contact, :2], axis=0).min() > 4e-3  # presses all over the gel
    tilts = [s._params(k)["tilt"] for k in range(20)]
    assert max(geo.quat_angle(np.array(q), np.array([0.0, 0.0, 0.0, 1.0])) for q in tilts) > np.deg2rad(3)
    # The default cycle motions keep their 70 % contact.
    press = Scenario("ball", seed=2, motion="press", start_time=T0).contact(t)
    assert press.in_contact.mean() == pytest.approx(0.7, abs=0.02)
