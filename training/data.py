"""How the training jobs get their frames: the foundation's store, saved split and loader, nothing else.

Thin helpers over :class:`unit_collect.core.loader.TactileDataset`: open the side a job needs with a clear
error when keys are missing, resolve the saved episode-level split (or make the UniT default one when
the store has none, and say so), and read a few fixed frames for image grids.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from training.config import DataConfig
from unit_collect.core import conventions as cv
from unit_collect.core.contact import MIN_PIXELS, THRESHOLD, detect_store_contact
from unit_collect.core.loader import LoaderError, LoaderSide, TactileDataset
from unit_collect.core.splits import NoSavedSplit, SavedSplit, load_split, make_split
from unit_collect.core.splits import SplitConfig as StoreSplitConfig
from unit_collect.core.store import EpisodeMeta, EpisodeStore, StoreError

log = logging.getLogger(__name__)


class DataError(ValueError):
    """The store lacks what a job needs (the message lists the keys it has)."""


def key_specs(dataset: Path, *, what: str = "the dataset") -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-frame (shape, dtype) of every data key of the store at ``dataset`` (:class:`DataError` naming
    ``what`` - e.g. "the --other store" - when it is not a readable store)."""
    try:
        store = EpisodeStore.open(dataset, mode="r")
    except StoreError as exc:
        raise DataError(f"cannot open {what}: {exc}") from None
    try:
        return {k: (tuple(store.spec(k).shape), np.dtype(store.spec(k).dtype)) for k in store.keys}
    finally:
        store.close()


def store_keys(dataset: Path, *, what: str = "the dataset") -> list[str]:
    """The data keys of the store at ``dataset`` (:class:`DataError` when it is not a readable store)."""
    return list(key_specs(dataset, what=what))


def describe_keys(specs: dict[str, tuple[tuple[int, ...], np.dtype]]) -> str:
    """``"key (shape) dtype, ..."`` of a store's keys, for error messages."""
    return ", ".join(f"{k} {shape} {dtype}" for k, (shape, dtype) in specs.items()) or "no keys"


def require_keys(
    dataset: Path,
    keys: Sequence[str],
    *,
    job: str,
    field: str = "data.image_key",
    what: str = "the dataset",
) -> list[str]:
    """Raise :class:`DataError` naming the missing keys, the keys present and the config ``field`` that
    picks another key (as a ``--set`` override); returns the keys present."""
    present = store_keys(dataset, what=what)
    missing = [k for k in keys if k not in present]
    if missing:
        where = str(dataset) if what == "the dataset" else f"{what} {dataset}"
        raise DataError(
            f"{where}: the {job} job needs key(s) {', '.join(missing)}, but the store has only "
            f"{', '.join(present) or 'no keys'}; choose another key with --set {field}=KEY"
        )
    return present


def require_image_key(dataset: Path, key: str, *, job: str, what: str = "the dataset") -> None:
    """:class:`DataError` unless ``key`` of the store holds (H, W, 3) uint8 images (the message names its
    shape and dtype and the store's image keys)."""
    specs = key_specs(dataset, what=what)
    require_keys(dataset, [key], job=job, what=what)
    shape, dtype = specs[key]
    if not cv.is_colour_image(shape, dtype):
        images = [k for k, (sh, dt) in specs.items() if cv.is_colour_image(sh, dt)]
        raise DataError(
            f"{dataset}: data.image_key {key!r} holds {shape} {dtype} per frame, not (H, W, 3) uint8 "
            f"images; image keys of this store: {', '.join(images) or 'none'} "
            "(choose one with --set data.image_key=KEY)"
        )


def resolve_image_key(data: DataConfig) -> str:
    """``data.image_key`` when the store has it; for the default key in a store that has exactly one other
    ``*tactile*image*`` key (UniT's pose data: ``tactile_left_image``), that key (logged)."""
    present = store_keys(data.dataset)
    if data.image_key in present or data.image_key != cv.TACTILE_KEY:
        return data.image_key
    candidates = [k for k in present if "tactile" in k and "image" in k]
    if len(candidates) == 1:
        log.info("%s has no %s: using its tactile key %s", data.dataset, data.image_key, candidates[0])
        return candidates[0]
    return data.image_key


def open_side(
    dataset: Path,
    keys: Sequence[str],
    *,
    side: LoaderSide,
    split: SavedSplit | None,
    image_hw: tuple[int, int] | None,
    with_index: bool = False,
    require_true: Sequence[str] = (),
    frame_mask: np.ndarray | None = None,
) -> TactileDataset:
    """The frames of one split side (``"all"`` = every active episode) at ``image_hw``; with
    ``require_true`` (bool keys, e.g. ``[contact]``) only the frames where they are all True."""
    try:
        return TactileDataset(
            dataset,
            side=side,
            keys=list(keys),
            split=split,
            image_hw=tuple(image_hw) if image_hw else None,
            with_index=with_index,
            require_true=require_true,
            frame_mask=frame_mask,
        )
    except LoaderError as exc:
        raise DataError(str(exc)) from None


@dataclass(frozen=True)
class ResolvedSplit:
    """The split a job uses, which side it evaluates on, and where it came from."""

    split: SavedSplit
    eval_side: LoaderSide
    source: str  # "saved" or "made (not saved): ..."


def resolve_split(dataset: Path, *, val_ratio: float, seed: int) -> ResolvedSplit:
    """The store's saved split; when it has none, the UniT default made on the fly (logged, not saved).

    Evaluation uses the ``test`` side when the split has one, else ``val``.
    """
    store = EpisodeStore.open(dataset, mode="r")
    try:
        try:
            split = load_split(store)
            source = "saved"
            _warn_unsplit_episodes(store, split, dataset)
        except NoSavedSplit:
            split = make_split(store, StoreSplitConfig(mode="unit", val_ratio=val_ratio, seed=seed))
            source = f"made (not saved): unit mode, seed {seed}, val_ratio {val_ratio}"
            log.warning(
                "%s has no saved split: using one made now (%s); save one with `unit-collect split %s`",
                dataset,
                source,
                dataset,
            )
    finally:
        store.close()
    eval_side: LoaderSide = "test" if split.test else "val"
    if not split.side(eval_side):
        raise DataError(
            f"{dataset}: the split has no {eval_side} episode to evaluate on ({len(split.train)} train)"
        )
    log.info(
        "split (%s): %d train / %d val / %d test episodes; evaluating on %s",
        source,
        len(split.train),
        len(split.val),
        len(split.test),
        eval_side,
    )
    return ResolvedSplit(split, eval_side, source)


def _warn_unsplit_episodes(store: EpisodeStore, split: SavedSplit, dataset: Path) -> None:
    """Warn when active episodes are on no side of the saved split (added after it was made): the job
    does not see them."""
    known = {*split.train, *split.val, *split.test, *(e.uuid for e in split.excluded)}
    metas = store.episode_metas()
    new = [metas[int(i)].uuid for i in store.active_episodes() if metas[int(i)].uuid not in known]
    if new:
        log.warning(
            "%s: %d episode(s) were added after the saved split was made and are not used; "
            "save a new split (`unit-collect split %s`) to train on them",
            dataset,
            len(new),
            dataset,
        )


def episode_metas(dataset: Path) -> dict[int, EpisodeMeta]:
    """Metadata of every active episode, by episode index."""
    store = EpisodeStore.open(dataset, mode="r")
    try:
        return {int(i): store.episode_meta(int(i)) for i in store.active_episodes()}
    finally:
        store.close()


def sample_episodes(ds: TactileDataset) -> np.ndarray:
    """Episode index of each sample of ``ds`` (N,)."""
    firsts = np.array([ds.frame_indices(i)[0] for i in range(len(ds))], dtype=np.int64)
    store = EpisodeStore.open(ds.dataset_dir, mode="r")
    try:
        ends = np.asarray(store.episode_ends, dtype=np.int64)
    finally:
        store.close()
    return np.searchsorted(ends, firsts, side="right")


def evenly_spaced(indices: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` entries of ``indices`` spread evenly from first to last."""
    if len(indices) == 0:
        return indices
    pos = np.linspace(0, len(indices) - 1, num=min(n, len(indices))).round().astype(int)
    return indices[pos]


def read_images(ds: TactileDataset, key: str, samples: Sequence[int]) -> torch.Tensor:
    """(len(samples), C, H, W) float images of the given samples of ``ds``."""
    return torch.stack([item[key] for item in ds.__getitems__([int(i) for i in samples])])


def default_pose_key(task: str) -> str:
    """The store key of a pose task's target: ``3Dpose`` for 3d, ``6Dpose`` for 6d."""
    return cv.POSE3D_KEY if task == "3d" else cv.POSE6D_KEY


def smallest_key(dataset: Path) -> str:
    """The store key with the fewest bytes per frame (to walk frames when only their index is needed)."""
    specs = key_specs(dataset)
    if not specs:
        raise DataError(f"{dataset}: the store has no data keys")
    return min(specs, key=lambda k: int(np.prod(specs[k][0], dtype=np.int64)) * specs[k][1].itemsize)


@dataclass(frozen=True)
class ContactChoice:
    """Whether a job uses contact frames only, from which source, and why (said in its summary.json).

    ``detected`` is the per-frame detector output (:mod:`unit_collect.core.contact`) for a store without
    a ``contact`` key; None when the key is used or every frame is."""

    contact_only: bool
    reason: str
    detected: np.ndarray | None = None

    @property
    def require_true(self) -> list[str]:
        """The loader's ``require_true`` for this choice."""
        return [cv.CONTACT_KEY] if self.contact_only and self.detected is None else []

    def as_summary(self) -> dict[str, object]:
        """The summary.json entry."""
        out: dict[str, object] = {"contact_only": self.contact_only, "reason": self.reason}
        if self.contact_only:
            out["source"] = f"key '{cv.CONTACT_KEY}'" if self.detected is None else "detector"
        if self.detected is not None:
            out["detector"] = {
                "threshold": THRESHOLD,
                "min_pixels": MIN_PIXELS,
                "frames": int(self.detected.sum()),
            }
        return out


def resolve_contact_only(data: DataConfig, *, default: bool, job: str) -> ContactChoice:
    """``data.contact_only`` resolved against the store: None = ``default`` when the store has a
    ``contact`` key (off without one); True without the key runs the image detector
    (:func:`unit_collect.core.contact.detect_store_contact`: each episode against its first frame)."""
    has = cv.CONTACT_KEY in store_keys(data.dataset)
    if data.contact_only is True and not has:
        detected = detect_store_contact(data.dataset, key=data.image_key)
        if not detected.any():
            raise DataError(
                f"{data.dataset}: data.contact_only is on, the store has no '{cv.CONTACT_KEY}' key and the "
                f"detector (>= {MIN_PIXELS} pixels changed by > {THRESHOLD} grey levels from each "
                "episode's first frame) found no contact frame"
            )
        return ContactChoice(
            True,
            f"data.contact_only=True; no '{cv.CONTACT_KEY}' key: detected from the images against each "
            "episode's first frame",
            detected,
        )
    if data.contact_only is not None:
        return ContactChoice(data.contact_only, f"data.contact_only={data.contact_only} (set in the config)")
    if not has:
        return ContactChoice(
            False,
            f"the store has no '{cv.CONTACT_KEY}' key: every frame is used (data.contact_only=true detects "
            "contact from the images)",
        )
    if default:
        return ContactChoice(
            True, f"default of the {job} job: frames without contact carry interpolated poses"
        )
    return ContactChoice(False, f"default of the {job} job: every frame")


def contact_flags(ds: TactileDataset) -> np.ndarray | None:
    """(len(ds),) bool: the ``contact`` flag of each sample's first frame, or None when the store has
    no ``contact`` key."""
    store = EpisodeStore.open(ds.dataset_dir, mode="r")
    try:
        if cv.CONTACT_KEY not in store.keys:
            return None
        flags = np.asarray(store.read_range(cv.CONTACT_KEY, 0, store.n_frames), dtype=bool).reshape(-1)
    finally:
        store.close()
    firsts = np.array([ds.frame_indices(i)[0] for i in range(len(ds))], dtype=np.int64)
    return flags[firsts]
