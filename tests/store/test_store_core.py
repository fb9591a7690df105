"""Creating, writing and reading stores: the API other modules build on, and the plain-zarr view of it."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import zarr
from store_helpers import check_episode, episode_arrays, frame

from unit_collect.core import conventions as cv
from unit_collect.core.store import (
    EpisodeMeta,
    EpisodeNotFoundError,
    EpisodeStore,
    ReadOnlyStoreError,
    StoreExistsError,
    WriterStateError,
)


def test_live_writer_commits_and_reopens(dataset: Path) -> None:
    with EpisodeStore.create(dataset, durable=False) as store:
        meta = EpisodeMeta(object="allen_key", operator="ana", sensor_serial="R0B 2G3K-V8RN", tags=["first"])
        with store.begin_episode(meta, flush_frames=3) as ep:
            for i in range(7):
                assert ep.append(frame(0, i)) == i
            for k in range(20):  # a raw stream at its own (faster) rate
                ep.append_raw(
                    "mocap", {"t": 0.005 * k, "pose": np.full(7, k, np.float32), "valid": k % 3 > 0}
                )
        assert ep.index == 0
        assert store.n_episodes == 1 and store.n_frames == 7
    store = EpisodeStore.open(dataset)
    m = store.episode_meta(0)
    assert (m.object, m.operator, m.tags, m.n_frames) == ("allen_key", "ana", ["first"], 7)
    assert m.uuid == meta.uuid and not m.recovered
    assert m.duration_s == pytest.approx(0.6) and m.rate_hz == pytest.approx(10.0)
    assert m.raw_samples == {"mocap": 20}
    assert store.keys == sorted([cv.TACTILE_KEY, cv.POSE6D_KEY, cv.TIMESTAMP_KEY, cv.POSE_VALID_KEY])
    check_episode(store, 0, 0, 7)
    raw = store.raw("mocap", 0)
    np.testing.assert_allclose(raw["t"], 0.005 * np.arange(20))
    assert raw["pose"].shape == (20, 7) and raw["valid"].dtype == np.bool_
    assert store.raw_streams == ["mocap"]


def test_plain_zarr_sees_a_replay_buffer(filled) -> None:
    store = filled(3, 5, 2)
    root = zarr.open_group(str(store.zarr_path), mode="r")
    ends = root["meta/episode_ends"][:]
    assert ends.dtype == np.int64 and list(ends) == [3, 8, 10]
    for key in store.keys:
        assert root[f"data/{key}"].shape[0] == 10
    assert root["data/tactile_image"].shape == (10, *cv.TACTILE_SHAPE)
    assert root["data/tactile_image"].chunks == (1, *cv.TACTILE_SHAPE)
    assert root["data/6Dpose"].dtype == np.float32 and root["data/timestamp"].dtype == np.float64
    np.testing.assert_array_equal(root["data/tactile_image"][4], episode_arrays(1, 5)[cv.TACTILE_KEY][1])
    # Format 2 on disk, metadata as plain JSON.
    zarray = json.loads((store.zarr_path / "data" / "tactile_image" / ".zarray").read_text())
    assert zarray["zarr_format"] == 2
    attrs = json.loads((store.zarr_path / ".zattrs").read_text())
    assert attrs["conventions"] == cv.conventions_attrs()
    assert attrs["conventions"]["quaternion_order"] == "xyzw" and attrs["conventions"]["color_order"] == "BGR"
    assert [e["n_frames"] for e in attrs["episodes"]] == [3, 5, 2]
    assert attrs["episodes"][1]["object"] == "obj1"


def test_read_frames_matches_zarr_in_any_order(filled) -> None:
    store = filled(4, 6)
    idx = [9, 0, 4, 4, 7]
    root = zarr.open_group(str(store.zarr_path), mode="r")
    for key in store.keys:
        got = store.read_frames(key, idx)
        np.testing.assert_array_equal(got, root[f"data/{key}"].get_orthogonal_selection((np.array(idx),)))
    out = np.empty((2, *cv.TACTILE_SHAPE), np.uint8)
    assert store.read_frames(cv.TACTILE_KEY, [1, 2], out=out) is out
    with pytest.raises(IndexError):
        store.read_frames(cv.TACTILE_KEY, [10])


def test_read_frames_decodes_each_chunk_once(filled, monkeypatch) -> None:
    store = filled(4, 6)
    handle = store.table.array(cv.TACTILE_KEY)
    assert handle.chunks[0] == 1  # one frame per chunk: the per-frame decode path
    decoded: list[int] = []
    real = type(handle)._decode_frame_into

    def counting(self, time_chunk: int, dest: np.ndarray) -> None:
        decoded.append(time_chunk)
        real(self, time_chunk, dest)

    monkeypatch.setattr(type(handle), "_decode_frame_into", counting)
    idx = [3, 3, 4, 3, 0, 4]  # overlapping windows and padded edges repeat frames
    got = store.read_frames(cv.TACTILE_KEY, idx)
    assert sorted(decoded) == [0, 3, 4]
    root = zarr.open_group(str(store.zarr_path), mode="r")
    expected = root[f"data/{cv.TACTILE_KEY}"].get_orthogonal_selection((np.array(idx),))
    np.testing.assert_array_equal(got, expected)
    # Low-dim keys hold many frames per chunk: unsorted indices still decode each chunk once.
    pose = store.table.array(cv.POSE6D_KEY)
    chunks: list[int] = []
    real_chunk = type(pose).decode_chunk

    def counting_chunk(self, time_chunk: int) -> np.ndarray:
        chunks.append(time_chunk)
        return real_chunk(self, time_chunk)

    monkeypatch.setattr(type(pose), "decode_chunk", counting_chunk)
    idx = [9, 0, 4, 4, 7, 0]
    got = store.read_frames(cv.POSE6D_KEY, idx)
    assert pose.chunks[0] > 1 and sorted(chunks) == sorted(set(chunks)) and len(chunks) >= 1
    np.testing.assert_array_equal(
        got, root[f"data/{cv.POSE6D_KEY}"].get_orthogonal_selection((np.array(idx),))
    )


def test_episode_and_ids(filled) -> None:
    store = filled(3, 4)
    ep = store.episode(1, keys=[cv.POSE6D_KEY])
    assert list(ep.data) == [cv.POSE6D_KEY] and len(ep) == 4 and ep.meta.object == "obj1"
    uid = store.episode_meta(1).uuid
    assert store.episode_slice(uid) == slice(3, 7) == store.episode_range(1)
    with pytest.raises(EpisodeNotFoundError, match=r"out of range: .* has 2 episodes"):
        store.episode_meta(2)
    # A stray -1 must not reach the last episode, neither for reads nor for edits.
    for call in (store.episode_meta, store.delete, store.relabel, lambda i: store.trim(i, 0, 1)):
        with pytest.raises(EpisodeNotFoundError, match="negative indexes are refused"):
            call(-1)
    assert store.active_episodes() == [0, 1] and store.episode_meta(1).trim is None
    with pytest.raises(EpisodeNotFoundError, match="uuid"):
        store.episode_meta("nope")


def test_writer_aborts_on_exception_and_commit_twice(filled) -> None:
    store = filled(2)
    with pytest.raises(RuntimeError, match="operator stopped"), store.begin_episode() as ep:
        for i in range(10):
            ep.append(frame(1, i))
        raise RuntimeError("operator stopped")
    assert store.n_episodes == 1 and store.n_frames == 2
    assert store.zarr_array(cv.TACTILE_KEY).shape[0] == 2  # the aborted frames are gone from disk
    ep = store.begin_episode()
    ep.append(frame(1, 0))
    assert ep.commit() == 1 and ep.commit() == 1
    with pytest.raises(WriterStateError):
        ep.append(frame(1, 1))
    empty = store.begin_episode()
    assert empty.commit() is None and store.n_episodes == 2
    assert store.verify().ok


def test_conventions_override_and_codec_choice(dataset: Path) -> None:
    store = EpisodeStore.create(dataset, image_codec="lz4", conventions={"color_order": "RGB"}, durable=False)
    store.add_episode(episode_arrays(0, 2))
    assert store.conventions["color_order"] == "RGB" and store.image_codec == "lz4"
    zarray = json.loads((store.zarr_path / "data" / "tactile_image" / ".zarray").read_text())
    assert (zarray["compressor"]["cname"], zarray["compressor"]["shuffle"]) == ("lz4", 0)
    default = EpisodeStore.create(dataset.parent / "default", durable=False)
    default.add_episode(episode_arrays(0, 1))
    zarray = json.loads((default.zarr_path / "data" / "tactile_image" / ".zarray").read_text())
    assert zarray["compressor"] == {
        "id": "blosc",
        "cname": "lz4",
        "clevel": 5,
        "shuffle": 2,
        "blocksize": 0,
    }
    with pytest.raises(ValueError, match="unknown image codec"):
        EpisodeStore.create(dataset.parent / "other", image_codec="png")  # type: ignore[arg-type]


def test_jpeg_codec_is_lossy_but_close(dataset: Path) -> None:
    from unit_collect.core.store.bench import tactile_like_frames

    imgs = tactile_like_frames(3)
    store = EpisodeStore.create(dataset, image_codec="jpeg", jpeg_quality=95, durable=False)
    store.add_episode({cv.TACTILE_KEY: imgs, cv.TIMESTAMP_KEY: np.arange(3.0)})
    got = store.read_frames(cv.TACTILE_KEY, [0, 1, 2])
    err = np.abs(got.astype(int) - imgs.astype(int)).mean()
    assert 0 < err < 3
    # zarr itself decodes it once the codec is registered (importing unit_collect.core.store does that).
    np.testing.assert_array_equal(
        zarr.open_group(str(store.zarr_path), mode="r")["data/tactile_image"][1], got[1]
    )


def test_create_refuses_existing_and_read_only_refuses_writes(filled, dataset: Path) -> None:
    filled(2).close()
    with pytest.raises(StoreExistsError, match="exist_ok"):
        EpisodeStore.create(dataset)
    (dataset.parent / "afile").write_text("x")
    for path in (dataset.parent / "afile", dataset.parent / "afile" / "sub"):
        with pytest.raises(StoreExistsError, match=f"{dataset.parent / 'afile'} is a file, not a directory"):
            EpisodeStore.create(path)
    again = EpisodeStore.create(dataset, exist_ok=True)
    assert again.n_episodes == 1
    again.close()
    reader = EpisodeStore.open(dataset, mode="r")
    with pytest.raises(ReadOnlyStoreError, match="mode='a'"):
        reader.add_episode(episode_arrays(1, 2))
    with pytest.raises(ReadOnlyStoreError):
        reader.set_attr("split", {})


def test_attributes_round_trip(filled, dataset: Path) -> None:
    store = filled(2)
    store.set_attr("split", {"mode": "unit", "train": ["a"], "val": []})
    with pytest.raises(ValueError, match="managed by the store"):
        store.set_attr("episodes", [])
    with pytest.raises(ValueError, match="JSON"):
        store.set_attr("bad", object())
    for value in (float("nan"), {"ratio": float("inf")}, [-float("inf")]):
        with pytest.raises(ValueError, match="finite numbers only"):
            store.set_attr("bad", value)
    store.close()
    reader = EpisodeStore.open(dataset)
    assert reader.get_attr("split")["mode"] == "unit" and reader.get_attr("missing", 3) == 3
    assert reader.attrs == {"split": {"mode": "unit", "train": ["a"], "val": []}}  # nothing "bad" saved
    assert json.loads((reader.zarr_path / ".zattrs").read_text())["split"]["train"] == ["a"]


def test_read_store_pickles_for_dataloader_workers(filled, dataset: Path) -> None:
    filled(3).close()
    reader = EpisodeStore.open(dataset)
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(
        clone.read_frames(cv.POSE6D_KEY, [2]), reader.read_frames(cv.POSE6D_KEY, [2])
    )
    writer = EpisodeStore.open(dataset, mode="a")
    with pytest.raises(Exception, match="mode='r'"):
        pickle.dumps(writer)
    writer.close()


def test_meta_validation() -> None:
    with pytest.raises(ValueError):
        EpisodeMeta(status="maybe")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        EpisodeMeta(trim=(5, 2))
    with pytest.raises(ValueError):
        EpisodeMeta(unknown_field=1)  # type: ignore[call-arg]
    for bad in ("../../x", "a/b", ".hidden", "", "x" * 129, "with space"):
        with pytest.raises(ValueError, match="uuid"):
            EpisodeMeta(uuid=bad)
    assert EpisodeMeta(uuid="ep-1_2.b").uuid == "ep-1_2.b"
    m = EpisodeMeta(created="2026-01-02T03:04:05")  # naive -> UTC
    assert m.created.tzinfo is not None and EpisodeMeta().uuid != EpisodeMeta().uuid
