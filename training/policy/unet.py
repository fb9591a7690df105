"""ConditionalUnet1D: the 1-D temporal U-Net of Diffusion Policy, conditioned by FiLM.

Input: a noisy action sequence ``(B, T, action_dim)``, the diffusion timestep ``(B,)`` and a global
condition ``(B, cond_dim)`` (observation features of ``n_obs_steps`` frames, flattened). Output: the
predicted noise, same shape as the input. Each residual block gets ``[step embedding, global cond]``
through a small MLP that predicts a per-channel scale and bias (FiLM). With ``T = 16`` and three levels
the time axis goes 16 -> 8 -> 4 and back.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Sequence

import torch
from torch import nn

logger = logging.getLogger(__name__)


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sin/cos embedding of the diffusion timestep: ``(B,)`` -> ``(B, dim)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / (half - 1))
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvNormMish(nn.Sequential):
    """Conv1d (same padding) -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts the first block's output per channel."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = ConvNormMish(c_in, c_out, kernel_size, n_groups)
        self.block2 = ConvNormMish(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # x: (B, c_in, T), cond: (B, cond_dim) -> (B, c_out, T)
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)  # (B, c_out, 1) each
        h = self.block2(scale * h + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """The noise-prediction network of the policy.

    Args:
        action_dim: channels of the denoised sequence.
        global_cond_dim: size of the flattened observation feature.
        down_dims: channels of each level (paper 256/512/1024).
        kernel_size: temporal kernel of every conv (paper 5).
        n_groups: GroupNorm groups (paper 8).
        step_embed_dim: size of the diffusion-step embedding (released configs 128).
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        *,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
    ) -> None:
        super().__init__()
        if not down_dims:
            raise ValueError("down_dims must name at least one level")
        for c in down_dims:
            if c % n_groups:
                raise ValueError(f"every down dim must be divisible by n_groups={n_groups}; got {c}")
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        n_levels = len(down_dims)

        def res(c_in: int, c_out: int) -> FiLMResBlock:
            return FiLMResBlock(c_in, c_out, cond_dim, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(itertools.pairwise(dims)):
            last = i == n_levels - 1
            resample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([res(c_in, c_out), res(c_out, c_out), resample]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up = nn.ModuleList()
        # The up path mirrors levels n-1 .. 1 (as in Diffusion Policy, the first level's output is not
        # used as a skip); each up level takes upsampled + skip channels and doubles the time axis.
        for c_out, c_in in reversed(list(itertools.pairwise(dims[1:]))):
            upsample = nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([res(2 * c_in, c_out), res(c_out, c_out), upsample]))
        self.head = nn.Sequential(
            ConvNormMish(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )
        self.horizon_divisor = 2 ** max(n_levels - 1, 0)
        logger.debug("ConditionalUnet1D: %.2f M parameters", sum(p.numel() for p in self.parameters()) / 1e6)

    def forward(self, x: torch.Tensor, timesteps: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """Predicted noise ``(B, T, action_dim)`` of ``x (B, T, action_dim)`` at ``timesteps (B,)``."""
        if x.shape[1] % self.horizon_divisor:
            raise ValueError(f"horizon {x.shape[1]} must be divisible by {self.horizon_divisor}")
        if timesteps.dim() == 0:
            timesteps = timesteps.expand(x.shape[0])
        cond = torch.cat([self.step_encoder(timesteps), global_cond], dim=-1)
        h = x.transpose(1, 2)  # (B, action_dim, T)
        skips = []
        for level, (res1, res2, downsample) in enumerate(self.down):
            h = res2(res1(h, cond), cond)
            if level > 0:
                skips.append(h)
            h = downsample(h)
        for block in self.mid:
            h = block(h, cond)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, cond), cond))
        return self.head(h).transpose(1, 2)
