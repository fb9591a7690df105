"""Episode-level train/val/test splits: reproducible, group-aware, frozen into the store, audited.

The split unit is the episode (or a group of episodes), never the frame: a continuous recording makes
neighbouring frames near-identical, so a frame-level split leaks. Two modes:

- ``unit``: bit-identical to diffusion_policy's ``get_val_mask`` + ``downsample_mask`` (the protocol of
  the UniT paper: seed 42, 9:1 by episode), so a UniT user gets the same validation episodes.
- ``stable``: an episode's side depends only on ``(seed, uuid)`` (or ``(seed, group key)``), so
  recording more episodes never moves an existing one between sides.

A split is frozen as a :class:`SavedSplit` (episode uuids per side plus a digest) in the store's root
attributes; every loader reads that saved split. :func:`audit_leakage` looks for near-duplicate frames
that landed on different sides. See docs/splits.md.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from unit_collect.core import conventions as cv
from unit_collect.core.conventions import DEFAULT_SPLIT_SEED
from unit_collect.core.store import EpisodeMeta

if TYPE_CHECKING:
    from unit_collect.core.store import EpisodeStore

logger = logging.getLogger(__name__)

SplitMode = Literal["unit", "stable"]
Side = Literal["train", "val", "test"]
SIDES: tuple[Side, ...] = ("train", "val", "test")

#: Root attribute of the store that holds the frozen split.
SPLIT_ATTR = "split"
SPLIT_FORMAT_VERSION = 1
# Salt of the stable-mode hash, so that our side assignment is uncorrelated with other uses of sha256.
_STABLE_SALT = b"unit-collect-split-v1"


class SplitError(Exception):
    """A split cannot be made, saved or used as asked (the message says why and what to do)."""


class SplitLeakError(SplitError):
    """The same episode (uuid) or frame index would be on two sides of a split."""


class NoSavedSplit(SplitError, LookupError):
    """The store holds no saved split (run ``unit-collect split DATASET``)."""


# --- diffusion_policy's protocol ------------------------------------------------------------------


def unit_val_mask(n_episodes: int, val_ratio: float, seed: int = 0) -> np.ndarray:
    """Validation mask ``(n_episodes,)`` bool, bit-identical to diffusion_policy's ``get_val_mask``.

    ``val_ratio <= 0`` gives no validation episode; otherwise ``round(n * val_ratio)`` episodes (Python
    rounding), at least one and leaving at least one for training, drawn with
    ``numpy.random.default_rng(seed).choice(n, size=n_val, replace=False)``.
    """
    mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0 or n_episodes == 0:
        return mask
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    rng = np.random.default_rng(seed=seed)
    mask[rng.choice(n_episodes, size=n_val, replace=False)] = True
    return mask


def unit_downsample_mask(mask: np.ndarray, max_n: int | None, seed: int = 0) -> np.ndarray:
    """Keep at most ``max_n`` of the True entries of ``mask``, as diffusion_policy's ``downsample_mask``.

    The kept entries are ``default_rng(seed).choice(n_true, size=max_n, replace=False)`` of the True
    positions in index order; ``max_n=None`` (or a mask with no more than ``max_n`` True) is unchanged.
    """
    mask = np.asarray(mask, dtype=bool)
    if max_n is None or int(mask.sum()) <= max_n:
        return mask.copy()
    true_idx = np.nonzero(mask)[0]
    rng = np.random.default_rng(seed=seed)
    kept = true_idx[rng.choice(len(true_idx), size=int(max_n), replace=False)]
    out = np.zeros_like(mask)
    out[kept] = True
    return out


# --- stable mode ----------------------------------------------------------------------------------


def stable_unit_interval(seed: int, key: str, stream: str = "side") -> float:
    """Map ``(seed, key)`` to a number in ``[0, 1)`` that depends on nothing else (sha256-based)."""
    digest = hashlib.sha256(b"\x00".join([_STABLE_SALT, stream.encode(), str(seed).encode(), key.encode()]))
    return int.from_bytes(digest.digest()[:8], "big") / 2.0**64


# --- configuration and the frozen split -----------------------------------------------------------


class SplitConfig(BaseModel):
    """How to split a store (the ``unit-collect split`` options)."""

    model_config = ConfigDict(extra="forbid")

    mode: SplitMode = Field("unit", description="unit: diffusion_policy-identical; stable: hash of uuid.")
    val_ratio: float = Field(0.1, description="Fraction of episodes (or groups) for validation; 0 = none.")
    test_ratio: float = Field(0.0, description="Fraction of episodes (or groups) for test; 0 = none.")
    seed: int = Field(DEFAULT_SPLIT_SEED, ge=0, description="Random seed, >= 0 as numpy needs (UniT: 42).")
    group_by: str | None = Field(
        None, description="Episode metadata field whose groups stay on one side (object, session, ...)."
    )
    max_train_episodes: int | None = Field(
        None, ge=1, description="Keep at most this many training episodes (or groups), as diffusion_policy."
    )

    @field_validator("val_ratio", "test_ratio")
    @classmethod
    def _ratio_in_range(cls, value: float, info: Any) -> float:
        if not (0.0 <= value < 1.0) or value != value:
            raise ValueError(f"{info.field_name} must be in [0, 1) (0 means no such side), got {value}")
        return value

    @model_validator(mode="after")
    def _ratios_leave_training(self) -> SplitConfig:
        if self.val_ratio + self.test_ratio >= 1.0:
            raise ValueError(
                f"val_ratio + test_ratio must be below 1 so that training keeps episodes, "
                f"got {self.val_ratio} + {self.test_ratio}"
            )
        return self


class ExcludedEpisode(BaseModel):
    """An episode of the store that is on no side, and why."""

    index: int
    uuid: str
    reason: str = Field(description="deleted, rejected, max_train_episodes, ...")


class SavedSplit(BaseModel):
    """A frozen split: what every loader uses. Saved in the store's root attribute ``split``."""

    model_config = ConfigDict(extra="forbid")

    format_version: int = SPLIT_FORMAT_VERSION
    mode: SplitMode
    seed: int
    val_ratio: float
    test_ratio: float
    group_by: str | None = None
    max_train_episodes: int | None = None
    n_episodes: int = Field(
        description="Episodes in the store when the split was made (all, incl. excluded)."
    )
    train: list[str] = Field(description="Episode uuids on the training side, in store order.")
    val: list[str] = Field(default_factory=list)
    test: list[str] = Field(default_factory=list)
    excluded: list[ExcludedEpisode] = Field(default_factory=list)
    created: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))
    digest: str = Field("", description="sha256 over everything but `created` and `digest`.")

    @model_validator(mode="after")
    def _sides_disjoint(self) -> SavedSplit:
        # A SplitLeakError (not a ValueError) passes through pydantic unchanged.
        seen: dict[str, str] = {}
        for side in SIDES:
            for uuid in getattr(self, side):
                if uuid in seen:
                    where = "twice on" if seen[uuid] == side else f"on both {seen[uuid]} and"
                    raise SplitLeakError(f"episode {uuid} is {where} {side}: a split must not leak")
                seen[uuid] = side
        return self

    def content_digest(self) -> str:
        """sha256 (hex) of the canonical JSON of the split's content (not its creation time)."""
        content = self.model_dump(mode="json", exclude={"created", "digest"})
        blob = json.dumps(content, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()

    def sealed(self) -> SavedSplit:
        """A copy with ``digest`` set from the content."""
        return self.model_copy(update={"digest": self.content_digest()})

    def side(self, side: Side) -> list[str]:
        """The uuids of one side."""
        if side not in SIDES:
            raise SplitError(f"unknown split side {side!r}; choose one of {', '.join(SIDES)}")
        return list(getattr(self, side))

    @classmethod
    def from_attrs(cls, data: dict, *, where: str = "store") -> SavedSplit:
        """Load a split saved in attributes and check its digest (a hand-edited split is refused)."""
        try:
            split = cls.model_validate(data)
        except ValueError as exc:
            raise SplitError(f"the split saved in {where} is not a valid split: {exc}") from exc
        if split.digest != split.content_digest():
            raise SplitError(
                f"the split saved in {where} does not match its digest (edited by hand?); "
                "make it again with `unit-collect split`"
            )
        return split


# --- making a split from episode records (pure logic) ---------------------------------------------


@dataclass(frozen=True)
class EpisodeRecord:
    """What splitting needs to know about one episode of a store."""

    index: int
    uuid: str
    group: str | None = None  # value of the group_by field, None when not grouping
    excluded: str | None = None  # reason when the episode is on no side (deleted, rejected)


def split_records(records: Sequence[EpisodeRecord], config: SplitConfig) -> SavedSplit:
    """Assign each eligible episode to a side (pure function of the records and the config).

    Units are episodes, or groups (in order of first appearance) when ``config.group_by`` is set. In
    ``unit`` mode validation units come from :func:`unit_val_mask` over the eligible units, test units
    likewise over the remaining ones with ``default_rng([seed, 1])``, then
    :func:`unit_downsample_mask` applies ``max_train_episodes``. In ``stable`` mode a unit goes to val
    when ``h < val_ratio``, to test when ``h < val_ratio + test_ratio``, else to train, with ``h =``
    :func:`stable_unit_interval` ``(seed, key)``; ``max_train_episodes`` keeps the training units with
    the smallest second hash.
    """
    _check_unique_uuids(records)
    eligible = [r for r in records if r.excluded is None]
    excluded = [ExcludedEpisode(index=r.index, uuid=r.uuid, reason=r.excluded) for r in records if r.excluded]
    if not eligible:
        raise SplitError(
            f"no episode to split: all {len(records)} episodes are excluded or the store is empty"
        )

    unit_keys = [r.group if config.group_by else r.uuid for r in eligible]
    if config.group_by:
        missing = [r.index for r in eligible if not r.group]
        if missing:
            raise SplitError(
                f"--group-by {config.group_by}: episodes {missing[:10]} have no value for "
                f"{config.group_by!r}; set it on those episodes or choose another field"
            )
    units = list(dict.fromkeys(unit_keys))  # first-appearance order
    side_of_unit = _assign_units(units, config)

    sides: dict[str, list[str]] = {s: [] for s in SIDES}
    for record, key in zip(eligible, unit_keys, strict=True):
        side = side_of_unit[key]
        if side is None:
            excluded.append(
                ExcludedEpisode(index=record.index, uuid=record.uuid, reason="max_train_episodes")
            )
        else:
            sides[side].append(record.uuid)
    excluded.sort(key=lambda e: e.index)
    for side, ratio in (("val", config.val_ratio), ("test", config.test_ratio)):
        if ratio > 0 and not sides[side]:
            logger.warning("%s side is empty (ratio %.3g, %d split units)", side, ratio, len(units))
    split = SavedSplit(
        mode=config.mode,
        seed=config.seed,
        val_ratio=config.val_ratio,
        test_ratio=config.test_ratio,
        group_by=config.group_by,
        max_train_episodes=config.max_train_episodes,
        n_episodes=len(records),
        train=sides["train"],
        val=sides["val"],
        test=sides["test"],
        excluded=excluded,
    )
    return split.sealed()


def _check_unique_uuids(records: Sequence[EpisodeRecord]) -> None:
    first: dict[str, int] = {}
    for r in records:
        if r.uuid in first:
            raise SplitLeakError(
                f"episodes {first[r.uuid]} and {r.index} share uuid {r.uuid} (a store merged with itself?): "
                "they could land on two sides; fix the store (`unit-collect store verify`) first"
            )
        first[r.uuid] = r.index


def _assign_units(units: list[str], config: SplitConfig) -> dict[str, Side | None]:
    """Side of each split unit; None for a training unit dropped by ``max_train_episodes``."""
    n = len(units)
    if config.mode == "unit":
        val = unit_val_mask(n, config.val_ratio, config.seed)
        test = np.zeros(n, dtype=bool)
        rest = np.nonzero(~val)[0]
        if config.test_ratio > 0:
            if len(rest) < 2:
                raise SplitError(f"too few split units ({n}) for train, val and test sides")
            n_test = min(max(1, round(n * config.test_ratio)), len(rest) - 1)
            rng = np.random.default_rng([config.seed, 1])
            test[rest[rng.choice(len(rest), size=n_test, replace=False)]] = True
        train = unit_downsample_mask(~val & ~test, config.max_train_episodes, config.seed)
        labels: list[Side | None] = []
        for i in range(n):
            labels.append("val" if val[i] else "test" if test[i] else "train" if train[i] else None)
        return dict(zip(units, labels, strict=True))

    out: dict[str, Side | None] = {}
    for key in units:
        h = stable_unit_interval(config.seed, key)
        out[key] = (
            "val" if h < config.val_ratio else "test" if h < config.val_ratio + config.test_ratio else "train"
        )
    if config.max_train_episodes is not None:
        train_units = sorted(
            (k for k, s in out.items() if s == "train"),
            key=lambda k: stable_unit_interval(config.seed, k, "keep"),
        )
        for key in train_units[config.max_train_episodes :]:
            out[key] = None
    return out


# --- splits of a store ----------------------------------------------------------------------------


def _group_value(meta: EpisodeMeta, group_by: str) -> str | None:
    """The value of ``group_by`` for one episode: an EpisodeMeta field, else a key of ``meta.extra``."""
    if group_by in EpisodeMeta.model_fields and group_by != "extra":
        value = getattr(meta, group_by)
    else:
        value = (meta.extra or {}).get(group_by)
    if value is None or value == "":
        return None
    if isinstance(value, (list, dict, tuple)):
        raise SplitError(
            f"--group-by {group_by}: the field holds a {type(value).__name__}, not a single value"
        )
    return str(value)


def episode_records(store: EpisodeStore, group_by: str | None = None) -> list[EpisodeRecord]:
    """One :class:`EpisodeRecord` per episode of ``store``: uuid, group value, exclusion reason."""
    metas = store.episode_metas()
    fields = EpisodeMeta.model_fields
    records = []
    for i, meta in enumerate(metas):
        reason = "deleted" if meta.deleted else "rejected" if meta.status == "rejected" else None
        group = _group_value(meta, group_by) if group_by else None
        records.append(EpisodeRecord(index=i, uuid=meta.uuid, group=group, excluded=reason))
    if group_by and group_by not in fields and records and all(r.group is None for r in records):
        raise SplitError(
            f"--group-by {group_by}: no episode has that field; "
            f"use one of {', '.join(sorted(fields))} or a key of the episodes' `extra`"
        )
    return records


def make_split(store: EpisodeStore, config: SplitConfig) -> SavedSplit:
    """Split the episodes of ``store`` as ``config`` says (nothing is saved; see :func:`save_split`)."""
    split = split_records(episode_records(store, config.group_by), config)
    check_frames_disjoint(store, split)
    return split


def split_indices(store: EpisodeStore, split: SavedSplit) -> dict[Side, list[int]]:
    """Episode indices of each side in the store as it is now (uuids no longer there are left out)."""
    index_of = {meta.uuid: i for i, meta in enumerate(store.episode_metas())}
    out: dict[Side, list[int]] = {}
    for side in SIDES:
        uuids = split.side(side)
        missing = [u for u in uuids if u not in index_of]
        if missing:
            logger.warning(
                "%d %s episodes of the saved split are no longer in the store: %s",
                len(missing),
                side,
                ", ".join(missing[:5]),
            )
        out[side] = sorted(index_of[u] for u in uuids if u in index_of)
    return out


def check_frames_disjoint(store: EpisodeStore, split: SavedSplit) -> None:
    """Raise :class:`SplitLeakError` if any frame index of the store would be on two sides."""
    ends = store.episode_ends
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    ranges = {
        side: [(int(starts[i]), int(ends[i]), i) for i in indices]
        for side, indices in split_indices(store, split).items()
    }
    check_ranges_disjoint(ranges)


def check_ranges_disjoint(ranges: dict[str, list[tuple[int, int, int]]]) -> None:
    """Raise :class:`SplitLeakError` if frame ranges ``(start, stop, episode)`` of two sides overlap."""
    flat = sorted((start, stop, side, ep) for side, items in ranges.items() for start, stop, ep in items)
    reach: tuple[int, str, int] | None = None  # furthest stop so far, its side and episode
    for start, stop, side, ep in flat:
        if reach is not None and start < reach[0] and side != reach[1]:
            raise SplitLeakError(
                f"frames {start}..{min(stop, reach[0]) - 1} belong to episode {reach[2]} ({reach[1]}) and "
                f"episode {ep} ({side}): episode frame ranges overlap; run `unit-collect store verify`"
            )
        if reach is None or stop > reach[0]:
            reach = (stop, side, ep)


def save_split(store: EpisodeStore, split: SavedSplit) -> None:
    """Freeze ``split`` into the store's root attributes (after checking it leaks nothing)."""
    split = split if split.digest == split.content_digest() else split.sealed()
    check_frames_disjoint(store, split)
    store.set_attr(SPLIT_ATTR, split.model_dump(mode="json"))
    logger.info("saved %s split %s into %s", split.mode, split.digest[:12], store.path)


def load_split(store: EpisodeStore) -> SavedSplit:
    """The split saved in ``store``; :class:`NoSavedSplit` if there is none."""
    data = store.get_attr(SPLIT_ATTR, None)
    if data is None:
        raise NoSavedSplit(
            f"{store.path} has no saved split: run `unit-collect split {store.path}` "
            "(or pass a SplitConfig to compute one without saving)"
        )
    return SavedSplit.from_attrs(data, where=str(store.path))


# --- leakage audit: tiny background-subtracted thumbnails -----------------------------------------

THUMB_HW = (24, 32)  # grayscale thumbnail compared between frames (10x smaller than 240x320)


def thumbnails(images: np.ndarray) -> np.ndarray:
    """Grayscale, area-downscaled thumbnails ``(N, 24, 32)`` float32 of ``(N, H, W[, C])`` uint8 images."""
    images = np.asarray(images)
    if images.ndim not in (3, 4) or images.dtype != np.uint8:
        raise SplitError(f"expected (N, H, W[, C]) uint8 images, got {images.shape} {images.dtype}")
    h, w = THUMB_HW
    out = np.empty((len(images), h, w), dtype=np.float32)
    for i, img in enumerate(images):
        # Channel order does not matter for a luminance-like signature; the weights only need to be fixed.
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 and img.shape[2] == 3 else img
        gray = gray[..., 0] if gray.ndim == 3 else gray
        out[i] = cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)
    return out


def frame_signatures(thumbs: np.ndarray, background: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Flattened signatures ``(N, 768)`` (thumbnail minus ``background``) and their contrast ``(N,)``.

    Subtracting the background (e.g. the median thumbnail of the dataset) removes the gel's fixed
    illumination pattern, the same in every tactile frame, so that only the contact is compared; the
    contrast (std of the signature, grey levels) tells a contact from none.
    """
    sig = (thumbs - background if background is not None else thumbs).reshape(len(thumbs), -1)
    return sig.astype(np.float32), sig.std(axis=1).astype(np.float32)


def near_duplicates(
    sig_a: np.ndarray, sig_b: np.ndarray, threshold: float, *, block: int = 2048
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs ``(i, j)`` of signatures whose relative distance is at most ``threshold``.

    The distance is ``|a - b| / sqrt((|a|^2 + |b|^2) / 2)``: 0 for identical frames, about 1.41 for
    unrelated ones, 2 for opposite ones; scaling both by one factor leaves it unchanged. Computed with
    blocked matrix products. Returns ``(i (K,), j (K,), distance (K,) float32)``.
    """
    a = np.asarray(sig_a, dtype=np.float32)
    b = np.asarray(sig_b, dtype=np.float32)
    norm_a = np.einsum("ij,ij->i", a, a)
    norm_b = np.einsum("ij,ij->i", b, b)
    out_i, out_j, out_d = [], [], []
    for start in range(0, len(a), block):
        na = norm_a[start : start + block, None]
        energy = np.maximum((na + norm_b[None, :]) / 2, 1e-12)
        sq = np.maximum(na + norm_b[None, :] - 2 * a[start : start + block] @ b.T, 0.0)
        dist = np.sqrt(sq / energy)  # (block, Nb)
        i, j = np.nonzero(dist <= threshold)
        out_i.append(i + start)
        out_j.append(j)
        out_d.append(dist[i, j])
    if not out_i:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    return np.concatenate(out_i), np.concatenate(out_j), np.concatenate(out_d).astype(np.float32)


class LeakPair(BaseModel):
    """Two near-identical frames on different sides (frame = index within its episode's stored frames)."""

    side_a: Side
    episode_a: int
    uuid_a: str
    frame_a: int
    side_b: Side
    episode_b: int
    uuid_b: str
    frame_b: int
    distance: float = Field(description="Relative distance of the two frames' signatures (0 = identical).")


class LeakageReport(BaseModel):
    """What :func:`audit_leakage` found. ``clean`` is True when no near-duplicate crosses sides."""

    key: str
    threshold: float
    frames_compared: int
    frames_without_contact: int = Field(description="Frames too close to the background to compare.")
    n_pairs: int = Field(description="All near-duplicate pairs across sides (``pairs`` lists the closest).")
    pairs_by_sides: dict[str, int] = Field(default_factory=dict, description="e.g. {'train/val': 3}.")
    episode_pairs: int = Field(0, description="Distinct (episode, episode) pairs involved.")
    pairs: list[LeakPair] = Field(default_factory=list)
    seconds: float

    @property
    def clean(self) -> bool:
        """No near-duplicate frame pair across sides."""
        return self.n_pairs == 0


def _default_image_key(store: EpisodeStore) -> str:
    keys = [k for k in store.keys if cv.is_image(store.spec(k).shape, store.spec(k).dtype)]
    if not keys:
        raise SplitError(f"{store.path} has no uint8 image key to audit (keys: {', '.join(store.keys)})")
    return "tactile_image" if "tactile_image" in keys else keys[0]


def audit_leakage(
    store: EpisodeStore,
    split: SavedSplit,
    *,
    key: str | None = None,
    max_frames: int = 2000,
    threshold: float = 0.25,
    min_contrast: float = 1.0,
    subtract_background: bool = True,
    max_pairs: int = 50,
) -> LeakageReport:
    """Look for near-duplicate frames that lie on different sides of ``split``.

    About ``max_frames`` frames are compared in all, spread evenly over each episode's trim range on
    every side (at least one per episode). Each becomes a 24x32 grayscale thumbnail minus the median
    thumbnail (``subtract_background``); frames whose signature has a std below ``min_contrast`` grey
    levels (no contact) are left out; pairs on different sides within :func:`near_duplicates`'s
    relative distance ``threshold`` are reported (0.25 catches re-recorded presses and contacts a few
    pixels apart; unrelated contacts are near 1.4). Cost grows with ``max_frames``, not with the
    dataset: 2,000 frames take a few seconds on one busy core, mostly reading and decoding them.
    """
    t0 = time.perf_counter()
    key = key or _default_image_key(store)
    indices = split_indices(store, split)
    per_episode = max(1, max_frames // max(sum(len(v) for v in indices.values()), 1))

    rows: list[tuple[Side, int, int]] = []  # (side, episode, frame within the episode's stored frames)
    first: dict[int, int] = {}
    for side, episodes in indices.items():
        for ep in episodes:
            kept, first[ep] = store.episode_slice(ep), store.episode_range(ep).start
            lo, hi = kept.start - first[ep], kept.stop - first[ep]
            if hi > lo:
                local = np.unique(np.linspace(lo, hi - 1, num=min(per_episode, hi - lo)).round().astype(int))
                rows += [(side, ep, int(f)) for f in local]
    if rows:
        thumbs = thumbnails(store.read_frames(key, np.array([first[ep] + f for _, ep, f in rows])))
    else:
        thumbs = np.zeros((0, *THUMB_HW), dtype=np.float32)
    background = np.median(thumbs, axis=0) if subtract_background and rows else None
    sig, contrast = frame_signatures(thumbs, background)
    usable = contrast >= min_contrast if subtract_background else np.ones(len(rows), dtype=bool)

    side_of_row = np.array([r[0] for r in rows])
    found: list[LeakPair] = []
    by_sides: dict[str, int] = {}
    for a, b in itertools.combinations(SIDES, 2):
        rows_a = np.nonzero((side_of_row == a) & usable)[0]
        rows_b = np.nonzero((side_of_row == b) & usable)[0]
        ia, ib, dist = near_duplicates(sig[rows_a], sig[rows_b], threshold)
        if len(ia):
            by_sides[f"{a}/{b}"] = len(ia)
        for i, j, d in zip(rows_a[ia], rows_b[ib], dist, strict=True):
            (sa, ea, fa), (sb, eb, fb) = rows[i], rows[j]
            found.append(
                LeakPair(
                    side_a=sa, episode_a=ea, uuid_a=store.episode_meta(ea).uuid, frame_a=fa,
                    side_b=sb, episode_b=eb, uuid_b=store.episode_meta(eb).uuid, frame_b=fb,
                    distance=round(float(d), 4),
                )
            )  # fmt: skip
    found.sort(key=lambda p: (p.distance, p.episode_a, p.frame_a))
    report = LeakageReport(
        key=key,
        threshold=threshold,
        frames_compared=len(rows),
        frames_without_contact=int((~usable).sum()),
        n_pairs=len(found),
        pairs_by_sides=by_sides,
        episode_pairs=len({(p.episode_a, p.episode_b) for p in found}),
        pairs=found[:max_pairs],
        seconds=time.perf_counter() - t0,
    )
    logger.info("leakage audit of %s: %d frames, %d cross-side pairs", key, len(rows), len(found))
    return report
