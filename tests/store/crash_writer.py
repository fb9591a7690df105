"""Writer process for test_store_crash.py (not a test module).

Reads ``ROUND DATASET REPORT`` lines on stdin; for each it forks a writer (so each writer starts at
once, without paying Python's import time again), prints the writer's pid and, once the test has
killed it, ``dead``. The writer opens the store in append mode (which repairs what the previous
writer left), then writes episodes, edits metadata and attributes forever, appending one JSON line
per committed episode to REPORT *after* the store call returned.
"""

from __future__ import annotations

import json
import os
import random
import sys

import numpy as np

from unit_collect.core.store import EpisodeMeta, EpisodeStore

IMAGE_SHAPE = (64, 64, 3)
RAW_PER_FRAME = 3


def payload(rnd: int, seq: int, i: int) -> dict[str, np.ndarray]:
    """Frame ``i`` of episode ``seq`` of round ``rnd``; the checker recomputes it."""
    img = np.full(IMAGE_SHAPE, (rnd * 37 + seq * 11 + i) % 251, np.uint8)
    img[::4, ::4, 1] = i % 256
    return {
        "cam": img,
        "timestamp": np.float64(rnd * 1e4 + seq * 100 + i * 0.1),
        "6Dpose": np.array([rnd, seq, i, 0, 0, 0, 1], np.float32),
    }


def stacked(rnd: int, seq: int, n: int) -> dict[str, np.ndarray]:
    frames = [payload(rnd, seq, i) for i in range(n)]
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def write_forever(dataset: str, rnd: int, report_path: str) -> None:
    rng = random.Random(rnd)
    store = EpisodeStore.open(dataset, mode="a", durable=False)
    with open(report_path, "a", buffering=1) as report:
        seq = 0
        while True:
            choice = rng.random()
            n = rng.randint(1, 12)
            meta = EpisodeMeta(extra={"round": rnd, "seq": seq})
            if choice < 0.6:
                with store.begin_episode(meta, flush_frames=rng.randint(1, 4)) as ep:
                    for i in range(n):
                        ep.append(payload(rnd, seq, i))
                        for k in range(RAW_PER_FRAME):
                            ep.append_raw("mocap", {"k": np.int64(i * RAW_PER_FRAME + k)})
                report.write(json.dumps({"uuid": meta.uuid, "n": n, "round": rnd, "seq": seq}) + "\n")
            elif choice < 0.85:
                raw = {"mocap": {"k": np.arange(n * RAW_PER_FRAME, dtype=np.int64)}}
                store.add_episode(stacked(rnd, seq, n), meta, raw=raw)
                report.write(json.dumps({"uuid": meta.uuid, "n": n, "round": rnd, "seq": seq}) + "\n")
            elif choice < 0.95 and store.n_episodes:
                store.relabel(rng.randrange(store.n_episodes), notes=f"round {rnd}")
            else:
                store.set_attr("last_round", {"round": rnd, "seq": seq})
            seq += 1


def main() -> None:
    for line in sys.stdin:
        rnd, dataset, report = line.split()
        pid = os.fork()
        if pid == 0:
            try:
                write_forever(dataset, int(rnd), report)
            finally:
                os._exit(1)
        print(pid, flush=True)
        os.waitpid(pid, 0)
        print("dead", flush=True)


if __name__ == "__main__":
    main()
