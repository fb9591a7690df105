"""The supervised downstream job shared by pose estimation and classification.

A :class:`HeadTask` says what to predict (target key or episode label, output size, loss, metrics);
:func:`run_head_job` does the rest with the paper's protocol: episode-level saved split, backbone
(frozen UniT encoder, fine-tuned UniT encoder, or a from-scratch baseline) + :class:`PoseHead`, AdamW
with warm-up + cosine, grad-norm clip, evaluation in eval mode every ``eval_every`` epochs, final metric
= mean of the last ``final_last_n`` evaluations.

With a frozen encoder the latents of every frame are computed once (eval mode, no gradients) and the
head trains on them: the same numbers as encoding each batch, at a fraction of the cost.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from training.config import ConfigError, VQGANModelConfig, _HeadJobConfig
from training.data import (
    ContactChoice,
    ResolvedSplit,
    open_side,
    resolve_contact_only,
    resolve_split,
    smallest_key,
)
from training.pose_head import HeadModel, PoseHead, count_trainable
from training.rundir import RunDir
from training.trainer import Loop, Runtime, cosine_with_warmup, open_run, run_job, setup_runtime
from training.verdict import judge
from training.vqgan import FrozenEncoder, load_encoder, load_state_strict

log = logging.getLogger(__name__)

INPUT = "input"
TARGET = "target"


@dataclass
class HeadTask:
    """What a head job predicts and how it is scored.

    ``target_fn(sample_batch) -> (B, ...)`` builds targets from a loader batch (dict of tensors);
    ``metrics_fn(pred, target) -> {name: float}`` scores a whole evaluation set; ``best_key`` (with
    ``best_mode``) picks ``best.pt`` and is the headline of the final metric.
    """

    name: str
    keys: list[str]
    out_dim: int
    target_fn: Callable[[dict[str, torch.Tensor]], torch.Tensor]
    loss_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    metrics_fn: Callable[[torch.Tensor, torch.Tensor], dict[str, float]]
    best_key: str
    best_mode: str = "min"
    with_index: bool = False
    baseline_fn: Callable[[torch.Tensor, torch.Tensor], dict[str, float]] | None = None
    summary_extra: dict[str, Any] = field(default_factory=dict)
    #: Headline metrics of the verdict (default: ``best_key``) and what the baseline is called.
    verdict_keys: list[str] = field(default_factory=list)
    baseline_name: str = "constant"
    #: Default of ``data.contact_only`` for this task (pose: on; lift-off frames carry interpolated poses).
    contact_default: bool = False


class TensorDictDataset(Dataset):
    """Rows of same-length tensors as dict samples (cached latents and targets)."""

    def __init__(self, **tensors: torch.Tensor) -> None:
        lengths = {len(t) for t in tensors.values()}
        if len(lengths) != 1:
            raise ValueError(f"tensors of different lengths: {lengths}")
        self.tensors = tensors

    def __len__(self) -> int:
        return len(next(iter(self.tensors.values())))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[i] for k, v in self.tensors.items()}

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        # Already a batch: the DataLoader's collate passes a dict of stacked tensors through.
        idx = torch.as_tensor(indices)
        return {k: v[idx] for k, v in self.tensors.items()}


def _identity_collate(batch: Any) -> Any:
    return batch


def build_backbone(cfg: _HeadJobConfig, pretrained: FrozenEncoder | None) -> tuple[nn.Module, dict[str, Any]]:
    """The backbone of ``cfg`` and its description: (module mapping images to latents or features, info).

    ``pretrained`` is the encoder of ``cfg.representation`` (loaded by :func:`run_head_job` before the
    run directory is made); ``cnn-scratch`` takes only its architecture. info holds ``latent_shape``
    (conv head) or ``feature_dim`` (MLP head), ``image_size`` and ``frozen``.
    """
    if cfg.backbone == "unit":
        enc = pretrained
        if enc is None:
            raise ConfigError("backbone 'unit' needs representation (a pretraining run dir or checkpoint)")
        if cfg.finetune:
            enc.unfreeze()
        return enc, {
            "latent_shape": enc.latent_shape,
            "image_size": enc.image_size,
            "frozen": not cfg.finetune,
        }
    if cfg.backbone == "cnn-scratch":
        arch = pretrained.cfg if pretrained is not None else VQGANModelConfig()
        enc = FrozenEncoder(arch).unfreeze()
        return enc, {"latent_shape": enc.latent_shape, "image_size": enc.image_size, "frozen": False}
    from training.policy.obs_encoder import ResNetGN  # the one ResNet of the code base (GroupNorm)

    net = ResNetGN((3, 4, 6, 3), 64)
    size = cfg.scratch_image_size or VQGANModelConfig().image_size
    return net, {"feature_dim": net.out_dim, "image_size": size, "frozen": False}


def _encode_all(
    rt: Runtime, encoder: nn.Module, ds: Dataset, task: HeadTask, image_key: str, batch_size: int
) -> TensorDictDataset:
    """Latents (frozen encoder, eval mode) and targets of every sample of ``ds``."""
    zs, ts = [], []
    encoder.eval()
    with torch.no_grad():
        for start in range(0, len(ds), batch_size):
            items = ds.__getitems__(list(range(start, min(start + batch_size, len(ds)))))
            batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
            with rt.autocast():
                zs.append(encoder(rt.to_device(batch[image_key])).float().cpu())
            ts.append(task.target_fn(batch))
    return TensorDictDataset(**{INPUT: torch.cat(zs), TARGET: torch.cat(ts)})


def _targets(
    cfg: _HeadJobConfig, task: HeadTask, split: ResolvedSplit, side: str, contact: ContactChoice
) -> torch.Tensor:
    """Targets of one side (the frames the job uses), read without the images."""
    # Labels from episode metadata need only the episode index: walk the smallest key for it.
    keys = task.keys or [smallest_key(cfg.data.dataset)]
    ds = open_side(
        cfg.data.dataset,
        keys,
        side=side,
        split=split.split,
        image_hw=None,
        with_index=task.with_index,
        require_true=contact.require_true,
        frame_mask=contact.detected,
    )
    out = []
    for start in range(0, len(ds), 1024):
        items = ds.__getitems__(list(range(start, min(start + 1024, len(ds)))))
        out.append(task.target_fn({k: torch.stack([it[k] for it in items]) for k in items[0]}))
    return torch.cat(out)


def run_head_job(cfg: _HeadJobConfig, out: Path, task: HeadTask, *, resume: bool = False) -> dict[str, Any]:
    """Train and evaluate ``task`` per ``cfg`` into run directory ``out``; returns the summary."""
    # The representation and the split are resolved before the run directory is made, so a bad one
    # leaves nothing behind (the encoder's random init before setup_runtime's seeding is then
    # overwritten: runs stay deterministic).
    if cfg.backbone == "resnet34-scratch" and (cfg.representation is not None or cfg.finetune):
        log.warning(
            "backbone resnet34-scratch trains from scratch: --representation and --finetune are ignored"
        )
    pretrained = load_encoder(cfg.representation) if cfg.representation is not None else None
    split = resolve_split(cfg.data.dataset, val_ratio=cfg.split.val_ratio, seed=cfg.split.seed)
    contact = resolve_contact_only(cfg.data, default=task.contact_default, job=task.name)
    log.info("frames: %s (%s)", "contact frames only" if contact.contact_only else "all", contact.reason)
    run, finished = open_run(out, cfg, resume=resume)
    if finished is not None:
        return finished
    return run_job(run, lambda: _train(cfg, run, task, resume, pretrained, split, contact))


def _train(
    cfg: _HeadJobConfig,
    run: RunDir,
    task: HeadTask,
    resume: bool,
    pretrained: FrozenEncoder | None,
    split: ResolvedSplit,
    contact: ContactChoice,
) -> dict[str, Any]:
    rt = setup_runtime(cfg.trainer)
    image_key = cfg.data.image_key
    log.info("%s on %s, images from key %s; split %s", task.name, cfg.data.dataset, image_key, split.source)
    backbone, info = build_backbone(cfg, pretrained)
    keys = [image_key, *[k for k in task.keys if k != image_key]]
    sides = {
        side: open_side(
            cfg.data.dataset,
            keys,
            side=side,
            split=split.split,
            image_hw=info["image_size"],
            with_index=task.with_index,
            require_true=contact.require_true,
            frame_mask=contact.detected,
        )
        for side in ("train", split.eval_side)
    }
    train_raw, eval_raw = sides["train"], sides[split.eval_side]
    cached = info["frozen"]
    if cached:
        backbone = rt.prepare(backbone)
        t0 = time.time()
        train_ds = _encode_all(rt, backbone, train_raw, task, image_key, cfg.trainer.batch_size)
        eval_ds = _encode_all(rt, backbone, eval_raw, task, image_key, cfg.trainer.batch_size)
        log.info(
            "encoded %d + %d frames with the frozen encoder in %.1f s",
            len(train_ds),
            len(eval_ds),
            time.time() - t0,
        )
        model: nn.Module = PoseHead(info["latent_shape"], task.out_dim, cfg.head)
    else:
        train_ds, eval_ds = train_raw, eval_raw
        model = HeadModel(
            backbone,
            task.out_dim,
            cfg.head,
            latent_shape=info.get("latent_shape"),
            feature_dim=info.get("feature_dim"),
        )
    model = rt.prepare(model)
    n_train = count_trainable(model)
    log.info(
        "%s: backbone %s (%s), %d trainable parameters",
        task.name,
        cfg.backbone,
        "frozen" if cached else "trained",
        n_train,
    )

    head_params = [
        p for n, p in model.named_parameters() if p.requires_grad and not n.startswith("backbone.")
    ]
    enc_params = [p for n, p in model.named_parameters() if p.requires_grad and n.startswith("backbone.")]
    groups = [{"params": head_params, "lr": cfg.optim.lr}]
    if enc_params:
        scale = cfg.optim.encoder_lr_scale if cfg.backbone == "unit" else 1.0
        groups.append({"params": enc_params, "lr": cfg.optim.lr * scale})
    opt = torch.optim.AdamW(groups, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
    net = rt.wrap_ddp(model)

    def inputs_targets(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        if cached:
            return rt.to_device(batch[INPUT]), batch[TARGET].to(rt.device)
        return rt.to_device(batch[image_key]), task.target_fn(batch).to(rt.device)

    def step_fn(batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        net.train()
        x, y = inputs_targets(batch)
        with rt.autocast():
            pred = net(x)
        loss = task.loss_fn(pred.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
        opt.step()
        sched.step()
        return {"loss": loss.item(), "grad_norm": float(grad_norm)}

    @torch.no_grad()
    def predict(ds: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
        model.eval()  # the reference evaluated in training mode (dropout on); we do not
        preds, targets = [], []
        for start in range(0, len(ds), cfg.trainer.batch_size):
            idx = list(range(start, min(start + cfg.trainer.batch_size, len(ds))))
            got = ds.__getitems__(idx)
            batch = got if isinstance(got, dict) else {k: torch.stack([it[k] for it in got]) for k in got[0]}
            x, y = inputs_targets(batch)
            with rt.autocast():
                preds.append(model(x).float().cpu())
            targets.append(y.cpu())
        return torch.cat(preds), torch.cat(targets)

    def eval_fn(step: int, epoch: int) -> dict[str, float]:
        return task.metrics_fn(*predict(eval_ds))

    def state_fn() -> dict[str, Any]:
        return {"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict()}

    def load_fn(state: dict[str, Any]) -> None:
        load_state_strict(model, state["model"], f"checkpoint {run.latest_checkpoint}")
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])

    train_indices = np.arange(min(len(train_ds), cfg.data.max_frames or len(train_ds)))
    loop = Loop(
        run,
        rt,
        cfg.trainer,
        train_ds,
        train_indices,
        job_config=cfg.model_dump(mode="json"),
        state_fn=state_fn,
        load_fn=load_fn,
        eval_fn=eval_fn,
        eval_every_epochs=cfg.eval_every,
        best_key=task.best_key,
        best_mode=task.best_mode,
        collate_fn=_identity_collate if cached else None,
    )
    sched = cosine_with_warmup(opt, cfg.optim.warmup_steps, loop.total_steps)
    if resume:
        loop.resume()
    t0 = time.time()
    last = loop.run(step_fn, lr_fn=lambda: opt.param_groups[0]["lr"])
    evals = [m for m in run.read_metrics() if m.get("kind") == "eval"]
    tail = evals[-cfg.final_last_n :]
    final = {
        k: float(np.mean([e[k] for e in tail]))
        for k in tail[-1]
        if k not in ("kind", "step", "epoch", "time")
    }
    baseline = None
    verdict = None
    if task.baseline_fn is not None:
        baseline = task.baseline_fn(
            *(_targets(cfg, task, split, side, contact) for side in ("train", split.eval_side))
        )
        verdict = judge(
            final,
            baseline,
            task.verdict_keys or [task.best_key],
            modes={task.best_key: task.best_mode},  # type: ignore[dict-item]
            baseline_name=task.baseline_name,
        ).model_dump(mode="json")
        log.info("verdict: %s", verdict["text"])
    summary = {
        "job": task.name,
        "backbone": cfg.backbone,
        "finetune": cfg.finetune,
        "representation": str(cfg.representation) if cfg.representation else None,
        "split": {
            "source": split.source,
            "eval_side": split.eval_side,
            "train_episodes": len(split.split.train),
            "eval_episodes": len(split.split.side(split.eval_side)),
            "train_frames": len(train_indices),
            "eval_frames": len(eval_ds),
        },
        "trainable_parameters": n_train,
        "steps": loop.step,
        "evaluations": len(evals),
        "final_metric": f"mean of the last {len(tail)} evaluations",
        "final": final,
        "last_eval": last,
        "best": {task.best_key: loop.best},
        "frames": contact.as_summary(),
        "baseline": baseline,
        "constant_baseline": baseline,  # the key's old spelling, kept for older readers
        "verdict": verdict,
        "wall_s_this_process": time.time() - t0,
        **task.summary_extra,
    }
    loop.finish(summary)
    return summary
