"""`unit-collect bench policy`: throughput of the diffusion-policy training step and inference latency.

Per preset, on random batches already on the device shaped like the UniT policy data (one tactile key
as cached 3x16x20 latents, ``n_cameras`` uint8 camera frames, 14-d ``qpos`` and actions):

- ``train_step``: observation encoders + U-Net forward/backward, AdamW and EMA update (steps/s and
  windows/s) -- what a `train policy` step costs once latents are cached;
- ``predict``: one observation -> a DDIM-sampled action sequence (16 steps), the latency a 10 Hz rollout
  must fit (the frozen UniT encoder of the tactile frames is extra: ``unit-collect bench train``).

On CUDA the training step is also measured with bf16 autocast.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from pydantic import BaseModel

from training.bench import time_per_call
from training.config import build_config
from training.policy.config import POLICY_PRESETS, PolicyConfig
from training.policy.ddim import DDIMScheduler
from training.policy.ema import EMA
from training.policy.model import PolicyNet, RangeNormalizer
from training.policy.obs_encoder import ObsEncoder
from training.trainer import resolve_device

logger = logging.getLogger(__name__)

LATENT = (3, 16, 20)
QPOS_DIM = ACTION_DIM = 14


class PolicyBenchRow(BaseModel):
    """One measurement."""

    what: str
    preset: str
    device: str
    amp: bool
    batch_size: int
    n_cameras: int
    steps: int
    per_s: float
    ms: float
    trainable_parameters: int
    torch_threads: int


def bench_policy(
    presets: Sequence[str] = ("tiny", "paper"),
    *,
    device: str = "cpu",
    steps: int = 3,
    batch_size: int | None = None,
    n_cameras: int = 1,
    threads: int | None = None,
) -> list[PolicyBenchRow]:
    """Measure each preset (batch default: 32 tiny / 8 paper on CPU, 64 on GPU); ``threads`` sets
    torch's CPU threads (every row records the count used)."""
    if threads is not None:
        torch.set_num_threads(threads)
    dev = resolve_device(device)
    rows: list[PolicyBenchRow] = []
    for preset in presets:
        rows += _bench_preset(preset, dev, steps=steps, batch_size=batch_size, n_cameras=n_cameras)
    return rows


def _bench_preset(
    preset: str, dev: torch.device, *, steps: int, batch_size: int | None, n_cameras: int
) -> list[PolicyBenchRow]:
    flags = {"data": {"dataset": "-"}, "representation": "-"}
    cfg = build_config(PolicyConfig, preset=preset, presets=POLICY_PRESETS, flags=flags)
    m = cfg.model
    bs = batch_size or (64 if dev.type == "cuda" else 32 if preset == "tiny" else 8)
    cams = [f"cam_{i}" for i in range(n_cameras)]
    obs_encoder = ObsEncoder(
        m,
        tactile_keys=["tactile_left_image"],
        latent_shape=LATENT,
        camera_keys=cams,
        lowdim_dims={"qpos": QPOS_DIM},
    )
    net = PolicyNet(
        m, obs_encoder, {"action": RangeNormalizer(ACTION_DIM), "qpos": RangeNormalizer(QPOS_DIM)}
    )
    net = net.to(dev)
    n_params = sum(p.numel() for p in net.parameters())
    ema = EMA(net, cfg.ema)
    sched = DDIMScheduler(cfg.ddim)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.optim.lr)
    cam_hw = tuple(m.camera_size) if m.camera_size else (224, 224)

    def batch(n: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        obs = {"tactile_left_image": torch.randn(n, m.n_obs_steps, *LATENT, device=dev)}
        for key in cams:
            obs[key] = torch.randint(0, 255, (n, m.n_obs_steps, *cam_hw, 3), dtype=torch.uint8, device=dev)
        obs["qpos"] = torch.rand(n, m.n_obs_steps, QPOS_DIM, device=dev) * 2 - 1
        return obs, torch.rand(n, m.horizon, ACTION_DIM, device=dev) * 2 - 1

    obs, action = batch(bs)
    one_obs, _ = batch(1)
    common = {"preset": preset, "device": dev.type, "n_cameras": n_cameras, "steps": steps}
    common |= {"trainable_parameters": n_params, "torch_threads": torch.get_num_threads()}
    rows = []
    for amp in [False, True] if dev.type == "cuda" else [False]:

        def train_step(amp: bool = amp) -> None:
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
                loss = net(obs, action, sched)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            ema.update(net)

        sec = time_per_call(train_step, steps, dev)
        rows.append(
            PolicyBenchRow(what="train_step", amp=amp, batch_size=bs, per_s=1 / sec, ms=sec * 1e3, **common)
        )
        logger.info("%s train step (%s, amp %s): %.1f ms", preset, dev.type, amp, sec * 1e3)
    net.eval()
    sec = time_per_call(lambda: net.predict(one_obs, sched), steps, dev)
    rows.append(
        PolicyBenchRow(what="predict", amp=False, batch_size=1, per_s=1 / sec, ms=sec * 1e3, **common)
    )
    return rows


def format_rows(rows: Sequence[PolicyBenchRow]) -> str:
    """A plain-text table of :func:`bench_policy` rows."""
    head = ("what", "preset", "device", "amp", "batch", "cams", "per s", "ms")
    lines = ["{:11s} {:6s} {:6s} {:5s} {:>5s} {:>4s} {:>9s} {:>9s}".format(*head)]
    for r in rows:
        lines.append(
            f"{r.what:11s} {r.preset:6s} {r.device:6s} {r.amp!s:5s} {r.batch_size:5d} {r.n_cameras:4d} "
            f"{r.per_s:9.2f} {r.ms:9.1f}"
        )
    return "\n".join(lines)
