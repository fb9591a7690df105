"""Key specs and the checks every frame passes before it is written (shape, dtype, key names)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from unit_collect.core.store import codecs
from unit_collect.core.store.errors import FrameError


@dataclass(frozen=True)
class KeySpec:
    """Per-frame shape and dtype of one array."""

    shape: tuple[int, ...]
    dtype: np.dtype


def coerce(key: str, value: Any, spec: KeySpec, where: str) -> np.ndarray:
    """``value`` as an array of ``spec``; :class:`FrameError` naming ``key`` and ``where`` otherwise."""
    arr = np.asarray(value)
    if arr.shape != spec.shape:
        raise FrameError(f"{where}: key {key!r} has shape {arr.shape}, expected {spec.shape}")
    if arr.dtype != spec.dtype:
        same_kind = np.can_cast(arr.dtype, spec.dtype, casting="same_kind")
        # Images and flags must arrive as exactly that type: a float image or int flag is a bug upstream.
        if not same_kind or spec.dtype in (np.dtype(np.uint8), np.dtype(np.bool_)):
            raise FrameError(f"{where}: key {key!r} has dtype {arr.dtype}, expected {spec.dtype}")
        arr = arr.astype(spec.dtype)
    return arr


def spec_for_new_key(key: str, sample: np.ndarray, where: str) -> KeySpec:
    """The spec of a key not yet in the store, checked against the standard keys' conventions."""
    if key in codecs.STANDARD_KEYS:
        shape, dtype = codecs.STANDARD_KEYS[key]
        spec = KeySpec(shape, dtype)
        coerce(key, sample, spec, where)
        return spec
    if sample.dtype.hasobject or sample.dtype.kind in "USV":
        raise FrameError(f"{where}: key {key!r} has dtype {sample.dtype}; only numeric and bool arrays")
    return KeySpec(tuple(sample.shape), sample.dtype)


def coerce_block(key: str, block: np.ndarray, spec: KeySpec, where: str) -> np.ndarray:
    """A ``(T, ...)`` block as ``spec`` rows, with the same checks as single frames."""
    if tuple(block.shape[1:]) != spec.shape:
        raise FrameError(
            f"{where}: key {key!r} has frames of shape {tuple(block.shape[1:])}, expected {spec.shape}"
        )
    if block.dtype != spec.dtype:
        coerce(key, block[0], spec, where)
        block = block.astype(spec.dtype)
    return np.ascontiguousarray(block)
