"""`unit-collect bench train`: training throughput of the pretraining and pose-head steps.

For each preset it times full optimiser steps on random (B, 3, H, W) batches already on the device:

- ``pretrain``: autoencoder + discriminator step with the GAN terms on (the steady state after
  ``disc_start``: generator pass, adaptive weight, hinge discriminator step);
- ``pose_head``: frozen encoder forward + head forward/backward/AdamW (what every step costs when the
  latents are not cached) and ``pose_head_cached``: the head alone on precomputed latents (what the pose
  job does with a frozen encoder).

On CUDA each is measured in fp32 and with bf16 autocast + channels_last. The loader's samples/s
(:func:`unit_collect.core.loader.bench_loader`, a small synthetic store) is reported beside them, so one can
see whether the data path keeps up with the model.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import torch
from pydantic import BaseModel

from training.config import PRESETS, HeadConfig, PretrainConfig, build_config
from training.losses import adaptive_weight, generator_loss, hinge_d_loss
from training.pose_head import PoseHead
from training.trainer import Runtime, resolve_device
from training.vqgan import VQGAN, FrozenEncoder, PatchDiscriminator

log = logging.getLogger(__name__)


class BenchRow(BaseModel):
    """One measurement."""

    what: str
    preset: str
    device: str
    amp: bool
    batch_size: int
    steps: int
    images_per_s: float
    step_ms: float


class TrainBench(BaseModel):
    """What :func:`bench_train` measured."""

    torch_threads: int
    rows: list[BenchRow]
    loader_samples_per_s: float | None = None
    loader_note: str = ""


def time_per_call(fn: Callable[[], None], steps: int, device: torch.device) -> float:
    """Seconds per call of ``fn``: the mean of ``steps`` calls after one warm-up (CUDA synchronised)."""
    fn()  # warm-up (allocations, cudnn autotune)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / steps


def _pretrain_step(cfg: PretrainConfig, rt: Runtime, batch: int) -> Callable[[], None]:
    model = rt.prepare(VQGAN(cfg.model))
    disc = rt.prepare(PatchDiscriminator(cfg.disc, cfg.model.in_channels))
    opt_ae = torch.optim.Adam(model.parameters(), lr=1e-4, betas=(0.5, 0.9))
    opt_d = torch.optim.Adam(disc.parameters(), lr=1e-4, betas=(0.5, 0.9))
    x = rt.to_device(torch.rand(batch, cfg.model.in_channels, *cfg.model.image_size))

    def step() -> None:
        with rt.autocast():
            xrec, qloss, _ = model(x)
        xrec = xrec.float()
        nll = (x - xrec).abs().mean()
        with rt.autocast():
            g = generator_loss(disc(xrec).float())
        w = adaptive_weight(nll, g, model.last_layer(), cfg.disc.disc_weight)
        loss = nll + qloss.float() + w * g
        opt_ae.zero_grad(set_to_none=True)
        loss.backward()
        opt_ae.step()
        with rt.autocast():
            d_loss = hinge_d_loss(disc(x).float(), disc(xrec.detach()).float())
        opt_d.zero_grad(set_to_none=True)
        d_loss.backward()
        opt_d.step()

    return step


def _pose_steps(
    cfg: PretrainConfig, rt: Runtime, batch: int
) -> tuple[Callable[[], None], Callable[[], None]]:
    enc = rt.prepare(FrozenEncoder(cfg.model)).eval()
    head = rt.prepare(PoseHead(cfg.model.latent_shape, 4, HeadConfig()))
    opt = torch.optim.AdamW(head.parameters(), lr=1e-4)
    x = rt.to_device(torch.rand(batch, cfg.model.in_channels, *cfg.model.image_size))
    y = torch.nn.functional.normalize(torch.randn(batch, 4, device=rt.device), dim=1)
    with torch.no_grad(), rt.autocast():
        z_cached = enc(x).float()

    def head_step(z: torch.Tensor) -> None:
        with rt.autocast():
            pred = head(z).float()
        loss = (1 - (torch.nn.functional.normalize(pred, dim=1) * y).sum(1).abs()).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def full() -> None:
        with torch.no_grad(), rt.autocast():
            z = enc(x).float()
        head_step(z)

    return full, lambda: head_step(z_cached)


def bench_train(
    presets: Sequence[str] = ("tiny", "paper"),
    *,
    device: str = "auto",
    steps: int = 3,
    batch_size: int | None = None,
    loader: bool = True,
) -> TrainBench:
    """Images/s of pretraining and pose-head steps for ``presets`` (see the module docstring)."""
    dev = resolve_device(device)
    batch = batch_size or (32 if dev.type == "cuda" else 2)
    rows: list[BenchRow] = []
    for preset in presets:
        cfg = build_config(PretrainConfig, preset=preset, presets=PRESETS, flags={"data": {"dataset": "-"}})
        for amp in (False, True) if dev.type == "cuda" else (False,):
            rt = Runtime(dev, amp=amp, channels_last=amp)
            torch.manual_seed(0)
            full, cached = _pose_steps(cfg, rt, batch)
            for what, fn in (
                ("pretrain", _pretrain_step(cfg, rt, batch)),
                ("pose_head", full),
                ("pose_head_cached", cached),
            ):
                sec = time_per_call(fn, steps, dev)
                rows.append(
                    BenchRow(
                        what=what,
                        preset=preset,
                        device=str(dev),
                        amp=amp,
                        batch_size=batch,
                        steps=steps,
                        images_per_s=batch / sec,
                        step_ms=sec * 1000,
                    )
                )
                log.info("%s %s amp=%s: %.1f images/s", what, preset, amp, batch / sec)
    result = TrainBench(torch_threads=torch.get_num_threads(), rows=rows)
    if loader:
        from unit_collect.core.loader import bench_loader

        lb = bench_loader(None, workers=(0,), batch_size=16, n_batches=6, synthetic_frames=128)
        result.loader_samples_per_s = lb.rows[0].samples_per_s
        result.loader_note = f"bench_loader: synthetic store, {lb.n_samples} frames, batch 16, 0 workers"
    return result


def format_table(result: TrainBench) -> str:
    """The bench result as a plain-text table."""
    lines = [
        f"{'what':18s} {'preset':6s} {'device':6s} {'amp':5s} {'batch':>5s} {'images/s':>10s} {'ms/step':>9s}"
    ]
    for r in result.rows:
        lines.append(
            f"{r.what:18s} {r.preset:6s} {r.device:6s} {r.amp!s:5s} {r.batch_size:5d} {r.images_per_s:10.1f}"
            f" {r.step_ms:9.1f}"
        )
    if result.loader_samples_per_s is not None:
        lines.append(f"loader: {result.loader_samples_per_s:.0f} samples/s ({result.loader_note})")
    lines.append(f"torch threads: {result.torch_threads}")
    return "\n".join(lines)
