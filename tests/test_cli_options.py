"""Shared option parsers of the `unit-collect` commands (unit_collect.app.cli.options)."""

from __future__ import annotations

import pytest
import typer

from unit_collect.app.cli.options import parse_size


def test_parse_size_reads_height_by_width() -> None:
    assert parse_size("120x160") == (120, 160)
    assert parse_size("60X80") == (60, 80)
    assert parse_size(None) is None


@pytest.mark.parametrize("bad", ["120", "x160", "axb", "4x160", "120x-1", ""])
def test_parse_size_refuses_what_is_not_a_size(bad: str) -> None:
    with pytest.raises(typer.BadParameter, match="HEIGHTxWIDTH"):
        parse_size(bad)
