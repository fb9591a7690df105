"""What a name may be: one rule for every tool that takes one (the dashboard's API and pages, the CLI).

Two kinds of names:

- **Path names** (datasets, splits, jobs) become directory names: 1-64 characters, letters, digits,
  ``_ . -``, not starting with ``.`` (so no ``..``, no separators, no hidden files).
- **Labels** (object names, tags, class names, operators, run names) are shown to people and stored
  in episode metadata: any language, spaces inside, but never blank, no control characters (newlines,
  NUL, ...), no bidirectional-text controls (a right-to-left override makes ``gnp.exe`` read as
  ``exe.png``), no invisible zero-width characters, no path separators (``/``, ``\\``: a label that
  reaches a file name stays one name) and not ``.`` or ``..``. Surrounding whitespace is removed.

:func:`check_label` and :func:`check_path_name` raise :class:`InvalidName` (a ``ValueError``) with a
message that names the character and its position; the ``Annotated`` types use them for pydantic models.
"""

from __future__ import annotations

import re
import unicodedata
from typing import Annotated

from pydantic import AfterValidator, Field

PATH_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
PATH_NAME_HELP = "1-64 characters: letters, digits, '_', '.', '-'; not starting with '.'"
_PATH_NAME_RE = re.compile(PATH_NAME_PATTERN)

#: Bidirectional controls (embeddings, overrides, isolates, marks) and invisible zero-width characters.
_BIDI_AND_INVISIBLE = frozenset(
    "\u061c\u200b\u200c\u200d\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2060\u2066\u2067\u2068\u2069\ufeff"
)
_SEPARATORS = frozenset("/\\")
_FORBIDDEN_CLASS = r"\u0000-\u001f\u007f-\u009f\u2028\u2029/\\" + "".join(
    f"\\u{ord(c):04x}" for c in sorted(_BIDI_AND_INVISIBLE)
)


def label_pattern(also_forbidden: str = "") -> str:
    """The label rule as a JSON-schema regex (for the OpenAPI schema and the pages): at least one
    character that is not whitespace, none of the forbidden ones (nor of ``also_forbidden``)."""
    bad = _FORBIDDEN_CLASS + re.escape(also_forbidden)
    return rf"^[^{bad}]*[^\s{bad}][^{bad}]*$"


LABEL_PATTERN = label_pattern()
LABEL_HELP = "not blank; no control characters, right-to-left or invisible characters, '/' or '\\'"


class InvalidName(ValueError):
    """A name or label that breaks the rule of this module; the message says what and where."""


def _describe(char: str) -> str:
    name = unicodedata.name(char, "")
    return f"U+{ord(char):04X}" + (f" {name}" if name else "")


def check_label(text: str, what: str = "label", *, max_length: int = 200, also_forbidden: str = "") -> str:
    """``text`` without surrounding whitespace, or :class:`InvalidName` saying why it cannot be a label
    (``also_forbidden``: characters refused on top of the rule, e.g. ``","`` in tags)."""
    if not isinstance(text, str):
        raise InvalidName(f"{what} must be text")
    value = text.strip()
    if not value:
        raise InvalidName(f"{what} must not be blank")
    if len(value) > max_length:
        raise InvalidName(f"{what} is {len(value)} characters long; at most {max_length}")
    if value in (".", ".."):
        raise InvalidName(f"{what} {value!r} is not a name")
    for position, char in enumerate(value, start=1):
        if char in _SEPARATORS:
            raise InvalidName(
                f"{what} must not contain {char!r} (character {position}): it is one name, not a path"
            )
        if char in also_forbidden:
            raise InvalidName(f"{what} must not contain {char!r} (character {position})")
        category = unicodedata.category(char)
        if category == "Cc" or category in ("Zl", "Zp"):
            raise InvalidName(f"{what} must not contain control characters ({_describe(char)} at {position})")
        if char in _BIDI_AND_INVISIBLE:
            where = f"{_describe(char)} at {position}"
            raise InvalidName(f"{what} must not contain right-to-left or invisible characters ({where})")
    return value


def check_path_name(name: str, what: str = "name") -> str:
    """``name`` when it may become a directory name (:data:`PATH_NAME_PATTERN`), else :class:`InvalidName`."""
    if not isinstance(name, str) or not _PATH_NAME_RE.fullmatch(name):
        raise InvalidName(f"invalid {what} {name!r}: {PATH_NAME_HELP}")
    return name


def _label_type(what: str, max_length: int, also_forbidden: str = "") -> object:
    schema = {"pattern": label_pattern(also_forbidden), "minLength": 1, "maxLength": max_length}
    return Annotated[
        str,
        AfterValidator(lambda v: check_label(v, what, max_length=max_length, also_forbidden=also_forbidden)),
        Field(json_schema_extra=schema),  # type: ignore[arg-type]
    ]


#: The pressed object's name (Record, Select, an edit on the Episodes page, ``record --object``).
ObjectName = _label_type("object name", 200)
#: One tag: a short word ("slip", "edge", "session-a"); no commas (the page separates tags by them).
Tag = _label_type("tag", 100, also_forbidden=",")
#: A class name, an operator, a split group, a run name.
Label = _label_type("label", 200)


__all__ = [
    "LABEL_HELP",
    "LABEL_PATTERN",
    "PATH_NAME_HELP",
    "PATH_NAME_PATTERN",
    "InvalidName",
    "Label",
    "ObjectName",
    "Tag",
    "check_label",
    "check_path_name",
    "label_pattern",
]
