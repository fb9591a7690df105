"""Option parsers shared by several `unit-collect` commands."""

from __future__ import annotations

from pathlib import Path

import typer

#: Bounds of a HEIGHTxWIDTH option (the simulated Mini's taxim resolution). The output is 240x320 whatever
#: the size; above 4x that, taxim needs gigabytes per frame and never keeps up, so such a size is a typo.
MIN_SIZE_PX = 8
MAX_SIZE_HW = (960, 1280)


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``"120x160"`` -> ``(120, 160)``: height x width, each from 8 px up to ``MAX_SIZE_HW``.

    ``None`` stays ``None``. Raises ``typer.BadParameter`` saying what is accepted.
    """
    if text is None:
        return None
    h, sep, w = text.strip().lower().partition("x")
    if not sep or not h.isdigit() or not w.isdigit() or int(h) < MIN_SIZE_PX or int(w) < MIN_SIZE_PX:
        raise typer.BadParameter(f"{text!r}: give HEIGHTxWIDTH in pixels, e.g. 120x160")
    height, width = int(h), int(w)
    if height > MAX_SIZE_HW[0] or width > MAX_SIZE_HW[1]:
        raise typer.BadParameter(
            f"{text!r} is too large: at most {MAX_SIZE_HW[0]}x{MAX_SIZE_HW[1]} (the output is 240x320 anyway)"
        )
    return height, width


def dataset_dir_problem(path: Path) -> str | None:
    """Why ``path`` cannot be a dataset directory (it, or a directory above it, is a file), or ``None``."""
    if path.is_file():
        return f"{path} is a file, not a dataset directory"
    for folder in path.parents:
        if folder.is_file():
            return f"{path} cannot be a dataset directory: {folder} is a file, not a directory"
    return None


def capture_modes(text: str) -> list[str]:
    """``--capture`` of the benchmarks: ``process``, ``thread`` or ``both`` (process first); raises
    ``typer.BadParameter`` saying what is accepted."""
    modes = {"process": ["process"], "thread": ["thread"], "both": ["process", "thread"]}.get(text.strip())
    if modes is None:
        raise typer.BadParameter(f"{text!r} is not one of process, thread, both")
    return modes
