"""Bad input: each gets a clear error naming what and where, and nothing committed is lost."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from store_helpers import check_episode, episode_arrays, frame

from unit_collect.core import conventions as cv
from unit_collect.core.store import (
    CorruptStoreError,
    DiskFullError,
    EpisodeStore,
    FrameError,
    NotAStoreError,
    StoreLockedError,
)
from unit_collect.core.store import chunks as chunk_io


def test_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(NotAStoreError, match="does not exist"):
        EpisodeStore.open(tmp_path / "missing")
    with pytest.raises(NotAStoreError, match=r"no replay_buffer\.zarr"):
        EpisodeStore.open(tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(NotAStoreError):
        EpisodeStore.open(tmp_path / "notes.txt")
    zarr.open_group(str(tmp_path / "g" / "replay_buffer.zarr"), mode="w", zarr_format=2).require_group("data")
    with pytest.raises(NotAStoreError, match="meta/episode_ends"):
        EpisodeStore.open(tmp_path / "g")
    zarr.open_group(str(tmp_path / "v3" / "replay_buffer.zarr"), mode="w", zarr_format=3)
    with pytest.raises(NotAStoreError, match="format 3"):
        EpisodeStore.open(tmp_path / "v3", mode="a")


def test_wrong_frames_are_refused_and_the_episode_goes_on(filled) -> None:
    store = filled(3)
    with store.begin_episode() as ep:
        ep.append(frame(1, 0))
        bad_shape = {**frame(1, 1), cv.TACTILE_KEY: np.zeros((480, 640, 3), np.uint8)}
        with pytest.raises(
            FrameError, match=r"'tactile_image' has shape \(480, 640, 3\), expected \(240, 320, 3\)"
        ):
            ep.append(bad_shape)
        with pytest.raises(FrameError, match="dtype float32, expected uint8"):
            ep.append({**frame(1, 1), cv.TACTILE_KEY: np.zeros(cv.TACTILE_SHAPE, np.float32)})
        with pytest.raises(FrameError, match=r"unknown \['cam_top'\]"):
            ep.append({**frame(1, 1), "cam_top": np.zeros(3)})
        missing = frame(1, 1)
        del missing[cv.POSE6D_KEY]
        with pytest.raises(FrameError, match=r"missing \['6Dpose'\]"):
            ep.append(missing)
        with pytest.raises(FrameError, match="pose_valid"):
            ep.append({**frame(1, 1), cv.POSE_VALID_KEY: np.int64(1)})
        with pytest.raises(FrameError, match="frame 1 in"):
            ep.append({**frame(1, 1), cv.POSE6D_KEY: np.zeros(6)})
        ep.append({**frame(1, 1), cv.POSE6D_KEY: frame(1, 1)[cv.POSE6D_KEY].astype(np.float64)})  # safe cast
    assert store.n_episodes == 2
    check_episode(store, 0, 0, 3)
    check_episode(store, 1, 1, 2)


def test_episode_key_set_must_match_the_store(filled) -> None:
    store = filled(2)
    with pytest.raises(FrameError, match=r"unknown key\(s\) \['extra_key'\]"):
        store.add_episode({**episode_arrays(1, 2), "extra_key": np.zeros((2, 3))})
    with store.begin_episode() as ep, pytest.raises(FrameError, match=r"missing key\(s\)"):
        ep.append({cv.TACTILE_KEY: frame(1, 0)[cv.TACTILE_KEY]})
    with pytest.raises(FrameError, match="same number of frames"):
        store.add_episode({**episode_arrays(1, 2), cv.TIMESTAMP_KEY: np.arange(3.0)})
    with pytest.raises(FrameError, match="already in"):
        store.add_episode(episode_arrays(1, 2), store.episode_meta(0))
    assert store.n_episodes == 1 and store.verify().ok


def test_standard_keys_are_checked_on_a_new_store(dataset: Path) -> None:
    store = EpisodeStore.create(dataset, durable=False)
    with pytest.raises(FrameError, match="'6Dpose' has shape"):
        store.add_episode({cv.POSE6D_KEY: np.zeros((3, 4), np.float32)})
    with pytest.raises(FrameError, match="'label' has dtype"):
        store.add_episode({cv.LABEL_KEY: np.array([0.5, 1.5])})
    assert store.n_episodes == 0


def _fail_writes_after(monkeypatch: pytest.MonkeyPatch, allowed: int, match: str = "") -> None:
    """Make the store's file writes raise ENOSPC once ``allowed`` matching writes have happened."""
    real = chunk_io.write_file_atomic
    count = {"n": 0}

    def write(path: Path, data: bytes, *, fsync: bool = False) -> None:
        if match in str(path):
            count["n"] += 1
            if count["n"] > allowed:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data, fsync=fsync)

    for module in list(sys.modules.values()):
        in_store = getattr(module, "__name__", "").startswith("unit_collect.core.store")
        if in_store and getattr(module, "write_file_atomic", None) is real:
            monkeypatch.setattr(module, "write_file_atomic", write)


def test_full_disk_mid_episode_keeps_committed_episodes(filled, dataset: Path, monkeypatch) -> None:
    store = filled(3, 2)
    _fail_writes_after(monkeypatch, allowed=5)
    ep = store.begin_episode(flush_frames=2)
    with pytest.raises(DiskFullError, match="disk is full") as info:
        for i in range(20):
            ep.append(frame(2, i))
    msg = str(info.value)
    assert "was not committed" in msg and "the 2 committed episodes" in msg and "intact" in msg
    assert ep.finished and store.n_episodes == 2
    monkeypatch.undo()
    store.close()
    store = EpisodeStore.open(dataset, mode="a")  # repairs whatever the failed rollback left
    assert store.n_episodes == 2 and store.verify().ok
    check_episode(store, 0, 0, 3)
    check_episode(store, 1, 1, 2)
    store.add_episode(episode_arrays(5, 2))
    check_episode(store, 2, 5, 2)


def test_full_disk_at_commit_commits_nothing(filled, dataset: Path, monkeypatch) -> None:
    store = filled(2)
    _fail_writes_after(monkeypatch, allowed=0, match=".zattrs")
    with pytest.raises(DiskFullError, match="nothing of this episode was committed"):
        store.add_episode(episode_arrays(1, 3))
    monkeypatch.undo()
    assert store.n_episodes == 1
    store.close()
    reopened = EpisodeStore.open(dataset, mode="a")
    assert reopened.n_episodes == 1 and reopened.n_frames == 2 and reopened.verify().ok


def test_second_writer_gets_the_holder_and_readers_are_not_blocked(filled, dataset: Path) -> None:
    store = filled(2)
    with pytest.raises(StoreLockedError, match=f"pid {os.getpid()}"):
        EpisodeStore.open(dataset, mode="a")
    assert EpisodeStore.open(dataset, mode="r").n_episodes == 1
    store.close()
    EpisodeStore.open(dataset, mode="a").close()


def test_lock_of_a_killed_writer_does_not_block(filled, dataset: Path) -> None:
    filled(2).close()
    code = (
        "import sys, time\nfrom unit_collect.core.store import EpisodeStore\n"
        f"s = EpisodeStore.open({str(dataset)!r}, mode='a')\nprint('locked', flush=True)\ntime.sleep(60)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "locked"
        with pytest.raises(StoreLockedError, match=f"pid {child.pid} on"):
            EpisodeStore.open(dataset, mode="a")
        assert EpisodeStore.open(dataset).n_episodes == 1
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    with EpisodeStore.open(dataset, mode="a") as store:
        assert store.n_episodes == 1


def test_corrupt_and_missing_chunks_are_named(filled, dataset: Path) -> None:
    store = filled(4)
    store.close()
    bad = dataset / "replay_buffer.zarr" / "data" / "tactile_image" / "2.0.0.0"
    bad.write_bytes(b"\x00garbage" * 10)
    (dataset / "replay_buffer.zarr" / "data" / "6Dpose" / "0.0").unlink()
    reader = EpisodeStore.open(dataset)
    report = reader.verify()
    assert not report.ok
    where = {p.where for p in report.errors}
    assert "data/tactile_image/2.0.0.0" in where and "data/6Dpose/0.0" in where
    assert "missing" in next(p.message for p in report.errors if p.where == "data/6Dpose/0.0")
    with pytest.raises(CorruptStoreError, match=r"data/tactile_image/2\.0\.0\.0"):
        reader.read_frames(cv.TACTILE_KEY, [2])
    np.testing.assert_array_equal(
        reader.read_frames(cv.TACTILE_KEY, [1])[0], episode_arrays(0, 4)[cv.TACTILE_KEY][1]
    )


def test_corrupt_attributes_are_reported(filled, dataset: Path) -> None:
    store = filled(3, 2)
    store.close()
    attrs = dataset / "replay_buffer.zarr" / ".zattrs"
    attrs.write_text("{not json")
    with pytest.raises(CorruptStoreError, match="not valid JSON"):
        EpisodeStore.open(dataset)


def test_full_disk_during_compact_leaves_the_store_unchanged(filled, dataset: Path, monkeypatch) -> None:
    store = filled(3, 4)
    store.delete(0)
    _fail_writes_after(monkeypatch, allowed=0, match=".compacting")
    with pytest.raises(DiskFullError, match="the store is unchanged"):
        store.compact()
    monkeypatch.undo()
    assert not list(dataset.glob("*.compacting"))
    assert store.n_episodes == 2 and store.verify().ok
    check_episode(store, 1, 1, 4)


def test_reader_during_a_live_write_sees_committed_episodes_only(filled, dataset: Path) -> None:
    store = filled(3)
    with store.begin_episode(flush_frames=2) as ep:
        for i in range(5):
            ep.append(frame(1, i))
        reader = EpisodeStore.open(dataset)
        assert reader.n_episodes == 1 and reader.n_frames == 3
        report = reader.verify()  # the staged frames are past the published length: nobody sees them
        assert report.clean and report.exit_code == 0
        assert any(p.severity == "info" and "in flight" in p.message for p in report.problems)
        assert reader.zarr_array(cv.TACTILE_KEY).shape[0] == 3
        with pytest.raises(IndexError):
            reader.read_frames(cv.TACTILE_KEY, [3])
    assert EpisodeStore.open(dataset).n_episodes == 2


def test_raw_stream_shorter_than_its_records_is_an_error_not_zeros(dataset: Path, tmp_path: Path) -> None:
    with EpisodeStore.create(dataset, durable=False) as store:
        for e in range(2):
            store.add_episode(episode_arrays(e, 3), raw={"mocap": {"t": np.arange(5.0) + 1}})
    zarr.open_array(str(dataset / "replay_buffer.zarr" / "raw" / "mocap" / "data" / "t"), mode="r+").resize(
        (7,)
    )
    with EpisodeStore.open(dataset) as store:
        np.testing.assert_array_equal(store.raw("mocap", 0)["t"], np.arange(5.0) + 1)
        with pytest.raises(
            CorruptStoreError, match="raw/mocap/data/t has 7 samples but the episode records say 10"
        ):
            store.raw("mocap", 1)
        with pytest.raises(
            CorruptStoreError, match="raw/mocap/data/t has 7 samples, the episode records say 10"
        ):
            store.check_complete()
        with EpisodeStore.create(tmp_path / "dst", durable=False) as dst:
            with pytest.raises(CorruptStoreError, match="missing committed frames"):
                dst.merge(store)
            assert dst.n_episodes == 0
