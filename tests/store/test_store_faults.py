"""Store faults (issue 9): a missing chunk is an error naming it in every read path, a failed write
leaves no orphan chunk file, small episode_ends chunks, old-layout stores open, read and append, and
the peers' view of each of these."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr
from peer_view import PeerReader, assert_peer_sees, our_view
from store_helpers import check_episode, episode_arrays, frame
from typer.testing import CliRunner

import unit_collect.core.store.chunks as chunk_io
from unit_collect.app.cli import app
from unit_collect.core import conventions as cv
from unit_collect.core.store import CorruptStoreError, DiskFullError, EpisodeMeta, EpisodeStore

runner = CliRunner()


@pytest.fixture(scope="module")
def peer() -> PeerReader:
    reader = PeerReader()
    yield reader
    reader.close()


def test_a_missing_chunk_is_an_error_naming_it_in_every_read_path(filled, dataset: Path) -> None:
    with filled(4, 3) as store:
        store.add_episode(episode_arrays(2, 2), raw={"mocap": {"t": np.arange(6.0)}})
    zdir = dataset / "replay_buffer.zarr"
    (zdir / "data" / "tactile_image" / "5.0.0.0").unlink()  # episode 1, its second frame
    (zdir / "raw" / "mocap" / "data" / "t" / "0").unlink()
    with EpisodeStore.open(dataset) as store:
        named = r"data/tactile_image/5\.0\.0\.0 is missing .*frame 5 of data/tactile_image"
        with pytest.raises(CorruptStoreError, match=named):
            store.read_frames(cv.TACTILE_KEY, [0, 5])
        with pytest.raises(CorruptStoreError, match=named):
            store.episode(1)
        with pytest.raises(CorruptStoreError, match=named):
            store.read_range(cv.TACTILE_KEY, 4, 7)
        with pytest.raises(CorruptStoreError, match=r"raw/mocap/data/t/0 is missing .*frames 0\.\.5"):
            store.raw("mocap", 2)
        check_episode(store, 0, 0, 4)  # the other frames read normally
        report = store.verify(decode=False)
        assert report.exit_code == 1
        assert {p.where for p in report.errors} == {"data/tactile_image/5.0.0.0", "raw/mocap/data/t/0"}
    result = runner.invoke(app, ["store", "verify", str(dataset)])
    assert result.exit_code == 1 and result.output.startswith("2 ERROR(S)")
    assert "data/tactile_image/5.0.0.0: chunk file is missing: frames 5..5 cannot be read" in result.output


def test_a_plain_store_without_fill_chunks_reads_them_as_zarr_does(tmp_path: Path) -> None:
    """Other writers may skip chunks equal to the fill value: there a missing chunk is zarr's fill value."""
    root = zarr.open_group(str(tmp_path / "ds" / "replay_buffer.zarr"), mode="w", zarr_format=2)
    arr = root.require_group("data").create_array("label", shape=(6,), chunks=(2,), dtype="int64")
    arr[:] = [0, 0, 5, 6, 0, 0]  # zarr 3 writes no file for the all-fill chunks 0 and 2
    root.require_group("meta").create_array("episode_ends", data=np.array([6]), compressors=None)
    with EpisodeStore.open(tmp_path / "ds") as store:
        np.testing.assert_array_equal(store.read_range("label", 0, 6), [0, 0, 5, 6, 0, 0])
        report = store.verify()
        assert report.ok and report.exit_code == 3 and len(report.warnings) == 2


def test_verify_exit_codes_for_warnings_only(filled, dataset: Path) -> None:
    store = filled(3)
    ep = store.begin_episode(flush_frames=1)
    for i in range(3):
        ep.append(frame(1, i))
    during = runner.invoke(app, ["store", "verify", str(dataset)])
    assert during.exit_code == 0 and during.output.startswith("OK"), during.output  # in flight: info
    assert "info: " in during.output and "in flight" in during.output
    # What a killed writer leaves: its progress record and staged chunks, with no live holder.
    writing = dataset / ".unit_collect_writing.json"
    record = json.loads(writing.read_text())
    lock = dataset / ".unit_collect.lock"
    ep.abort()
    store.close()
    writing.write_text(json.dumps({**record, "pid": 2**22 + 1}))
    lock.write_text(json.dumps({"pid": 2**22 + 1, "host": os.uname().nodename}))
    left = runner.invoke(app, ["store", "verify", str(dataset), "--quick"])
    assert left.exit_code == 3 and left.output.startswith("1 WARNING(S)"), left.output
    assert "was interrupted" in left.output
    EpisodeStore.open(dataset, mode="a").close()  # the repair clears it
    assert runner.invoke(app, ["store", "verify", str(dataset)]).exit_code == 0


def _files(zdir: Path) -> set[str]:
    """Every file and link under the store, except our publication generations (they change names)."""
    out = set()
    for d, _dirs, files in os.walk(zdir):
        rel = os.path.relpath(d, zdir)
        if not rel.startswith(".unit_collect"):
            out.update(os.path.join(rel, f) for f in files)
    return out


@pytest.mark.parametrize("allowed", [3, 9, 40])
def test_a_failed_write_leaves_no_orphan_chunk_file(filled, dataset: Path, monkeypatch, allowed: int) -> None:
    store = filled(3, 2)
    zdir = dataset / "replay_buffer.zarr"
    before = _files(zdir)
    real = chunk_io.write_file_atomic
    count = {"n": 0}

    def write(path: Path, data: bytes, *, fsync: bool = False) -> None:
        count["n"] += 1
        if count["n"] > allowed:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data, fsync=fsync)

    for module in ("chunks", "table", "publish"):
        monkeypatch.setattr(f"unit_collect.core.store.{module}.write_file_atomic", write)
    ep = store.begin_episode(flush_frames=2)
    with pytest.raises(DiskFullError, match=r"committed episodes in .* are intact"):
        for i in range(30):
            ep.append(frame(2, i))
            ep.append_raw("mocap", {"t": float(i)})
        ep.commit()
    monkeypatch.undo()
    assert _files(zdir) == before, "the rollback left files behind"
    assert store.n_episodes == 2 and store.verify().clean
    store.add_episode(episode_arrays(4, 2))
    check_episode(store, 2, 4, 2)


def test_episode_ends_use_small_chunks(filled, dataset: Path) -> None:
    with filled(*[1] * 5):
        pass
    ends = dataset / "replay_buffer.zarr" / "meta" / "episode_ends"
    meta = json.loads((ends / ".zarray").read_text())
    assert meta["chunks"] == [1024] and meta["shape"] == [5]
    assert (ends / "0").stat().st_size == 8 * 1024  # 8 KiB, not the 512 KiB chunk of older stores


def write_old_store(dataset: Path, lengths: list[int]) -> None:
    """A store as the previous version wrote it (regular files, records committed by a replace of the root
    .zattrs, a 65536-entry uncompressed episode_ends chunk, 1-frame lz4+bitshuffle image chunks)."""
    zdir = dataset / "replay_buffer.zarr"
    root = zarr.open_group(str(zdir), mode="w", zarr_format=2)
    image = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.BITSHUFFLE)
    lowdim = numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
    arrays = {
        k: np.concatenate([episode_arrays(e, n)[k] for e, n in enumerate(lengths)]) for k in frame(0, 0)
    }
    data = root.require_group("data")
    for key, values in arrays.items():
        chunks = (1, *values.shape[1:]) if key == cv.TACTILE_KEY else (2048, *values.shape[1:])
        created = data.create_array(
            key,
            shape=values.shape,
            chunks=chunks,
            dtype=values.dtype,
            compressors=image if key == cv.TACTILE_KEY else lowdim,
            fill_value=False if values.dtype == np.bool_ else 0,
        )
        created.with_config({"write_empty_chunks": True})[:] = values
    ends = np.cumsum(lengths).astype(np.int64)
    root.require_group("meta").create_array(
        "episode_ends", shape=(len(ends),), chunks=(65536,), dtype="int64", compressors=None
    )[:] = ends
    raw = root.require_group("raw").require_group("mocap")
    raw.require_group("data").create_array("t", data=np.arange(2.0 * len(lengths)), chunks=(8192,))
    raw.require_group("meta").create_array(
        "episode_ends", data=2 * np.arange(1, len(lengths) + 1), chunks=(65536,)
    )
    metas = [
        EpisodeMeta(n_frames=n, raw_samples={"mocap": 2}, extra={"episode": e}) for e, n in enumerate(lengths)
    ]
    attrs = {
        "unit_collect": {"format": "unit-collect-episode-store", "version": 1, "image_codec": "lossless"},
        "conventions": cv.conventions_attrs(),
        "episodes": [m.to_json() for m in metas],
    }
    (zdir / ".zattrs").write_text(json.dumps(attrs, indent=1))


def test_a_store_of_the_previous_version_opens_reads_and_appends(dataset: Path, peer: PeerReader) -> None:
    write_old_store(dataset, [3, 2])
    with EpisodeStore.open(dataset) as old:
        check_episode(old, 0, 0, 3)
        check_episode(old, 1, 1, 2)
        assert old.raw("mocap", 1)["t"].tolist() == [2.0, 3.0] and old.verify().clean
        expected = our_view(old)
    assert_peer_sees(peer, dataset, expected)
    with EpisodeStore.open(dataset, mode="a", durable=False) as store:
        with store.begin_episode(flush_frames=2) as ep:
            for i in range(4):
                ep.append(frame(2, i))
                ep.append_raw("mocap", {"t": 10.0 + i})
        store.add_episode(episode_arrays(3, 2), raw={"mocap": {"t": np.array([20.0])}})
        for e, n in enumerate([3, 2, 4, 2]):
            check_episode(store, e, e, n)
        assert store.raw("mocap", 2)["t"].tolist() == [10.0, 11.0, 12.0, 13.0]
        assert store.verify().clean
        assert_peer_sees(peer, dataset, our_view(store))
    ends = json.loads((dataset / "replay_buffer.zarr" / "meta" / "episode_ends" / ".zarray").read_text())
    assert ends["chunks"] == [65536] and ends["shape"] == [4]  # its old chunking is kept


@pytest.mark.parametrize("codec", ["lossless", "zstd", "lz4"])
def test_peers_read_every_lossless_codec(tmp_path: Path, codec: str, peer: PeerReader) -> None:
    with EpisodeStore.create(tmp_path / codec, image_codec=codec, durable=False) as store:
        store.add_episode(episode_arrays(0, 3))
        store.add_episode(episode_arrays(1, 2))
        assert_peer_sees(peer, tmp_path / codec, our_view(store))


def test_a_48x48_key_is_an_image_to_the_store_and_the_loader(dataset: Path) -> None:
    assert cv.is_image((48, 48), np.uint8) and cv.is_image((48, 48, 3), np.uint8)
    assert not cv.is_image((24, 24, 3), np.uint8) and not cv.is_image((48, 48, 2), np.uint8)
    assert not cv.is_image((48, 48, 3), np.float32) and not cv.is_image((*cv.MARKER_GRID, 2), np.float32)
    from unit_collect.core.loader import TactileDataset

    with EpisodeStore.create(dataset, durable=False) as store:
        store.add_episode({"thumb": np.full((4, 48, 48, 3), 51, np.uint8), "t": np.arange(4.0)})
        assert store.table.array("thumb").chunks[0] == 1  # one frame per chunk, as every image
    ds = TactileDataset(dataset, side="all", image_hw=(16, 16))
    assert ds.image_keys == ["thumb"]
    assert tuple(ds[0]["thumb"].shape) == (3, 16, 16) and float(ds[0]["thumb"].max()) == pytest.approx(0.2)


def test_without_symbolic_links_the_store_publishes_file_by_file(dataset: Path, monkeypatch, peer) -> None:
    """FAT/exFAT have no links: the store still records, commits, edits and reopens (plain files)."""

    def no_links(*args: object, **kwargs: object) -> None:
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "symlink", no_links)
    with EpisodeStore.create(dataset, durable=False) as store:
        with store.begin_episode(flush_frames=2) as ep:
            for i in range(3):
                ep.append(frame(0, i))
        store.add_episode(episode_arrays(1, 2))
        store.relabel(1, notes="kept")
    zdir = dataset / "replay_buffer.zarr"
    assert not any(p.is_symlink() for p in zdir.rglob("*"))
    with EpisodeStore.open(dataset, mode="a", durable=False) as store:
        check_episode(store, 0, 0, 3)
        check_episode(store, 1, 1, 2)
        assert store.episode_meta(1).notes == "kept" and store.verify().clean
        assert_peer_sees(peer, dataset, our_view(store))
