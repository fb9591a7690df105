"""Edits that change metadata only: labels, status, trims, soft delete, user attributes, and
``discard_last``. Each is one atomic publish of the new records (the frames stay where they are)."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping
from typing import Any

from unit_collect.core.store.errors import EpisodeNotFoundError
from unit_collect.core.store.layout import RESERVED_ATTRS
from unit_collect.core.store.meta import STORE_MANAGED_FIELDS, EpisodeMeta
from unit_collect.core.store.reads import EpisodeId
from unit_collect.core.store.table import ArrayTable

logger = logging.getLogger(__name__)


def update_metas(table: ArrayTable, updates: Mapping[int, Mapping[str, Any]]) -> None:
    """Apply validated field updates to episodes and publish them in one step."""
    table.require_writable()
    new = list(table.metas)
    for i, changes in updates.items():
        new[i] = EpisodeMeta.model_validate({**new[i].model_dump(), **changes})
    with table.editing():
        table.publish(new)


def set_deleted(table: ArrayTable, episodes: EpisodeId | Iterable[EpisodeId], deleted: bool) -> None:
    """Soft-delete (or undelete) episodes: the data stays until ``compact``."""
    update_metas(table, {i: {"deleted": deleted} for i in table.indices(episodes)})


def trim(table: ArrayTable, episode: EpisodeId, start: int, stop: int | None) -> None:
    """Keep frames ``[start, stop)`` of an episode (relative to its stored frames)."""
    i = table.index(episode)
    n = table.metas[i].n_frames or 0
    stop = n if stop is None else int(stop)
    if not 0 <= int(start) < stop <= n:
        raise ValueError(f"trim({start}, {stop}) of episode {i}: need 0 <= start < stop <= {n}")
    update_metas(table, {i: {"trim": None if (start, stop) == (0, n) else (int(start), stop)}})


def relabel(table: ArrayTable, episode: EpisodeId, fields: Mapping[str, Any]) -> int:
    """Change user metadata fields of an episode; returns its index."""
    bad = sorted(set(fields) & STORE_MANAGED_FIELDS)
    if bad:
        raise ValueError(f"{bad} are managed by the store (use delete/undelete/trim); cannot relabel them")
    unknown = sorted(set(fields) - set(EpisodeMeta.model_fields))
    if unknown:
        raise ValueError(f"unknown metadata field(s) {unknown}; put free-form values in extra={{...}}")
    i = table.index(episode)
    update_metas(table, {i: fields})
    return i


def discard_last(table: ArrayTable) -> EpisodeMeta:
    """Remove the last committed episode for good; its frames' chunk files are deleted after the publish."""
    table.require_writable()
    table.require_no_writer()
    if not table.metas:
        raise EpisodeNotFoundError(f"{table.zarr_dir} has no episodes to discard")
    meta = table.metas[-1]
    with table.editing():
        table.publish(table.metas[:-1])
        table.drop_staged()
    logger.info("discarded episode %s (%s frames)", meta.uuid, meta.n_frames)
    return meta


def set_attr(table: ArrayTable, key: str, value: Any) -> None:
    """Set a strict-JSON user attribute (published on its own: a plain store stays plain)."""
    table.require_writable()
    if key in RESERVED_ATTRS:
        raise ValueError(f"attribute {key!r} is managed by the store; use another name")
    try:
        json.dumps(value, allow_nan=False)  # NaN/Infinity are not JSON: strict parsers reject them
    except (TypeError, ValueError) as exc:
        raise ValueError(f"attribute {key!r} is not JSON-serialisable (finite numbers only): {exc}") from exc
    _publish_attrs(table, {**table.attrs, key: value})


def del_attr(table: ArrayTable, key: str) -> None:
    """Remove a user attribute (no error if absent)."""
    table.require_writable()
    if key in RESERVED_ATTRS:
        raise ValueError(f"attribute {key!r} is managed by the store")
    if key in table.attrs:
        _publish_attrs(table, {k: v for k, v in table.attrs.items() if k != key})


def _publish_attrs(table: ArrayTable, attrs: dict[str, Any]) -> None:
    old = table.attrs
    table.attrs = attrs
    try:
        with table.editing():
            table.publish(None if table.native else table.meta_list, records=False)
    except BaseException:
        table.attrs = old
        raise
