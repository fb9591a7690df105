"""The recorder against a real on-disk store, with fake devices that fail the ways real ones do."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from pydantic import ValidationError
from recorder_fakes import FakeMocap, FakeSensor

from hardware.errors import UnknownRigidBody
from unit_collect.app.recorder import (
    TAG_CLOCK_JUMP,
    TAG_MOCAP_RESTARTED,
    TAG_MOCAP_SILENT,
    TAG_SENSOR_DISCONNECTED,
    LiveFrame,
    Recorder,
    RecorderConfig,
    RecorderStatus,
)
from unit_collect.app.recorder.threads import ListenerThread
from unit_collect.core import geometry as g
from unit_collect.core.conventions import POSE6D_KEY, POSE_VALID_KEY, TIMESTAMP_KEY, TRUE_POSE6D_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore, FrameError


def _record(rec: Recorder, seconds: float, object_name: str = "usb_plug") -> None:
    rec.start_episode(EpisodeMeta(object=object_name), duration_s=seconds)
    assert rec.wait(seconds + 5.0)


def test_records_aligned_frames_and_raw_mocap(store: EpisodeStore, scenario) -> None:
    sensor, mocap = FakeSensor(scenario), FakeMocap(scenario)
    with Recorder(store, sensor, mocap, RecorderConfig()) as rec:
        _record(rec, 1.5)
        result = rec.last_result
        lateness = rec.tick_lateness_s
    assert not sensor.is_connected and not mocap.is_connected  # the recorder connected, so it disconnects
    assert result is not None and result.index == 0 and result.reason == "duration reached"
    ep, meta = store.episode(0), store.episode_meta(0)
    n = len(ep)
    stats = meta.extra["recording"]
    assert stats["frames"] + stats["dropped_frames"] == 15  # every tick wrote a frame or counted a drop
    # The fake sensor runs at 25 fps, so a tick finds no new frame only on a starved host; the drop rate
    # itself is measured by `unit-collect bench record`, here only a gross loss fails.
    assert n == stats["frames"] >= 10
    assert len(lateness) == 15
    # Absolute schedule: lateness does not accumulate (a sleep(1/rate) loop lags more every tick).
    assert np.median(lateness) < 0.1  # a sleep(1/rate) loop would lag more with every tick
    t = ep[TIMESTAMP_KEY]
    assert np.all(np.diff(t) > 0)  # newest frame per tick: never the same frame twice
    assert ep[POSE_VALID_KEY].all()
    pose, truth = ep[POSE6D_KEY].astype(np.float64), ep[TRUE_POSE6D_KEY].astype(np.float64)
    assert np.abs(pose[:, :3] - truth[:, :3]).max() < 1e-4  # 0.1 mm: the fake mocap has exact timestamps
    assert g.quat_angle(pose[:, 3:], truth[:, 3:]).max() < 1e-3
    raw = store.raw("mocap", 0)
    span = raw[TIMESTAMP_KEY][-1] - raw[TIMESTAMP_KEY][0]
    assert len(raw[TIMESTAMP_KEY]) / span == pytest.approx(120, rel=0.15)
    assert raw["sensor_valid"].all() and raw["usb_plug_pose"].shape[1] == 7
    assert raw[TIMESTAMP_KEY][0] <= t[0] and raw[TIMESTAMP_KEY][-1] >= t[-1]
    assert meta.object == "usb_plug" and meta.raw_samples["mocap"] == len(raw[TIMESTAMP_KEY])


def test_countdown_then_cancel_commits_nothing(store: EpisodeStore, scenario) -> None:
    with Recorder(store, FakeSensor(scenario), None, RecorderConfig(countdown_s=5.0)) as rec:
        rec.start_episode(EpisodeMeta(object="ball"))
        time.sleep(0.3)
        status = rec.status()
        assert status.state == "countdown" and 4.0 < status.countdown_left_s < 5.0
        result = rec.stop()
    assert result is not None and result.index is None and "cancelled" in result.reason
    assert store.n_episodes == 0


def test_stop_and_discard_and_minutes_against_target(store: EpisodeStore, scenario) -> None:
    with Recorder(store, FakeSensor(scenario), None, RecorderConfig(target_minutes=1.0)) as rec:
        rec.start_episode(EpisodeMeta(object="ball"))
        time.sleep(0.6)
        assert rec.state == "recording"
        with pytest.raises(RuntimeError, match="already"):
            rec.start_episode(EpisodeMeta(object="ball"))
        with pytest.raises(RuntimeError, match="stop"):
            rec.discard_last()
        result = rec.stop()
        assert result is not None and result.index == 0 and result.frames >= 1
        _record(rec, 0.3, "nut")  # another object does not count
        _record(rec, 0.5, "ball")
        status = rec.status()
        assert store.n_episodes == 3
        metas = store.episode_metas()
        minutes = (metas[0].duration_s + metas[2].duration_s) / 60
        assert status.minutes_recorded == pytest.approx(minutes)
        assert "ball" in status.line() and "/1 min" in status.line()
        assert rec.discard_last().uuid == metas[2].uuid
        assert store.n_episodes == 2
        assert rec.status().minutes_recorded == pytest.approx(metas[0].duration_s / 60)
        # Episode 1 is now the store's last, but this recorder did not commit it last: kept.
        with pytest.raises(RuntimeError, match=r"not episode 2.*nothing discarded"):
            rec.discard_last()
        assert store.n_episodes == 2
    with (
        Recorder(store, FakeSensor(scenario), None) as fresh,
        pytest.raises(RuntimeError, match="committed no"),
    ):
        fresh.discard_last()  # never removes what another session recorded
    assert TRUE_POSE6D_KEY in store.keys and POSE6D_KEY not in store.keys  # no mocap: no pose columns


def test_sensor_unplugged_mid_episode_ends_it_cleanly(store: EpisodeStore, scenario) -> None:
    sensor = FakeSensor(scenario)
    with Recorder(store, sensor, FakeMocap(scenario), RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="usb_plug", tags=["session-a"]), duration_s=30)
        time.sleep(0.8)
        sensor.unplug()
        assert rec.wait(5.0), "the episode should end by itself when the camera goes away"
        result = rec.last_result
        status = rec.status()
    assert result is not None and result.index == 0 and TAG_SENSOR_DISCONNECTED in result.tags
    assert status.state == "idle" and status.sensor_error and "check the cable" in status.sensor_error
    meta = store.episode_meta(0)
    assert meta.tags == ["session-a", TAG_SENSOR_DISCONNECTED]
    assert "check the cable" in meta.notes  # the driver's message, kept with the episode
    assert meta.n_frames == result.frames >= 5
    assert len(store.episode(0)) == meta.n_frames  # every frame written before the fault is there


def test_mocap_silent_then_restarted(store: EpisodeStore, scenario) -> None:
    mocap = FakeMocap(scenario)
    with Recorder(store, FakeSensor(scenario), mocap, RecorderConfig(mocap_silent_s=0.3)) as rec:
        rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=3.0)
        time.sleep(0.8)
        mocap.silent = True
        t_silent = time.time()
        time.sleep(0.9)
        status = rec.status()
        assert status.mocap == "silent" and "mocap silent" in status.line()
        mocap.restart()
        mocap.silent = False
        t_back = time.time()
        assert rec.wait(5.0)
        final = rec.status()
    assert final.mocap == "ok" and final.mocap_restarts == 1
    ep, meta = store.episode(0), store.episode_meta(0)
    valid, t = ep[POSE_VALID_KEY], ep[TIMESTAMP_KEY]
    # The last frames may wait out align_wait_s for a sample on a starved host: leave them out.
    back = (t > t_back + 0.1) & (t < t[-1] - 0.5)
    assert valid[t < t_silent - 0.05].all() and valid[back].all()
    assert valid[back].any() and valid[t < t_silent - 0.05].any()
    silent = (t > t_silent + 0.05) & (t < t_back - 0.05)
    assert silent.any() and not valid[silent].any()  # frames were recorded, with no sample after them
    assert TAG_MOCAP_SILENT in meta.tags and TAG_MOCAP_RESTARTED in meta.tags
    assert meta.extra["recording"]["mocap_restarts"] == 1


def test_untracked_body_gives_invalid_poses(store: EpisodeStore, scenario) -> None:
    mocap = FakeMocap(scenario)
    mocap.untracked.add("usb_plug")
    with Recorder(store, FakeSensor(scenario), mocap, RecorderConfig()) as rec:
        _record(rec, 0.6)
        status = rec.status()
    assert status.tracking == {"sensor": True, "usb_plug": False}
    assert "usb_plug:LOST" in status.line()
    assert not store.episode(0)[POSE_VALID_KEY].any()


def test_clock_jump_is_detected_and_marked(store: EpisodeStore, scenario) -> None:
    offset = [0.0]
    with Recorder(
        store, FakeSensor(scenario), None, RecorderConfig(), wall_clock=lambda: time.time() + offset[0]
    ) as rec:
        rec.start_episode(EpisodeMeta(object="ball"), duration_s=1.2)
        time.sleep(0.5)
        offset[0] = -3600.0  # the wall clock steps back an hour (NTP, a user)
        assert rec.wait(5.0)
        status = rec.status()
    meta = store.episode_meta(0)
    assert status.clock_jumps == 1 and TAG_CLOCK_JUMP in meta.tags and "-3600" in meta.notes
    stats = meta.extra["recording"]
    assert stats["frames"] + stats["dropped_frames"] == 12  # the monotonic schedule did not notice


def test_slow_listener_never_slows_recording(store: EpisodeStore, scenario) -> None:
    seen: list[LiveFrame] = []
    release = threading.Event()

    def slow(frame: LiveFrame) -> None:
        seen.append(frame)
        release.wait(120.0)  # released at the end; on a loaded host the recording may take long

    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig()) as rec:
        rec.add_frame_listener(slow)
        fast: list[LiveFrame] = []
        remove = rec.add_frame_listener(fast.append)
        deadline = time.monotonic() + 5.0  # idle: listeners see a live preview (once the sensor streams)
        while not fast:
            assert time.monotonic() < deadline, "no preview frame while idle"
            time.sleep(0.05)
        assert not fast[-1].recording
        _record(rec, 1.0)
        remove()
        release.set()
    stats = store.episode_meta(0).extra["recording"]
    assert stats["frames"] + stats["dropped_frames"] == 10 and stats["frames"] >= 7  # see the first test
    # Blocked on a preview frame, the slow listener got at most its mailbox's worth (the newest) of the
    # 10 recorded frames; idle frames after the release may follow, as many as the host's load lets in.
    assert seen and sum(f.recording for f in seen) <= ListenerThread.MAILBOX
    recorded = [f for f in fast if f.recording]
    assert [f.episode_frame for f in recorded] == list(range(len(recorded)))
    assert all(f.pose_valid and f.pose is not None for f in recorded)


def test_single_body_mode_records_world_poses(store: EpisodeStore, scenario) -> None:
    config = RecorderConfig(sensor_body=None, object_body="usb_plug")
    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), config) as rec:
        _record(rec, 0.5)
    ep = store.episode(0)
    assert ep[POSE_VALID_KEY].all()
    _, world_object = scenario.world_poses(ep[TIMESTAMP_KEY])
    assert np.abs(ep[POSE6D_KEY][:, :3] - world_object[:, :3]).max() < 1e-4


def test_a_rig_whose_keys_do_not_fit_the_store_is_refused_before_recording(
    store: EpisodeStore, scenario
) -> None:
    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig()) as rec:
        _record(rec, 0.3)
        _record(rec, 0.3)  # the same rig appends: its keys are the store's
    assert store.n_episodes == 2
    assert Recorder(store, FakeSensor(scenario), FakeMocap(scenario)).frame_keys() == set(store.keys)
    assert Recorder(store, FakeSensor(scenario), None).frame_keys() == set(store.keys) - {
        "6Dpose",
        "3Dpose",
        "pose_valid",
    }
    with Recorder(store, FakeSensor(scenario), None) as rec:  # the same store, without mocap
        with pytest.raises(
            FrameError, match=r"would not write \['3Dpose', '6Dpose', 'pose_valid'\].*--mocap"
        ):
            rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=0.3)
        assert rec.state == "idle" and rec.last_result is None  # no countdown, no episode
    assert store.n_episodes == 2


def test_unknown_rigid_body_is_refused_with_the_names(store: EpisodeStore, scenario) -> None:
    rec = Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig(object_body="allen_key"))
    with pytest.raises(UnknownRigidBody, match=r"allen_key.*sensor.*usb_plug"):
        rec.connect()


def test_bad_config_is_refused(store: EpisodeStore, scenario) -> None:
    with pytest.raises(ValueError, match="exceeds the frame rate"):
        Recorder(store, FakeSensor(scenario, fps=12.0), None, RecorderConfig(rate_hz=20))
    with pytest.raises(ValidationError, match="rate_hz"):
        RecorderConfig(rate_hz=0)
    with pytest.raises(ValidationError, match="extra"):
        RecorderConfig(rate=10)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="both 'usb_plug'"):
        RecorderConfig(sensor_body="usb_plug")


def test_status_is_a_pydantic_health_line(store: EpisodeStore, scenario) -> None:
    with Recorder(store, FakeSensor(scenario), FakeMocap(scenario), RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="usb_plug"))
        deadline = (
            time.monotonic() + 5.0
        )  # frames are written ~align_wait after their tick: poll, don't sleep
        while (status := rec.status()).episode_frames + status.dropped_frames < 8:
            assert time.monotonic() < deadline, status
            time.sleep(0.05)
        rec.stop()
    again = RecorderStatus.model_validate_json(status.model_dump_json())
    assert again == status
    assert status.state == "recording" and status.episode_frames + status.dropped_frames >= 8
    assert status.measured_rate_hz == pytest.approx(10, rel=0.4)  # a starved host drops ticks
    assert status.mocap == "ok" and status.mocap_rate_hz > 80  # the fake streams 120 Hz
    assert status.mocap_latency_ms is not None and 1.9 < status.mocap_latency_ms < 1000  # >= the fake 2 ms
    assert status.disk_free_gb is not None and status.disk_free_gb > 0
    assert status.pose_valid_fraction == 1.0


class _StallingSensor(FakeSensor):
    """A sensor whose next ``read_since`` blocks the tick thread once (a host stall, a slow USB call);
    ``history`` frames are kept for late readers (the base class keeps 32)."""

    def __init__(self, scenario, stall_s: float, history: int = 32) -> None:
        self.HISTORY = history
        super().__init__(scenario)
        self.stall_s = stall_s
        self.stall = threading.Event()
        self.stalled_at: float | None = None

    def read_since(self, *args, **kwargs):
        if self.stall.is_set():
            self.stall.clear()
            self.stalled_at = time.time()
            time.sleep(self.stall_s)
        return super().read_since(*args, **kwargs)


def test_a_stalled_tick_thread_takes_the_frames_it_missed(store: EpisodeStore, scenario) -> None:
    """The tick thread blocks for 0.45 s (4 ticks): those ticks take their frames from the sensor's
    history afterwards instead of being counted lost."""
    sensor = _StallingSensor(scenario, stall_s=0.45)
    with Recorder(store, sensor, None, RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="ball"), duration_s=1.5)
        time.sleep(0.5)
        sensor.stall.set()
        assert rec.wait(6.5)
    meta = store.episode_meta(0)
    stats = meta.extra["recording"]
    assert stats["late_ticks"] >= 1
    assert stats["frames"] + stats["dropped_frames"] == 15
    assert stats["frames_lost"]["recorder"] == 0  # 32 frames of history cover a 0.45 s stall
    t = store.episode(0)[TIMESTAMP_KEY]
    assert sensor.stalled_at is not None
    during = (t > sensor.stalled_at + 0.1) & (t < sensor.stalled_at + 0.35)
    assert during.sum() >= 1, "frames captured while the tick thread was blocked were recorded"
    assert len(store.episode(0)) == stats["frames"] and np.all(np.diff(t) > 0)


def test_frames_overwritten_before_they_were_read_are_lost_to_the_recorder(
    store: EpisodeStore, scenario
) -> None:
    """With 3 frames of history a 1 s stall loses the frames in between: the recorder's fault."""
    sensor = _StallingSensor(scenario, stall_s=1.0, history=3)
    with Recorder(store, sensor, None, RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="ball"), duration_s=2.0)
        time.sleep(0.4)
        sensor.stall.set()
        assert rec.wait(8.0)
        status = rec.status()
    stats = store.episode_meta(0).extra["recording"]
    lost = stats["frames_lost"]
    assert lost["recorder"] >= 3 and stats["dropped_frames"] == sum(lost.values())
    assert stats["frames"] + stats["dropped_frames"] == 20
    assert (
        status.last_episode_frames_lost is not None
        and status.last_episode_frames_lost.recorder == lost["recorder"]
    )


class _PausingSensor(FakeSensor):
    """A camera that delivers nothing while ``paused`` is set (a frozen stream that recovers)."""

    def __init__(self, scenario) -> None:
        super().__init__(scenario)
        self.paused = threading.Event()

    def _grab(self):
        while True:
            frame = super()._grab()
            if not self.paused.is_set():
                return frame


def test_ticks_without_a_captured_frame_are_lost_to_the_sensor(store: EpisodeStore, scenario) -> None:
    sensor = _PausingSensor(scenario)
    with Recorder(store, sensor, None, RecorderConfig()) as rec:
        rec.start_episode(EpisodeMeta(object="ball"), duration_s=2.0)
        time.sleep(0.5)
        sensor.paused.set()
        time.sleep(0.6)
        sensor.paused.clear()
        assert rec.wait(8.0)
        line = rec.status().line()
    result = rec.last_result
    stats = store.episode_meta(0).extra["recording"]
    lost = stats["frames_lost"]
    assert lost["sensor"] >= 4 and lost["recorder"] == 0 and lost["disk"] == 0
    assert stats["frames"] + stats["dropped_frames"] == 20
    assert result is not None and result.frames_lost.sensor == lost["sensor"]
    assert f"lost {lost['sensor']} (sensor {lost['sensor']}" in result.line()
    assert "lost 0" in line  # idle again: the health line shows the running episode's losses
