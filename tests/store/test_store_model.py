"""Random sequences of edits agree with a plain-Python model of the store (hypothesis)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unit_collect.core.store import EpisodeMeta, EpisodeStore

OPS = st.lists(
    st.one_of(
        st.tuples(st.just("add"), st.integers(1, 9)),
        st.tuples(st.just("live"), st.integers(0, 6)),
        st.tuples(st.just("discard"), st.just(0)),
        st.tuples(st.just("delete"), st.integers(0, 50)),
        st.tuples(st.just("undelete"), st.integers(0, 50)),
        st.tuples(st.just("trim"), st.integers(0, 50)),
        st.tuples(st.just("compact"), st.just(0)),
        st.tuples(st.just("reopen"), st.just(0)),
    ),
    max_size=12,
)


def _rows(tag: int, n: int) -> dict[str, np.ndarray]:
    """Rows that say which episode (tag) and which frame they are."""
    cam = np.zeros((n, 64, 64, 3), np.uint8)
    cam[..., 0] = tag
    cam[..., 1] = np.arange(n)[:, None, None]
    return {"cam": cam, "pose": np.stack([np.full(n, tag), np.arange(n)], axis=1).astype(np.float32)}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=OPS)
def test_edits_match_a_model(ops: list[tuple[str, int]]) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="store-model-"))
    try:
        store = EpisodeStore.create(tmp, durable=False)
        model: list[dict] = []  # per episode: tag, frames kept (as original frame numbers), deleted
        tag = 0
        for op, arg in ops:
            if op == "add":
                tag += 1
                store.add_episode(_rows(tag, arg), EpisodeMeta(extra={"tag": tag}))
                model.append({"tag": tag, "frames": list(range(arg)), "deleted": False})
            elif op == "live":
                tag += 1
                with store.begin_episode(EpisodeMeta(extra={"tag": tag}), flush_frames=2) as ep:
                    rows = _rows(tag, arg)
                    for i in range(arg):
                        ep.append({k: v[i] for k, v in rows.items()})
                if arg:  # an empty live episode commits nothing
                    model.append({"tag": tag, "frames": list(range(arg)), "deleted": False})
            elif op == "discard" and model:
                store.discard_last()
                model.pop()
            elif op in ("delete", "undelete") and model:
                i = arg % len(model)
                getattr(store, op)(i)
                model[i]["deleted"] = op == "delete"
            elif op == "trim" and model:
                i = arg % len(model)
                n = store.episode_meta(i).n_frames
                start, stop = (arg % n), n  # relative to the stored frames
                if n > 1 and start < stop:
                    store.trim(i, start, stop)
                    stored = model[i].setdefault("stored", model[i]["frames"])
                    model[i]["frames"] = stored[start:stop]
            elif op == "compact":
                store.compact()
                model = [
                    {"tag": m["tag"], "frames": m["frames"], "deleted": False}
                    for m in model
                    if not m["deleted"]
                ]
            elif op == "reopen":
                store.close()
                store = EpisodeStore.open(tmp, mode="a", durable=False)
        assert store.n_episodes == len(model)
        assert store.active_episodes() == [i for i, m in enumerate(model) if not m["deleted"]]
        for i, m in enumerate(model):
            sl = store.episode_slice(i)
            pose = store.read_range("pose", sl.start, sl.stop)
            assert pose[:, 0].tolist() == [m["tag"]] * len(m["frames"])
            assert pose[:, 1].tolist() == m["frames"]
            cam = store.read_frames("cam", np.arange(sl.start, sl.stop))
            assert cam[:, 0, 0, 0].tolist() == [m["tag"]] * len(m["frames"])
            assert store.episode_meta(i).extra["tag"] == m["tag"]
        assert store.verify().ok
        store.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
