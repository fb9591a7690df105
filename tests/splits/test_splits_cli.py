"""`unit-collect split`: saving, --json indices, --dry-run, --show, --audit, and clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from splits_helpers import gel_frames
from typer.testing import CliRunner

from unit_collect.app.cli import app
from unit_collect.core.splits import load_split, unit_val_mask
from unit_collect.core.store import EpisodeStore

runner = CliRunner()


def _run(*args: str):
    return runner.invoke(app, ["split", *map(str, args)])


def test_json_indices_are_saved_and_match_the_unit_protocol(make_store) -> None:
    path = make_store(10)
    result = _run(path, "--val-ratio", "0.2", "--test-ratio", "0.1", "--seed", "42", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["val"] == np.nonzero(unit_val_mask(10, 0.2, 42))[0].tolist()
    assert len(out["test"]) == 1 and sorted(out["train"] + out["val"] + out["test"]) == list(range(10))
    assert out["saved"] is True
    with EpisodeStore.open(path) as store:
        assert load_split(store).digest == out["digest"]
    shown = json.loads(_run(path, "--show", "--json").stdout)
    assert shown["saved"] is True and shown["digest"] == out["digest"]
    assert {k: shown[k] for k in ("train", "val", "test")} == {k: out[k] for k in ("train", "val", "test")}


def test_dry_run_saves_nothing_and_text_output_summarises(make_store) -> None:
    path = make_store(6, objects=["a", "b", "a", "c", "b", "c"])
    result = _run(path, "--val-ratio", "0.34", "--mode", "stable", "--group-by", "object", "--dry-run")
    assert result.exit_code == 0, result.output
    assert "stable split" in result.stdout and "group by object" in result.stdout
    assert "not saved (--dry-run)" in result.stdout
    with EpisodeStore.open(path) as store:
        assert store.get_attr("split") is None


def test_audit_reports_duplicates_across_sides(make_store) -> None:
    val = int(np.nonzero(unit_val_mask(4, 0.25, 42))[0][0])
    train = next(i for i in range(4) if i != val)
    images = {i: gel_frames(5, seed=i) for i in range(4)}
    images[val] = images[train].copy()
    path = make_store(4, 5, images=images)
    result = _run(path, "--val-ratio", "0.25", "--audit", "--json")
    assert result.exit_code == 0, result.output
    audit = json.loads(result.stdout)["audit"]
    assert audit["n_pairs"] >= 5 and {(p["episode_a"], p["episode_b"]) for p in audit["pairs"]} == {
        (train, val)
    }
    text = _run(path, "--show", "--audit").stdout
    assert "near-duplicate frame pairs across sides" in text


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--val-ratio", "1.5"], "--val-ratio: val_ratio must be in [0, 1)"),
        (["--val-ratio", "0.6", "--test-ratio", "0.5"], "must be below 1"),
        (["--group-by", "nosuch"], "no episode has that field"),
        (["--max-train-episodes", "0"], "--max-train-episodes"),
    ],
)
def test_bad_options_are_clear_errors(make_store, args: list[str], message: str) -> None:
    result = _run(make_store(3), *args)
    assert result.exit_code == 2
    assert message in result.stderr and "Traceback" not in result.output


def test_show_without_a_saved_split_a_missing_store_and_an_empty_one(make_store, tmp_path) -> None:
    result = _run(make_store(3), "--show")
    assert result.exit_code == 2 and "has no saved split" in result.stderr
    result = _run(tmp_path / "nothing")
    assert result.exit_code == 2 and "does not exist" in result.stderr
    result = _run(make_store(0))
    assert result.exit_code == 2 and "no episode to split" in result.stderr


def test_show_refuses_the_options_of_a_new_split(make_store) -> None:
    path = make_store(6)
    assert _run(path, "--val-ratio", "0.5").exit_code == 0
    saved = json.loads(_run(path, "--show", "--json").stdout)
    # Even an option given at its default value is refused: it says the user expected it to act.
    for args, named in (
        (["--val-ratio", "0.1"], "--val-ratio"),
        (["--seed", "7", "--mode", "stable"], "--seed, --mode"),
        (["--dry-run", "--group-by", "object"], "--group-by, --dry-run"),
    ):
        result = _run(path, "--show", *args)
        assert result.exit_code == 2 and "Traceback" not in result.output
        assert f"makes no new one: drop {named}" in result.stderr
    shown = json.loads(_run(path, "--json", "--show").stdout)
    assert shown["digest"] == saved["digest"] and len(shown["val"]) == 3


def test_a_second_writer_gets_a_clear_error_in_a_real_subprocess(make_store) -> None:
    path = make_store(3)
    with EpisodeStore.open(path, mode="a"):  # this process holds the writer lock
        proc = subprocess.run(
            [str(Path(sys.executable).parent / "unit-collect"), "split", str(path)],
            capture_output=True,
            text=True,
        )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr


def test_help_documents_every_option() -> None:
    result = runner.invoke(app, ["split", "--help"])
    for option in ("--val-ratio", "--test-ratio", "--seed", "--mode", "--group-by", "--json", "--dry-run",
                   "--audit", "--show", "--max-train-episodes"):  # fmt: skip
        assert option in result.stdout
