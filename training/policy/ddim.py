"""A DDIM noise scheduler for the diffusion policy (our own; no diffusers).

Facts from the UniT policy configs: 75 training steps, ``squaredcos_cap_v2`` betas, epsilon prediction
(``prediction="sample"``, the clean sequence, is the other Diffusion Policy option),
16 inference steps, predicted clean sample clipped to ``[-1, 1]`` (actions are normalised to that range),
``alpha_bar`` of the step after the last one taken as 1 (``set_alpha_to_one``). Inference timesteps use
"leading" spacing: ``t = k * (T // n)`` for ``k = n-1 .. 0`` (with T = 75, n = 16: 60, 56, ..., 0).

Shapes: samples are ``(B, horizon, action_dim)``; timesteps are ``(B,)`` int64 or a Python int.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import torch

from training.policy.config import DDIMConfig

logger = logging.getLogger(__name__)


def cosine_betas(num_steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Betas of the cosine schedule (Nichol & Dhariwal), capped at ``max_beta``: ``(num_steps,)`` float64."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [
        min(1.0 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
        for i in range(num_steps)
    ]
    return torch.tensor(betas, dtype=torch.float64)


class DDIMScheduler:
    """Forward noising for training and deterministic (eta 0) DDIM sampling for inference."""

    def __init__(self, config: DDIMConfig | None = None) -> None:
        self.config = config or DDIMConfig()
        n = self.config.num_train_timesteps
        if self.config.beta_schedule == "squaredcos_cap_v2":
            betas = cosine_betas(n)
        else:
            betas = torch.linspace(self.config.beta_start, self.config.beta_end, n, dtype=torch.float64)
        self.betas = betas
        self.alphas = 1.0 - betas
        # Kept in float64: the products are computed once and cast where they are used.
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        self.timesteps = self.inference_timesteps(self.config.num_inference_steps)

    @property
    def num_train_timesteps(self) -> int:
        """Number of diffusion steps of training (T)."""
        return self.config.num_train_timesteps

    def inference_timesteps(self, num_inference_steps: int) -> torch.Tensor:
        """The timesteps visited when sampling, descending ("leading" spacing): ``(n,)`` int64."""
        if not 1 <= num_inference_steps <= self.num_train_timesteps:
            raise ValueError(f"num_inference_steps must be in [1, {self.num_train_timesteps}]")
        ratio = self.num_train_timesteps // num_inference_steps
        return (torch.arange(num_inference_steps, dtype=torch.int64) * ratio).flip(0)

    def _alpha_bar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``alpha_bar[t]`` broadcast to ``like``'s shape; ``t < 0`` gives 1 (the clean end)."""
        t = t.to(torch.int64).cpu()
        ab = torch.where(t >= 0, self.alphas_cumprod[t.clamp(min=0)], torch.ones((), dtype=torch.float64))
        ab = ab.to(device=like.device, dtype=like.dtype)
        return ab.reshape(-1, *([1] * (like.dim() - 1)))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise`` for per-sample ``timesteps (B,)``."""
        if timesteps.shape != (x0.shape[0],):
            raise ValueError(f"timesteps must be ({x0.shape[0]},), got {tuple(timesteps.shape)}")
        ab = self._alpha_bar(timesteps, x0)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise

    def training_target(self, x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """What the network learns to output: ``noise`` (epsilon prediction) or ``x0`` (sample)."""
        return noise if self.config.prediction == "epsilon" else x0

    def step(
        self,
        model_output: torch.Tensor,
        t: int,
        sample: torch.Tensor,
        *,
        prev_t: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """One DDIM update from ``t`` to ``prev_t`` (default ``t - T // n``) given the network's output
        (predicted noise, or the predicted clean sample with ``prediction="sample"``)."""
        if prev_t is None:
            prev_t = t - self.num_train_timesteps // self.config.num_inference_steps
        batch = sample.shape[0]
        ab_t = self._alpha_bar(torch.full((batch,), t), sample)
        ab_prev = self._alpha_bar(torch.full((batch,), prev_t), sample)
        if self.config.prediction == "epsilon":
            eps = model_output
            x0 = (sample - (1.0 - ab_t).sqrt() * eps) / ab_t.sqrt()
        else:
            x0 = model_output
            # From the unclipped prediction, as diffusers' DDIM (which Diffusion Policy uses) does.
            eps = (sample - ab_t.sqrt() * x0) / (1.0 - ab_t).sqrt()
        if self.config.clip_sample:
            x0 = x0.clamp(-1.0, 1.0)
        variance = (1.0 - ab_prev) / (1.0 - ab_t) * (1.0 - ab_t / ab_prev)
        std = self.config.eta * variance.clamp(min=0).sqrt()
        direction = (1.0 - ab_prev - std**2).clamp(min=0).sqrt() * eps
        prev = ab_prev.sqrt() * x0 + direction
        if self.config.eta > 0:
            noise = torch.randn(sample.shape, generator=generator, device=sample.device, dtype=sample.dtype)
            prev = prev + std * noise
        return prev

    @torch.no_grad()
    def sample(
        self,
        model: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
        shape: tuple[int, ...],
        *,
        global_cond: torch.Tensor,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ) -> torch.Tensor:
        """Draw ``shape`` samples: start from N(0, I) and denoise with ``model(x, t, global_cond)``."""
        # The chain runs in float32 even under bf16 autocast: 16 small updates would lose precision.
        x = torch.randn(shape, generator=generator, device=device, dtype=torch.float32)
        steps = self.timesteps.tolist()
        for i, t in enumerate(steps):
            prev_t = steps[i + 1] if i + 1 < len(steps) else -1
            t_batch = torch.full((shape[0],), t, dtype=torch.int64, device=device)
            out = model(x, t_batch, global_cond).float()
            x = self.step(out, t, x, prev_t=prev_t, generator=generator)
        return x
