"""`unit-collect bench science`: the UniT paper's protocol end to end on simulated data.

Steps, all under ``out/`` (re-running with the same ``out`` reuses every store and finished run, so an
interrupted full run continues where it stopped):

1. data (``out/data/``): the ball pressed in the ``explore`` scenario (pretraining), held-out ball
   episodes, one ``hold`` store per pose object, other library objects (unseen); taxim at 120x160.
2. pretraining (``out/runs/pretrain_vq``, ``pretrain_novq``): ``unit-collect train pretrain`` on the
   ball only, VQ and the w/o-VQ ablation.
3. pose (``out/runs/pose_<object>_<task>_<backbone>_s<seed>``): ``unit-collect train pose`` per object,
   task (3d, 6d), backbone (frozen UniT, frozen no-VQ, cnn-scratch, resnet34-scratch) and seed; contact
   frames only, held-out episodes (split 80/20 by episode, seed 42); the constant baseline of each run.
4. reconstruction: L1 on contact pixels of the held-out ball, the pose objects and the unseen objects,
   against the ball's mean frame (:mod:`training.recon_eval`).
5. report (``results.json``, ``table.md``, ``recon_grid.png``, ``pose_bars.png``;
   :mod:`unit_collect.app.science.report`).

Training runs are real subprocess jobs (``python -m unit_collect.app.cli train ...``, one torch thread
each, up to ``jobs`` at once): the same command, run directory and summary.json a user gets.
Rendering and the reconstruction scores run in this process.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field

from unit_collect.app.science.scales import RENDER_SIZE, DataSpec, ScienceScale

log = logging.getLogger(__name__)

DONE_MARK = ".bench_science_done"  # written into a data folder once its store is complete
ARGV_MARK = "bench_command.json"  # written into a run directory once its job finished


class BenchOptions(BaseModel):
    """How the benchmark runs (the scale says what it runs)."""

    out: Path
    preset: str = Field("cpu", description="training preset of every job (cpu, paper, small, tiny)")
    device: Literal["cpu", "cuda", "auto"] = Field("cpu", description="cpu, cuda or auto")
    jobs: int = Field(1, ge=1, le=64, description="training subprocesses at once")
    threads: int = Field(1, ge=1, le=256, description="torch threads per job")
    seeds: list[int] | None = Field(None, description="seeds of the pose heads (default: the scale's)")


@dataclass
class Job:
    """One training subprocess."""

    name: str
    out: Path
    argv: list[str]
    meta: dict[str, Any]
    after: tuple[Job, ...] = ()  # the runs whose output this one reads (a frozen head: its pretraining)

    @property
    def identity(self) -> Any:
        """What a finished run must have been made by: its command, and those of the runs it reads (a
        pretraining redone with other steps makes its frozen heads stale though their commands are
        the same)."""
        if not self.after:
            return self.argv[1:]
        return {"argv": self.argv[1:], "after": {job.name: job.identity for job in self.after}}

    @property
    def done(self) -> bool:
        """Finished, with exactly this identity (a run of another scale or preset is redone)."""
        mark = self.out / ARGV_MARK
        return (
            (self.out / "summary.json").is_file()
            and mark.is_file()
            and json.loads(mark.read_text()) == self.identity
        )

    def mark_finished(self) -> None:
        """Record what made the finished run in its directory (``done`` compares it)."""
        (self.out / ARGV_MARK).write_text(json.dumps(self.identity))

    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "summary.json").read_text())


# --- 1. data ---------------------------------------------------------------------------------------


def make_data(spec: DataSpec, folder: Path, renderer: Any) -> Path:
    """The store of ``spec`` in ``folder/spec.name`` (rendered unless complete from an earlier run)."""
    from unit_collect.app.sim_dataset import write_sim_dataset

    path = folder / spec.name
    if _complete(path, spec):
        return path
    if path.exists():  # interrupted while writing: start it again
        shutil.rmtree(path)
    t0 = time.perf_counter()
    summary = write_sim_dataset(
        path,
        objects=spec.objects,
        episodes=spec.episodes,
        frames=spec.frames,
        seed=spec.seed,
        renderer=renderer,
        motion=spec.motion,
        scenario=spec.scenario,
        render_size=RENDER_SIZE,
    )
    (path / DONE_MARK).write_text(json.dumps({**summary.model_dump(), "spec": spec.model_dump()}))
    log.info("data %s: %d frames in %.0f s", spec.name, summary.frames, time.perf_counter() - t0)
    return path


def _complete(path: Path, spec: DataSpec) -> bool:
    """The store at ``path`` was written completely for exactly ``spec``."""
    mark = path / DONE_MARK
    return mark.is_file() and json.loads(mark.read_text()).get("spec") == spec.model_dump()


def reference_frame(renderer: Any) -> np.ndarray:
    """The no-contact frame of the simulated sensor (blank gel, markers at rest), 240x320 BGR uint8."""
    from hardware.markers import MARKER_RADIUS_PX, draw_markers, marker_grid_px

    blank = renderer.background().copy()
    draw_markers(blank, marker_grid_px(), MARKER_RADIUS_PX)
    return blank


# --- 2-3. training jobs ----------------------------------------------------------------------------


def _train_argv(kind: str, dataset: Path, out: Path, opts: BenchOptions, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "unit_collect.app.cli",
        "train",
        kind,
        str(dataset),
        "--out",
        str(out),
        "--preset",
        opts.preset,
        "--device",
        opts.device,
        "--set",
        f"trainer.threads={opts.threads}",
        *extra,
    ]


def pretrain_jobs(scale: ScienceScale, opts: BenchOptions, data: dict[str, Path]) -> list[Job]:
    """The pretraining runs: VQ and (when the scale says so) the w/o-VQ ablation."""
    runs = opts.out / "runs"
    other = ["--other", str(data["unseen"])] if "unseen" in data else []
    jobs = []
    for name, flags in (("pretrain_vq", []), ("pretrain_novq", ["--no-vq"])):
        if name == "pretrain_novq" and not scale.no_vq:
            continue
        argv = _train_argv(
            "pretrain",
            data["pretrain"],
            runs / name,
            opts,
            "--steps",
            str(scale.pretrain_steps),
            *flags,
            *other,
        )
        jobs.append(Job(name, runs / name, argv, {"vq": name == "pretrain_vq"}))
    return jobs


def pose_jobs(
    scale: ScienceScale, opts: BenchOptions, data: dict[str, Path], pretrain: list[Job]
) -> list[Job]:
    """Every (object, task, backbone, seed) pose run, seed by seed, cheap backbones first; a frozen
    head's identity includes its pretraining job's (of ``pretrain``)."""
    runs = opts.out / "runs"
    vq, novq = runs / "pretrain_vq", runs / "pretrain_novq"
    reads = {job.out: job for job in pretrain}
    seeds = opts.seeds or scale.seeds
    hw = _input_size(opts.preset)
    jobs = []
    order = {"unit": 0, "no-vq": 1, "cnn-scratch": 2, "resnet34-scratch": 3}
    # Seed by seed (each seed's full comparison before the next: a partial run still compares them all).
    backbones = [b for b in scale.backbones if b != "no-vq" or scale.no_vq]  # no w/o-VQ pretraining: none
    for seed in seeds:
        for backbone in sorted(backbones, key=order.__getitem__):
            for spec in scale.pose:
                for task in scale.tasks:
                    name = f"pose_{spec.name}_{task}_{backbone}_s{seed}"
                    extra = ["--task", task, "--set", f"trainer.seed={seed}", "--set", "split.val_ratio=0.2"]
                    after: tuple[Job, ...] = ()
                    if backbone in ("unit", "no-vq"):
                        rep = vq if backbone == "unit" else novq
                        extra += ["--backbone", "unit", "--representation", str(rep)]
                        epochs = scale.head_epochs
                        after = (reads[rep],)
                    elif backbone == "cnn-scratch":  # the UniT encoder's architecture, random init, trained
                        extra += ["--backbone", "cnn-scratch", "--representation", str(vq)]
                        epochs = scale.scratch_epochs
                    else:
                        extra += ["--backbone", "resnet34-scratch"]
                        epochs = scale.resnet_epochs
                        if hw is not None:
                            extra += ["--set", f"scratch_image_size=[{hw[0]},{hw[1]}]"]
                    extra += ["--set", f"trainer.epochs={epochs}"]
                    argv = _train_argv("pose", data[spec.name], runs / name, opts, *extra)
                    meta = {
                        "object": spec.name,
                        "task": task,
                        "backbone": backbone,
                        "seed": seed,
                        "epochs": epochs,
                    }
                    jobs.append(Job(name, runs / name, argv, meta, after))
    return jobs


def _input_size(preset: str) -> tuple[int, int] | None:
    """The UniT encoder's input size of ``preset`` (resnet34-scratch gets the same input), None for the
    paper's 128x160."""
    from training.config import PRESETS

    size = PRESETS.get(preset, {}).get("model", {}).get("image_size")
    return tuple(size) if size else None  # type: ignore[return-value]


def run_jobs(jobs: list[Job], *, parallel: int, log_dir: Path, threads: int = 1) -> list[str]:
    """Run the jobs not yet done, up to ``parallel`` at once; returns the names of those that failed
    (their output is in ``log_dir/NAME.txt``)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    todo = [j for j in jobs if not j.done]
    running: list[tuple[Job, subprocess.Popen, Any, float]] = []
    failed: list[str] = []
    while todo or running:
        while todo and len(running) < parallel:
            job = todo.pop(0)
            if job.out.exists():  # an unfinished run of an earlier, interrupted benchmark
                shutil.rmtree(job.out)
            fh = (log_dir / f"{job.name}.txt").open("w")
            log.info("start %s", job.name)
            proc = subprocess.Popen(job.argv, stdout=fh, stderr=subprocess.STDOUT, env=env)
            running.append((job, proc, fh, time.perf_counter()))
        time.sleep(0.2)
        for entry in list(running):
            job, proc, fh, t0 = entry
            if proc.poll() is None:
                continue
            fh.close()
            running.remove(entry)
            if proc.returncode == 0 and (job.out / "summary.json").is_file():
                job.mark_finished()
            if proc.returncode != 0 or not job.done:
                failed.append(job.name)
                log.error(
                    "%s failed (exit %s): see %s", job.name, proc.returncode, log_dir / f"{job.name}.txt"
                )
            else:
                log.info("done %s in %.0f s", job.name, time.perf_counter() - t0)
    return failed


# --- 4. reconstruction -----------------------------------------------------------------------------


def reconstruction(
    scale: ScienceScale, opts: BenchOptions, data: dict[str, Path], reference: np.ndarray
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Scores per representation and set ({"vq": {"training object": ReconScore...}}) and the frames
    of the grid (inputs and the VQ model's reconstructions per set)."""
    from training.recon_eval import load_autoencoder, reconstruct, reference_at, score, store_frames

    sets = {"training object (held-out ball)": data["held_out"]}
    for spec in scale.pose:
        sets[f"downstream ({spec.name})"] = data[spec.name]
    if "unseen" in data and scale.unseen is not None:
        sets[f"unseen ({', '.join(scale.unseen.objects)})"] = data["unseen"]
    scores: dict[str, Any] = {}
    grid: dict[str, Any] = {}
    for rep in ("vq", "novq"):
        run = opts.out / "runs" / f"pretrain_{rep}"
        if not (run / "summary.json").is_file():
            continue
        model, cfg = load_autoencoder(run)
        hw = tuple(cfg.model.image_size)
        mean = store_frames(data["pretrain"], hw, max_frames=512, contact_only=False).mean(0)
        ref = reference_at(reference, hw)
        scores[rep] = {}
        for label, path in sets.items():
            x = store_frames(path, hw, max_frames=scale.recon_frames)
            recon = reconstruct(model, x)
            scores[rep][label] = score(x, recon, mean, ref).model_dump()
            if rep == "vq":
                pick = np.linspace(0, len(x) - 1, 4).round().astype(int)
                grid[label] = (x[pick], recon[pick])
        del model
    return scores, grid


# --- the whole benchmark ---------------------------------------------------------------------------


def run_bench(scale: ScienceScale, opts: BenchOptions, *, report_only: bool = False) -> dict[str, Any]:
    """Run ``scale`` per ``opts`` (see the module docstring); returns the results (also results.json).

    ``report_only`` runs nothing: it reports the runs of ``opts.out`` that are finished (a partial
    benchmark's figures, e.g. while the full scale still runs); its stores must be complete."""
    from hardware.sim.render import SimRenderer
    from unit_collect.app.science import report

    t_start = time.perf_counter()
    opts.out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    renderer = SimRenderer(markers=True, batch_size=4, render_size=RENDER_SIZE)
    t0 = time.perf_counter()
    specs = {"pretrain": scale.pretrain, "held_out": scale.held_out, **{s.name: s for s in scale.pose}}
    if scale.unseen is not None:
        specs["unseen"] = scale.unseen
    if report_only:
        missing = [k for k, spec in specs.items() if not _complete(opts.out / "data" / spec.name, spec)]
        if missing:
            raise FileNotFoundError(
                f"{opts.out}: no complete store for {', '.join(missing)}: nothing to report"
            )
        data = {key: opts.out / "data" / spec.name for key, spec in specs.items()}
    else:
        data = {key: make_data(spec, opts.out / "data", renderer) for key, spec in specs.items()}
    reference = reference_frame(renderer)
    timings["data_s"] = time.perf_counter() - t0
    logs = opts.out / "logs"

    t0 = time.perf_counter()
    pre = pretrain_jobs(scale, opts, data)
    failed = [] if report_only else run_jobs(pre, parallel=opts.jobs, log_dir=logs, threads=opts.threads)
    timings["pretrain_s"] = time.perf_counter() - t0
    if "pretrain_vq" in failed:
        raise RuntimeError(f"pretraining failed: see {logs / 'pretrain_vq.txt'}")
    poses = pose_jobs(scale, opts, data, pre)
    t0 = time.perf_counter()
    if not report_only:
        failed += run_jobs(poses, parallel=opts.jobs, log_dir=logs, threads=opts.threads)
    timings["pose_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    recon, grid = reconstruction(scale, opts, data, reference)
    timings["reconstruction_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start

    results = {
        "scale": scale.model_dump(mode="json"),
        "options": opts.model_dump(mode="json"),
        "machine": report.machine(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "pretrain": {j.name: _pretrain_row(j) for j in pre if j.done},
        "pose": [{**j.meta, **_pose_row(j.summary())} for j in poses if j.done],
        "failed": failed,
        "not_finished": [j.name for j in [*pre, *poses] if not j.done],
        "reconstruction": recon,
        "timings": timings,
    }
    results["pose_table"] = report.aggregate(results["pose"])
    results["targets"] = report.targets(results)
    (opts.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    (opts.out / "table.md").write_text(report.markdown(results))
    report.write_recon_grid(opts.out / "recon_grid.png", grid)
    report.write_pose_bars(opts.out / "pose_bars.png", results["pose_table"])
    return results


def _pretrain_row(job: Job) -> dict[str, Any]:
    s = job.summary()
    return {
        "steps": s.get("steps"),
        "wall_s": s.get("wall_s_this_process"),
        "final_eval": s.get("final_eval"),
        "baseline": s.get("baseline"),
        "verdict": (s.get("verdict") or {}).get("text"),
    }


def _pose_row(s: dict[str, Any]) -> dict[str, Any]:
    final, base = s.get("final") or {}, s.get("baseline") or {}
    return {
        "rot_mae_rad": final.get("rot_mae_rad"),
        "rot_const": base.get("rot_mae_rad"),
        "pos_mae_mm": final.get("pos_mae_mm"),
        "pos_const": base.get("pos_mae_mm"),
        "better_than_baseline": (s.get("verdict") or {}).get("better_than_baseline"),
        "steps": s.get("steps"),
        "wall_s": s.get("wall_s_this_process"),
        "train_frames": (s.get("split") or {}).get("train_frames"),
        "eval_frames": (s.get("split") or {}).get("eval_frames"),
        "contact_only": (s.get("frames") or {}).get("contact_only"),
    }
