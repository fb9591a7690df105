"""Crash safety: a writer killed with SIGKILL at random moments never loses a committed episode and never
leaves a store that does not open, verify and read back exactly what was written; and BEFORE any repair,
at every such moment, zarr-python 2.x reading it as diffusion_policy's ReplayBuffer does (the peers'
view, tests/peers/peer_reader.py) opens it and sees exactly the committed episodes."""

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
from peer_view import PeerReader, assert_peer_sees, our_view

from unit_collect.core.store import EpisodeStore

HELPER = Path(__file__).with_name("crash_writer.py")
ROUNDS = 18
TIME_BUDGET_S = 30.0


def _wait_for_line(path: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (path.exists() and path.read_text().strip()):
        time.sleep(0.01)


def _check_store(dataset: Path, committed: dict[str, dict], peer: PeerReader) -> dict[str, int]:
    """The peers' view before any repair; then repair (append-mode open), verify, and compare every
    episode with what its writer wrote."""
    with EpisodeStore.open(dataset) as before:  # read-only: repairs nothing
        assert_peer_sees(peer, dataset, our_view(before))
        assert set(committed) <= {m.uuid for m in before.episode_metas()}, (
            "a committed episode is not visible"
        )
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
    peer = PeerReader()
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
            stats = _check_store(dataset, committed, peer)
            rounds += 1
    finally:
        helper.kill()
        helper.wait(10)
        peer.close()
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


@pytest.mark.parametrize("committed_before", [0, 2])
def test_killed_live_episode_is_recovered_up_to_the_last_flush(tmp_path: Path, committed_before: int) -> None:
    """A writer paused mid-episode (frames flushed, arrays and a raw stream perhaps new): peers and our
    readers see the committed episodes only, during the write and after a SIGKILL, until a repair
    recovers the flushed frames."""
    dataset = tmp_path / "ds"
    with EpisodeStore.create(dataset, durable=False) as store:
        for seq in range(committed_before):
            store.add_episode(stacked(6, seq, 3 + seq), raw={"mocap": {"k": np.arange(2)}})
    code = RECOVERY_WRITER.format(here=str(HELPER.parent), dataset=str(dataset))
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    peer = PeerReader()
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "flushed"
        with EpisodeStore.open(dataset) as reader:  # meanwhile: the committed episodes, no damage
            assert reader.n_episodes == committed_before and reader.verify().clean
            expected = our_view(reader)
        assert_peer_sees(peer, dataset, expected)
        assert len(expected["episode_ends"]) == committed_before
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        assert_peer_sees(peer, dataset, expected)  # killed, not repaired: still exactly the committed ones
        with EpisodeStore.open(dataset) as reader:
            assert reader.verify().exit_code == 3  # the interrupted write is reported (a warning)
    finally:
        child.kill()
        child.wait(10)
    with EpisodeStore.open(dataset, mode="a") as store:
        assert store.n_episodes == committed_before + 1
        assert_peer_sees(peer, dataset, our_view(store))
        peer.close()
        meta = store.episode_meta(committed_before)
        assert meta.recovered and meta.n_frames == 4 and meta.object == "ball"
        assert meta.rate_hz == pytest.approx(10.0)
        start = store.episode_range(committed_before).start
        for key, arr in stacked(7, 3, 4).items():
            np.testing.assert_array_equal(store.read_range(key, start, start + 4), arr)
        assert store.verify().clean
