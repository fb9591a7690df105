"""What a store takes from a rig, checked before recording: keys, raw mocap fields, pose frame; bounded
durations; an episode that never heard from its mocap is tagged. Real on-disk stores, fake devices."""

from __future__ import annotations

import math

import numpy as np
import pytest
import zarr
from recorder_fakes import FakeMocap, FakeSensor

from unit_collect.app.recorder import (
    TAG_MOCAP_SILENT,
    Recorder,
    RecorderConfig,
    RigLayout,
    check_store_layout,
    pose_frame_of,
    raw_fields,
    rig_layout,
)
from unit_collect.core import conventions as cv
from unit_collect.core.store import EpisodeMeta, EpisodeStore, FrameError

SINGLE = RecorderConfig(sensor_body=None, object_body="usb_plug")


def _record(rec: Recorder, seconds: float = 0.3) -> None:
    rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=seconds)
    assert rec.wait(seconds + 5.0)


def test_world_and_sensor_frame_poses_never_share_a_dataset(store: EpisodeStore, scenario) -> None:
    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), SINGLE) as rec:
        _record(rec)
    assert store.n_episodes == 1
    meta = store.episode_meta(0)
    assert meta.extra["pose_frame"] == "world" and pose_frame_of(meta) == "world"
    assert set(store.raw("mocap", 0)) == raw_fields(("usb_plug",))
    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig()) as rec:
        with pytest.raises(
            FrameError, match=r"holds world-frame poses.*sensor-frame poses.*--sensor-body none"
        ):
            rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=0.3)
        assert rec.state == "idle" and rec.last_result is None
    assert store.n_episodes == 1  # nothing recorded, nothing lost


def test_sensor_frame_dataset_refuses_single_body_mode(tmp_path, scenario) -> None:
    with EpisodeStore.create(tmp_path / "d") as store:
        with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig()) as rec:
            _record(rec)
        assert store.episode_meta(0).extra["pose_frame"] == "sensor"
        with pytest.raises(FrameError, match="holds sensor-frame poses"):
            check_store_layout(store, rig_layout(FakeSensor(scenario).info, SINGLE, with_mocap=True))


def test_other_rigid_bodies_would_lose_the_raw_stream(store: EpisodeStore, scenario) -> None:
    """Same keys, same pose frame, other body names: the raw samples' fields differ, so refuse."""
    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig()) as rec:
        _record(rec)
    other = RecorderConfig(sensor_body="sensor", object_body="plug2")
    mocap = FakeMocap(scenario, bodies=("sensor", "plug2"))
    with (
        Recorder(store, FakeSensor(scenario), mocap, other) as rec,
        pytest.raises(FrameError, match=r"raw mocap stream 'mocap' with fields .*plug2_pose"),
    ):
        rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=0.3)
    assert store.n_episodes == 1 and store.episode_meta(0).raw_samples["mocap"] > 0


def test_episodes_recorded_before_the_pose_frame_was_kept_are_read_from_their_settings(tmp_path) -> None:
    """Older `record` runs kept the recorder settings in extra["recorder"]: sensor_body None = world."""
    n = 2
    pose = np.tile(np.array([0.4, 0, 0, 0, 0, 0, 1], np.float32), (n, 1))
    arrays = {
        cv.TACTILE_KEY: np.zeros((n, *cv.TACTILE_SHAPE), np.uint8),
        cv.TIMESTAMP_KEY: np.arange(n, dtype=np.float64),
        cv.POSE6D_KEY: pose,
        cv.POSE3D_KEY: pose[:, 3:],
        cv.POSE_VALID_KEY: np.ones(n, bool),
    }
    with EpisodeStore.create(tmp_path / "d") as store:
        store.add_episode(arrays, {"object": "usb_plug", "extra": {"recorder": {"sensor_body": None}}})
        keys = frozenset(arrays)
        with pytest.raises(FrameError, match="holds world-frame poses"):
            check_store_layout(store, RigLayout(keys, pose_frame="sensor"))
        check_store_layout(store, RigLayout(keys, pose_frame="world"))  # the same mode is fine


@pytest.mark.parametrize("duration", [math.inf, 1e308, math.nan, -1.0, 0.0, 86400.5])
def test_unbounded_durations_are_refused_before_anything_starts(store, scenario, duration) -> None:
    with Recorder(store, FakeSensor(scenario), None) as rec:
        with pytest.raises(ValueError, match=r"duration_s: .* is out of range \(allowed: > 0 and <= 86400 s"):
            rec.start_episode(EpisodeMeta(object="ball"), duration_s=duration)
        assert rec.state == "idle"
    assert store.n_episodes == 0


def test_a_mocap_never_heard_from_tags_the_episode_silent(store: EpisodeStore, scenario, caplog) -> None:
    """Connected, but not one frame (a server that answers and does not stream, multicast that does not
    reach this host): every pose is invalid, so the episode is marked like a stream that stopped."""
    mocap = FakeMocap(scenario)
    mocap.silent = True
    config = RecorderConfig(mocap_silent_s=0.2)
    with Recorder(store, FakeSensor(scenario), mocap, config) as rec:
        rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=0.8)
        assert rec.wait(15.0)  # the start waits up to 3 s for mocap coverage first
        result = rec.last_result
    assert result is not None and result.index == 0
    assert TAG_MOCAP_SILENT in result.tags
    meta = store.episode_meta(0)
    assert TAG_MOCAP_SILENT in meta.tags and "no mocap frame at all" in meta.notes
    assert meta.extra["recording"]["pose_valid_fraction"] == 0.0
    assert "restarted" not in caplog.text


def test_an_empty_unit_store_keeps_its_keys_and_refuses_another_rig(tmp_path, scenario) -> None:
    """A replay buffer made by the UniT authors' code with no episode yet: its arrays say what it takes."""
    root = zarr.open_group(str(tmp_path / "unit" / "replay_buffer.zarr"), mode="w", zarr_format=2)
    data = root.require_group("data")
    data.create_array(
        "tactile_left_image", shape=(0, *cv.TACTILE_SHAPE), dtype=np.uint8, chunks=(8, 240, 320, 3)
    )
    data.create_array("6Dpose", shape=(0, 7), dtype=np.float32, chunks=(100, 7))
    root.require_group("meta").create_array("episode_ends", data=np.zeros(0, np.int64))
    store = EpisodeStore.open(tmp_path / "unit", mode="a")
    with Recorder(store, FakeSensor(scenario), None) as rec:
        with pytest.raises(FrameError, match=r"would not write \['6Dpose', 'tactile_left_image'\]"):
            rec.start_episode(EpisodeMeta(object="ball"), duration_s=0.3)  # refused before the countdown
        assert rec.state == "idle"
    assert store.n_episodes == 0 and set(store.keys) == {"tactile_left_image", "6Dpose"}
