"""Soft delete of datasets and jobs, undone from the page (its toast's Undo, or the trash list).

- A deleted **dataset** is moved, whole, to ``DATA_DIR/datasets/.trash/NAME`` (hidden folders are never
  listed as datasets), so nothing is lost and Restore moves it back. Nothing ever empties the trash: a
  user does that by hand (``rm -r DATA_DIR/datasets/.trash/NAME``), knowing what is there.
- A deleted **job** keeps its run directory and its row in the queue; its id is written to
  ``DATA_DIR/trash.json`` and the job is left out of the queue list until restored. Only finished jobs
  can be deleted (cancel a running one first), and not a pretraining run that a waiting job still needs.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from pathlib import Path

from unit_collect.app.service.errors import Conflict, NotFound
from unit_collect.app.service.paths import safe_child

logger = logging.getLogger(__name__)

TRASH_DIR = ".trash"


class Trash:
    """Deleted datasets (a folder) and deleted job ids (a JSON file), both under the data directory."""

    def __init__(self, data_dir: Path, datasets_dir: Path) -> None:
        self.datasets_dir = datasets_dir
        self.folder = datasets_dir / TRASH_DIR
        self.jobs_file = data_dir / "trash.json"
        self._lock = threading.Lock()

    # --- datasets -----------------------------------------------------------------------------------

    def datasets(self) -> list[str]:
        """Names of the deleted datasets, sorted."""
        if not self.folder.is_dir():
            return []
        return sorted(p.name for p in self.folder.iterdir() if p.is_dir())

    def delete_dataset(self, name: str) -> None:
        """Move dataset ``name`` into the trash (its store must be closed by the caller)."""
        source = safe_child(self.datasets_dir, name)
        with self._lock:
            target = safe_child(self.folder, name)
            if target.exists():
                raise Conflict(
                    f"a deleted dataset named {name!r} is in the trash already ({target}): "
                    "restore or remove that one first"
                )
            self.folder.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
        logger.info("dataset %r moved to %s", name, target)

    def restore_dataset(self, name: str) -> None:
        """Move a deleted dataset back (409 when a dataset of that name exists again)."""
        with self._lock:
            source = safe_child(self.folder, name)
            if not source.is_dir():
                raise NotFound(f"no deleted dataset {name!r} in the trash")
            target = safe_child(self.datasets_dir, name)
            if target.exists():
                raise Conflict(f"a dataset named {name!r} exists again: rename it before restoring this one")
            os.replace(source, target)
        logger.info("dataset %r restored", name)

    # --- jobs ---------------------------------------------------------------------------------------

    def jobs(self) -> set[str]:
        """Ids of the deleted jobs."""
        try:
            return set(json.loads(self.jobs_file.read_text()).get("jobs", []))
        except FileNotFoundError:
            return set()
        except (OSError, ValueError, AttributeError) as exc:  # unreadable: treat as empty, say so
            logger.warning("cannot read %s (%s): no job is hidden", self.jobs_file, exc)
            return set()

    def set_job_deleted(self, job_id: str, deleted: bool) -> None:
        with self._lock:
            ids = self.jobs()
            ids = ids | {job_id} if deleted else ids - {job_id}
            tmp = self.jobs_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"jobs": sorted(ids)}))
            os.replace(tmp, self.jobs_file)
