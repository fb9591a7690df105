"""Reconstruction quality of a pretraining run on contact regions, against the mean-frame predictor.

The paper's claim (3) is that UniT reconstructions generalise to objects outside the pretraining set.
Most pixels of a tactile frame are the blank gel, which any model (and the training set's mean frame)
gets nearly right, so the score is taken where the contact is:

- contact frames: frames whose ``contact`` key is True (all frames when the store has no such key);
- contact pixels: pixels of those frames whose largest channel differs from the no-contact
  ``reference`` frame (blank gel, markers at rest, at the model's input size) by more than
  ``threshold`` (8/255 by default: the imprint of a 0.3 mm press changes ~60 grey levels, sensor-free
  resampling noise stays below 8);
- L1 in [0, 1] units at the model's input size, of the model's reconstruction and of the mean frame
  of the pretraining store (``mean_frame``), on the same pixels; ``ratio`` = mean-frame L1 / model L1
  (> 1: the model is better; the issue's target for unseen objects is >= 2).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field

from training.config import PretrainConfig
from training.data import evenly_spaced, open_side, read_images, store_keys
from training.vqgan import VQGAN, load_state_strict, read_checkpoint, resolve_checkpoint
from unit_collect.core import conventions as cv
from unit_collect.core.loader import images_to_chw

#: Default contact-pixel threshold ([0, 1] units, max over channels).
THRESHOLD = 8 / 255


class ReconScore(BaseModel):
    """Reconstruction L1 of one store's contact regions (see the module docstring)."""

    frames: int = Field(description="Contact frames scored.")
    contact_px_fraction: float = Field(description="Share of their pixels in the contact region.")
    l1_contact: float
    l1_contact_meanframe: float
    ratio: float = Field(description="Mean-frame L1 / model L1 on contact pixels (> 1: model better).")
    l1_all: float = Field(description="Model L1 over every pixel of the scored frames.")
    l1_all_meanframe: float


def load_autoencoder(path: Path | str, checkpoint: str = "best") -> tuple[VQGAN, PretrainConfig]:
    """The VQGAN (eval mode, CPU) of a pretraining run directory or checkpoint file, and its config."""
    ckpt = resolve_checkpoint(Path(path), checkpoint)
    state = read_checkpoint(ckpt)
    cfg = PretrainConfig.model_validate(state["config"])
    model = VQGAN(cfg.model)
    load_state_strict(model, state["model"], f"checkpoint {ckpt}")
    return model.eval(), cfg


def store_frames(
    dataset: Path, hw: tuple[int, int], *, max_frames: int, contact_only: bool = True
) -> torch.Tensor:
    """Up to ``max_frames`` frames (evenly spaced) of every active episode of ``dataset`` at ``hw``,
    (N, 3, h, w) float in [0, 1]; only contact frames when ``contact_only`` and the store has the key."""
    keys = [cv.TACTILE_KEY]
    need = [cv.CONTACT_KEY] if contact_only and cv.CONTACT_KEY in store_keys(dataset) else []
    ds = open_side(dataset, keys, side="all", split=None, image_hw=hw, require_true=need)
    chosen = evenly_spaced(np.arange(len(ds)), max_frames)
    return torch.cat(
        [read_images(ds, cv.TACTILE_KEY, chosen[i : i + 256]) for i in range(0, len(chosen), 256)]
    )


def reference_at(reference: np.ndarray, hw: tuple[int, int]) -> torch.Tensor:
    """A uint8 (H, W, 3) no-contact frame as (3, h, w) float at the model's size (the loader's resize)."""
    return torch.from_numpy(images_to_chw(reference[None], hw)[0])


@torch.no_grad()
def reconstruct(model: VQGAN, x: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """The model's reconstructions of ``x`` clamped to [0, 1]."""
    return torch.cat([model(x[i : i + batch])[0].float().clamp(0, 1) for i in range(0, len(x), batch)])


def score(
    x: torch.Tensor,
    recon: torch.Tensor,
    mean_frame: torch.Tensor,
    reference: torch.Tensor,
    *,
    threshold: float = THRESHOLD,
) -> ReconScore:
    """:class:`ReconScore` of reconstructions ``recon`` of frames ``x`` (N, 3, h, w), against
    ``mean_frame`` (3, h, w), on the pixels where ``x`` differs from ``reference`` (3, h, w)."""
    mask = (x - reference[None]).abs().amax(1) > threshold  # (N, h, w)
    e_model = (x - recon).abs().mean(1)
    e_mean = (x - mean_frame[None]).abs().mean(1)
    if not bool(mask.any()):
        raise ValueError("no contact pixel in the scored frames: nothing to score")
    l1_c, l1_cm = float(e_model[mask].mean()), float(e_mean[mask].mean())
    return ReconScore(
        frames=len(x),
        contact_px_fraction=float(mask.float().mean()),
        l1_contact=l1_c,
        l1_contact_meanframe=l1_cm,
        ratio=l1_cm / max(l1_c, 1e-12),
        l1_all=float(e_model.mean()),
        l1_all_meanframe=float(e_mean.mean()),
    )
