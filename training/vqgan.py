"""The UniT VQGAN: CNN encoder, vector quantizer, decoder and PatchGAN discriminator.

Architecture of the taming-transformers VQGAN as configured by UniT (reference.md, section 1): GroupNorm(32,
eps 1e-6) + swish residual blocks, stride-2 convs with (0, 1, 0, 1) padding to downsample, nearest + conv
to upsample, self-attention at the configured feature heights and in the middle, no output activation.
With the paper preset a (B, 3, 128, 160) image in [0, 1] maps to a (B, 3, 16, 20) latent.

Parameter accounting (matches the paper's 25.18 M / 37.15 M): the encoder counts ``encoder`` +
``quant_conv``; the decoder counts ``post_quant_conv`` + ``decoder``; the codebook is reported apart.

:func:`load_encoder` is the public way for downstream jobs (pose, classification, policy) to get the
frozen representation: the pre-quantisation latent ``quant_conv(encoder(x))``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from training.config import DiscriminatorConfig, PretrainConfig, VQGANModelConfig

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable, or made for another architecture."""


def _norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(groups, channels, eps=1e-6, affine=True)


class ResnetBlock(nn.Module):
    """GroupNorm -> swish -> conv3x3, twice, with a 1x1 shortcut when the width changes."""

    def __init__(self, in_ch: int, out_ch: int, dropout: float, groups: int) -> None:
        super().__init__()
        self.norm1 = _norm(in_ch, groups)
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, padding=1)
        self.norm2 = _norm(out_ch, groups)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.shortcut = nn.Conv2d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return self.shortcut(x) + h


class AttnBlock(nn.Module):
    """Single-head spatial self-attention with 1x1 q/k/v/out projections."""

    def __init__(self, ch: int, groups: int) -> None:
        super().__init__()
        self.norm = _norm(ch, groups)
        self.q = nn.Conv2d(ch, ch, 1)
        self.k = nn.Conv2d(ch, ch, 1)
        self.v = nn.Conv2d(ch, ch, 1)
        self.proj_out = nn.Conv2d(ch, ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        y = self.norm(x)
        # (B, C, H, W) -> (B, 1, HW, C) for scaled_dot_product_attention
        q, k, v = (t.reshape(b, 1, c, h * w).transpose(2, 3) for t in (self.q(y), self.k(y), self.v(y)))
        out = F.scaled_dot_product_attention(q, k, v)
        return x + self.proj_out(out.transpose(2, 3).reshape(b, c, h, w))


class Downsample(nn.Module):
    """Stride-2 3x3 conv after asymmetric (0, 1, 0, 1) padding (halves H and W exactly)."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(ch, ch, 3, stride=2, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1)))


class Upsample(nn.Module):
    """Nearest x2 then 3x3 conv."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(ch, ch, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class _Level(nn.Module):
    def __init__(self, blocks: list[nn.Module], attns: list[nn.Module], resample: nn.Module | None) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.attns = nn.ModuleList(attns)
        self.resample = resample if resample is not None else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x)
            if self.attns:
                x = self.attns[i](x)
        return self.resample(x)


class _Mid(nn.Module):
    def __init__(self, ch: int, dropout: float, groups: int) -> None:
        super().__init__()
        self.block_1 = ResnetBlock(ch, ch, dropout, groups)
        self.attn_1 = AttnBlock(ch, groups)
        self.block_2 = ResnetBlock(ch, ch, dropout, groups)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block_2(self.attn_1(self.block_1(x)))


class Encoder(nn.Module):
    """(B, in_channels, H, W) -> (B, z_channels, H / 2**(L-1), W / 2**(L-1))."""

    def __init__(self, cfg: VQGANModelConfig) -> None:
        super().__init__()
        mults = [1, *cfg.ch_mult]
        res = cfg.image_size[0]
        self.conv_in = nn.Conv2d(cfg.in_channels, cfg.ch, 3, padding=1)
        levels = []
        for i, mult in enumerate(cfg.ch_mult):
            c_in, c_out = cfg.ch * mults[i], cfg.ch * mult
            g = cfg.norm_groups
            blocks = [
                ResnetBlock(c_in if j == 0 else c_out, c_out, cfg.dropout, g)
                for j in range(cfg.num_res_blocks)
            ]
            attns = [AttnBlock(c_out, g) for _ in blocks] if res in cfg.attn_resolutions else []
            last = i == len(cfg.ch_mult) - 1
            levels.append(_Level(blocks, attns, None if last else Downsample(c_out)))
            if not last:
                res //= 2
        self.down = nn.ModuleList(levels)
        top = cfg.ch * cfg.ch_mult[-1]
        self.mid = _Mid(top, cfg.dropout, cfg.norm_groups)
        self.norm_out = _norm(top, cfg.norm_groups)
        self.conv_out = nn.Conv2d(top, cfg.z_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x)
        for level in self.down:
            h = level(h)
        return self.conv_out(F.silu(self.norm_out(self.mid(h))))


class Decoder(nn.Module):
    """(B, z_channels, h, w) -> (B, in_channels, h * 2**(L-1), w * 2**(L-1)); no output activation."""

    def __init__(self, cfg: VQGANModelConfig) -> None:
        super().__init__()
        top = cfg.ch * cfg.ch_mult[-1]
        res = cfg.image_size[0] // 2 ** (len(cfg.ch_mult) - 1)
        self.conv_in = nn.Conv2d(cfg.z_channels, top, 3, padding=1)
        self.mid = _Mid(top, cfg.dropout, cfg.norm_groups)
        levels = []
        c_in = top
        for i in reversed(range(len(cfg.ch_mult))):
            c_out = cfg.ch * cfg.ch_mult[i]
            blocks = []
            for _ in range(cfg.num_res_blocks + 1):
                blocks.append(ResnetBlock(c_in, c_out, cfg.dropout, cfg.norm_groups))
                c_in = c_out
            attns = [AttnBlock(c_out, cfg.norm_groups) for _ in blocks] if res in cfg.attn_resolutions else []
            levels.append(_Level(blocks, attns, Upsample(c_out) if i != 0 else None))
            if i != 0:
                res *= 2
        self.up = nn.ModuleList(levels)  # lowest resolution first
        self.norm_out = _norm(c_in, cfg.norm_groups)
        self.conv_out = nn.Conv2d(c_in, cfg.in_channels, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(z))
        for level in self.up:
            h = level(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class VectorQuantizer(nn.Module):
    """Nearest-codebook quantisation with straight-through gradients ('legacy' beta placement)."""

    def __init__(self, n_embed: int, embed_dim: int, beta: float) -> None:
        super().__init__()
        self.beta = beta
        self.embedding = nn.Embedding(n_embed, embed_dim)
        nn.init.uniform_(self.embedding.weight, -1.0 / n_embed, 1.0 / n_embed)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, C, h, w) -> (quantised z, codebook loss, indices (B, h, w))."""
        b, c, h, w = z.shape
        flat = z.permute(0, 2, 3, 1).reshape(-1, c).float()
        codebook = self.embedding.weight.float()
        dist = flat.pow(2).sum(1, keepdim=True) - 2 * flat @ codebook.t() + codebook.pow(2).sum(1)[None]
        idx = dist.argmin(1)
        zq = codebook[idx].view(b, h, w, c).permute(0, 3, 1, 2).to(z.dtype)
        # legacy form: ||sg(z) - e||^2 + beta * ||z - sg(e)||^2  (beta multiplies the codebook term)
        loss = F.mse_loss(zq.detach(), z) + self.beta * F.mse_loss(zq, z.detach())
        zq = z + (zq - z).detach()
        return zq, loss, idx.view(b, h, w)


class VQGAN(nn.Module):
    """UniT's autoencoder. ``use_vq=False`` drops the quantizer and both quant convs (the ablation)."""

    def __init__(self, cfg: VQGANModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        if cfg.use_vq:
            self.quant_conv = nn.Conv2d(cfg.z_channels, cfg.embed_dim, 1)
            self.quantize = VectorQuantizer(cfg.n_embed, cfg.embed_dim, cfg.beta)
            self.post_quant_conv = nn.Conv2d(cfg.embed_dim, cfg.z_channels, 1)

    def encode_pre_quant(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] -> the pre-quantisation latent (B, embed_dim, h, w)."""
        h = self.encoder(x)
        return self.quant_conv(h) if self.cfg.use_vq else h

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) -> (reconstruction, codebook loss (0 without VQ), pre-quant latent)."""
        h = self.encode_pre_quant(x)
        if self.cfg.use_vq:
            zq, qloss, _ = self.quantize(h)
            return self.decoder(self.post_quant_conv(zq)), qloss, h
        return self.decoder(h), h.new_zeros(()), h

    def last_layer(self) -> torch.Tensor:
        """The decoder's last conv weight (where the adaptive GAN weight is measured)."""
        return self.decoder.conv_out.weight

    def parameter_counts(self) -> dict[str, int]:
        """Encoder (+ quant_conv), decoder (+ post_quant_conv) and codebook parameter counts."""
        enc = _count(self.encoder) + (_count(self.quant_conv) if self.cfg.use_vq else 0)
        dec = _count(self.decoder) + (_count(self.post_quant_conv) if self.cfg.use_vq else 0)
        quant = _count(self.quantize) if self.cfg.use_vq else 0
        return {"encoder": enc, "decoder": dec, "quantizer": quant, "autoencoder": enc + dec + quant}


class PatchDiscriminator(nn.Module):
    """PatchGAN (pix2pix NLayerDiscriminator): BatchNorm, LeakyReLU 0.2, N(0, 0.02) init."""

    def __init__(self, cfg: DiscriminatorConfig, in_channels: int = 3) -> None:
        super().__init__()
        ndf = cfg.ndf
        layers: list[nn.Module] = [nn.Conv2d(in_channels, ndf, 4, 2, 1), nn.LeakyReLU(0.2, True)]
        mult = 1
        for n in range(1, cfg.n_layers + 1):
            prev, mult = mult, min(2**n, 8)
            stride = 2 if n < cfg.n_layers else 1
            layers += [
                nn.Conv2d(ndf * prev, ndf * mult, 4, stride, 1, bias=False),
                nn.BatchNorm2d(ndf * mult),
                nn.LeakyReLU(0.2, True),
            ]
        layers.append(nn.Conv2d(ndf * mult, 1, 4, 1, 1))
        self.main = nn.Sequential(*layers)
        self.apply(_init_disc)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> patch logits (B, 1, h', w')."""
        return self.main(x)


def _init_disc(m: nn.Module) -> None:
    if isinstance(m, nn.Conv2d):
        nn.init.normal_(m.weight, 0.0, 0.02)
    elif isinstance(m, nn.BatchNorm2d):
        nn.init.normal_(m.weight, 1.0, 0.02)
        nn.init.zeros_(m.bias)


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def describe(cfg: PretrainConfig) -> dict:
    """Parameter counts and latent shape of a pretraining config, built on the meta device (no memory)."""
    with torch.device("meta"):
        model = VQGAN(cfg.model)
        disc = PatchDiscriminator(cfg.disc, cfg.model.in_channels)
    counts = model.parameter_counts()
    counts["discriminator"] = _count(disc)
    return {
        "preset": cfg.preset,
        "use_vq": cfg.model.use_vq,
        "input_shape": [cfg.model.in_channels, *cfg.model.image_size],
        "latent_shape": list(cfg.model.latent_shape),
        "parameters": counts,
        "parameters_millions": {k: round(v / 1e6, 2) for k, v in counts.items()},
    }


# --- frozen encoder for downstream jobs -----------------------------------------------------------------


class FrozenEncoder(nn.Module):
    """Encoder (+ quant_conv) of a trained VQGAN: (B, 3, H, W) in [0, 1] -> pre-quant latent (B, C, h, w).

    Frozen by default (``requires_grad=False``, eval mode kept by :meth:`train`); call
    :meth:`unfreeze` to fine-tune it.
    """

    def __init__(self, cfg: VQGANModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.quant_conv = nn.Conv2d(cfg.z_channels, cfg.embed_dim, 1) if cfg.use_vq else nn.Identity()
        self.frozen = True
        self.requires_grad_(False)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of the output."""
        return self.cfg.latent_shape

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) the encoder was trained on; inputs of another size are resized bilinearly."""
        return self.cfg.image_size

    def unfreeze(self) -> FrozenEncoder:
        """Make the encoder trainable (fine-tuning)."""
        self.frozen = False
        self.requires_grad_(True)
        return self.train(self.training)

    def train(self, mode: bool = True) -> FrozenEncoder:
        # A frozen encoder stays in eval mode even when the surrounding model trains.
        return super().train(mode and not self.frozen)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[-2:]) != tuple(self.cfg.image_size):
            x = F.interpolate(x, size=self.cfg.image_size, mode="bilinear", align_corners=False)
        return self.quant_conv(self.encoder(x))


def resolve_checkpoint(path: Path, name: str = "best") -> Path:
    """A checkpoint file from a run directory (``checkpoints/<name>.pt``, else ``latest.pt``) or a file."""
    path = Path(path)
    if path.is_dir():
        for candidate in (path / "checkpoints" / f"{name}.pt", path / "checkpoints" / "latest.pt"):
            if candidate.is_file():
                return candidate
        raise CheckpointError(f"{path} is a directory without checkpoints/{name}.pt or checkpoints/latest.pt")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    return path


def read_checkpoint(path: Path) -> dict:
    """Load a checkpoint dict (CPU tensors) with a clear error when it is not one of ours."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise CheckpointError(f"{path} is not a UniT Collect checkpoint (no 'model'/'config' entries)")
    return state


def load_state_strict(module: nn.Module, state: dict[str, torch.Tensor], what: str) -> None:
    """``load_state_dict(strict=True)`` with the mismatches spelled out instead of a partial load."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in own.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})")
        if shapes:
            parts.append(f"{len(shapes)} with another shape (e.g. {shapes[:2]})")
        raise CheckpointError(f"{what} does not match the architecture: " + "; ".join(parts))
    module.load_state_dict(state, strict=True)


def load_encoder(path: Path | str, *, device: str | torch.device = "cpu") -> FrozenEncoder:
    """The frozen UniT encoder of a pretraining run dir or checkpoint file.

    Returns a module mapping (B, 3, H, W) float in [0, 1] (same colour order as the training frames; other
    sizes are resized to the training size) to the pre-quantisation latent (B, C, h, w), 3x16x20 for the
    paper preset. Raises :class:`CheckpointError` for a missing file or a checkpoint of another job or
    architecture.
    """
    ckpt = resolve_checkpoint(Path(path))
    state = read_checkpoint(ckpt)
    if state["config"].get("job") != "pretrain":
        raise CheckpointError(f"{ckpt} is a {state['config'].get('job')!r} checkpoint, not a pretraining one")
    cfg = PretrainConfig.model_validate(state["config"])
    enc = FrozenEncoder(cfg.model)
    prefix = ("encoder.", "quant_conv.") if cfg.model.use_vq else ("encoder.",)
    sub = {k: v for k, v in state["model"].items() if k.startswith(prefix)}
    load_state_strict(enc, sub, f"checkpoint {ckpt}")
    log.info("loaded UniT encoder from %s (latent %s)", ckpt, cfg.model.latent_shape)
    return enc.to(device).eval()
