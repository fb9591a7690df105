"""Exponential moving average of a module's weights, with Diffusion Policy's warm-up schedule.

``decay(step) = 1 - (1 + step / inv_gamma) ** -power`` clamped to ``[min_decay, max_decay]`` (released
configs: inv_gamma 1, power 0.75, max 0.9999): early steps follow the live weights closely, later steps
average over thousands of updates. Buffers (e.g. normaliser statistics) are copied, not averaged.
"""

from __future__ import annotations

import copy
import logging

import torch
from torch import nn

from training.policy.config import EMAConfig

logger = logging.getLogger(__name__)


class EMA:
    """Holds ``averaged``, a frozen copy of ``model`` that :meth:`update` moves towards ``model``."""

    def __init__(self, model: nn.Module, config: EMAConfig | None = None) -> None:
        self.config = config or EMAConfig()
        self.averaged = copy.deepcopy(model).eval()
        self.averaged.requires_grad_(False)
        self.step = 0

    def decay(self) -> float:
        """Decay used by the next update."""
        c = self.config
        value = 1.0 - (1.0 + self.step / c.inv_gamma) ** -c.power
        return min(max(value, c.min_decay), c.max_decay)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """``averaged = d * averaged + (1 - d) * model`` for trainable floats; copy everything else."""
        d = self.decay()
        live = dict(model.named_parameters())
        for name, p_avg in self.averaged.named_parameters():
            p = live[name]
            if p.requires_grad and p.is_floating_point():
                p_avg.lerp_(p.detach(), 1.0 - d)
            else:
                p_avg.copy_(p.detach())
        live_buffers = dict(model.named_buffers())
        for name, b_avg in self.averaged.named_buffers():
            b_avg.copy_(live_buffers[name])
        self.step += 1

    def state_dict(self) -> dict:
        """Weights and step, for checkpoints."""
        return {"step": self.step, "averaged": self.averaged.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (strict: a different architecture is an error)."""
        self.averaged.load_state_dict(state["averaged"], strict=True)
        self.step = int(state["step"])
