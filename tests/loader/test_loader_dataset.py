"""TactileDataset over real stores: content, split sides, windows, trims and invalid frames, UniT stores."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import zarr
from loader_helpers import FRAMES, N_EPISODES

from unit_collect.core.loader import LoaderError, TactileDataset, image_to_tensor
from unit_collect.core.splits import NoSavedSplit, SplitConfig, make_split, save_split, split_indices
from unit_collect.core.store import CorruptStoreError, EpisodeStore


def _frames(ds: TactileDataset) -> list[int]:
    return [int(ds[i]["label"]) for i in range(len(ds))]


def test_samples_are_resized_floats_in_stored_colour_order(store_path: Path) -> None:
    ds = TactileDataset(store_path, side="all", keys=["cam_wrist", "6Dpose", "label"], with_index=True)
    assert len(ds) == N_EPISODES * FRAMES
    sample = ds[13]
    img = sample["cam_wrist"]
    assert img.shape == (3, 128, 160) and img.dtype == torch.float32
    expected = torch.tensor([13, 255 - 13, 7], dtype=torch.float32) / 255
    assert torch.allclose(img, expected[:, None, None].expand(3, 128, 160), atol=1e-6)  # channel 0 stays B
    assert sample["6Dpose"].shape == (7,) and float(sample["6Dpose"][0]) == 13.0
    assert sample["label"].dtype == torch.int64 and int(sample["frame"]) == 13 and int(sample["episode"]) == 1


def test_resize_is_bilinear_like_torch_interpolate() -> None:
    img = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    ours = image_to_tensor(img)
    ref = F.interpolate(
        torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255, size=(128, 160), mode="bilinear",
        align_corners=False,
    )[0]  # fmt: skip
    assert ours.shape == (3, 128, 160) and float((ours - ref).abs().max()) < 1e-5
    assert float(ours.min()) >= 0.0 and float(ours.max()) <= 1.0
    grey = image_to_tensor(img[..., 0], hw=None)
    assert grey.shape == (1, 240, 320)


def test_sides_follow_the_saved_split(store_path: Path) -> None:
    with pytest.raises(NoSavedSplit, match="unit-collect split"):
        TactileDataset(store_path, side="train")
    cfg = SplitConfig(val_ratio=0.25, test_ratio=0.25, seed=5, group_by="object")
    with EpisodeStore.open(store_path, mode="a") as store:
        split = make_split(store, cfg)
        save_split(store, split)
        indices = split_indices(store, split)
    seen: dict[int, str] = {}
    for side in ("train", "val", "test"):
        frames = _frames(TactileDataset(store_path, side=side, keys=["label"]))
        assert sorted({f // FRAMES for f in frames}) == indices[side]
        for f in frames:
            assert seen.setdefault(f, side) == side
    assert sorted(seen) == list(range(N_EPISODES * FRAMES))
    on_the_fly = TactileDataset(store_path, side="val", keys=["label"], split=cfg)
    assert on_the_fly.split.digest == split.digest


def test_horizon_windows_stay_in_one_episode_with_edge_padding(store_path: Path) -> None:
    ds = TactileDataset(
        store_path, side="all", keys=["label", "cam_wrist"], horizon=3, pad_before=1, pad_after=2
    )
    per_episode = FRAMES - 3 + 1 + 1 + 2
    assert len(ds) == N_EPISODES * per_episode
    first = [ds[i]["label"].tolist() for i in range(per_episode)]
    expected = [[max(0, min(FRAMES - 1, s + k)) for k in range(3)] for s in range(-1, FRAMES - 3 + 2 + 1)]
    assert first == expected  # [[0,0,1], [0,1,2], ..., [6,7,7], [7,7,7]]
    for i in range(len(ds)):
        labels = ds[i]["label"]
        assert len({int(x) // FRAMES for x in labels}) == 1
    with_images = TactileDataset(store_path, side="all", keys=["cam_wrist"], horizon=3)
    assert with_images[0]["cam_wrist"].shape == (3, 3, 128, 160)
    # Padding beyond horizon - 1 is capped (diffusion_policy's rule): no window of pure padding.
    capped = TactileDataset(store_path, side="all", keys=["label"], horizon=3, pad_before=5, pad_after=9)
    assert len(capped) == N_EPISODES * (FRAMES - 3 + 1 + 2 + 2)
    assert capped[0]["label"].tolist() == [0, 0, 0] and capped[1]["label"].tolist() == [0, 0, 1]


def test_trim_invalid_spans_and_pose_valid_are_respected(store_path: Path) -> None:
    with EpisodeStore.open(store_path, mode="a") as store:
        store.trim(1, 2, 6)  # keep stored frames 2..5 of episode 1 (global 10..13)
        store.relabel(2, invalid_spans=[(1, 3)])  # global 17, 18
        store.delete(3)
    pose_frames = set(_frames(TactileDataset(store_path, side="all", keys=["label", "6Dpose"])))
    image_frames = set(_frames(TactileDataset(store_path, side="all", keys=["label", "cam_wrist"])))
    all_frames = set(range(N_EPISODES * FRAMES))
    trimmed = {8, 9, 14, 15}
    deleted = set(range(24, 32))
    assert image_frames == all_frames - trimmed - deleted  # invalid spans only matter for poses
    assert pose_frames == image_frames - {17, 18}
    windows = TactileDataset(store_path, side="all", keys=["label", "6Dpose"], horizon=2)
    for i in range(len(windows)):
        assert not {17, 18} & set(windows[i]["label"].tolist())
    assert len(windows) == (FRAMES - 1) * 5 + (4 - 1) + 4  # eps 0,4..7; ep 1 trimmed; ep 2: 0 | 3..7


def test_pose_valid_false_frames_are_dropped_with_pose_keys(tmp_path: Path) -> None:
    path = tmp_path / "pv"
    with EpisodeStore.create(path, durable=False) as store:
        valid = np.array([True, True, False, True, True])
        store.add_episode(
            {"6Dpose": np.zeros((5, 7), np.float32), "label": np.arange(5), "pose_valid": valid}
        )
    assert _frames(TactileDataset(path, side="all", keys=["label", "6Dpose"])) == [0, 1, 3, 4]
    assert _frames(TactileDataset(path, side="all", keys=["label"])) == [0, 1, 2, 3, 4]
    assert _frames(TactileDataset(path, side="all", keys=["label"], drop_invalid=True)) == [0, 1, 3, 4]


def test_episodes_deleted_after_the_split_are_skipped(store_path: Path, caplog) -> None:
    with EpisodeStore.open(store_path, mode="a") as store:
        split = make_split(store, SplitConfig(val_ratio=0.0))
        save_split(store, split)
        store.delete(0)
    with caplog.at_level(logging.WARNING):
        ds = TactileDataset(store_path, side="train", keys=["label"])
    assert min(_frames(ds)) == FRAMES and "now deleted or rejected" in caplog.text


def test_unit_code_store_reads_read_only(tmp_path: Path) -> None:
    root = zarr.open_group(str(tmp_path / "unit" / "replay_buffer.zarr"), mode="w", zarr_format=2)
    n = 30
    img = np.random.default_rng(0).integers(0, 255, (n, 240, 320, 3), dtype=np.uint8)
    root.create_array("data/tactile_left_image", data=img, chunks=(10, 240, 320, 3))
    root.create_array("data/6Dpose", data=np.arange(n * 7, dtype=np.float32).reshape(n, 7))
    root.create_array("meta/episode_ends", data=np.arange(3, n + 1, 3, dtype=np.int64))
    with pytest.raises(NoSavedSplit, match="SplitConfig"):
        TactileDataset(tmp_path / "unit", side="train")
    ds = TactileDataset(tmp_path / "unit", side="val", split=SplitConfig(seed=42, val_ratio=0.1))
    assert len(ds) == 3 and ds.image_keys == ["tactile_left_image"]
    sample = ds[1]
    ref = image_to_tensor(img[int(sample["6Dpose"][0]) // 7])
    assert torch.equal(sample["tactile_left_image"], ref)


def test_bad_arguments_are_clear_errors(store_path: Path) -> None:
    with pytest.raises(LoaderError, match="unknown key"):
        TactileDataset(store_path, side="all", keys=["tactile_right_image"])
    with pytest.raises(LoaderError, match="horizon must be at least 1"):
        TactileDataset(store_path, side="all", horizon=0)
    with pytest.raises(LoaderError, match="side must be"):
        TactileDataset(store_path, side="validation")  # type: ignore[arg-type]
    with pytest.raises(LoaderError, match="has no sample"):
        TactileDataset(store_path, side="all", keys=["label"], horizon=FRAMES + 1)
    with pytest.raises(IndexError):
        TactileDataset(store_path, side="all", keys=["label"])[N_EPISODES * FRAMES]
    for hw in ((0, 0), (-5, 10), (128,), (128.0, 160), "128x160"):
        with pytest.raises(LoaderError, match="image_hw must be"):
            TactileDataset(store_path, side="all", keys=["cam_wrist"], image_hw=hw)  # type: ignore[arg-type]
    with pytest.raises(LoaderError, match="keys is empty"):
        TactileDataset(store_path, side="all", keys=[])


def test_array_shorter_than_episode_ends_is_an_error_not_zeros(tmp_path: Path) -> None:
    root = zarr.open_group(str(tmp_path / "unit" / "replay_buffer.zarr"), mode="w", zarr_format=2)
    root.create_array("data/6Dpose", data=np.ones((15, 7), dtype=np.float32), chunks=(100, 7))
    root.create_array("meta/episode_ends", data=np.array([10, 20], dtype=np.int64))
    ds = TactileDataset(tmp_path / "unit", side="all", keys=["6Dpose"], drop_invalid=False)
    assert len(ds) == 20 and float(ds[14]["6Dpose"][0]) == 1.0
    with pytest.raises(CorruptStoreError, match="data/6Dpose has 15 rows but meta/episode_ends says 20"):
        ds[15]
