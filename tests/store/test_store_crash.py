"""Crash safety: a writer killed with SIGKILL at random moments never loses a committed episode and never
leaves a store that does not open, verify and read back exactly what was written."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from crash_writer import RAW_PER_FRAME, stacked

from unit_collect.core.store import EpisodeStore

HELPER = Path(__file__).with_name("crash_writer.py")
ROUNDS = 18
TIME_BUDGET_S = 30.0


def _wait_for_line(path: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (path.exists() and path.read_text().strip()):
        time.sleep(0.01)


def _check_store(dataset: Path, committed: dict[str, dict]) -> dict[str, int]:
    """Repair (append-mode open), verify, and compare every episode with what its writer wrote."""
    EpisodeStore.open(dataset, mode="a", durable=False).close()
    store = EpisodeStore.open(dataset)
    report = store.verify()
    assert report.ok and not report.problems, report.summary()
    root = zarr.open_group(str(store.zarr_path), mode="r")  # the plain-zarr view is consistent too
    end = int(root["meta/episode_ends"][-1]) if store.n_episodes else 0
    assert all(root[f"data/{k}"].shape[0] == end for k in store.keys)
    metas = {m.uuid: (i, m) for i, m in enumerate(store.episode_metas())}
    for uid, rec in committed.items():
        assert uid in metas, f"committed episode {rec} was lost"
        assert metas[uid][1].n_frames == rec["n"] and not metas[uid][1].recovered
    stats = {"episodes": store.n_episodes, "recovered": 0}
    for i, m in metas.values():
        stats["recovered"] += m.recovered
        want = stacked(m.extra["round"], m.extra["seq"], m.n_frames)  # recovered ones: a prefix of it
        sl = store.episode_slice(i)
        for key, arr in want.items():
            np.testing.assert_array_equal(
                store.read_range(key, sl.start, sl.stop), arr, err_msg=f"{key} ep {i}"
            )
        raw = store.raw("mocap", i)["k"]
        np.testing.assert_array_equal(raw, np.arange(len(raw)))
        assert m.recovered or len(raw) == m.n_frames * RAW_PER_FRAME
    return stats


def test_sigkill_at_random_points_never_loses_committed_episodes(tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    EpisodeStore.create(dataset, durable=False).close()
    helper = subprocess.Popen(
        [sys.executable, str(HELPER)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=HELPER.parent,
    )
    assert helper.stdin is not None and helper.stdout is not None
    rng = random.Random(20261212)
    committed: dict[str, dict] = {}
    start = time.monotonic()
    rounds = 0
    stats: dict[str, int] = {}
    try:
        for rnd in range(ROUNDS):
            if time.monotonic() - start > TIME_BUDGET_S:
                break
            report = tmp_path / f"round{rnd}.jsonl"
            helper.stdin.write(f"{rnd} {dataset} {report}\n")
            helper.stdin.flush()
            pid = int(helper.stdout.readline())
            if rnd % 3 == 0:  # every third writer lives until it has committed something (loaded machines)
                _wait_for_line(report, timeout_s=5.0)
                time.sleep(rng.uniform(0.0, 0.1))
            else:
                time.sleep(rng.uniform(0.02, 0.4))
            os.kill(pid, signal.SIGKILL)
            assert helper.stdout.readline().strip() == "dead"
            if report.exists():
                for line in report.read_text().splitlines():
                    rec = json.loads(line)
                    committed[rec["uuid"]] = rec
            stats = _check_store(dataset, committed)
            rounds += 1
    finally:
        helper.kill()
        helper.wait(10)
    assert rounds >= 12, f"only {rounds} kill rounds fitted in {TIME_BUDGET_S} s"
    assert committed, "no writer committed anything before being killed: the test exercised nothing"
    print(f"{rounds} kills, {len(committed)} committed episodes reported, final store {stats}")


RECOVERY_WRITER = """
import sys, time
sys.path.insert(0, {here!r})
from crash_writer import payload
from unit_collect.core.store import EpisodeMeta, EpisodeStore
store = EpisodeStore.open({dataset!r}, mode="a", durable=False)
ep = store.begin_episode(EpisodeMeta(object="ball", extra={{"round": 7, "seq": 3}}), flush_frames=2)
for i in range(5):  # two flushes reach the disk (4 frames); the fifth frame is still in memory
    ep.append(payload(7, 3, i))
    ep.append_raw("mocap", {{"k": i * 3}})
print("flushed", flush=True)
time.sleep(60)
"""


def test_killed_live_episode_is_recovered_up_to_the_last_flush(tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    EpisodeStore.create(dataset, durable=False).close()
    code = RECOVERY_WRITER.format(here=str(HELPER.parent), dataset=str(dataset))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "flushed"
        reader = EpisodeStore.open(dataset)  # a reader meanwhile sees no episode and no damage
        assert reader.n_episodes == 0 and reader.verify().ok
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    with EpisodeStore.open(dataset, mode="a") as store:
        assert store.n_episodes == 1
        meta = store.episode_meta(0)
        assert meta.recovered and meta.n_frames == 4 and meta.object == "ball"
        assert meta.rate_hz == pytest.approx(10.0)
        for key, arr in stacked(7, 3, 4).items():
            np.testing.assert_array_equal(store.read_range(key, 0, 4), arr)
        assert store.verify().ok
