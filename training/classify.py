"""`unit-collect train classify`: object classification from tactile frames (the paper's YCB-Sight test).

Labels come from the store's ``label`` key (int per frame) when it has one, else from each episode's
metadata (``class_label``, or the field named by ``label_meta``, ``object`` by default). Class names are
sorted and numbered from 0; the mapping is in summary.json. The split is episode-level (the reference
split frames, which leaks near-identical neighbours across sides). Metric: accuracy on held-out episodes;
``--finetune`` trains the encoder too (the paper's "Fine-Tune" column).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from training.config import ClassifyConfig
from training.data import DataError, episode_metas, require_keys, resolve_image_key
from training.head_job import HeadTask, run_head_job

log = logging.getLogger(__name__)


def accuracy(pred: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Accuracy (fraction) and cross-entropy of logits ``pred`` (N, K) against labels ``target`` (N,)."""
    return {
        "accuracy": float((pred.argmax(1) == target).float().mean()),
        "cross_entropy": float(F.cross_entropy(pred, target)),
    }


def majority_baseline(train: torch.Tensor, test: torch.Tensor) -> dict[str, float]:
    """Accuracy of always predicting the most frequent training class."""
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
    present = require_keys(cfg.data.dataset, [cfg.data.image_key], job="classify")
    if cfg.label_key in present:
        key = cfg.label_key
        labels = _read_label_values(cfg)
        names = [str(v) for v in labels]
        lookup = {int(v): i for i, v in enumerate(labels)}
        table = torch.full((max(lookup) + 1,), -1, dtype=torch.long)
        for v, i in lookup.items():
            table[v] = i

        def target_fn(batch: dict[str, torch.Tensor]) -> torch.Tensor:
            return table[batch[key].long().reshape(-1)]

        keys, with_index, source = [key], False, f"key '{key}'"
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
        summary_extra={"classes": names, "label_source": source},
    )


def _read_label_values(cfg: ClassifyConfig) -> list[int]:
    """Sorted distinct values of the label key over the whole store."""
    from unit_collect.store import EpisodeStore

    store = EpisodeStore.open(cfg.data.dataset, mode="r")
    try:
        values = np.unique(np.asarray(store.read_range(cfg.label_key, 0, store.n_frames)).reshape(-1))
    finally:
        store.close()
    if len(values) < 2:
        raise DataError(
            f"{cfg.data.dataset}: '{cfg.label_key}' holds {len(values)} distinct value(s); need 2+"
        )
    return [int(v) for v in values]


def run_classify(cfg: ClassifyConfig, out: Path, *, resume: bool = False) -> dict[str, Any]:
    """Train a classification head per ``cfg`` into run directory ``out``; returns the summary."""
    return run_head_job(cfg, out, classify_task(cfg), resume=resume)
