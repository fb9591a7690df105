"""The report of `unit-collect bench science`: the paper's table beside ours, the issue's targets,
a reconstruction grid and a bar chart (PNG, drawn with OpenCV: no plotting library needed)."""

from __future__ import annotations

import os
import platform
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: The UniT paper's figures (real data; ../shared/docs/reference.md): rad and mm.
PAPER = {
    "3d": {"unit": 0.128, "resnet34-scratch": 0.433},
    "6d": {"unit": 0.155, "unit_pos_mm": 4.8},
}
#: The issue's targets (full mode, mean over seeds).
ROT_TARGET = 0.6  # UniT-frozen 6D rotation MAE <= 0.6x the constant
POS_TARGET = 0.6  # position MAE <= 0.6x the constant
RECON_TARGET = 2.0  # unseen objects: mean-frame L1 / model L1 on contact pixels >= 2
MARGIN = 0.05  # as training.verdict: "better than the constant" needs 5 %

LABELS = {
    "unit": "UniT (frozen)",
    "no-vq": "w/o VQ (frozen)",
    "cnn-scratch": "cnn-scratch",
    "resnet34-scratch": "resnet34-scratch",
}


def machine() -> dict[str, Any]:
    """Where the benchmark ran: CPU count, model name, load average at the end, platform."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = [round(v, 1) for v in os.getloadavg()]
    except OSError:
        load = []
    return {"cpus": os.cpu_count(), "cpu": model, "load_avg": load, "platform": platform.platform()}


def _stats(values: list[float]) -> dict[str, float]:
    arr = np.asarray([v for v in values if v is not None], dtype=float)
    if len(arr) == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if len(arr) > 1 else 0.0, "n": len(arr)}


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and std over seeds per (object, task, backbone), with the constant baseline beside it."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r["object"], r["task"], r["backbone"])].append(r)
    out = []
    for (obj, task, backbone), rs in sorted(groups.items()):
        out.append(
            {
                "object": obj,
                "task": task,
                "backbone": backbone,
                "seeds": [r["seed"] for r in rs],
                "epochs": rs[0].get("epochs"),
                "rot": _stats([r["rot_mae_rad"] for r in rs]),
                "rot_const": _stats([r["rot_const"] for r in rs])["mean"],
                "pos": _stats([r["pos_mae_mm"] for r in rs]) if task == "6d" else None,
                "pos_const": _stats([r["pos_const"] for r in rs])["mean"] if task == "6d" else None,
                "wall_s": _stats([r["wall_s"] for r in rs])["mean"],
                "train_frames": rs[0]["train_frames"],
                "eval_frames": rs[0]["eval_frames"],
            }
        )
    return out


def _row(table: list[dict[str, Any]], obj: str, task: str, backbone: str) -> dict[str, Any] | None:
    return next((r for r in table if (r["object"], r["task"], r["backbone"]) == (obj, task, backbone)), None)


def targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Each target of issue 8 with the measured figure and met / missed (or not measured)."""
    table = results["pose_table"]
    out: list[dict[str, Any]] = []
    objects = sorted({r["object"] for r in table})

    def add(name: str, measured: str, met: bool | None) -> None:
        out.append({"target": name, "measured": measured, "met": met})

    for obj in objects:
        unit = _row(table, obj, "6d", "unit")
        if unit is None:
            add(f"{obj}: UniT-frozen 6D rotation <= {ROT_TARGET}x constant", "6D not run", None)
            continue
        ratio = unit["rot"]["mean"] / unit["rot_const"]
        learned = ratio <= 1 - MARGIN  # an ordering between models no better than a constant says nothing
        add(
            f"{obj}: UniT-frozen 6D rotation <= {ROT_TARGET}x constant",
            f"{unit['rot']['mean']:.3f} vs {unit['rot_const']:.3f} rad ({ratio:.2f}x)",
            ratio <= ROT_TARGET,
        )
        for other in ("cnn-scratch", "no-vq"):
            row = _row(table, obj, "6d", other)
            name = f"{obj}: UniT-frozen 6D rotation below {other}"
            if row is None:
                add(name, f"{other} not run at this scale", None)
            else:
                text = f"{unit['rot']['mean']:.3f} vs {row['rot']['mean']:.3f} rad"
                if not learned:
                    text += " (UniT no better than the constant: the ordering says nothing)"
                add(name, text, learned and unit["rot"]["mean"] < row["rot"]["mean"])
        pratio = unit["pos"]["mean"] / unit["pos_const"]
        add(
            f"{obj}: UniT-frozen 6D position <= {POS_TARGET}x constant",
            f"{unit['pos']['mean']:.2f} vs {unit['pos_const']:.2f} mm ({pratio:.2f}x)",
            pratio <= POS_TARGET,
        )
    unseen = {k: v for k, v in results["reconstruction"].get("vq", {}).items() if k.startswith("unseen")}
    for label, s in unseen.items():
        add(
            f"{label}: reconstruction beats the mean frame >= {RECON_TARGET}x",
            f"{s['ratio']:.2f}x",
            s["ratio"] >= RECON_TARGET,
        )
    if not unseen:
        add(
            f"unseen objects: reconstruction >= {RECON_TARGET}x the mean frame",
            "no unseen set at this scale",
            None,
        )
    return out


def _pm(s: dict[str, float] | None, digits: int = 3) -> str:
    if s is None or s["n"] == 0:
        return "-"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}" if s["n"] > 1 else f"{s['mean']:.{digits}f}"


def markdown(results: dict[str, Any]) -> str:
    """The benchmark's report as Markdown (printed by the command, saved as table.md)."""
    scale, opts, m = results["scale"], results["options"], results["machine"]
    n_seeds = len(opts.get("seeds") or scale["seeds"])
    done = max((len(r["seeds"]) for r in results["pose_table"]), default=0)
    seeds_text = f"{n_seeds} seed(s)" if done == n_seeds else f"the seeds finished: {done} of {n_seeds}"
    lines = [
        f"# bench science, scale {scale['name']} ({results['date']})",
        "",
        f"Machine: {m['cpus']} CPUs ({m['cpu']}), load average at the end {m['load_avg']}; preset "
        f"{opts['preset']}, device {opts['device']}, {opts['jobs']} job(s) at once, {opts['threads']} torch "
        f"thread(s) each. Wall time {results['timings']['total_s'] / 60:.1f} min (data "
        f"{results['timings']['data_s']:.0f} s, pretraining {results['timings']['pretrain_s']:.0f} s, pose "
        f"{results['timings']['pose_s']:.0f} s).",
        "",
        f"## Pose on held-out episodes (contact frames; mean ± std over {seeds_text})",
        "",
        "| object | task | backbone | epochs | rotation MAE (rad) | / constant | position MAE (mm) "
        "| / constant | "
        "paper (real data) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    table = results["pose_table"]
    for obj in sorted({r["object"] for r in table}):
        for task in ("3d", "6d"):
            rows = [r for r in table if r["object"] == obj and r["task"] == task]
            if not rows:
                continue
            const = rows[0]
            pos_c = f"{const['pos_const']:.2f}" if task == "6d" else "-"
            lines.append(
                f"| {obj} | {task} | constant | - | {const['rot_const']:.3f} | 1.00 | {pos_c} | 1.00 | - |"
            )
            for r in rows:
                paper = PAPER[task].get(r["backbone"])
                if task == "6d" and r["backbone"] == "unit":
                    paper_text = f"{paper} rad / {PAPER['6d']['unit_pos_mm']} mm"
                else:
                    paper_text = f"{paper} rad" if paper is not None else "-"
                pos = _pm(r["pos"], 2) if r["pos"] else "-"
                pos_ratio = f"{r['pos']['mean'] / r['pos_const']:.2f}" if r["pos"] else "-"
                lines.append(
                    f"| {obj} | {task} | {LABELS[r['backbone']]} | {r['epochs']} | {_pm(r['rot'])} | "
                    f"{r['rot']['mean'] / r['rot_const']:.2f} | {pos} | {pos_ratio} | {paper_text} |"
                )
    lines += [
        "",
        "The paper's figures are on real data (its own rig, 128x160 input, 400 epochs); ours are simulated, "
        "at this scale's budget: compare orderings and ratios to the constant, not the absolute numbers.",
    ]
    if "resnet34-scratch" in scale["backbones"]:
        lines.append(
            f"resnet34-scratch: reduced budget ({scale['resnet_epochs']} epoch(s) against "
            f"{scale['head_epochs']} for the heads), at the UniT preset's input size."
        )
    lines += [
        "",
        "## Reconstruction L1 on contact pixels vs the ball's mean frame",
        "",
        "| set | representation | frames | contact px | model L1 | mean-frame L1 | mean-frame / model |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for rep, sets in results["reconstruction"].items():
        for label, s in sets.items():
            lines.append(
                f"| {label} | {'UniT (VQ)' if rep == 'vq' else 'w/o VQ'} | {s['frames']} | "
                f"{s['contact_px_fraction']:.1%} | {s['l1_contact']:.4f} | {s['l1_contact_meanframe']:.4f} | "
                f"{s['ratio']:.2f}x |"
            )
    lines += ["", "## Targets of issue 8 (judged on the full scale)", ""]
    for t in results["targets"]:
        mark = "MET" if t["met"] else ("not measured" if t["met"] is None else "MISSED")
        lines.append(f"- {mark}: {t['target']}: {t['measured']}")
    if scale["name"] != "full":
        lines.append(f"- (scale {scale['name']}: the targets are for the full scale; shown for orientation)")
    if results["failed"]:
        lines += ["", f"Failed runs (logs under logs/): {', '.join(results['failed'])}"]
    if results["not_finished"]:
        lines += [
            "",
            f"NOT FINISHED ({len(results['not_finished'])} runs; this report is partial): "
            + ", ".join(results["not_finished"]),
        ]
    return "\n".join(lines) + "\n"


def _label(img: np.ndarray, text: str, y: int) -> None:
    cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def write_recon_grid(path: Path, grid: dict[str, tuple[Any, Any]], scale: int = 4) -> None:
    """Per set: a row of input frames above a row of reconstructions (stored BGR, nearest-upscaled)."""
    if not grid:
        return
    blocks = []
    for label, (x, recon) in grid.items():
        rows = []
        for t in (x, recon):
            imgs = (t.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).numpy()
            rows.append(np.concatenate(list(imgs), axis=1))
        block = np.concatenate(rows, axis=0)
        block = cv2.resize(block, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        head = np.full((22, block.shape[1], 3), 255, np.uint8)
        _label(head, f"{label}: input (top), reconstruction (bottom)", 16)
        blocks.append(np.concatenate([head, block], axis=0))
    width = max(b.shape[1] for b in blocks)
    blocks = [np.pad(b, ((0, 0), (0, width - b.shape[1]), (0, 0)), constant_values=255) for b in blocks]
    cv2.imwrite(str(path), np.concatenate(blocks, axis=0))


COLOURS = {  # BGR
    "constant": (170, 170, 170),
    "unit": (180, 110, 30),
    "no-vq": (60, 160, 230),
    "cnn-scratch": (80, 170, 80),
    "resnet34-scratch": (60, 60, 200),
}


def write_pose_bars(path: Path, table: list[dict[str, Any]]) -> None:
    """Bar chart of rotation MAE (mean, with a ±std whisker) per (object, task), one bar per backbone
    and the constant, so "better than a constant" is visible at a glance."""
    if not table:
        return
    groups = sorted({(r["object"], r["task"]) for r in table})
    backbones = [
        "constant",
        *[b for b in COLOURS if b != "constant" and any(r["backbone"] == b for r in table)],
    ]
    values: dict[tuple[str, str], dict[str, tuple[float, float]]] = {}
    for g in groups:
        rows = [r for r in table if (r["object"], r["task"]) == g]
        values[g] = {"constant": (rows[0]["rot_const"], 0.0)}
        for r in rows:
            values[g][r["backbone"]] = (r["rot"]["mean"], r["rot"]["std"])
    top = max(m + s for v in values.values() for m, s in v.values()) * 1.1
    bar, gap, left, bottom, height = 26, 30, 60, 60, 300
    legend = [("constant" if b == "constant" else LABELS[b]) for b in backbones]
    width = max(
        left + len(groups) * (len(backbones) * bar + gap) + 20,
        left + sum(20 + 8 * len(t) for t in legend) + 10,
        500,  # the title
    )
    img = np.full((height + bottom + 60, width, 3), 255, np.uint8)
    y0 = 40 + height
    cv2.line(img, (left - 5, y0), (width - 10, y0), (0, 0, 0), 1)
    for k in range(5):
        v = top * k / 4
        y = int(y0 - v / top * height)
        cv2.line(img, (left - 5, y), (left, y), (0, 0, 0), 1)
        cv2.putText(img, f"{v:.2f}", (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    _label(img, "rotation MAE (rad), held-out episodes; whisker: std over seeds", 20)
    x = left + 10
    for g in groups:
        for b in backbones:
            if b in values[g]:
                m, s = values[g][b]
                y = int(y0 - m / top * height)
                cv2.rectangle(img, (x, y), (x + bar - 4, y0), COLOURS[b], -1)
                if s > 0:
                    ys = int(s / top * height)
                    cv2.line(img, (x + bar // 2 - 2, y - ys), (x + bar // 2 - 2, y + ys), (0, 0, 0), 1)
            x += bar
        cv2.putText(
            img,
            f"{g[0]} {g[1]}",
            (x - len(backbones) * bar, y0 + 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.42,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
        x += gap
    lx = left
    for b, text in zip(backbones, legend, strict=True):
        cv2.rectangle(img, (lx, y0 + 32), (lx + 12, y0 + 44), COLOURS[b], -1)
        cv2.putText(img, text, (lx + 16, y0 + 43), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        lx += 20 + 8 * len(text)
    cv2.imwrite(str(path), img)
