"""PyTorch access to a store through its saved split: :class:`TactileDataset` and :func:`make_dataloader`.

This module imports torch; nothing in the web service imports it (training runs in subprocesses).

A sample is a dict of tensors, one per chosen key. Images (by the one rule,
:func:`unit_collect.core.conventions.is_image`: uint8 ``(H, W[, C])``, at least 32x32) come out as
float32 ``(3, 128, 160)`` in ``[0, 1]``: scaled first, then resized bilinearly (half-pixel centres, no
antialiasing: what ``torch.nn.functional.interpolate(mode="bilinear")`` does), colour order
as stored (BGR for our stores and UniT's). Other keys keep their stored dtype and shape. With
``horizon=H`` a sample is ``H`` consecutive frames of ONE episode, each tensor gaining a leading ``H``
axis; windows may start up to ``pad_before`` frames before an episode's first frame and end up to
``pad_after`` frames after its last one, the missing frames repeating the first / last frame (the
padding rule of diffusion_policy's sequence sampler).

Only the frames a reader should see are used: each episode's trim range, never deleted or rejected
episodes, and (by default when a pose key is loaded) no frame inside the episode's ``invalid_spans`` or
with ``pose_valid`` False; a window containing such a frame is dropped. See docs/splits.md.
"""

from __future__ import annotations

import logging
import os
import random
import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
from pydantic import BaseModel, Field
from torch.utils.data import DataLoader, Dataset

from unit_collect.core import conventions as cv
from unit_collect.core.splits import (
    NoSavedSplit,
    SavedSplit,
    SplitConfig,
    load_split,
    make_split,
    split_indices,
)
from unit_collect.core.store import EpisodeStore

logger = logging.getLogger(__name__)

LoaderSide = Literal["train", "val", "test", "all"]
POSE_KEYS: frozenset[str] = frozenset({cv.POSE6D_KEY, cv.POSE3D_KEY})


class LoaderError(ValueError):
    """The dataset cannot be loaded as asked (unknown key, bad horizon, empty side, ...)."""


def _check_image_hw(image_hw: Any) -> tuple[int, int]:
    """``image_hw`` as ``(height, width)`` of positive ints, or :class:`LoaderError` saying what is wrong."""
    try:
        h, w = image_hw
    except (TypeError, ValueError):
        raise LoaderError(f"image_hw must be (height, width) or None, got {image_hw!r}") from None
    integers = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (h, w))
    if not integers or h < 1 or w < 1:
        raise LoaderError(f"image_hw must be two positive integers (height, width), got {image_hw!r}")
    return int(h), int(w)


def images_to_chw(
    images: np.ndarray, hw: tuple[int, int] | None = cv.MODEL_INPUT_HW, out: np.ndarray | None = None
) -> np.ndarray:
    """uint8 ``(N, H, W[, C])`` frames -> float32 ``(N, C, h, w)`` in ``[0, 1]``, bilinear, stored channels.

    Plain numpy/OpenCV on purpose: torch ops on small tensors fight the training process's intra-op
    threads (measured ~35x slower on a busy 2-core machine), and DataLoader workers gain nothing.
    """
    n, height, width = images.shape[:3]
    channels = images.shape[3] if images.ndim == 4 else 1
    h, w = hw if hw is not None else (height, width)
    if out is None:
        out = np.empty((n, channels, h, w), dtype=np.float32)
    for k in range(n):
        img = images[k].astype(np.float32)
        if (h, w) != (height, width):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
        img = img.reshape(h, w, channels)
        np.multiply(img.transpose(2, 0, 1), np.float32(1.0 / 255.0), out=out[k])
    return out


def image_to_tensor(image: np.ndarray, hw: tuple[int, int] | None = cv.MODEL_INPUT_HW) -> torch.Tensor:
    """One uint8 ``(H, W[, C])`` frame -> float32 ``(C, h, w)`` tensor (see :func:`images_to_chw`)."""
    return torch.from_numpy(images_to_chw(image[None], hw)[0])


def collate_samples(samples: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples into a batch with numpy (same result as ``default_collate`` for these dicts)."""
    return {k: torch.from_numpy(np.stack([s[k].numpy() for s in samples])) for k in samples[0]}


class PerProcessStore:
    """Mixin of the datasets that read the store at ``self.dataset_dir``: one read-only handle per process.

    zarr/file handles must not cross a fork, so each process (a DataLoader worker) opens its own on first
    use, and pickling (spawned workers) leaves the handle behind.
    """

    dataset_dir: Path
    _store: EpisodeStore | None = None
    _pid: int | None = None

    def _handle(self) -> EpisodeStore:
        if self._store is None or self._pid != os.getpid():
            self._store = EpisodeStore.open(self.dataset_dir, mode="r")
            self._pid = os.getpid()
        return self._store

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_store": None, "_pid": None}


class TactileDataset(PerProcessStore, Dataset):
    """Frames (or windows of frames) of one side of a store's split, as dicts of tensors.

    Args:
        dataset_dir: the dataset directory (holding ``replay_buffer.zarr``), ours or UniT's.
        side: ``"train"``, ``"val"``, ``"test"`` or ``"all"`` (every active episode, no split needed).
        keys: data keys to load (default: every ``data/*`` key).
        split: ``None`` uses the split saved in the store; a :class:`SavedSplit` is used as given; a
            :class:`SplitConfig` is computed on the fly (nothing saved), e.g. for a read-only UniT store.
        horizon: frames per sample; ``None`` gives single frames without the leading time axis.
        pad_before, pad_after: how far a window may reach before / after an episode (edge frames repeat;
            each capped at ``horizon - 1``, as diffusion_policy's sampler does).
        image_hw: size images are resized to (``None`` keeps the stored size).
        drop_invalid: skip frames in ``invalid_spans`` or with ``pose_valid`` False; ``None`` means "when
            a pose key is loaded".
        with_index: add ``"episode"`` and ``"frame"`` (global index of each frame) int64 entries.
        require_true: bool keys (e.g. ``contact``) a frame must have True to be used; a window containing
            a frame where one is False is dropped, as for ``drop_invalid``. The keys need not be loaded.
        frame_mask: ``(n_frames,)`` bool over the whole store (e.g. :mod:`unit_collect.core.contact`'s
            detector): only frames where it is True are used, as for ``require_true``.
    """

    def __init__(
        self,
        dataset_dir: str | Path,
        *,
        side: LoaderSide = "train",
        keys: Sequence[str] | None = None,
        split: SavedSplit | SplitConfig | None = None,
        horizon: int | None = None,
        pad_before: int = 0,
        pad_after: int = 0,
        image_hw: tuple[int, int] | None = cv.MODEL_INPUT_HW,
        drop_invalid: bool | None = None,
        with_index: bool = False,
        require_true: Sequence[str] = (),
        frame_mask: np.ndarray | None = None,
    ) -> None:
        if horizon is not None and horizon < 1:
            raise LoaderError(f"horizon must be at least 1 (or None for single frames), got {horizon}")
        if pad_before < 0 or pad_after < 0:
            raise LoaderError(f"pad_before and pad_after must be >= 0, got {pad_before}, {pad_after}")
        if side not in ("train", "val", "test", "all"):
            raise LoaderError(f"side must be train, val, test or all, got {side!r}")
        if image_hw is not None:
            image_hw = _check_image_hw(image_hw)
        if keys is not None and len(keys) == 0:
            raise LoaderError("keys is empty: name the data keys to load, or pass None for all of them")
        self.dataset_dir = Path(dataset_dir)
        self.side = side
        self.horizon = horizon
        self.image_hw = image_hw
        self.with_index = with_index

        store = EpisodeStore.open(self.dataset_dir, mode="r")
        try:
            available = store.keys
            self.keys = list(keys) if keys is not None else available
            unknown = [k for k in self.keys if k not in available]
            if unknown:
                raise LoaderError(
                    f"{self.dataset_dir}: unknown key(s) {', '.join(unknown)}; "
                    f"the store has {', '.join(available)}"
                )
            self.image_keys = [k for k in self.keys if cv.is_image(store.spec(k).shape, store.spec(k).dtype)]
            self.split = self._resolve_split(store, split)
            episodes = self._episodes_of_side(store)
            if drop_invalid is None:
                drop_invalid = bool(POSE_KEYS & set(self.keys))
            self.episodes = np.asarray(episodes, dtype=np.int64)
            required = self._required_flags(store, require_true)
            if frame_mask is not None:
                mask = np.asarray(frame_mask, dtype=bool).reshape(-1)
                if len(mask) != store.n_frames:
                    raise LoaderError(
                        f"{self.dataset_dir}: frame_mask has {len(mask)} entries, the store "
                        f"{store.n_frames} frames"
                    )
                required = mask if required is None else required & mask
            self.require_true = list(require_true)
            self._ep, self._lo, self._hi, self._first = self._index(
                store, episodes, drop_invalid, pad_before, pad_after, required
            )
        finally:
            store.close()
        if len(self) == 0:
            raise LoaderError(
                f"{self.dataset_dir}: side {side!r} has no sample "
                f"({len(episodes)} episodes, horizon {horizon})"
            )
        logger.info(
            "%s side %s: %d episodes, %d samples, keys %s",
            self.dataset_dir,
            side,
            len(episodes),
            len(self),
            ", ".join(self.keys),
        )

    # --- building the sample index ------------------------------------------------------------------

    def _resolve_split(
        self, store: EpisodeStore, split: SavedSplit | SplitConfig | None
    ) -> SavedSplit | None:
        if isinstance(split, SplitConfig):
            return make_split(store, split)
        if split is not None:
            return split
        if self.side == "all":
            return None
        try:
            return load_split(store)
        except NoSavedSplit as exc:
            raise NoSavedSplit(
                f"{exc}; for a read-only UniT store pass split=SplitConfig(seed=42, val_ratio=0.1)"
            ) from None

    def _episodes_of_side(self, store: EpisodeStore) -> list[int]:
        if self.split is None:
            return list(store.active_episodes())
        active = set(store.active_episodes())
        chosen = split_indices(store, self.split)[self.side]  # type: ignore[index]
        dropped = [i for i in chosen if i not in active]
        if dropped:
            logger.warning("episodes %s of the saved split are now deleted or rejected: not loaded", dropped)
        return [i for i in chosen if i in active]

    def _required_flags(self, store: EpisodeStore, keys: Sequence[str]) -> np.ndarray | None:
        """(n_frames,) bool: every key of ``keys`` True (None when ``keys`` is empty)."""
        if not keys:
            return None
        out = np.ones(store.n_frames, dtype=bool)
        for key in keys:
            if key not in store.keys:
                raise LoaderError(
                    f"{self.dataset_dir}: require_true key {key!r} is not in the store "
                    f"(it has {', '.join(store.keys)})"
                )
            spec = store.spec(key)
            if np.dtype(spec.dtype) != np.bool_ or tuple(spec.shape) not in ((), (1,)):
                raise LoaderError(
                    f"{self.dataset_dir}: require_true key {key!r} holds {tuple(spec.shape)} {spec.dtype} "
                    "per frame, not one bool"
                )
            out &= np.asarray(store.read_range(key, 0, store.n_frames), dtype=bool).reshape(-1)
        return out

    def _index(
        self,
        store: EpisodeStore,
        episodes: Sequence[int],
        drop_invalid: bool,
        pad_before: int,
        pad_after: int,
        required: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per sample: its episode, that episode's usable range ``[lo, hi)`` (global frames) and the
        sample's first frame (``lo - pad_before`` at the earliest)."""
        pose_valid = None
        if drop_invalid and cv.POSE_VALID_KEY in store.keys:
            pose_valid = store.read_range(cv.POSE_VALID_KEY, 0, store.n_frames)
        horizon = self.horizon or 1
        # As diffusion_policy's sequence sampler: more padding than horizon - 1 would only add windows
        # made entirely of repeated edge frames.
        pad_before, pad_after = min(pad_before, horizon - 1), min(pad_after, horizon - 1)
        eps, los, his, firsts = [], [], [], []
        for ep in episodes:
            kept, first = store.episode_slice(ep), store.episode_range(ep).start
            lo, hi = kept.start, kept.stop
            meta = store.episode_meta(ep)
            ok = np.ones(hi - lo, dtype=bool)
            if drop_invalid:
                for s0, s1 in meta.invalid_spans:  # relative to the episode's first stored frame
                    ok[max(first + s0 - lo, 0) : max(first + s1 - lo, 0)] = False
                if pose_valid is not None:
                    ok &= np.asarray(pose_valid[lo:hi], dtype=bool)
            if required is not None:
                ok &= required[lo:hi]
            # Window starts s (relative to lo) from -pad_before to n - horizon + pad_after; it is kept
            # when every real frame it covers (after clipping to the episode) is usable.
            n = hi - lo
            starts = np.arange(-pad_before, n - horizon + pad_after + 1)
            if len(starts) == 0 or n == 0:
                continue
            bad = np.concatenate([[0], np.cumsum(~ok)])
            a = np.clip(starts, 0, n - 1)
            b = np.clip(starts + horizon - 1, 0, n - 1)
            keep = (bad[b + 1] - bad[a]) == 0
            firsts.append(lo + starts[keep])
            for out, value in ((eps, ep), (los, lo), (his, hi)):
                out.append(np.full(int(keep.sum()), value, dtype=np.int64))
        if not firsts:
            return tuple(np.zeros(0, dtype=np.int64) for _ in range(4))  # type: ignore[return-value]
        return tuple(np.concatenate(v).astype(np.int64) for v in (eps, los, his, firsts))  # type: ignore[return-value]

    # --- reading ------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._first)

    def frame_indices(self, i: int) -> np.ndarray:
        """Global frame indices of sample ``i``: ``(horizon,)``, or ``(1,)`` for single frames."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        horizon = self.horizon or 1
        return np.clip(self._first[i] + np.arange(horizon), self._lo[i], self._hi[i] - 1)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([i])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        """A batch of samples with one store read per key (the DataLoader calls this when it exists)."""
        store = self._handle()
        frames = np.stack([self.frame_indices(int(i)) for i in indices])  # (B, T)
        flat = frames.reshape(-1)
        samples: list[dict[str, torch.Tensor]] = [{} for _ in indices]
        for key in self.keys:
            values = store.read_frames(key, flat)  # any order: each needed chunk is decoded once
            if key in self.image_keys:
                values = images_to_chw(values, self.image_hw)
            batch = torch.from_numpy(values.reshape(*frames.shape, *values.shape[1:]))  # (B, T, ...)
            for b, sample in enumerate(samples):
                sample[key] = batch[b] if self.horizon is not None else batch[b, 0]
        if self.with_index:
            for b, (i, sample) in enumerate(zip(indices, samples, strict=True)):
                sample["episode"] = torch.tensor(int(self._ep[int(i)]), dtype=torch.int64)
                sample["frame"] = torch.from_numpy(
                    frames[b] if self.horizon is not None else frames[b, 0, ...]
                )
        return samples

    def close(self) -> None:
        """Close this process's store handle (it reopens on the next read)."""
        if self._store is not None:
            self._store.close()
            self._store = None


# --- data loaders ---------------------------------------------------------------------------------


def seed_worker(worker_id: int) -> None:
    """``worker_init_fn``: seed numpy and ``random`` from the worker's torch seed (itself drawn from the
    loader's seeded generator), so augmentations are reproducible run to run."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_dataloader(
    dataset: TactileDataset,
    *,
    batch_size: int = 32,
    shuffle: bool = True,
    num_workers: int = 2,
    seed: int = 0,
    drop_last: bool = False,
    pin_memory: bool | None = None,
    prefetch_factor: int | None = None,
    persistent_workers: bool | None = None,
    multiprocessing_context: str | None = None,
) -> DataLoader:
    """A deterministic DataLoader: the same ``seed`` gives the same batches in the same order, for any
    ``num_workers`` (each worker opens its own store handle). ``pin_memory`` defaults to CUDA present.

    ``multiprocessing_context`` (``"fork"``, ``"forkserver"``, ``"spawn"``; default: the platform's)
    matters when the process already runs threads of another library, e.g. jax from the simulated
    sensor: forking such a process can deadlock, so pass ``"forkserver"`` there."""
    generator = torch.Generator()
    generator.manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        num_workers=num_workers,
        drop_last=drop_last,
        generator=generator,
        worker_init_fn=seed_worker,
        collate_fn=collate_samples,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
        prefetch_factor=prefetch_factor if num_workers > 0 else None,
        persistent_workers=(num_workers > 0) if persistent_workers is None else persistent_workers,
        multiprocessing_context=multiprocessing_context if num_workers > 0 else None,
    )


# --- benchmark ------------------------------------------------------------------------------------


class LoaderBenchRow(BaseModel):
    """Throughput of one DataLoader configuration."""

    num_workers: int
    batches: int
    samples: int
    seconds: float = Field(description="Time for the measured batches (after the first one).")
    first_batch_s: float = Field(description="Time to the first batch (worker start-up included).")
    samples_per_s: float


class LoaderBench(BaseModel):
    """What :func:`bench_loader` measured."""

    dataset: str
    synthetic: bool
    keys: list[str]
    n_samples: int
    batch_size: int
    image_hw: tuple[int, int] | None
    rows: list[LoaderBenchRow]


def bench_loader(
    dataset_dir: str | Path | None = None,
    *,
    workers: Sequence[int] = (0, 1, 2),
    batch_size: int = 32,
    n_batches: int = 20,
    keys: Sequence[str] | None = None,
    side: LoaderSide = "all",
    synthetic_frames: int = 1024,
) -> LoaderBench:
    """Measure DataLoader samples/s for each worker count in ``workers`` (shuffled, as in training).

    ``dataset_dir=None`` writes a temporary synthetic store of ``synthetic_frames`` 240x320x3 tactile
    frames with 6D poses (removed afterwards) and loads ``tactile_image`` + ``6Dpose``. Each row times
    ``n_batches`` batches after the first (whose time, with worker start-up, is reported apart).
    """
    tmp = None
    try:
        if dataset_dir is None:
            tmp = Path(tempfile.mkdtemp(prefix="unit-collect-bench-loader-"))
            dataset_dir = tmp / "bench"
            write_synthetic_store(dataset_dir, n_frames=synthetic_frames)
            keys = keys or [cv.TACTILE_KEY, cv.POSE6D_KEY]
        dataset = TactileDataset(dataset_dir, side=side, keys=keys)
        rows = []
        for nw in workers:
            loader = make_dataloader(dataset, batch_size=batch_size, num_workers=nw, seed=0, drop_last=True)
            t0 = time.perf_counter()
            it = iter(loader)
            next(it)
            t1 = time.perf_counter()
            done = 0
            for _ in range(n_batches):
                try:
                    next(it)
                except StopIteration:
                    it = iter(loader)
                    next(it)
                done += 1
            t2 = time.perf_counter()
            del it, loader
            rows.append(
                LoaderBenchRow(
                    num_workers=nw,
                    batches=done,
                    samples=done * batch_size,
                    seconds=t2 - t1,
                    first_batch_s=t1 - t0,
                    samples_per_s=done * batch_size / max(t2 - t1, 1e-9),
                )
            )
            logger.info("loader bench: %d workers, %.0f samples/s", nw, rows[-1].samples_per_s)
        return LoaderBench(
            dataset=str(dataset_dir),
            synthetic=tmp is not None,
            keys=dataset.keys,
            n_samples=len(dataset),
            batch_size=batch_size,
            image_hw=dataset.image_hw,
            rows=rows,
        )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def write_synthetic_store(
    dataset_dir: Path, *, n_frames: int, frames_per_episode: int = 64, seed: int = 0
) -> None:
    """A store of smooth random tactile-like frames (compressible like real ones) for benchmarks."""
    from unit_collect.core.store import EpisodeMeta

    rng = np.random.default_rng(seed)
    store = EpisodeStore.create(dataset_dir)
    try:
        base = cv2.GaussianBlur(rng.integers(0, 255, cv.TACTILE_SHAPE, dtype=np.uint8), (0, 0), 8)
        for start in range(0, n_frames, frames_per_episode):
            n = min(frames_per_episode, n_frames - start)
            noise = rng.integers(-6, 7, (n, *cv.TACTILE_SHAPE), dtype=np.int16)
            images = np.clip(base.astype(np.int16) + noise, 0, 255).astype(np.uint8)
            pose = np.zeros((n, cv.POSE6D_DIM), dtype=np.float32)
            pose[:, 6] = 1.0
            pose[:, :3] = rng.normal(0, 0.01, (n, 3))
            arrays = {
                cv.TACTILE_KEY: images,
                cv.POSE6D_KEY: pose,
                cv.TIMESTAMP_KEY: 1.7e9 + (start + np.arange(n)) / cv.DEFAULT_RATE_HZ,
            }
            store.add_episode(arrays, EpisodeMeta(object="bench", sensor_serial="sim"))
    finally:
        store.close()
