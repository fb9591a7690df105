"""Our DDIM scheduler and EMA against diffusers' (a dev-only dependency): the same numbers, step by step.

diffusers is the library the Diffusion Policy code builds on; ours is written to the same facts (75 steps,
squaredcos_cap_v2 betas, leading spacing, clipped x0, alpha_bar of the final step taken as 1, EMA warm-up
1 - (1 + step / inv_gamma) ** -power). These tests fail if either drifts from the other.
"""

from __future__ import annotations

import pytest
import torch
from diffusers import DDIMScheduler as DiffusersDDIM
from diffusers.training_utils import EMAModel
from torch import nn

from training.policy.config import DDIMConfig, EMAConfig
from training.policy.ddim import DDIMScheduler
from training.policy.ema import EMA


def _pair(**overrides) -> tuple[DDIMScheduler, DiffusersDDIM]:
    cfg = DDIMConfig(**overrides)
    theirs = DiffusersDDIM(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_start=cfg.beta_start,
        beta_end=cfg.beta_end,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type=cfg.prediction,
        timestep_spacing="leading",
    )
    theirs.set_timesteps(cfg.num_inference_steps)
    return DDIMScheduler(cfg), theirs


@pytest.mark.parametrize("schedule", ["squaredcos_cap_v2", "linear"])
def test_schedule_and_timesteps_match(schedule: str) -> None:
    ours, theirs = _pair(beta_schedule=schedule)
    assert torch.allclose(ours.alphas_cumprod.float(), theirs.alphas_cumprod.float(), atol=1e-6)
    assert ours.timesteps.tolist() == theirs.timesteps.tolist()


def test_forward_noising_matches() -> None:
    ours, theirs = _pair()
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(6, 16, 14, generator=gen) * 2 - 1
    noise = torch.randn(6, 16, 14, generator=gen)
    t = torch.tensor([0, 1, 17, 40, 60, 74])
    assert torch.allclose(ours.add_noise(x0, noise, t), theirs.add_noise(x0, noise, t), atol=1e-5)


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_deterministic_sampling_chain_matches(prediction: str) -> None:
    ours, theirs = _pair(prediction=prediction)
    gen = torch.Generator().manual_seed(1)
    weight = torch.randn(14, 14, generator=gen) * 0.3

    def model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        # Any smooth function of (x, t) serves: both chains see the same outputs.
        return torch.tanh(x @ weight) * (1 + t.float().reshape(-1, 1, 1) / 75)

    x_ours = x_theirs = torch.randn(3, 16, 14, generator=gen)
    steps = ours.timesteps.tolist()
    for i, t in enumerate(steps):
        prev_t = steps[i + 1] if i + 1 < len(steps) else -1
        t_batch = torch.full((3,), t)
        x_ours = ours.step(model(x_ours, t_batch), t, x_ours, prev_t=prev_t)
        x_theirs = theirs.step(model(x_theirs, t_batch), t, x_theirs, eta=0.0).prev_sample
        assert torch.allclose(x_ours, x_theirs, atol=1e-4), f"chains part at t={t}"


def test_ema_follows_diffusers_warmup_and_averaging() -> None:
    torch.manual_seed(2)
    live = nn.Sequential(nn.Linear(5, 7), nn.ReLU(), nn.Linear(7, 3))
    cfg = EMAConfig(inv_gamma=1.0, power=0.75, min_decay=0.0, max_decay=0.9999)
    ours = EMA(live, cfg)
    theirs = EMAModel(
        live.parameters(),
        decay=cfg.max_decay,
        min_decay=cfg.min_decay,
        use_ema_warmup=True,
        inv_gamma=cfg.inv_gamma,
        power=cfg.power,
    )
    optimizer = torch.optim.SGD(live.parameters(), lr=0.1)
    for _ in range(40):
        loss = live(torch.randn(8, 5)).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        ours.update(live)
        theirs.step(live.parameters())
    for mine, shadow in zip(ours.averaged.parameters(), theirs.shadow_params, strict=True):
        assert torch.allclose(mine, shadow, atol=1e-6)
    # After 40 updates the average trails the live weights: the test would pass trivially otherwise.
    pairs = zip(ours.averaged.parameters(), live.parameters(), strict=True)
    assert not all(torch.allclose(a, b) for a, b in pairs)
