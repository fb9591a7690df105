"""make_dataloader: deterministic batches across worker counts; bench_loader runs."""

from __future__ import annotations

from pathlib import Path

import torch

from unit_collect.core.loader import TactileDataset, bench_loader, make_dataloader

# Other tests in this process import jax (the simulated sensor), whose threads make fork unsafe.
_CTX = {"multiprocessing_context": "forkserver"}


def _order(loader) -> list[list[int]]:
    return [batch["label"].tolist() for batch in loader]


class Noisy(TactileDataset):
    """A dataset whose samples are worker RNG draws (module level: workers unpickle it)."""

    def __getitem__(self, i: int):
        return {"r": torch.tensor(__import__("numpy").random.random())}

    __getitems__ = None  # the fetcher falls back to __getitem__


def test_same_seed_same_batches_for_any_number_of_workers(store_path: Path) -> None:
    ds = TactileDataset(store_path, side="all", keys=["label", "cam_wrist"])
    with_workers = _order(make_dataloader(ds, batch_size=8, num_workers=2, seed=3, **_CTX))
    assert ds._store is None  # only the workers opened the store, each its own handle
    in_process = _order(make_dataloader(ds, batch_size=8, num_workers=0, seed=3))
    assert in_process == with_workers
    assert sorted(x for batch in in_process for x in batch) == list(range(len(ds)))
    assert _order(make_dataloader(ds, batch_size=8, num_workers=0, seed=4)) != in_process
    batch = next(iter(make_dataloader(ds, batch_size=4, num_workers=0, shuffle=False)))
    assert batch["cam_wrist"].shape == (4, 3, 128, 160) and batch["label"].tolist() == [0, 1, 2, 3]


def test_worker_seeds_are_reproducible(store_path: Path) -> None:
    ds = Noisy(store_path, side="all", keys=["label"])
    runs = [  # two fresh loaders with the same seed
        [b["r"].tolist() for b in make_dataloader(ds, batch_size=16, num_workers=2, seed=1, **_CTX)]
        for _ in range(2)
    ]
    assert runs[0] == runs[1]


def test_bench_loader_reports_rows_for_each_worker_count() -> None:
    result = bench_loader(workers=(0,), batch_size=8, n_batches=2, synthetic_frames=32)
    assert result.synthetic and result.keys == ["tactile_image", "6Dpose"] and result.n_samples == 32
    (row,) = result.rows
    assert row.num_workers == 0 and row.samples == 16 and row.samples_per_s > 0
    assert not Path(result.dataset).exists()  # the temporary store is removed


def test_a_missing_chunk_stops_the_loader_naming_it(store_path: Path) -> None:
    """Never an all-zero image: the dataset and the DataLoader (in a worker too) raise naming the chunk."""
    import pytest

    from unit_collect.core.store import CorruptStoreError

    (store_path / "replay_buffer.zarr" / "data" / "cam_wrist" / "13.0.0.0").unlink()
    ds = TactileDataset(store_path, side="all", keys=["label", "cam_wrist"], image_hw=None)
    named = r"chunk file data/cam_wrist/13\.0\.0\.0 is missing .*frame 13 of data/cam_wrist"
    with pytest.raises(CorruptStoreError, match=named):
        ds[13]
    assert ds[12]["label"].item() == 12
    for workers in (0, 1):
        loader = make_dataloader(ds, batch_size=8, shuffle=False, num_workers=workers, **_CTX)
        with pytest.raises(CorruptStoreError, match=named):
            list(loader)
