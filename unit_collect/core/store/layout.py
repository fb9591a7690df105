"""Names and paths of a store on disk, and the checks that a path holds one (docs/data-format.md)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import uuid as uuid_lib
from pathlib import Path
from typing import Any, Literal

from unit_collect.core.store.errors import NotAStoreError

logger = logging.getLogger(__name__)

ZARR_NAME = "replay_buffer.zarr"
FORMAT_NAME = "unit-collect-episode-store"
FORMAT_VERSION = 1
WRITING_NAME = ".unit_collect_writing.json"
RESERVED_ATTRS = frozenset({"unit_collect", "conventions", "episodes"})
FOREIGN_UUID_NAMESPACE = uuid_lib.UUID("5b0c0c3e-8a43-4f1e-9d55-2f6f0c1d7a11")
#: ``meta/episode_ends`` chunk length of new stores: 1024 entries, 8 KiB (older stores used 65536).
EPISODE_ENDS_CHUNK = 1024
ZGROUP = json.dumps({"zarr_format": 2}, indent=2).encode()

Mode = Literal["r", "a"]


def resolve_zarr_path(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(dataset_dir, zarr_dir)`` for a dataset directory or a path to its ``replay_buffer.zarr``."""
    p = Path(path).expanduser()
    if p.suffix == ".zarr" or ((p / ".zgroup").exists() and not (p / ZARR_NAME).exists()):
        return p.parent, p
    return p, p / ZARR_NAME


def check_is_store(dataset: Path, zdir: Path, mode: Mode) -> None:
    """Raise :class:`NotAStoreError` saying what is missing unless ``zdir`` holds a replay buffer."""
    if not dataset.exists():
        raise NotAStoreError(f"{dataset} does not exist")
    for path in (dataset, zdir):
        if path.exists() and not path.is_dir():
            raise NotAStoreError(f"{path} is a file, not a dataset directory")
    if not zdir.is_dir():
        # A crash between the two renames of compact() leaves only the backup: open repairs that.
        if (dataset / (ZARR_NAME + ".old")).is_dir():
            if mode == "a":
                return
            raise NotAStoreError(
                f"{zdir} is missing after an interrupted compact; open it once with mode='a' to restore"
            )
        raise NotAStoreError(
            f"{dataset} is not an episode store: it has no {ZARR_NAME} inside (record one with "
            f"`unit-collect record` or `unit-collect sim-dataset`, or EpisodeStore.create in Python)"
        )
    if not (zdir / ".zgroup").exists():
        hint = (
            " (a zarr format 3 store? this toolkit reads format 2)" if (zdir / "zarr.json").exists() else ""
        )
        raise NotAStoreError(f"{zdir} is not a zarr format 2 group: no .zgroup{hint}")
    if not (zdir / "meta" / "episode_ends" / ".zarray").exists():
        raise NotAStoreError(f"{zdir} is a zarr group but not a replay buffer: no meta/episode_ends array")


def write_groups(zdir: Path, *groups: str) -> None:
    """Create ``zdir`` (or its sub-groups ``groups``) as zarr format 2 groups (a ``.zgroup`` each)."""
    for rel in groups or ("",):
        path = zdir / rel if rel else zdir
        path.mkdir(parents=True, exist_ok=True)
        if not (path / ".zgroup").exists():
            (path / ".zgroup").write_bytes(ZGROUP)


def restore_if_interrupted_compact(dataset: Path, zdir: Path) -> None:
    """Finish or undo a compact() that a crash interrupted (the store is whole either way)."""
    old = dataset / (ZARR_NAME + ".old")
    new = dataset / (ZARR_NAME + ".compacting")
    if not zdir.exists() and old.is_dir():
        os.replace(old, zdir)
        logger.warning("restored %s from the backup of an interrupted compact", zdir)
    for leftover in (old, new):
        if leftover.is_dir():
            shutil.rmtree(leftover)


def read_json(path: Path) -> Any:
    """A JSON file's content (``None`` if it does not exist)."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
