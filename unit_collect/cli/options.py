"""Option parsers shared by several `unit-collect` commands."""

from __future__ import annotations

import typer


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``"120x160"`` -> ``(120, 160)`` (height x width, each at least 8 px); ``None`` stays ``None``."""
    if text is None:
        return None
    h, sep, w = text.lower().partition("x")
    if not sep or not h.isdigit() or not w.isdigit() or int(h) < 8 or int(w) < 8:
        raise typer.BadParameter(f"{text!r}: give HEIGHTxWIDTH in pixels, e.g. 120x160")
    return int(h), int(w)
