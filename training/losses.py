"""Losses of UniT pretraining: hinge GAN terms, the adaptive GAN weight, LPIPS (local weights), SSIM.

LPIPS is never downloaded. :func:`load_lpips` reads one local file or a directory of files holding the
VGG16 feature weights and the five LPIPS linear layers, in any of these namings:

- torchvision's VGG16: ``features.<i>.weight`` / ``features.<i>.bias``;
- the ``lpips`` / taming full model: ``net.slice<k>.<i>.weight`` / ``...bias``;
- the LPIPS linear layers: ``lin<k>.model.1.weight`` (``lpips``'s ``vgg.pth``) or ``lin<k>.weight``.

So ``torchvision``'s ``vgg16-397923af.pth`` plus ``lpips``'s ``weights/v0.1/vgg.pth`` in one directory
work as they are.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

log = logging.getLogger(__name__)


class LPIPSWeightsError(FileNotFoundError):
    """LPIPS was asked for but its local weights are missing or incomplete (message names the path)."""


# --- GAN terms ---------------------------------------------------------------------------------------


def hinge_d_loss(logits_real: torch.Tensor, logits_fake: torch.Tensor) -> torch.Tensor:
    """Discriminator hinge loss: 0.5 * (mean relu(1 - D(x)) + mean relu(1 + D(x_hat)))."""
    return 0.5 * (F.relu(1.0 - logits_real).mean() + F.relu(1.0 + logits_fake).mean())


def generator_loss(logits_fake: torch.Tensor) -> torch.Tensor:
    """Generator term: -mean D(x_hat)."""
    return -logits_fake.mean()


def adaptive_weight(
    nll: torch.Tensor, g_loss: torch.Tensor, last_layer: torch.Tensor, disc_weight: float
) -> torch.Tensor:
    """||d nll / d W|| / (||d g / d W|| + 1e-4) at the decoder's last conv ``W``, clamped to [0, 1e4],
    times ``disc_weight``; detached (it is a weight, not a loss)."""
    nll_grad = torch.autograd.grad(nll, last_layer, retain_graph=True)[0]
    g_grad = torch.autograd.grad(g_loss, last_layer, retain_graph=True)[0]
    w = torch.norm(nll_grad) / (torch.norm(g_grad) + 1e-4)
    return torch.clamp(w, 0.0, 1e4).detach() * disc_weight


# --- SSIM ----------------------------------------------------------------------------------------------


def ssim(x: torch.Tensor, y: torch.Tensor, *, window: int = 7, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of two (B, C, H, W) images in [0, 1] with a Gaussian window (per channel)."""
    c = x.shape[1]
    coords = torch.arange(window, dtype=x.dtype, device=x.device) - (window - 1) / 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    g = (g / g.sum()).to(x.dtype)
    kernel = (g[:, None] * g[None, :]).expand(c, 1, window, window).contiguous()

    def blur(t: torch.Tensor) -> torch.Tensor:
        return F.conv2d(t, kernel, groups=c)

    c1, c2 = 0.01**2, 0.03**2
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    den = (mx**2 + my**2 + c1) * (sxx + syy + c2)
    return (num / den).mean()


# --- LPIPS ---------------------------------------------------------------------------------------------

# VGG16 'features' layout: (out channels or 'M' for max-pool); LPIPS taps relu1_2..relu5_3.
_VGG16 = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]
_TAPS = (3, 8, 15, 22, 29)  # index of the ReLU after conv1_2, conv2_2, conv3_3, conv4_3, conv5_3
_TAP_CHANNELS = (64, 128, 256, 512, 512)
_SLICE_ENDS = (4, 9, 16, 23, 30)  # lpips 'net.slice<k>' spans features[prev_end:end]


class LPIPS(nn.Module):
    """Learned perceptual distance (VGG16 variant), frozen. Inputs (B, 3, H, W) in [0, 1]."""

    def __init__(self) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for v in _VGG16:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c_in, int(v), 3, padding=1), nn.ReLU(inplace=False)]
                c_in = int(v)
        self.features = nn.Sequential(*layers)
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in _TAP_CHANNELS)
        # The 'scaling layer' of LPIPS: inputs in [-1, 1] are shifted/scaled to ImageNet statistics.
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> LPIPS:
        return super().train(False)

    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        h = ((x * 2 - 1) - self.shift) / self.scale
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in _TAPS:
                out.append(h)
            if i == _TAPS[-1]:
                break
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """(B,) perceptual distance of ``x`` and ``y``."""
        total = x.new_zeros(x.shape[0])
        for lin, fx, fy in zip(self.lins, self._taps(x), self._taps(y), strict=True):
            nx = fx / (fx.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            ny = fy / (fy.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + lin((nx - ny) ** 2).mean(dim=(1, 2, 3))
        return total


def _rename(key: str) -> str | None:
    """Map a weight name of torchvision / lpips / taming to this module's names (None = ignore)."""
    if m := re.fullmatch(r"features\.(\d+)\.(weight|bias)", key):
        return key
    if m := re.fullmatch(r"net\.slice(\d)\.(\d+)\.(weight|bias)", key):
        return f"features.{m.group(2)}.{m.group(3)}"
    if m := re.fullmatch(r"lin(\d)\.(?:model\.1\.)?weight", key):
        return f"lins.{m.group(1)}.weight"
    return None


def load_lpips(path: Path) -> LPIPS:
    """LPIPS with weights from the local file or directory ``path`` (see the module docstring).

    Raises :class:`LPIPSWeightsError` naming ``path`` when it does not exist or lacks weights.
    """
    path = Path(path)
    if not path.exists():
        raise LPIPSWeightsError(
            f"LPIPS weights not found at {path}: put VGG16 + LPIPS linear weights there, or unset "
            "loss.lpips_path to train with L1 (+ SSIM) only. Nothing is downloaded."
        )
    files = sorted(p for p in path.iterdir() if p.suffix in {".pt", ".pth"}) if path.is_dir() else [path]
    model = LPIPS()
    wanted = model.state_dict()
    found: dict[str, torch.Tensor] = {}
    for f in files:
        try:
            state = torch.load(f, map_location="cpu", weights_only=True)
        except Exception as exc:
            # torch's own text is paragraphs of advice (incl. weights_only=False, unsafe here): one line.
            raise LPIPSWeightsError(
                f"cannot read LPIPS weights {f}: not a PyTorch tensor state-dict file ({type(exc).__name__})"
            ) from None
        if not isinstance(state, dict):
            raise LPIPSWeightsError(f"LPIPS weights {f} hold a {type(state).__name__}, not a state dict")
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        for key, value in state.items():
            name = _rename(key)
            if name in wanted and name not in ("shift", "scale"):
                found[name] = value
    missing = sorted(k for k in wanted if k not in found and k not in ("shift", "scale"))
    if missing:
        raise LPIPSWeightsError(
            f"LPIPS weights at {path} are incomplete: {len(missing)} tensors missing (e.g. {missing[:4]})"
        )
    for k in ("shift", "scale"):
        found[k] = wanted[k]
    model.load_state_dict(found, strict=True)
    log.info("loaded LPIPS weights from %s", path)
    return model
