"""`unit-collect store info|verify|compact|merge` and `unit-collect bench store`."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from store_helpers import episode_arrays, write_plain_store
from typer.testing import CliRunner

from unit_collect.app.cli import app
from unit_collect.core.store import EpisodeStore, IncompatibleStoreError, StoreError

runner = CliRunner()
CLI = Path(sys.executable).with_name("unit-collect")  # the installed console script


def test_info_text_and_json(filled, dataset: Path) -> None:
    store = filled(3, 2)
    store.delete(1)
    store.close()
    result = runner.invoke(app, ["store", "info", str(dataset)])
    assert result.exit_code == 0, result.output
    assert "episodes: 2 (1 active, 1 deleted" in result.output and "data/tactile_image" in result.output
    result = runner.invoke(app, ["store", "info", str(dataset), "--json"])
    info = json.loads(result.output)
    assert info["n_frames"] == 5 and info["episodes"][1]["deleted"] is True
    assert info["arrays"]["tactile_image"]["chunks"] == [1, 240, 320, 3]


def test_verify_exit_codes(filled, dataset: Path) -> None:
    filled(3).close()
    ok = runner.invoke(app, ["store", "verify", str(dataset)])
    assert ok.exit_code == 0 and ok.output.startswith("OK")
    (dataset / "replay_buffer.zarr" / "data" / "tactile_image" / "1.0.0.0").write_bytes(b"broken")
    bad = runner.invoke(app, ["store", "verify", str(dataset)])
    assert bad.exit_code == 1 and "data/tactile_image/1.0.0.0" in bad.output
    quick = runner.invoke(app, ["store", "verify", str(dataset), "--quick", "--json"])
    report = json.loads(quick.output)  # a damaged chunk is present: only a full verify decodes it
    full = json.loads(runner.invoke(app, ["store", "verify", str(dataset), "--json"]).output)
    assert quick.exit_code == 0 and report["decoded"] is False and full["decoded"] is True
    assert report["chunks_checked"] == full["chunks_checked"] == 3 + 3  # 1 frame/chunk images, 1 chunk each


def test_quick_verify_names_a_missing_chunk_file(filled, dataset: Path) -> None:
    filled(3).close()
    (dataset / "replay_buffer.zarr" / "data" / "6Dpose" / "0.0").unlink()
    for args in (["--quick"], []):
        result = runner.invoke(app, ["store", "verify", str(dataset), *args])
        assert result.exit_code == 1 and "data/6Dpose/0.0: chunk file is missing" in result.output
    assert (
        "chunks present (quick: not decoded)"
        in runner.invoke(app, ["store", "verify", str(dataset), "--quick"]).output
    )


def test_compact_and_merge(filled, dataset: Path, tmp_path: Path) -> None:
    store = filled(3, 2, 4)
    store.delete(0)
    store.close()
    result = runner.invoke(app, ["store", "compact", str(dataset)])
    assert result.exit_code == 0 and "removed 1 episode, frames 9 -> 6, 2 episodes left" in result.output
    merged = tmp_path / "merged"
    result = runner.invoke(app, ["store", "merge", str(merged), str(dataset), str(dataset)])
    assert result.exit_code == 0, result.output
    assert "added 2 episodes" in result.output and "skipped 2 already present" in result.output
    assert EpisodeStore.open(merged).n_frames == 6


def test_merge_checks_every_source_before_writing(filled, dataset: Path, tmp_path: Path) -> None:
    filled(2).close()
    result = runner.invoke(
        app, ["store", "merge", str(tmp_path / "new"), str(dataset), str(tmp_path / "nope")]
    )
    assert result.exit_code == 2 and "does not exist" in result.output
    assert not (tmp_path / "new").exists()


def _cli(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(CLI), *map(str, args)], capture_output=True, text=True, timeout=120)


def _episode_uuids(dataset: Path) -> list[str]:
    with EpisodeStore.open(dataset) as store:
        return [m.uuid for m in store.episode_metas()]


def test_merging_a_plain_store_again_or_a_copy_of_it_adds_nothing(tmp_path: Path) -> None:
    write_plain_store(tmp_path / "unit", [3, 2, 0, 4])  # an empty episode has nothing to store
    shutil.copytree(tmp_path / "unit", tmp_path / "copy")
    first = _cli("store", "merge", tmp_path / "dst", tmp_path / "unit")
    assert first.returncode == 0 and "added 3 episodes" in first.stdout, first.stderr
    for source in ("unit", "copy"):
        again = _cli("store", "merge", tmp_path / "dst", tmp_path / source)
        assert again.returncode == 0
        assert "added 0 episodes, skipped 3 already present and 0 deleted, 1 empty" in again.stdout
    source_uuids = _episode_uuids(tmp_path / "unit")
    assert _episode_uuids(tmp_path / "dst") == source_uuids[:2] + source_uuids[3:]
    # One episode, one frame: the counts read right.
    write_plain_store(tmp_path / "one", [1], seed=9)
    one = _cli("store", "merge", tmp_path / "single", tmp_path / "one")
    assert "added 1 episode," in one.stdout and "single/replay_buffer.zarr: 1 episode, 1 frame" in one.stdout


def test_rerun_of_a_killed_plain_merge_copies_each_episode_once(tmp_path: Path) -> None:
    n = 40
    write_plain_store(tmp_path / "unit", [3] * n, image_chunk=3)
    dst = tmp_path / "dst"
    proc = subprocess.Popen(
        [str(CLI), "store", "merge", str(dst), str(tmp_path / "unit")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    attrs = dst / "replay_buffer.zarr" / ".zattrs"
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if len(json.loads(attrs.read_text())["episodes"]) >= 3:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL, "the merge finished before it could be killed"
    copied = len(_episode_uuids(dst))
    assert 3 <= copied < n
    rerun = _cli("store", "merge", dst, tmp_path / "unit")
    assert rerun.returncode == 0, rerun.stderr
    assert f"added {n - copied} episodes, skipped {copied} already present" in rerun.stdout
    assert _episode_uuids(dst) == _episode_uuids(tmp_path / "unit")
    assert _cli("store", "verify", dst).returncode == 0


def test_merge_refuses_a_source_missing_frames_before_creating_dst(tmp_path: Path) -> None:
    write_plain_store(tmp_path / "good", [5, 5])
    write_plain_store(tmp_path / "short", [10, 10], rows={"6Dpose": 15})
    result = _cli("store", "merge", tmp_path / "dst", tmp_path / "good", tmp_path / "short")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "data/6Dpose has 15 rows, meta/episode_ends says 20" in result.stderr
    assert not (tmp_path / "dst").exists()


def test_negative_episode_ends_are_called_negative(tmp_path: Path) -> None:
    write_plain_store(tmp_path / "neg", [5, 5])
    ends = zarr.open_array(str(tmp_path / "neg" / "replay_buffer.zarr" / "meta" / "episode_ends"), mode="r+")
    ends[:] = [-1, 10]
    result = _cli("store", "info", tmp_path / "neg")
    assert result.returncode == 2 and "meta/episode_ends has negative entries: [-1 10]" in result.stderr


def _labelled_store(path: Path) -> Path:
    """A store whose frames carry an extra ``label`` key (so it cannot merge with ``filled``'s)."""
    with EpisodeStore.create(path, durable=False) as store:
        arrays = episode_arrays(7, 2)
        store.add_episode({**arrays, "label": np.array([1, 1], np.int64)})
    return path


def test_merge_checks_compatibility_of_all_sources_before_writing(
    filled, dataset: Path, tmp_path: Path
) -> None:
    filled(2, 3).close()
    rec = _labelled_store(tmp_path / "rec")
    new = tmp_path / "m1"
    result = runner.invoke(app, ["store", "merge", str(new), str(dataset), str(rec)])
    assert result.exit_code == 2 and "keys/shapes/dtypes differ at ['label']" in result.output
    assert f"the sources {dataset} and {rec} cannot go into one store" in result.output
    assert "added" not in result.output and not new.exists()
    # An existing destination is left exactly as it was when a later source does not fit it.
    existing = tmp_path / "existing"
    runner.invoke(app, ["store", "merge", str(existing), str(dataset)])
    before = sorted(
        (p.relative_to(existing), p.stat().st_mtime_ns) for p in existing.rglob("*") if p.is_file()
    )
    result = runner.invoke(app, ["store", "merge", str(existing), str(dataset), str(rec)])
    assert result.exit_code == 2 and "differ at ['label']" in result.output
    after = sorted(
        (p.relative_to(existing), p.stat().st_mtime_ns) for p in existing.rglob("*") if p.is_file()
    )
    assert after == before


def test_check_mergeable_reads_only(filled, dataset: Path, tmp_path: Path) -> None:
    filled(2).close()
    rec = _labelled_store(tmp_path / "rec")
    with EpisodeStore.open(dataset) as a, EpisodeStore.open(rec) as b:
        with pytest.raises(IncompatibleStoreError, match=r"differ at \['label'\]"):
            a.check_mergeable(b)
        with pytest.raises(StoreError, match="into itself"):
            a.check_mergeable(a)


def test_errors_speak_to_cli_users_and_never_show_errno(filled, dataset: Path, tmp_path: Path) -> None:
    filled(2).close()
    afile = tmp_path / "afile"
    afile.write_text("not a dataset")
    for args in (
        ["info", str(afile)],
        ["merge", str(afile), str(dataset)],
        ["merge", str(tmp_path / "m"), str(afile)],
    ):
        result = runner.invoke(app, ["store", *args])
        assert result.exit_code == 2, result.output
        assert result.output.strip() == f"error: {afile} is a file, not a dataset directory"
    assert not (tmp_path / "m").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    result = runner.invoke(app, ["store", "info", str(empty)])
    assert result.exit_code == 2 and "`unit-collect record`" in result.output and "Errno" not in result.output


def test_os_errors_are_shown_without_errno_numbers() -> None:
    from unit_collect.app.cli.store import _describe_error

    err = FileNotFoundError(2, "No such file or directory", "/x/y")
    assert _describe_error(err) == "/x/y: no such file or directory"


def test_bench_store_creates_a_missing_workdir(tmp_path: Path) -> None:
    workdir = tmp_path / "not" / "yet"
    args = ["bench", "store", "--frames", "10", "--reads", "10", "--json", "--workdir", str(workdir)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert workdir.is_dir() and list(workdir.iterdir()) == []
    (tmp_path / "blocker").write_text("")
    result = runner.invoke(app, [*args[:-1], str(tmp_path / "blocker" / "sub")])
    assert result.exit_code == 2 and "Errno" not in result.output and "blocker" in result.output


def test_locked_store_is_a_clear_error(filled, dataset: Path) -> None:
    store = filled(2)
    result = runner.invoke(app, ["store", "compact", str(dataset)])
    assert result.exit_code == 2 and "being written by another process" in result.output
    store.close()


@pytest.mark.parametrize("command", ["info", "verify", "compact"])
def test_bad_path_exits_2_with_one_line(tmp_path: Path, command: str) -> None:
    result = runner.invoke(app, ["store", command, str(tmp_path / "missing")])
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit)
    assert result.output.strip() == f"error: {tmp_path / 'missing'} does not exist"


def test_installed_command_reports_without_traceback(tmp_path: Path) -> None:
    proc = subprocess.run(
        [str(CLI), "store", "info", str(tmp_path)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "is not an episode store" in proc.stderr and "Traceback" not in proc.stderr + proc.stdout


def test_help_on_every_command() -> None:
    for args in (["store"], ["store", "info"], ["store", "verify"], ["store", "compact"], ["store", "merge"]):
        result = runner.invoke(app, [*args, "--help"])
        assert result.exit_code == 0 and "Usage" in result.output
    assert "--frames" in runner.invoke(app, ["bench", "store", "--help"]).output


def test_bench_store_runs_small(tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        [
            "bench",
            "store",
            "--frames",
            "12",
            "--reads",
            "12",
            "--codecs",
            "--json",
            "--workdir",
            str(tmp_path / "work"),
            "--json-out",
            str(tmp_path / "out dir" / "figures.json"),
        ],
    )
    assert result.exit_code == 0, result.output
    figures = json.loads(result.output)
    assert json.loads((tmp_path / "out dir" / "figures.json").read_text()) == figures
    for rate in ("write", "read", "read_zarr_indexing", "baseline_read"):
        assert figures[rate]["per_s"] > 0 and figures[rate]["per_cpu_s"] > 0
    assert (
        0
        < figures["bytes_per_frame"]
        < figures["lz4_bytes_per_frame"]
        <= figures["raw_bytes_per_frame"] + 100
    )
    assert figures["jpeg_bytes_per_frame"] < figures["bytes_per_frame"]
    codecs = {c["codec"]: c for c in figures["codecs"]}
    assert len(codecs) == 9 and all(c["encode_per_s"] > 0 and c["ratio"] > 0.9 for c in codecs.values())
    assert codecs["jpeg q95 (lossy)"]["ratio"] > 5 * codecs["blosc lz4-5 bitshuffle (default)"]["ratio"]
    assert list((tmp_path / "work").iterdir()) == []  # cleaned up
