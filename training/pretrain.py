"""`unit-collect train pretrain`: UniT VQGAN representation learning on every frame of an episode store.

Per batch (alternating, as taming-transformers):

1. autoencoder step: ``L1(x, x_hat)`` (+ ``perceptual_weight`` x LPIPS when ``loss.lpips_path`` is set,
   + ``ssim_weight`` x (1 - SSIM)) + ``codebook_weight`` x codebook loss, plus from ``disc_start`` the
   generator term ``-D(x_hat)`` scaled by the adaptive weight (gradient-norm ratio at the decoder's last
   conv, clamped to [0, 1e4], x ``disc_weight``) and ``disc_factor``;
2. discriminator step (from ``disc_start``): hinge loss on ``x`` vs ``x_hat.detach()``.

Two Adam optimisers (betas 0.5, 0.9), lr = ``base_lr`` x batch x world size. Every ``image_every`` steps
the job writes reconstruction grids (training object and other objects, the paper's Fig. 3) and the
latent as an RGB image (Fig. 5) to ``images/``, and logs the probe frames' L1 (``best.pt`` = lowest).
The probe frames are contact frames when the store has a ``contact`` key (64 scored, ``n_grid`` shown);
summary.json compares their L1 with the mean-frame predictor's (``baseline``, ``verdict``).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from training.config import PretrainConfig
from training.data import (
    contact_flags,
    episode_metas,
    evenly_spaced,
    open_side,
    read_images,
    require_image_key,
    resolve_image_key,
    sample_episodes,
)
from training.losses import adaptive_weight, generator_loss, hinge_d_loss, load_lpips, ssim
from training.rundir import RunDir, write_bytes_atomic
from training.trainer import Loop, open_run, run_job, setup_runtime, unwrap
from training.verdict import judge
from training.vqgan import VQGAN, CheckpointError, PatchDiscriminator, describe, load_state_strict
from unit_collect.core.loader import TactileDataset

log = logging.getLogger(__name__)


def run_pretrain(cfg: PretrainConfig, out: Path, *, resume: bool = False) -> dict[str, Any]:
    """Train the VQGAN of ``cfg`` into run directory ``out``; returns the summary (also summary.json).

    With ``resume`` the run continues from ``out/checkpoints/latest.pt`` (``cfg`` should be the saved
    config, possibly with a longer schedule). Raises :class:`training.trainer.JobCancelled` on SIGTERM.
    """
    # Inputs first (store keys, LPIPS weights, device): a bad one must not leave a run directory behind.
    cfg.data.image_key = resolve_image_key(cfg.data)
    require_image_key(cfg.data.dataset, cfg.data.image_key, job="pretrain")
    if cfg.other_dataset is not None:
        require_image_key(cfg.other_dataset, cfg.data.image_key, job="pretrain", what="the --other store")
    lpips = None
    if cfg.loss.lpips_path is not None and cfg.loss.perceptual_weight > 0:
        lpips = load_lpips(cfg.loss.lpips_path)
    run, finished = open_run(out, cfg, resume=resume)
    if finished is not None:
        return finished
    return run_job(run, lambda: _train(cfg, run, resume, lpips))


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)


#: Probe frames scored per evaluation (their L1 picks best.pt); the grids show the first ``n_grid``.
N_SCORED = 64
#: Training frames averaged into the mean-frame predictor (the baseline of ``probe_l1``).
N_MEAN = 256


class _Probes:
    """Fixed frames for the reconstruction grids and the probe L1: contact frames of the training object
    (when the store has a ``contact`` key: blank lift-off frames would make the score measure the
    background) and, when known, of other objects; and the mean-frame predictor they are judged
    against."""

    def __init__(self, cfg: PretrainConfig, ds: TactileDataset, indices: np.ndarray) -> None:
        key, n = cfg.data.image_key, cfg.n_grid
        self.other: torch.Tensor | None = None
        self.other_label = ""
        metas = episode_metas(cfg.data.dataset)
        episodes = sample_episodes(ds)[indices]
        objects = [metas[int(e)].object or "unknown" for e in episodes]
        names, counts = np.unique(np.asarray(objects), return_counts=True)
        main = names[np.argmax(counts)]
        is_main = np.asarray(objects) == main
        touching = _contact_of(ds, indices)
        self.frames = (
            "contact frames" if touching is not None else "all frames (the store has no contact key)"
        )
        if touching is not None and not (touching & is_main).any():
            touching, self.frames = None, "all frames (none has contact)"
        chosen = is_main & touching if touching is not None else is_main
        self.train = read_images(ds, key, evenly_spaced(indices[chosen], N_SCORED))
        self.mean = read_images(ds, key, evenly_spaced(indices, N_MEAN)).mean(0, keepdim=True)
        if cfg.other_dataset is not None:
            other = open_side(cfg.other_dataset, [key], side="all", split=None, image_hw=cfg.model.image_size)
            pool = np.arange(len(other))
            flags = _contact_of(other, pool)
            if flags is not None and flags.any():
                pool = pool[flags]
            self.other = read_images(other, key, evenly_spaced(pool, N_SCORED))
            self.other_label = f"frames of {cfg.other_dataset}"
        elif not is_main.all():
            # Less frequent objects of the same store: trained on too, but not the main object.
            others = ~is_main & touching if touching is not None else ~is_main
            self.other = read_images(ds, key, evenly_spaced(indices[others if others.any() else ~is_main], n))
            names_other = sorted(str(n) for n in set(names) - {main})
            self.other_label = f"objects {', '.join(names_other)} of the same store (also trained on)"
        else:
            log.info("no other-object frames for the generalisation grid (give --other DATASET)")
        log.info("probe frames: %d of the training object, %s", len(self.train), self.frames)

    def mean_frame_l1(self) -> dict[str, float]:
        """The mean-frame predictor's L1 on the probe frames (the baseline of ``probe_l1*``)."""
        out = {"probe_l1_train_object": float((self.train - self.mean).abs().mean())}
        if self.other is not None:
            out["probe_l1_other_objects"] = float((self.other - self.mean).abs().mean())
        out["probe_l1"] = out["probe_l1_train_object"]
        return out


def _contact_of(ds: TactileDataset, indices: np.ndarray) -> np.ndarray | None:
    flags = contact_flags(ds)
    return None if flags is None else flags[indices]


def _train(cfg: PretrainConfig, run: RunDir, resume: bool, lpips: torch.nn.Module | None) -> dict[str, Any]:
    rt = setup_runtime(cfg.trainer)
    key = cfg.data.image_key
    dataset = open_side(cfg.data.dataset, [key], side="all", split=None, image_hw=cfg.model.image_size)
    indices = np.arange(
        len(dataset) if cfg.data.max_frames is None else min(len(dataset), cfg.data.max_frames)
    )
    log.info("pretraining on %d frames of %s (%s)", len(indices), cfg.data.dataset, key)
    if lpips is None and cfg.loss.perceptual_weight > 0:  # said in train.log: the paper's loss has LPIPS
        log.info("no LPIPS weights (loss.lpips_path): reconstruction loss is L1 only, perceptual term off")

    model = rt.prepare(VQGAN(cfg.model))
    disc = rt.prepare(PatchDiscriminator(cfg.disc, cfg.model.in_channels)) if cfg.disc.enabled else None
    if lpips is not None:
        lpips = rt.prepare(lpips)
    lr = cfg.optim.base_lr * (cfg.trainer.batch_size * rt.world_size if cfg.optim.scale_lr else 1)
    log.info(
        "autoencoder / discriminator lr %.3g (batch %d x %d processes)",
        lr,
        cfg.trainer.batch_size,
        rt.world_size,
    )
    opt_ae = torch.optim.Adam(model.parameters(), lr=lr, betas=cfg.optim.betas)
    opt_d = torch.optim.Adam(disc.parameters(), lr=lr, betas=cfg.optim.betas) if disc is not None else None
    ae = rt.wrap_ddp(model)
    d_net = rt.wrap_ddp(disc) if disc is not None else None
    size = tuple(cfg.model.image_size)
    probes = _Probes(cfg, dataset, indices)

    def step_fn(batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        ae.train()
        x = _resize(rt.to_device(batch[key]), size)
        with rt.autocast():
            xrec, qloss, _ = ae(x)
        xrec = xrec.float()
        rec = (x - xrec).abs().mean()
        nll = cfg.loss.l1_weight * rec
        out = {"rec_l1": rec.item(), "codebook": float(qloss.detach())}
        if lpips is not None:
            with rt.autocast():
                p = lpips(x, xrec).float().mean()
            nll = nll + cfg.loss.perceptual_weight * p
            out["lpips"] = p.item()
        if cfg.loss.ssim_weight > 0:
            s = ssim(x, xrec)
            nll = nll + cfg.loss.ssim_weight * (1 - s)
            out["ssim"] = s.item()
        loss = nll + cfg.loss.codebook_weight * qloss.float()
        gan_on = d_net is not None and step >= cfg.disc.disc_start
        if gan_on:
            d_net.train()  # as the reference: BatchNorm in training mode for both passes
            with rt.autocast():
                g = generator_loss(d_net(xrec).float())
            w = adaptive_weight(nll, g, unwrap(ae).last_layer(), cfg.disc.disc_weight)
            loss = loss + w * cfg.disc.disc_factor * g
            out.update(g_loss=g.item(), d_weight=w.item())
        opt_ae.zero_grad(set_to_none=True)
        loss.backward()
        opt_ae.step()
        out["loss"] = loss.item()
        if gan_on:
            with rt.autocast():
                real = d_net(x).float()
                fake = d_net(xrec.detach()).float()
            d_loss = cfg.disc.disc_factor * hinge_d_loss(real, fake)
            opt_d.zero_grad(set_to_none=True)
            d_loss.backward()
            opt_d.step()
            out.update(d_loss=d_loss.item(), logits_real=real.mean().item(), logits_fake=fake.mean().item())
        return out

    def state_fn() -> dict[str, Any]:
        state = {"model": model.state_dict(), "opt_ae": opt_ae.state_dict()}
        if disc is not None:
            state.update(disc=disc.state_dict(), opt_d=opt_d.state_dict())
        return state

    def load_fn(state: dict[str, Any]) -> None:
        load_state_strict(model, state["model"], f"checkpoint {run.latest_checkpoint} (autoencoder)")
        opt_ae.load_state_dict(state["opt_ae"])
        if disc is not None:
            if "disc" not in state:
                raise CheckpointError(
                    f"{run.latest_checkpoint} has no discriminator; it was trained with --no-disc"
                )
            load_state_strict(disc, state["disc"], f"checkpoint {run.latest_checkpoint} (discriminator)")
            opt_d.load_state_dict(state["opt_d"])

    @torch.no_grad()
    def eval_fn(step: int, epoch: int) -> dict[str, float]:
        model.eval()
        metrics: dict[str, float] = {}
        rows = []
        for name, frames in (("train_object", probes.train), ("other_objects", probes.other)):
            if frames is None:
                continue
            x = _resize(frames.to(rt.device), size)
            with rt.autocast():
                xrec, _, z = model(x)
            xrec = xrec.float().clamp(0, 1)
            metrics[f"probe_l1_{name}"] = (x - xrec).abs().mean().item()
            shown = evenly_spaced(np.arange(len(x)), cfg.n_grid)
            rows += [x[shown], xrec[shown]]
            if name == "train_object" and rt.is_main:
                _write_latent_image(run.image_path("latent", step), x[shown], z.float()[shown])
        metrics["probe_l1"] = metrics["probe_l1_train_object"]
        if rt.is_main:
            _write_grid(run.image_path("reconstruction", step), rows)
        return metrics

    loop = Loop(
        run,
        rt,
        cfg.trainer,
        dataset,
        indices,
        job_config=cfg.model_dump(mode="json"),
        state_fn=state_fn,
        load_fn=load_fn,
        eval_fn=eval_fn,
        eval_every_epochs=None,
        eval_every_steps=cfg.image_every,
        best_key="probe_l1",
    )
    if resume:
        loop.resume()
    t0 = time.time()
    final = loop.run(step_fn, lr_fn=lambda: opt_ae.param_groups[0]["lr"])
    train_lines = [m for m in run.read_metrics() if m.get("kind") == "train"]
    baseline = probes.mean_frame_l1()
    verdict = None
    if final:
        keys = [k for k in ("probe_l1_train_object", "probe_l1_other_objects") if k in final]
        verdict = judge(final, baseline, keys, baseline_name="mean-frame").model_dump(mode="json")
        log.info("verdict: %s", verdict["text"])
    summary = {
        "job": "pretrain",
        "steps": loop.step,
        "epochs": loop.step / loop.steps_per_epoch,
        "frames": len(indices),
        "final_eval": final,
        "best_probe_l1": loop.best,
        "probe_frames": probes.frames,
        "baseline": baseline,
        "verdict": verdict,
        "last_train": train_lines[-1] if train_lines else None,
        "other_objects": probes.other_label or None,
        "wall_s_this_process": time.time() - t0,
        "model": describe(cfg),
    }
    loop.finish(summary)
    return summary


def _to_uint8(x: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) float [0, 1] -> (B, H, W, 3) uint8 (channel order unchanged: stored BGR stays BGR)."""
    return (x.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()


def _write_grid(path: Path, rows: list[torch.Tensor]) -> None:
    """PNG with one row per tensor (ground truth / reconstruction pairs), frames side by side."""
    width = max(r.shape[0] for r in rows)
    lines = []
    for r in rows:
        imgs = list(_to_uint8(r))
        imgs += [np.zeros_like(imgs[0])] * (width - len(imgs))
        lines.append(np.concatenate(imgs, axis=1))
    grid = np.concatenate(lines, axis=0)
    scale = max(1, 128 // rows[0].shape[-2])  # small presets: enlarge so the grid can be looked at
    if scale > 1:
        grid = cv2.resize(grid, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    ok, png = cv2.imencode(".png", grid)
    if not ok:
        raise RuntimeError(f"cv2 could not encode the {grid.shape} grid for {path}")
    # Atomic: the dashboard serves these files while the job runs.
    write_bytes_atomic(path, png.tobytes())


def _write_latent_image(path: Path, x: torch.Tensor, z: torch.Tensor) -> None:
    """Input frames above their latents shown as RGB (first three channels, min-max per channel over the
    batch, nearest-upscaled to the input size), like the paper's Fig. 5."""
    if z.shape[1] < 3:
        z = z.repeat(1, 3, 1, 1)[:, :3]
    z = z[:, :3]
    lo = z.amin(dim=(0, 2, 3), keepdim=True)
    hi = z.amax(dim=(0, 2, 3), keepdim=True)
    zn = (z - lo) / (hi - lo).clamp_min(1e-8)
    # Latent channel 0/1/2 as R/G/B: reverse to BGR for cv2.imwrite.
    zimg = F.interpolate(zn.flip(1), size=x.shape[-2:], mode="nearest")
    _write_grid(path, [x, zimg])
