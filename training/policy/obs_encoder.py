"""Observation encoders of the diffusion policy: tactile heads, camera ResNets, low-dim pass-through.

Per observation frame the feature is the concatenation, in a fixed key order, of
- for each tactile key: the FROZEN UniT encoder's pre-quantisation latent ``(3, 16, 20)`` (fed
  ``[0, 1]`` pixels, the range it was pretrained on) -> :class:`TactileHead` -> ``tactile_embed_dim``;
- for each camera key (``cam_*``): a ResNet with GroupNorm trained from scratch (:class:`ResNetGN`,
  ResNet34 layout by default) -> global average pool -> ``8 * camera_width`` features;
- the low-dim keys, already normalised to ``[-1, 1]``.
The ``n_obs_steps`` frame features are flattened into the U-Net's global condition.

The frozen encoder is held OUTSIDE the trainable :class:`ObsEncoder` (see :class:`TactileLatents`), so
optimiser, EMA and checkpoints only ever see trainable weights and the encoder cannot drift.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from training.policy.config import PolicyModelConfig
from training.pose_head import SqueezeExcite

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def images_to_unit_float(images: torch.Tensor) -> torch.Tensor:
    """``(..., H, W, 3)`` uint8 -> ``(..., 3, H, W)`` float32 in ``[0, 1]`` (colour order unchanged)."""
    if images.dtype != torch.uint8:
        raise TypeError(f"expected uint8 images, got {images.dtype}")
    return images.movedim(-1, -3).float().div_(255.0)


class TactileLatents(nn.Module):
    """The frozen UniT encoder: uint8 ``(B, H, W, 3)`` frames -> latents ``(B, C, h, w)``, never trained.

    Wraps the module of :func:`training.vqgan.load_encoder` (which resizes to its training size);
    stays in eval mode and without gradients whatever the caller does.
    """

    def __init__(self, encoder: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.encoder.requires_grad_(False)
        self.eval()

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of one latent."""
        return tuple(self.encoder.latent_shape)

    def train(self, mode: bool = True) -> TactileLatents:
        # Frozen: eval mode whatever the surrounding code asks (no dropout/norm statistics drift).
        return super().train(False)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.encoder(images_to_unit_float(images))


class TactileHead(nn.Module):
    """UniT's conv head on a latent: [conv3x3 -> GroupNorm -> LeakyReLU(0.01) -> SE -> MaxPool 2] per
    width, then global average pool (or flatten) and a linear layer: ``(B, C, h, w)`` -> ``(B, embed)``."""

    def __init__(
        self,
        latent_shape: tuple[int, int, int],
        *,
        channels: Sequence[int],
        groups: int,
        se_reduction: int,
        pool: str,
        embed_dim: int,
    ) -> None:
        super().__init__()
        c, h, w = latent_shape
        blocks: list[nn.Module] = []
        for width in channels:
            blocks += [
                nn.Conv2d(c, width, 3, padding=1),
                nn.GroupNorm(groups, width),
                nn.LeakyReLU(0.01),
                SqueezeExcite(width, se_reduction),
                nn.MaxPool2d(2),
            ]
            c, h, w = width, h // 2, w // 2
        if h < 1 or w < 1:
            raise ValueError(f"latent {latent_shape} is too small for {len(channels)} pooling blocks")
        self.trunk = nn.Sequential(*blocks)
        self.pool = pool
        self.proj = nn.Linear(c if pool == "avg" else c * h * w, embed_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.trunk(z)
        h = h.mean(dim=(2, 3)) if self.pool == "avg" else h.flatten(1)
        return self.proj(h)


def _gn(channels: int) -> nn.GroupNorm:
    # Diffusion Policy's BatchNorm -> GroupNorm swap: 16 channels per group (EMA-safe, batch-independent).
    return nn.GroupNorm(max(channels // 16, 1), channels)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with GroupNorm."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = _gn(c_out)
        self.shortcut = (
            nn.Identity()
            if stride == 1 and c_in == c_out
            else nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), _gn(c_out))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        h = self.norm2(self.conv2(h))
        return F.relu(h + self.shortcut(x))


class ResNetGN(nn.Module):
    """A ResNet (basic blocks; ResNet34 = blocks 3,4,6,3 at width 64) with GroupNorm, from scratch.

    ``(B, 3, H, W)`` float -> ``(B, out_dim)`` after global average pooling; ``out_dim = width * 2**(S-1)``.
    """

    def __init__(self, blocks: Sequence[int] = (3, 4, 6, 3), width: int = 64) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False),
            _gn(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages: list[nn.Module] = []
        c_in = width
        for i, n_blocks in enumerate(blocks):
            c_out = width * 2**i
            for j in range(n_blocks):
                stages.append(BasicBlock(c_in, c_out, stride=2 if (j == 0 and i > 0) else 1))
                c_in = c_out
        self.stages = nn.Sequential(*stages)
        self.out_dim = c_in
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x)).mean(dim=(2, 3))


class CameraEncoder(nn.Module):
    """uint8 ``(B, H, W, 3)`` camera frames -> resize -> normalise -> :class:`ResNetGN` -> ``(B, D)``."""

    def __init__(self, cfg: PolicyModelConfig) -> None:
        super().__init__()
        self.size = tuple(cfg.camera_size) if cfg.camera_size is not None else None
        self.imagenet_norm = cfg.camera_imagenet_norm
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.backbone = ResNetGN(cfg.camera_blocks, cfg.camera_width)
        self.out_dim = self.backbone.out_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images_to_unit_float(images)
        if self.size is not None and tuple(x.shape[-2:]) != self.size:
            x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False, antialias=True)
        if self.imagenet_norm:
            x = (x - self.mean) / self.std
        return self.backbone(x)


class ObsEncoder(nn.Module):
    """All trainable observation encoders; ``forward(obs)`` -> global condition ``(B, n_obs * feat)``.

    ``obs`` maps each tactile key to latents ``(B, n_obs, C, h, w)`` (from :class:`TactileLatents`),
    each camera key to uint8 frames ``(B, n_obs, H, W, 3)`` and each low-dim key to normalised
    ``(B, n_obs, D)`` floats.
    """

    def __init__(
        self,
        cfg: PolicyModelConfig,
        *,
        tactile_keys: Sequence[str],
        latent_shape: tuple[int, int, int] | None,
        camera_keys: Sequence[str],
        lowdim_dims: dict[str, int],
    ) -> None:
        super().__init__()
        if tactile_keys and latent_shape is None:
            raise ValueError("tactile keys need the encoder's latent_shape")
        self.tactile_keys = list(tactile_keys)
        self.camera_keys = list(camera_keys)
        self.lowdim_keys = list(lowdim_dims)
        self.tactile = nn.ModuleDict(
            {
                k: TactileHead(
                    latent_shape,
                    channels=cfg.tactile_channels,
                    groups=cfg.tactile_groups,
                    se_reduction=cfg.tactile_se_reduction,
                    pool=cfg.tactile_pool,
                    embed_dim=cfg.tactile_embed_dim,
                )
                for k in self.tactile_keys
            }
        )
        self.cameras = nn.ModuleDict({k: CameraEncoder(cfg) for k in self.camera_keys})
        self.frame_dim = (
            cfg.tactile_embed_dim * len(self.tactile_keys)
            + sum(m.out_dim for m in self.cameras.values())
            + sum(lowdim_dims.values())
        )
        if self.frame_dim == 0:
            raise ValueError("the policy has no observation: no tactile, camera or low-dim key")
        self.n_obs_steps = cfg.n_obs_steps

    @property
    def out_dim(self) -> int:
        """Size of the global condition (all observation frames)."""
        return self.frame_dim * self.n_obs_steps

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        feats = []
        batch = None
        for key in self.tactile_keys:
            z = obs[key]  # (B, T, C, h, w)
            batch = z.shape[0]
            feats.append(self.tactile[key](z.flatten(0, 1)).unflatten(0, z.shape[:2]))
        for key in self.camera_keys:
            img = obs[key]  # (B, T, H, W, 3) uint8
            batch = img.shape[0]
            feats.append(self.cameras[key](img.flatten(0, 1)).unflatten(0, img.shape[:2]))
        for key in self.lowdim_keys:
            feats.append(obs[key])  # (B, T, D)
            batch = obs[key].shape[0]
        return torch.cat(feats, dim=-1).reshape(batch, -1)  # (B, T * frame_dim)
