"""`bench science` reuses a finished run only if nothing it was made from changed: its command, and for
a frozen head the pretraining it reads (a longer pretraining with the same head commands is redone)."""

from __future__ import annotations

from pathlib import Path

from unit_collect.app.science.bench import BenchOptions, Job, pose_jobs, pretrain_jobs
from unit_collect.app.science.scales import SCALES, ScienceScale


def _jobs(scale: ScienceScale, out: Path) -> tuple[list[Job], list[Job]]:
    data = {key: out / "data" / key for key in ("pretrain", "held_out", "allen_key", "unseen")}
    opts = BenchOptions(out=out)
    pre = pretrain_jobs(scale, opts, data)
    return pre, pose_jobs(scale, opts, data, pre)


def _finish(job: Job) -> None:  # what a successful training subprocess and run_jobs leave behind
    job.out.mkdir(parents=True, exist_ok=True)
    (job.out / "summary.json").write_text("{}")
    job.mark_finished()


def test_a_frozen_head_is_redone_when_its_pretraining_changes(tmp_path) -> None:
    scale = SCALES["quick"]
    pre, poses = _jobs(scale, tmp_path)
    for job in [*pre, *poses]:
        _finish(job)
    assert all(job.done for job in [*pre, *poses])

    longer = scale.model_copy(update={"pretrain_steps": 2 * scale.pretrain_steps})
    pre2, poses2 = _jobs(longer, tmp_path)
    assert not any(job.done for job in pre2)
    frozen = [j for j in poses2 if j.meta["backbone"] in ("unit", "no-vq")]
    scratch = [j for j in poses2 if j.meta["backbone"] == "cnn-scratch"]
    assert [j.argv for j in frozen] == [j.argv for j in poses if j.meta["backbone"] in ("unit", "no-vq")]
    assert frozen and not any(job.done for job in frozen)  # same commands, stale inputs
    assert scratch and all(job.done for job in scratch)  # random init: the pretrained weights are not read
