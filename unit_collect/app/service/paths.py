"""Names that become paths (datasets, splits, jobs) and the check that they stay in the data directory.

A name is validated twice: by its pattern (letters, digits, ``_ . -``, not starting with a dot, so no
``..``, no separators, no hidden files) and, once joined, by resolving the path and checking it is still
inside its root (this also catches symlinks planted in the data directory pointing elsewhere).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from fastapi import Path as PathParam
from pydantic import StringConstraints

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
NAME_HELP = "1-64 characters: letters, digits, '_', '.', '-'; not starting with '.' or a separator"
_NAME_RE = re.compile(NAME_PATTERN)

# For request bodies (pydantic) and path parameters (FastAPI) respectively.
SafeName = Annotated[str, StringConstraints(pattern=NAME_PATTERN)]
DatasetName = Annotated[str, PathParam(pattern=NAME_PATTERN, description=f"Dataset name: {NAME_HELP}.")]
SplitName = Annotated[str, PathParam(pattern=NAME_PATTERN, description=f"Split name: {NAME_HELP}.")]
JobId = Annotated[str, PathParam(pattern=NAME_PATTERN, description="Job id as returned by POST /api/jobs.")]


class UnsafePath(ValueError):
    """A name would point outside the data directory."""


def safe_child(root: Path, name: str, *, suffix: str = "") -> Path:
    """``root / (name + suffix)``, refusing anything that is not a plain name or resolves outside ``root``."""
    if not _NAME_RE.fullmatch(name):
        raise UnsafePath(f"invalid name {name!r}: {NAME_HELP}")
    root_resolved = root.resolve()
    child = (root / f"{name}{suffix}").resolve()
    if not child.is_relative_to(root_resolved) or child == root_resolved:
        raise UnsafePath(f"{name!r} resolves outside {root}")
    return root / f"{name}{suffix}"
