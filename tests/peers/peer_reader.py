"""The peers' view of a store: run by the tests with zarr-python 2.x (``.venv/peers``), not imported.

It opens the store as diffusion_policy's ``ReplayBuffer`` does (and so every UniT dataset class) and
checks the contract that class relies on, as stated from its code (diffusion_policy/common/
replay_buffer.py, ``ReplayBuffer.__init__``, ``create_from_path``, ``copy_from_store``):

- ``zarr.open(path, "r")`` gives a root group holding a ``data`` group and a ``meta`` group;
- ``meta`` holds ``episode_ends``: int64, the cumulative EXCLUSIVE end of each episode;
- every array in ``data`` has ``shape[0] == episode_ends[-1]`` (asserted in ``__init__``; with no
  episode, ``episode_ends[-1]`` fails, so an empty store must have no data array either);
- an episode ``i`` is read as ``data/<key>[start:end]``, ``start = episode_ends[i - 1]`` (0 for the first);
- ``copy_from_path(..., store=MemoryStore())`` copies ``/meta`` and each ``/data/<key>`` key by key
  (``zarr.copy_store``), so every file there must be readable, and the copy must hold the same.

Protocol: one zarr path per line on stdin; one JSON line per path on stdout: ``{"ok": true,
"episode_ends": [...], "shapes": {key: shape}, "rows": {key: [sha256 of each episode's rows]}}`` or
``{"ok": false, "error": "..."}``.
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np
import zarr


def view(path: str) -> dict:
    root = zarr.open(path, "r")
    if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
        return {"ok": False, "error": f"not a replay buffer: groups {sorted(root.group_keys())}"}
    ends = np.asarray(root["meta"]["episode_ends"][:])
    if ends.dtype != np.int64:
        return {"ok": False, "error": f"meta/episode_ends is {ends.dtype}, not int64"}
    shapes = {key: list(arr.shape) for key, arr in root["data"].arrays()}
    for key, shape in shapes.items():
        if not len(ends) or shape[0] != ends[-1]:
            return {
                "ok": False,
                "error": f"data/{key} has {shape[0]} rows, episode_ends {ends.tolist()[-3:]}",
            }
    rows = {}
    for key, arr in root["data"].arrays():
        starts = [0, *ends[:-1].tolist()]
        rows[key] = [
            hashlib.sha256(arr[s:e].tobytes()).hexdigest() for s, e in zip(starts, ends.tolist(), strict=True)
        ]
    copy = zarr.MemoryStore()
    mem = zarr.group(store=copy)
    zarr.copy_store(root.store, copy, source_path="/meta", dest_path="/meta")
    mem.create_group("data", overwrite=True)
    for key in shapes:
        zarr.copy_store(root.store, copy, source_path=f"/data/{key}", dest_path=f"/data/{key}")
    if not np.array_equal(mem["meta"]["episode_ends"][:], ends):
        return {"ok": False, "error": "the copied meta/episode_ends differs"}
    for key in shapes:
        if list(mem["data"][key].shape) != shapes[key] or mem["data"][key][:].shape[0] != ends[-1]:
            return {"ok": False, "error": f"the copied data/{key} differs"}
    return {"ok": True, "episode_ends": ends.tolist(), "shapes": shapes, "rows": rows}


def main() -> None:
    for line in sys.stdin:
        try:
            out = view(line.strip())
        except Exception as exc:  # any failure is the answer: the peer could not read the store
            out = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
