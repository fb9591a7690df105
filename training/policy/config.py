"""Typed config of `unit-collect train policy` (torch-free: the dashboard builds its form from it).

Defaults are the UniT policy protocol (``../shared/docs/reference.md`` section 1 "Policy" and the
authors' released configs): horizon 16, 2 observation steps, 8 action steps, ConditionalUnet1D with
down dims 256/512/1024 and kernel 5, DDIM with 75 training / 16 inference steps (squaredcos_cap_v2,
epsilon), EMA, AdamW 1e-4. Resolution order (preset < file < flags < ``--set``) is
:func:`training.config.build_config` with :data:`POLICY_PRESETS`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from training.config import FallbackSplitConfig, HeadOptimConfig, TrainerConfig, Width
from unit_collect.core.conventions import POSE6D_KEY


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class PolicyDataConfig(_Section):
    """Which store keys the policy reads (discovered from the store when left as None)."""

    dataset: Path = Field(..., description="Episode store (directory) to train on.")
    tactile_keys: list[str] | None = Field(
        None, description="Tactile image keys (frozen UniT encoder); None = every 'tactile*image' key."
    )
    camera_keys: list[str] | None = Field(
        None, description="Camera image keys (ResNets trained from scratch); None = every 'cam_*' key."
    )
    lowdim_keys: list[str] | None = Field(
        None,
        description="Low-dimensional observation keys appended to the features; None = 'qpos' when "
        "present, else the action_fallback key when actions are derived from it.",
    )
    action_key: str = Field("action", description="Store key of the actions (N, action_dim).")
    action_fallback: str | None = Field(
        POSE6D_KEY,
        description="When the store has no action_key: the action at frame t is this key at frame t+1 "
        "(the episode's last frame repeats). None = a store without action_key is an error.",
    )


class DDIMConfig(_Section):
    """The DDIM noise scheduler (:mod:`training.policy.ddim`)."""

    num_train_timesteps: int = Field(75, ge=2, le=10000, description="Diffusion steps used in training.")
    num_inference_steps: int = Field(
        16, ge=1, le=10000, description="DDIM steps when sampling (released configs 16; the paper says 24)."
    )
    beta_schedule: Literal["squaredcos_cap_v2", "linear"] = Field(
        "squaredcos_cap_v2", description="Noise schedule of the betas."
    )
    beta_start: float = Field(1e-4, gt=0, lt=1, description="First beta (linear schedule only).")
    beta_end: float = Field(0.02, gt=0, lt=1, description="Last beta (linear schedule only).")
    prediction: Literal["epsilon", "sample"] = Field(
        "epsilon", description="What the U-Net predicts: the added noise (paper) or the clean sample."
    )
    clip_sample: bool = Field(True, description="Clip the predicted clean sample to [-1, 1].")
    eta: float = Field(0.0, ge=0, le=1, description="0 = deterministic DDIM; 1 = DDPM-like noise.")

    @model_validator(mode="after")
    def _inference_fits(self) -> DDIMConfig:
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"num_inference_steps ({self.num_inference_steps}) must not exceed "
                f"num_train_timesteps ({self.num_train_timesteps})"
            )
        return self


class EMAConfig(_Section):
    """EMA of the trainable weights (:mod:`training.policy.ema`); evaluation uses the EMA weights."""

    enabled: bool = Field(True, description="Keep an EMA copy of the weights and evaluate with it.")
    inv_gamma: float = Field(1.0, gt=0, description="Warm-up scale of the decay schedule (steps).")
    power: float = Field(0.75, gt=0, le=1, description="Warm-up exponent of the decay schedule.")
    min_decay: float = Field(0.0, ge=0, le=1, description="Lower bound of the decay.")
    max_decay: float = Field(0.9999, ge=0, le=1, description="Upper bound of the decay.")


class PolicyModelConfig(_Section):
    """Architecture of the diffusion policy (observation encoders + ConditionalUnet1D)."""

    horizon: int = Field(16, ge=1, le=1024, description="Length of each predicted action sequence (frames).")
    n_obs_steps: int = Field(2, ge=1, le=64, description="Observation frames the policy conditions on.")
    n_action_steps: int = Field(8, ge=1, le=1024, description="Actions executed per prediction at rollout.")
    down_dims: list[Width] = Field(
        [256, 512, 1024], min_length=1, max_length=6, description="Channels of the U-Net levels."
    )
    kernel_size: int = Field(5, ge=1, le=31, description="Temporal kernel of the U-Net convs (odd).")
    n_groups: int = Field(8, ge=1, le=64, description="GroupNorm groups in the U-Net.")
    step_embed_dim: int = Field(128, ge=2, le=4096, description="Diffusion-step embedding size (even).")
    input_perturb: float = Field(
        0.1, ge=0.0, le=1.0, description="Extra noise added to the noised input only (DDPM-IP, as released)."
    )
    tactile_channels: list[Width] = Field(
        [128, 256, 512], min_length=1, max_length=6, description="Conv block widths of each tactile head."
    )
    tactile_groups: int = Field(4, ge=1, le=64, description="GroupNorm groups of the tactile head.")
    tactile_se_reduction: int = Field(16, ge=1, le=256, description="Squeeze-excitation reduction.")
    tactile_pool: Literal["avg", "flatten"] = Field(
        "avg",
        description="avg = global average pool before the linear layer (reference.md); flatten = the "
        "released code's flattened last feature map.",
    )
    tactile_embed_dim: int = Field(512, ge=1, le=8192, description="Feature size per tactile key and frame.")
    camera_blocks: list[Width] = Field(
        [3, 4, 6, 3], min_length=1, max_length=6, description="Residual blocks per stage (ResNet34: 3,4,6,3)."
    )
    camera_width: int = Field(64, ge=16, le=512, description="Channels of the first ResNet stage (64).")
    camera_size: tuple[int, int] | None = Field(
        (224, 224), description="(height, width) camera frames are resized to; None = native size."
    )
    camera_imagenet_norm: bool = Field(
        True, description="Standardise camera pixels with ImageNet mean/std (as the released config)."
    )

    @model_validator(mode="after")
    def _check(self) -> PolicyModelConfig:
        if self.n_obs_steps > self.horizon:
            raise ValueError(f"n_obs_steps ({self.n_obs_steps}) must not exceed horizon ({self.horizon})")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps ({self.n_obs_steps - 1 + self.n_action_steps}) must not "
                f"exceed horizon ({self.horizon})"
            )
        divisor = 2 ** (len(self.down_dims) - 1)
        if self.horizon % divisor:
            raise ValueError(f"horizon {self.horizon} must be divisible by {divisor} (2**(len(down_dims)-1))")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        bad = [c for c in self.down_dims if c % self.n_groups]
        if bad:
            raise ValueError(f"down_dims {bad} are not divisible by n_groups={self.n_groups}")
        bad = [c for c in self.tactile_channels if c % self.tactile_groups]
        if bad:
            raise ValueError(f"tactile_channels {bad} not divisible by tactile_groups={self.tactile_groups}")
        if self.step_embed_dim % 2:
            raise ValueError(f"step_embed_dim must be even, got {self.step_embed_dim}")
        if self.camera_width % 16:
            raise ValueError(f"camera_width must be a multiple of 16, got {self.camera_width}")
        return self


class PolicyConfig(_Section):
    """`unit-collect train policy`: diffusion policy on tactile (frozen UniT), camera and low-dim keys."""

    #: Top-level fields a resumed run must keep (see training.config.architecture_changes).
    architecture: ClassVar[tuple[str, ...]] = ("preset", "model", "ddim")
    #: Files a resumed run must keep reading (see training.config.input_changes).
    inputs: ClassVar[tuple[str, ...]] = ("data.dataset", "representation")

    job: Literal["policy"] = Field("policy", description="Job kind (fixed).")
    preset: Literal["paper", "tiny"] = Field("paper", description="Preset the config started from.")
    data: PolicyDataConfig = Field(..., description="The store and which of its keys the policy reads.")
    representation: Path = Field(..., description="Pretraining run directory or checkpoint (frozen encoder).")
    model: PolicyModelConfig = Field(default_factory=PolicyModelConfig, description="Policy architecture.")
    ddim: DDIMConfig = Field(default_factory=DDIMConfig, description="Noise schedule and sampler.")
    ema: EMAConfig = Field(default_factory=EMAConfig, description="EMA of the trainable weights.")
    optim: HeadOptimConfig = Field(default_factory=HeadOptimConfig, description="AdamW and its schedule.")
    split: FallbackSplitConfig = Field(
        default_factory=FallbackSplitConfig, description="Split used when none is saved."
    )
    trainer: TrainerConfig = Field(
        default_factory=lambda: TrainerConfig(epochs=500, batch_size=128), description="The shared loop."
    )
    cache_latents: bool = Field(
        True,
        description="Encode every tactile frame once with the frozen encoder and train on the cached "
        "latents (identical results without augmentation, far faster).",
    )
    eval_every: int = Field(10, ge=1, description="Epochs between held-out evaluations (and after the last).")
    eval_max_samples: int = Field(
        512, ge=1, description="Held-out windows used per evaluation (evenly spaced over the held-out set)."
    )
    eval_seed: int = Field(0, ge=0, description="Seed of the evaluation's sampling noise (repeatable).")


#: Architecture and schedule per preset; 'paper' is the defaults above.
POLICY_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "tiny": {
        "model": {
            # One level: the released U-Net never uses its first level's skip, so with several levels
            # full-resolution detail passes only through down/up-sampling and learns slowly (docs/policy.md).
            "down_dims": [64],
            "step_embed_dim": 16,
            "tactile_channels": [8, 16],
            "tactile_se_reduction": 4,
            "tactile_embed_dim": 16,
            "camera_blocks": [1, 1],
            "camera_width": 16,
            "camera_size": [32, 32],
        },
        # Epsilon prediction needs thousands of steps before it uses the observations at high noise
        # levels; predicting the clean sequence learns the same mapping in a few hundred (docs/policy.md).
        "ddim": {"prediction": "sample"},
        "optim": {"lr": 3e-3, "warmup_steps": 10},
        "trainer": {"batch_size": 32, "steps": 150, "log_every": 10, "checkpoint_every": 100},
        "eval_every": 100,
        "eval_max_samples": 64,
    },
}
