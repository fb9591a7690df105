"""`unit-collect` commands: split (placeholder until its owner fills it in)."""

from __future__ import annotations

import typer


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""
