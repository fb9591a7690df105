"""The simulated Mini: taxim renders that follow the pose, deterministic for a seed, markers that shear."""

from __future__ import annotations

import logging
import os
import time

import numpy as np
import pytest

from hardware.sensor import open_sensor
from hardware.sim import Scenario, get_object
from hardware.sim.render import SimRenderer, get_taxim, height_map, prune_cache
from hardware.sim.sensor import SimSensor, render_at
from unit_collect.core import geometry as geo

T0 = 1_767_225_600.0


@pytest.fixture(scope="module")
def renderer() -> SimRenderer:
    r = SimRenderer(disk_cache=False)
    r.warm_up()
    return r


def _pose(x_mm: float, y_mm: float, yaw_deg: float, depth_mm: float) -> np.ndarray:
    half = np.deg2rad(yaw_deg) / 2
    return np.array([x_mm * 1e-3, y_mm * 1e-3, -depth_mm * 1e-3, 0.0, 0.0, np.sin(half), np.cos(half)])


def test_render_follows_the_pose(renderer: SimRenderer) -> None:
    plug = get_object("usb_plug")
    poses = np.stack([_pose(0, 0, 0, 0.6), _pose(0, 0, 30, 0.6), _pose(2, -1, 0, 0.6), _pose(0, 0, 0, 0.6)])
    images, shear = renderer.render(plug, poses)
    assert images.shape == (4, 240, 320, 3) and images.dtype == np.uint8 and shear.shape == (4, 7, 9, 2)
    diff = lambda a, b: np.abs(images[a].astype(int) - images[b].astype(int)).mean()  # noqa: E731
    assert diff(0, 1) > 1.0 and diff(0, 2) > 1.0  # another angle / offset makes another image
    # The same pose at another place in a taxim batch: equal up to float rounding in XLA's batching.
    assert diff(0, 3) < 0.1
    # Away from the gel there is no contact: the background frame, the same for any pose.
    lifted, _ = renderer.render(plug, np.stack([_pose(0, 0, 0, -2.0), _pose(3, 1, 50, -2.0)]))
    assert np.array_equal(lifted[0], lifted[1])
    assert np.abs(lifted[0].astype(int) - images[0].astype(int)).mean() > 1.0


def test_output_is_taxim_in_bgr_order(renderer: SimRenderer) -> None:
    ball = get_object("ball")
    pose = _pose(0, 0, 0, 0.5)
    hm = height_map(ball, pose, (240, 320))
    rgb = np.asarray(get_taxim().render(hm[None], with_shadow=False))[0]
    no_markers = SimRenderer(markers=False, disk_cache=False)
    image, _ = no_markers.render(ball, pose[None])
    expected_bgr = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)[..., ::-1]
    assert np.abs(image[0].astype(int) - expected_bgr.astype(int)).max() <= 1


def test_deterministic_for_a_seed(renderer: SimRenderer) -> None:
    def frames(seed: int) -> tuple[np.ndarray, np.ndarray]:
        s = Scenario("strawberry", seed=seed, motion="random", start_time=T0)
        start, end = s.contact_window(0)
        images, _, poses = render_at(s, np.linspace(start + 0.3, end - 0.3, 3), renderer)
        return images, poses

    a_img, a_pose = frames(11)
    fresh = SimRenderer(disk_cache=False)  # another renderer: nothing shared but taxim itself
    s = Scenario("strawberry", seed=11, motion="random", start_time=T0)
    start, end = s.contact_window(0)
    b_img, _, b_pose = render_at(s, np.linspace(start + 0.3, end - 0.3, 3), fresh)
    assert np.array_equal(a_img, b_img) and np.array_equal(a_pose, b_pose)
    c_img, _ = frames(12)
    assert np.abs(a_img.astype(int) - c_img.astype(int)).mean() > 0.5


def test_markers_move_with_the_contact_shear(renderer: SimRenderer) -> None:
    ball = get_object("ball")
    anchor = _pose(0, 0, 0, 0.8)
    slid = _pose(0.3, 0.0, 0, 0.8)  # the ball moved 0.3 mm along +x since touch-down
    _, shear = renderer.render(ball, np.stack([anchor, slid]), np.stack([anchor, anchor]))
    assert np.abs(shear[0]).max() == 0.0
    centre = shear[1, 3, 4]  # the marker under the ball follows it: 0.3 mm = 5 px at 240x320
    assert centre[0] == pytest.approx(0.3 / 0.059, rel=0.05) and abs(centre[1]) < 0.05
    assert np.abs(shear[1, 0, 0]).max() < 0.1  # far from the contact the gel does not move


def test_sim_sensor_streams_at_its_rate_with_true_pose() -> None:
    scenario = Scenario("ball", seed=1, motion="press", start_time=time.time())
    sensor = open_sensor("sim", scenario=scenario, rate_hz=10.0, cache_dir=None, disk_cache=False)
    assert isinstance(sensor, SimSensor)
    with sensor:
        frames = [sensor.read(timeout_ms=5000) for _ in range(5)]
        assert sensor.info.settings["object"] == "ball" and sensor.info.kind == "sim"
    stamps = np.array([f.timestamp for f in frames])
    # 10 Hz on the scenario's grid (a frame the renderer could not finish in time is skipped, never
    # delivered late: how often that happens is a benchmark figure, not asserted here).
    gaps = np.diff(stamps) / 0.1
    assert np.allclose(gaps, np.round(gaps), atol=1e-4) and gaps.min() > 0.99
    for f in frames:
        assert f.image.shape == (240, 320, 3) and f.shear.shape == (7, 9, 2)
        assert np.allclose(f.true_pose, scenario.relative_pose(f.timestamp))
    # Frame times lie on the scenario's grid, so a replayed scenario renders the same frames.
    k = (stamps - scenario.config.start_time) * 10.0
    assert np.allclose(k, np.round(k), atol=1e-6)


def test_sim_spec_conflicting_object_is_refused() -> None:
    with pytest.raises(ValueError, match="conflicts"):
        open_sensor("sim:nut", scenario=Scenario("ball"))


def test_disk_cache_round_trip(tmp_path) -> None:
    plug = get_object("usb_plug")
    poses = np.stack([_pose(1, 0, 10, 0.5), _pose(-1, 1, -20, 0.7)])
    first = SimRenderer(cache_dir=tmp_path)
    a, _ = first.render(plug, poses)
    second = SimRenderer(cache_dir=tmp_path)
    b, _ = second.render(plug, poses)
    assert np.array_equal(a, b) and second.stats["taxim_frames"] == 0 and second.stats["cache_hits"] == 2
    assert geo.quat_angle(poses[0, 3:], poses[1, 3:]) > 0  # two distinct contacts, two cache entries
    assert len(list((tmp_path / "sim_frames").rglob("*.png"))) == 2


def test_cache_is_pruned_oldest_first(tmp_path) -> None:
    folder = tmp_path / "sim_frames" / "ab"
    folder.mkdir(parents=True)
    for i in range(5):
        path = folder / f"{i}.png"
        path.write_bytes(b"x" * 1000)
        os.utime(path, (1000 + i, 1000 + i))
    assert prune_cache(tmp_path / "sim_frames", max_mb=0.0025) == 3
    assert sorted(p.name for p in folder.iterdir()) == ["3.png", "4.png"]


def test_too_slow_renders_degrade_to_half_size_once(caplog) -> None:
    sensor = SimSensor(Scenario("ball"), disk_cache=False)
    with caplog.at_level(logging.WARNING):
        sensor._degrade(0.25)  # what the render thread does after three batches slower than real time
        sensor._degrade(0.25)
    assert sensor.renderer.render_size == (120, 160) and sensor.info.settings["render_size"] == [120, 160]
    assert "250 ms per frame cannot hold 10 Hz" in caplog.text
