"""The diffusion policy: observation encoders + ConditionalUnet1D + DDIM, with its normalisers.

Training (:meth:`PolicyNet.forward`): normalised action sequences ``(B, horizon, action_dim)`` are noised
at a random timestep and the U-Net, conditioned on the observation features of ``n_obs_steps`` frames,
predicts the noise (epsilon). Inference (:meth:`PolicyNet.predict`): DDIM denoising from Gaussian noise
in 16 steps, then un-normalised. Actions and low-dim observations are mapped per dimension to
``[-1, 1]`` with the training set's min/max (:class:`RangeNormalizer`), as Diffusion Policy does, so
that the scheduler's clip to ``[-1, 1]`` is meaningful.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F
from torch import nn

from training.policy.config import PolicyModelConfig
from training.policy.ddim import DDIMScheduler
from training.policy.obs_encoder import ObsEncoder
from training.policy.unet import ConditionalUnet1D

logger = logging.getLogger(__name__)


class RangeNormalizer(nn.Module):
    """Per-dimension affine map of ``[min, max]`` to ``[-1, 1]`` (constant dimensions map to 0)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))

    @classmethod
    def fit(cls, values: torch.Tensor, eps: float = 1e-4) -> RangeNormalizer:
        """Fit on ``(N, dim)`` values."""
        lo, hi = values.min(dim=0).values.double(), values.max(dim=0).values.double()
        span = hi - lo
        flat = span < eps
        scale = torch.where(flat, torch.ones_like(span), 2.0 / span.clamp(min=eps))
        offset = torch.where(flat, -(lo + hi) / 2, -1.0 - scale * lo)
        norm = cls(values.shape[1])
        norm.scale.copy_(scale.float())
        norm.offset.copy_(offset.float())
        return norm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Undo :meth:`forward`."""
        return (y - self.offset) / self.scale


class PolicyNet(nn.Module):
    """Every trainable part of the policy (what the optimiser, EMA and checkpoints see).

    ``obs`` batches hold, per key, ``(B, n_obs, ...)``: tactile latents, uint8 camera frames, or
    NORMALISED low-dim values; actions are normalised ``(B, horizon, action_dim)``. The normalisers
    (``normalizers["action"]`` and one per low-dim key) travel with the weights in checkpoints.
    """

    def __init__(
        self, cfg: PolicyModelConfig, obs_encoder: ObsEncoder, normalizers: dict[str, RangeNormalizer]
    ) -> None:
        super().__init__()
        if "action" not in normalizers:
            raise ValueError("normalizers must include 'action'")
        self.cfg = cfg
        self.obs_encoder = obs_encoder
        self.normalizers = nn.ModuleDict(normalizers)
        action_dim = int(normalizers["action"].scale.numel())
        self.action_dim = action_dim
        self.unet = ConditionalUnet1D(
            action_dim,
            obs_encoder.out_dim,
            down_dims=cfg.down_dims,
            kernel_size=cfg.kernel_size,
            n_groups=cfg.n_groups,
            step_embed_dim=cfg.step_embed_dim,
        )

    def forward(
        self, obs: dict[str, torch.Tensor], action: torch.Tensor, scheduler: DDIMScheduler
    ) -> torch.Tensor:
        """Training loss of one batch: MSE to the noise (or to the clean actions); global torch RNG."""
        cond = self.obs_encoder(obs)
        noise = torch.randn_like(action)
        # DDPM-IP (released config): perturb only the noise used to build the input, not the target.
        noised_with = (
            noise + self.cfg.input_perturb * torch.randn_like(action) if self.cfg.input_perturb else noise
        )
        t = torch.randint(0, scheduler.num_train_timesteps, (action.shape[0],), device=action.device)
        pred = self.unet(scheduler.add_noise(action, noised_with, t), t, cond)
        return F.mse_loss(pred, scheduler.training_target(action, noise))

    @torch.no_grad()
    def predict(
        self,
        obs: dict[str, torch.Tensor],
        scheduler: DDIMScheduler,
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Normalised action sequences ``(B, horizon, action_dim)`` sampled with DDIM."""
        cond = self.obs_encoder(obs)
        shape = (cond.shape[0], self.cfg.horizon, self.action_dim)
        return scheduler.sample(self.unet, shape, global_cond=cond, generator=generator, device=cond.device)
