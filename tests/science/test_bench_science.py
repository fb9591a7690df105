"""`unit-collect bench science --smoke`: the whole pipeline (simulated data, pretraining and pose
subprocess jobs, reconstruction scores, report) on a small budget, and it learns: UniT-frozen rotation
MAE below the constant baseline. About 2-3 minutes on one core (docs/science.md)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from unit_collect.app.cli import app


@pytest.mark.slow
@pytest.mark.timeout(900)  # its training runs beside the suite's servers, which run at device priority
def test_smoke_pipeline_beats_the_constant(tmp_path) -> None:
    out = tmp_path / "bench"
    r = CliRunner().invoke(
        app,
        ["bench", "science", "--smoke", "--out", str(out), "--jobs", "1", "--figures", str(tmp_path / "img")],
    )
    assert r.exit_code == 0, r.output
    results = json.loads((out / "results.json").read_text())
    assert results["failed"] == []
    (row,) = [p for p in results["pose"] if p["backbone"] == "unit"]
    assert row["contact_only"] is True and row["eval_frames"] > 0
    assert row["rot_mae_rad"] < row["rot_const"], row
    pretrain = results["pretrain"]["pretrain_vq"]
    assert pretrain["steps"] == results["scale"]["pretrain_steps"] and pretrain["baseline"]["probe_l1"] > 0
    recon = results["reconstruction"]["vq"]["training object (held-out ball)"]
    assert recon["frames"] > 0 and recon["l1_contact"] > 0 and recon["l1_contact_meanframe"] > 0
    # The report: the paper's figures beside ours, the targets, both figures.
    assert "0.128 rad" in r.output and "constant" in r.output and "Targets of issue 8" in r.output
    assert (out / "table.md").read_text() in r.output
    for png in ("recon_grid.png", "pose_bars.png"):
        assert (out / png).stat().st_size > 1000
        assert (tmp_path / "img" / f"science_smoke_{png}").is_file()
    # Re-running reuses the stores and the finished runs.
    again = CliRunner().invoke(app, ["bench", "science", "--smoke", "--out", str(out), "--jobs", "1"])
    assert again.exit_code == 0, again.output
    assert json.loads((out / "results.json").read_text())["timings"]["pretrain_s"] < 5
