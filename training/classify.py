"""`unit-collect train classify`: object classification from tactile frames (the paper's YCB-Sight test).

Labels come from the store's ``label`` key (one integer or bool per frame, any values) when it has one,
else from each episode's metadata (``class_label``, or the field named by ``label_meta``, ``object`` by
default); a ``label_key`` other than the default that the store lacks is an error, not a fallback.
Class names are sorted and numbered from 0; the mapping is in summary.json. The split is episode-level
(the reference split frames, which leaks near-identical neighbours across sides). Metric: accuracy on
held-out episodes; ``--finetune`` trains the encoder too (the paper's "Fine-Tune" column).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from training.config import ClassifyConfig
from training.data import DataError, episode_metas, key_specs, require_image_key, resolve_image_key
from training.head_job import HeadTask, run_head_job
from unit_collect.core.conventions import LABEL_KEY

log = logging.getLogger(__name__)


def accuracy(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Accuracy (fraction) and cross-entropy of logits ``pred`` (N, K) against labels ``target`` (N,)."""
    return {
        "accuracy": float((pred.argmax(1) == target).float().mean()),
        "cross_entropy": float(F.cross_entropy(pred, target)),
    }


def majority_baseline(train: torch.Tensor, test: torch.Tensor) -> dict[str, float]:
    """Accuracy of always predicting the most frequent training class (warns when held-out classes never
    occur in training: no model can get those right)."""
    unseen = sorted(set(test.unique().tolist()) - set(train.unique().tolist()))
    if unseen:
        log.warning(
            "classes %s of the held-out episodes never occur in the training episodes: their frames "
            "cannot be classified right (label more episodes of each class, or save another split)",
            unseen,
        )
    majority = int(torch.bincount(train).argmax())
    return {"accuracy": float((test == majority).float().mean())}


def _episode_labels(cfg: ClassifyConfig) -> tuple[dict[int, int], list[str]]:
    metas = episode_metas(cfg.data.dataset)
    raw: dict[int, str] = {}
    for ep, meta in metas.items():
        value = meta.class_label if meta.class_label is not None else getattr(meta, cfg.label_meta, None)
        if value is None:
            value = meta.extra.get(cfg.label_meta)
        if value is None:
            raise DataError(
                f"{cfg.data.dataset}: no '{cfg.label_key}' key and episode {ep} has neither class_label nor "
                f"'{cfg.label_meta}' metadata; label the episodes (store relabel), add a "
                f"'{cfg.label_key}' key, or choose another with --set label_key=KEY / label_meta=FIELD"
            )
        raw[ep] = str(value)
    names = sorted(set(raw.values()))
    if len(names) < 2:
        raise DataError(f"{cfg.data.dataset}: classification needs at least 2 classes, found {names}")
    index = {n: i for i, n in enumerate(names)}
    return {ep: index[v] for ep, v in raw.items()}, names


def classify_task(cfg: ClassifyConfig) -> HeadTask:
    """The :class:`HeadTask` of a classification config (labels from the key or episode metadata)."""
    cfg.data.image_key = resolve_image_key(cfg.data)
    require_image_key(cfg.data.dataset, cfg.data.image_key, job="classify")
    specs = key_specs(cfg.data.dataset)
    if cfg.label_key in specs:
        key = cfg.label_key
        values = _read_label_values(cfg, specs)
        names = [str(v) for v in values.tolist()]
        sorted_values = torch.as_tensor(values)

        def target_fn(batch: dict[str, torch.Tensor]) -> torch.Tensor:
            # Position in the sorted distinct values: any int labels (negative, sparse, bool) map to 0..K-1.
            return torch.searchsorted(sorted_values, batch[key].reshape(-1).to(sorted_values.dtype))

        keys, with_index, source = [key], False, f"key '{key}'"
    elif cfg.label_key != LABEL_KEY:
        # Only the default key may be absent (then labels come from metadata): a named one is a typo.
        raise DataError(
            f"{cfg.data.dataset}: label_key {cfg.label_key!r} is not in the store; "
            f"{_label_key_hint(specs)}, or leave label_key unset to use the episode metadata"
        )
    else:
        ep_label, names = _episode_labels(cfg)
        table = torch.full((max(ep_label) + 1,), -1, dtype=torch.long)
        for ep, i in ep_label.items():
            table[ep] = i

        def target_fn(batch: dict[str, torch.Tensor]) -> torch.Tensor:
            return table[batch["episode"].long().reshape(-1)]

        keys, with_index, source = [], True, f"episode metadata ('class_label' or '{cfg.label_meta}')"
    log.info("classification: %d classes from %s: %s", len(names), source, names)

    def loss_fn(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return F.cross_entropy(pred, target)

    return HeadTask(
        name="classify",
        keys=keys,
        out_dim=len(names),
        target_fn=target_fn,
        loss_fn=loss_fn,
        metrics_fn=accuracy,
        best_key="accuracy",
        best_mode="max",
        with_index=with_index,
        baseline_fn=majority_baseline,
        baseline_name="majority-class",
        summary_extra={"classes": names, "label_source": source},
    )


def _is_label_spec(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """One integer or bool per frame."""
    return (np.issubdtype(dtype, np.integer) or dtype == np.bool_) and tuple(shape) in ((), (1,))


def _label_key_hint(specs: dict[str, tuple[tuple[int, ...], np.dtype]]) -> str:
    suitable = [k for k, (shape, dtype) in specs.items() if _is_label_spec(shape, dtype)]
    return f"keys with one integer label per frame: {', '.join(suitable) or 'none'}"


def _read_label_values(cfg: ClassifyConfig, specs: dict[str, tuple[tuple[int, ...], np.dtype]]) -> np.ndarray:
    """Sorted distinct values (int64) of the label key over the whole store; the key must hold one
    integer or bool per frame."""
    from unit_collect.core.store import EpisodeStore

    shape, dtype = specs[cfg.label_key]
    if not _is_label_spec(shape, dtype):
        raise DataError(
            f"{cfg.data.dataset}: label_key {cfg.label_key!r} holds {shape} {dtype} per frame, not one "
            f"integer class label; {_label_key_hint(specs)}"
        )
    store = EpisodeStore.open(cfg.data.dataset, mode="r")
    try:
        values = np.unique(np.asarray(store.read_range(cfg.label_key, 0, store.n_frames)).reshape(-1))
    finally:
        store.close()
    if len(values) < 2:
        raise DataError(
            f"{cfg.data.dataset}: '{cfg.label_key}' holds {len(values)} distinct value(s); need 2+"
        )
    return values.astype(np.int64)


def run_classify(cfg: ClassifyConfig, out: Path, *, resume: bool = False) -> dict[str, Any]:
    """Train a classification head per ``cfg`` into run directory ``out``; returns the summary."""
    return run_head_job(cfg, out, classify_task(cfg), resume=resume)
