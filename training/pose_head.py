"""The UniT downstream head and the backbones that feed it (pose and classification).

:class:`PoseHead` is the paper's decoder head: per width in ``channels`` a block [conv3x3 -> GroupNorm(4)
-> LeakyReLU(0.01) -> squeeze-excitation (reduction 16) -> MaxPool 2], then flatten and an MLP with ReLU
and dropout. On a 3x16x20 latent with widths 128/256/512 and MLP 2048 -> 256 -> 128 -> out it has about
2.08 M parameters.

:class:`HeadModel` puts a backbone in front: the frozen (or fine-tuned) UniT encoder, the same encoder
architecture from scratch (``cnn-scratch``), or a ResNet34 from scratch (``resnet34-scratch``, the paper's
baseline; no ImageNet weights here) whose pooled 512 features go straight into the MLP.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from training.config import HeadConfig


class SqueezeExcite(nn.Module):
    """Channel gate: global average pool -> Linear(c, c/r) -> ReLU -> Linear(c/r, c) -> sigmoid."""

    def __init__(self, channels: int, reduction: int) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.fc = nn.Sequential(
            nn.Linear(channels, hidden, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, channels, bias=False),
            nn.Sigmoid(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.fc(x.mean(dim=(2, 3)))[:, :, None, None]


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, dropout: float) -> nn.Sequential:
    """Linear -> ReLU -> Dropout per hidden width, then a final Linear to ``out_dim``."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU(inplace=True), nn.Dropout(dropout)]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class PoseHead(nn.Module):
    """(B, C, h, w) latent -> (B, out_dim): conv/GN/SE blocks, flatten, MLP."""

    def __init__(self, latent_shape: tuple[int, int, int], out_dim: int, cfg: HeadConfig) -> None:
        super().__init__()
        c, h, w = latent_shape
        blocks: list[nn.Module] = []
        for width in cfg.channels:
            if width % cfg.groups:
                raise ValueError(f"head width {width} is not divisible by groups={cfg.groups}")
            blocks += [
                nn.Conv2d(c, width, 3, padding=1),
                nn.GroupNorm(cfg.groups, width),
                nn.LeakyReLU(0.01),
                SqueezeExcite(width, cfg.se_reduction),
                nn.MaxPool2d(2),
            ]
            c, h, w = width, h // 2, w // 2
        if h < 1 or w < 1:
            raise ValueError(f"latent {latent_shape} is too small for {len(cfg.channels)} pooling blocks")
        self.blocks = nn.Sequential(*blocks)
        self.mlp = mlp(c * h * w, cfg.mlp, out_dim, cfg.dropout)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.blocks(z).flatten(1))


class HeadModel(nn.Module):
    """Backbone + head: (B, 3, H, W) in [0, 1] -> (B, out_dim).

    ``backbone`` maps images to either a latent (B, C, h, w) -> :class:`PoseHead`, or pooled features
    (B, D) -> MLP, told apart by ``latent_shape`` (None for pooled features of size ``feature_dim``).
    """

    def __init__(
        self,
        backbone: nn.Module,
        out_dim: int,
        cfg: HeadConfig,
        *,
        latent_shape: tuple[int, int, int] | None = None,
        feature_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.backbone = backbone
        if latent_shape is not None:
            self.head: nn.Module = PoseHead(latent_shape, out_dim, cfg)
        elif feature_dim is not None:
            self.head = mlp(feature_dim, cfg.mlp, out_dim, cfg.dropout)
        else:
            raise ValueError("HeadModel needs latent_shape or feature_dim")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(x))


def count_trainable(module: nn.Module) -> int:
    """Trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
