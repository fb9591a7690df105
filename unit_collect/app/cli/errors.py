"""Turning bad command-line input into one ``error: ...`` line and exit status 2.

Configs are pydantic models (the single place their limits live), so a wrong option surfaces as a
``ValidationError``; users should see which option is wrong and what it accepts, not pydantic's report.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import typer
from pydantic import ValidationError

#: pydantic's bound names, as the user reads them.
_BOUNDS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}


def validation_message(exc: ValidationError, options: Mapping[str, str] | None = None) -> str:
    """``"<option>: <reason> (allowed: ...)"`` for each error of ``exc``, joined with ``"; "`` (a check
    across fields gives its reason alone).

    ``options`` maps a model field to its command-line option (``{"rate_hz": "--rate"}``), or
    ``"Model.field"`` when one command fills several models with a field of the same name
    (``{"SimMotiveConfig.rate_hz": "--mocap-rate"}``); other fields are shown as ``--field-name``.
    """
    return "; ".join(_one(e, exc.title, options or {}) for e in exc.errors())


def _one(error: Any, model: str, options: Mapping[str, str]) -> str:
    loc = error.get("loc") or ()
    field = str(loc[0]) if loc else ""
    reason = str(error.get("msg", "invalid value")).removeprefix("Value error, ")
    if not field:  # a check across fields: its message says which options
        return reason
    where = options.get(f"{model}.{field}", options.get(field, "--" + field.replace("_", "-")))
    ctx = error.get("ctx") or {}
    if error.get("type") == "literal_error" and "expected" in ctx:
        allowed = str(ctx["expected"]).replace("'", "").replace(" or ", ", ")
        return f"{where}: unknown value {error.get('input')!r} (allowed: {allowed})"
    bounds = [f"{_BOUNDS[k]} {ctx[k]}" for k in _BOUNDS if k in ctx]
    if bounds:
        return f"{where}: {error.get('input')!r} is out of range (allowed: {' and '.join(bounds)})"
    return f"{where}: {reason}"


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print ``error: message`` on stderr; return the ``typer.Exit`` to raise (2: bad input)."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


__all__ = ["fail", "validation_message"]
