"""DDIM scheduler: schedule values, noising, single steps and full deterministic sampling."""

from __future__ import annotations

import math

import pytest
import torch
from pydantic import ValidationError

from training.policy.config import DDIMConfig
from training.policy.ddim import DDIMScheduler


def _alpha_bar(t: float) -> float:
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def test_cosine_schedule_matches_closed_form() -> None:
    sched = DDIMScheduler()
    assert sched.betas.shape == (75,)
    # Uncapped steps: alpha_bar_t is the closed form's ratio to t=0 (the product telescopes).
    for t in (0, 10, 37, 70):
        expected = _alpha_bar((t + 1) / 75) / _alpha_bar(0.0)
        assert sched.alphas_cumprod[t].item() == pytest.approx(expected, rel=1e-9)
    assert torch.all(sched.alphas_cumprod[1:] < sched.alphas_cumprod[:-1])
    assert sched.betas.max().item() == pytest.approx(0.999)  # the last beta hits the cap
    assert sched.alphas_cumprod[-1].item() < 1e-4


def test_linear_schedule_is_linear() -> None:
    sched = DDIMScheduler(DDIMConfig(beta_schedule="linear", num_train_timesteps=10, num_inference_steps=5))
    assert torch.allclose(sched.betas, torch.linspace(1e-4, 0.02, 10, dtype=torch.float64))


def test_inference_timesteps_are_leading_spaced() -> None:
    sched = DDIMScheduler()
    assert sched.timesteps.tolist() == list(range(60, -1, -4))
    assert len(sched.timesteps) == 16


def test_more_inference_than_training_steps_is_refused() -> None:
    with pytest.raises(ValidationError, match="must not exceed"):
        DDIMConfig(num_train_timesteps=10, num_inference_steps=20)


def test_add_noise_interpolates_signal_and_noise() -> None:
    sched = DDIMScheduler()
    x0 = torch.randn(4, 16, 3)
    noise = torch.randn(4, 16, 3)
    t = torch.tensor([0, 20, 50, 74])
    xt = sched.add_noise(x0, noise, t)
    ab = sched.alphas_cumprod[t].float().view(-1, 1, 1)
    assert torch.allclose(xt, ab.sqrt() * x0 + (1 - ab).sqrt() * noise, atol=1e-6)
    assert torch.allclose(sched.add_noise(x0, torch.zeros_like(x0), t), ab.sqrt() * x0, atol=1e-6)
    with pytest.raises(ValueError, match="timesteps must be"):
        sched.add_noise(x0, noise, torch.tensor([1, 2]))


def test_step_with_true_noise_lands_on_the_previous_marginal() -> None:
    sched = DDIMScheduler()
    x0 = torch.rand(2, 16, 3) * 2 - 1  # inside the clip range
    eps = torch.randn(2, 16, 3)
    t, prev_t = 40, 36
    xt = sched.add_noise(x0, eps, torch.full((2,), t))
    prev = sched.step(eps, t, xt, prev_t=prev_t)
    expected = sched.add_noise(x0, eps, torch.full((2,), prev_t))
    assert torch.allclose(prev, expected, atol=1e-5)
    # The last step (prev_t = -1, alpha_bar = 1) returns the clean sample itself.
    x_last = sched.add_noise(x0, eps, torch.zeros(2, dtype=torch.int64))
    assert torch.allclose(sched.step(eps, 0, x_last, prev_t=-1), x0, atol=1e-5)


def test_step_clips_the_predicted_clean_sample() -> None:
    sched = DDIMScheduler()
    xt = torch.full((1, 16, 2), 50.0)
    out = sched.step(torch.zeros_like(xt), 0, xt, prev_t=-1)
    assert out.abs().max().item() == pytest.approx(1.0)


class _Oracle(torch.nn.Module):
    """Predicts the exact noise that separates x from a known clean target."""

    def __init__(self, sched: DDIMScheduler, target: torch.Tensor) -> None:
        super().__init__()
        self.sched, self.target = sched, target

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        ab = self.sched.alphas_cumprod[t].float().view(-1, 1, 1)
        return (x - ab.sqrt() * self.target) / (1 - ab).sqrt()


def test_sampling_is_deterministic_and_reaches_the_target() -> None:
    sched = DDIMScheduler()
    target = torch.rand(3, 16, 5) * 1.6 - 0.8
    cond = torch.zeros(3, 1)
    oracle = _Oracle(sched, target)
    a = sched.sample(oracle, (3, 16, 5), global_cond=cond, generator=torch.Generator().manual_seed(1))
    b = sched.sample(oracle, (3, 16, 5), global_cond=cond, generator=torch.Generator().manual_seed(1))
    assert a.shape == (3, 16, 5)
    assert torch.equal(a, b)
    assert torch.allclose(a, target, atol=1e-4)


def test_sampling_noise_depends_on_the_seed() -> None:
    sched = DDIMScheduler()

    def zero_eps(x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x)

    shape = (2, 16, 4)
    cond = torch.zeros(2, 1)
    a = sched.sample(zero_eps, shape, global_cond=cond, generator=torch.Generator().manual_seed(1))
    b = sched.sample(zero_eps, shape, global_cond=cond, generator=torch.Generator().manual_seed(2))
    assert a.shape == shape
    assert not torch.equal(a, b)


def test_sample_prediction_steps_with_the_predicted_clean_sequence() -> None:
    sched = DDIMScheduler(DDIMConfig(prediction="sample"))
    x0 = torch.rand(2, 16, 3) * 2 - 1
    eps = torch.randn(2, 16, 3)
    xt = sched.add_noise(x0, eps, torch.full((2,), 40))
    prev = sched.step(x0, 40, xt, prev_t=36)  # the network output IS the clean sample here
    assert torch.allclose(prev, sched.add_noise(x0, eps, torch.full((2,), 36)), atol=1e-5)
    assert torch.equal(sched.training_target(x0, eps), x0)
    assert torch.equal(DDIMScheduler().training_target(x0, eps), eps)
