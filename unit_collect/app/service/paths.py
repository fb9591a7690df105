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

from unit_collect.core.names import PATH_NAME_HELP, PATH_NAME_PATTERN

NAME_PATTERN = PATH_NAME_PATTERN  # the one rule: unit_collect.core.names
NAME_HELP = PATH_NAME_HELP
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


def confined_path(value: Path, roots: list[Path], *, base: Path) -> Path:
    """``value`` (a path typed in a browser form) resolved, when it lies inside one of ``roots``.

    A relative path is taken relative to ``base`` (one of the roots). Symlinks are followed before the
    check, so a link planted in a root that points elsewhere is refused too. Raises :class:`UnsafePath`.
    """
    path = (base / value) if not value.is_absolute() else value
    resolved = path.resolve()
    for root in roots:
        if resolved.is_relative_to(root.resolve()):
            return resolved
    shown = " or ".join(str(r) for r in roots)
    raise UnsafePath(f"{value} is outside {shown}: put the file there and give its name")
