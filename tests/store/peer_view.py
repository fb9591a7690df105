"""The peers' view in the tests: a long-lived zarr-python 2.x process (``.venv/peers``, made by
``make install``) running tests/peers/peer_reader.py, and our own view in the same form to compare."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

import pytest

from unit_collect.core.store import EpisodeStore

ROOT = Path(__file__).resolve().parents[2]
PEER_PYTHON = ROOT / ".venv" / "peers" / "bin" / "python"
PEER_READER = ROOT / "tests" / "peers" / "peer_reader.py"


class PeerReader:
    """zarr-python 2.x reading stores the way diffusion_policy's ReplayBuffer does."""

    def __init__(self) -> None:
        if not PEER_PYTHON.exists():
            pytest.fail(
                f"{PEER_PYTHON} is missing: the peers' view needs zarr-python 2.x in its own venv; "
                "run `make install` (it creates .venv/peers from tests/peers/constraints.txt)"
            )
        self._proc = subprocess.Popen(
            [str(PEER_PYTHON), str(PEER_READER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )

    def view(self, store_path: Path) -> dict[str, Any]:
        """What a peer sees of the store at ``store_path`` (a dataset dir or its ``.zarr``)."""
        zdir = store_path if store_path.suffix == ".zarr" else store_path / "replay_buffer.zarr"
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write(f"{zdir}\n")
        self._proc.stdin.flush()
        line = self._proc.stdout.readline()
        assert line, f"the peer reader died (exit {self._proc.poll()})"
        return json.loads(line)

    def close(self) -> None:
        self._proc.kill()
        self._proc.wait(10)


def our_view(store: EpisodeStore) -> dict[str, Any]:
    """The committed episodes as our store reads them, in the peer reader's form."""
    ends = store.episode_ends.tolist()
    starts = [0, *ends[:-1]]
    rows = {
        key: [
            hashlib.sha256(store.read_range(key, s, e).tobytes()).hexdigest()
            for s, e in zip(starts, ends, strict=True)
        ]
        for key in store.keys
    }
    return {"episode_ends": ends, "rows": rows}


def assert_peer_sees(peer: PeerReader, dataset: Path, expected: dict[str, Any]) -> None:
    """The peer opens the store (ReplayBuffer's contract holds) and sees exactly ``expected``."""
    seen = peer.view(dataset)
    assert seen["ok"], f"a zarr 2 / ReplayBuffer reader cannot open {dataset}: {seen['error']}"
    assert seen["episode_ends"] == expected["episode_ends"]
    assert seen["rows"] == expected["rows"]
