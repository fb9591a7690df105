"""Typed configs of the training jobs (torch-free: the dashboard builds its forms from their JSON schema).

Every job has one top-level model (:class:`PretrainConfig`, :class:`PoseConfig`, :class:`ClassifyConfig`)
built from nested sections. Defaults are the UniT paper's protocol (``../shared/docs/reference.md``,
section 1). A config is resolved in this order, later wins:

1. the preset (``paper`` / ``small`` / ``cpu`` / ``tiny``) of the architecture and schedule, wherever it is
   named (``--preset``, the file's or ``--set``'s ``preset`` field; two different names are an error),
2. a JSON or YAML file (``--config FILE``), a nested mapping shaped like the model,
3. the explicit CLI flags (``--steps``, ``--batch-size``, ...),
4. ``--set section.field=value`` overrides (values parsed as YAML scalars / lists).

The resolved config is saved as ``config.json`` in the run directory and is what a resumed run reloads.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from unit_collect.core.conventions import DEFAULT_SPLIT_SEED, LABEL_KEY, MODEL_INPUT_HW, TACTILE_KEY

Preset = Literal["paper", "small", "tiny", "cpu"]
Device = Literal["auto", "cpu", "cuda"]
PoseTask = Literal["3d", "6d"]
Backbone = Literal["unit", "resnet34-scratch", "cnn-scratch"]

M = TypeVar("M", bound=BaseModel)

#: One Adam/AdamW beta: in [0, 1) (1 would never forget; torch refuses it with a traceback).
Beta = Annotated[float, Field(ge=0.0, lt=1.0)]
#: A channel width / multiplier / layer size of a list field (each item >= 1).
Width = Annotated[int, Field(ge=1, le=8192)]

#: Upper bounds of a schedule (far beyond any real run; they keep the dashboard's forms sane).
MAX_STEPS = 10_000_000
MAX_EPOCHS = 100_000


class ConfigError(ValueError):
    """A config file, preset or ``--set`` override that cannot be applied (the message says which)."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --- model architecture --------------------------------------------------------------------------


class VQGANModelConfig(_Section):
    """The taming-transformers style VQGAN autoencoder of UniT (encoder, quantizer, decoder)."""

    in_channels: int = Field(3, ge=1, le=16, description="Input image channels.")
    image_size: tuple[int, int] = Field(
        MODEL_INPUT_HW, description="Input (height, width) in pixels; frames are bilinearly resized to it."
    )
    ch: int = Field(128, ge=4, le=512, description="Base channel count of encoder and decoder.")
    ch_mult: list[Annotated[int, Field(ge=1, le=64)]] = Field(
        [1, 1, 2, 4],
        min_length=1,
        max_length=6,
        description="Channel multiplier per level; len-1 stride-2 downsamplings (x8 for 4 levels).",
    )
    num_res_blocks: int = Field(
        2, ge=0, le=8, description="Residual blocks per encoder level (+1 in decoder)."
    )
    attn_resolutions: list[int] = Field(
        [16], description="Feature heights (pixels) at which a self-attention block is inserted."
    )
    dropout: float = Field(0.0, ge=0.0, le=0.9, description="Dropout inside residual blocks.")
    norm_groups: int = Field(
        32, ge=1, le=64, description="GroupNorm groups (the paper: 32; tiny uses fewer)."
    )
    z_channels: int = Field(3, ge=1, le=256, description="Channels of the encoder output z.")
    embed_dim: int = Field(3, ge=1, le=256, description="Codebook vector size (channels of the latent).")
    n_embed: int = Field(1024, ge=2, le=65536, description="Number of codebook entries.")
    beta: float = Field(0.25, ge=0.0, le=10.0, description="Commitment weight ('legacy' form).")
    use_vq: bool = Field(
        True, description="False = the paper's 'w/o VQ' ablation: no quantizer and no quant convs."
    )

    @model_validator(mode="after")
    def _check_divisible(self) -> VQGANModelConfig:
        factor = 2 ** (len(self.ch_mult) - 1)
        h, w = self.image_size
        if h % factor or w % factor:
            raise ValueError(
                f"image_size {self.image_size} must be divisible by {factor} (2**(len(ch_mult)-1))"
            )
        if self.ch % self.norm_groups:
            raise ValueError(f"ch={self.ch} must be a multiple of norm_groups={self.norm_groups} (GroupNorm)")
        return self

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of the pre-quantisation latent."""
        factor = 2 ** (len(self.ch_mult) - 1)
        c = self.embed_dim if self.use_vq else self.z_channels
        return (c, self.image_size[0] // factor, self.image_size[1] // factor)


class DiscriminatorConfig(_Section):
    """PatchGAN discriminator and the adversarial term."""

    enabled: bool = Field(True, description="False = the paper's 'w/o discriminator' ablation.")
    n_layers: int = Field(3, ge=1, le=6, description="Strided conv layers of the PatchGAN.")
    ndf: int = Field(64, ge=4, le=512, description="Base channel count of the discriminator.")
    disc_start: int = Field(10000, ge=0, description="Optimiser step from which the GAN terms are on.")
    disc_weight: float = Field(0.8, ge=0.0, le=100.0, description="Multiplier of the adaptive weight.")
    disc_factor: float = Field(1.0, ge=0.0, le=100.0, description="Factor of the GAN terms once started.")


class LossConfig(_Section):
    """Reconstruction losses of pretraining."""

    l1_weight: float = Field(1.0, ge=0.0, description="Weight of the L1 reconstruction term.")
    perceptual_weight: float = Field(
        1.0, ge=0.0, description="Weight of LPIPS; only used when lpips_path is set."
    )
    lpips_path: Path | None = Field(
        None,
        description="Local LPIPS checkpoint (VGG16 features + linear layers, one .pt/.pth state dict). "
        "None = no perceptual term. Nothing is ever downloaded.",
    )
    ssim_weight: float = Field(0.0, ge=0.0, description="Weight of (1 - SSIM); 0 disables it.")
    codebook_weight: float = Field(1.0, ge=0.0, description="Weight of the quantizer's codebook loss.")


# --- optimisation and the shared loop --------------------------------------------------------------


class TrainerConfig(_Section):
    """Settings of the shared training loop (:mod:`training.trainer`), used by every job."""

    seed: int = Field(0, ge=0, description="Seed of python, numpy and torch (data order included).")
    device: Device = Field("auto", description="'auto' picks cuda when available, else cpu.")
    deterministic: bool = Field(True, description="Deterministic kernels (bit-identical CPU reruns).")
    amp: bool = Field(True, description="bf16 autocast on CUDA (ignored on CPU).")
    channels_last: bool = Field(True, description="channels_last memory format on CUDA.")
    batch_size: int = Field(32, ge=1, le=8192, description="Per-process batch size.")
    epochs: int | None = Field(
        None, ge=1, le=MAX_EPOCHS, description="Epochs to train (ignored when steps is set)."
    )
    steps: int | None = Field(
        None, ge=1, le=MAX_STEPS, description="Optimiser steps to train (wins over epochs)."
    )
    num_workers: int = Field(0, ge=0, le=64, description="DataLoader worker processes.")
    log_every: int = Field(10, ge=1, description="Steps between metrics.jsonl lines.")
    checkpoint_every: int = Field(500, ge=1, description="Steps between 'latest' checkpoints.")
    threads: int | None = Field(None, ge=1, le=256, description="torch CPU threads (None = torch default).")

    @model_validator(mode="after")
    def _one_length(self) -> TrainerConfig:
        if self.epochs is None and self.steps is None:
            raise ValueError("set trainer.epochs or trainer.steps")
        return self


class PretrainOptimConfig(_Section):
    """Two Adam optimisers (autoencoder, discriminator), lr scaled by the effective batch."""

    base_lr: float = Field(4.5e-6, gt=0.0, le=1.0, description="lr per sample: lr = base_lr x batch x gpus.")
    betas: tuple[Beta, Beta] = Field((0.5, 0.9), description="Adam betas of both optimisers, each in [0, 1).")
    scale_lr: bool = Field(True, description="Multiply base_lr by batch_size x world size (as the paper).")


class HeadOptimConfig(_Section):
    """AdamW with cosine schedule and warm-up, as the UniT heads."""

    lr: float = Field(1e-4, gt=0.0, le=1.0, description="Peak learning rate.")
    betas: tuple[Beta, Beta] = Field((0.95, 0.999), description="AdamW betas, each in [0, 1).")
    weight_decay: float = Field(1e-6, ge=0.0, le=1.0, description="AdamW weight decay.")
    warmup_steps: int = Field(500, ge=0, description="Linear warm-up steps before the cosine decay.")
    grad_clip: float = Field(1.0, gt=0.0, description="Max global grad norm.")
    encoder_lr_scale: float = Field(
        1.0, ge=0.0, le=10.0, description="lr multiplier of the encoder when fine-tuning."
    )


class HeadConfig(_Section):
    """Conv+GroupNorm+SE head and MLP of the UniT downstream tasks."""

    channels: list[Width] = Field(
        [128, 256, 512], min_length=1, max_length=6, description="Conv block widths (each >= 1)."
    )
    groups: int = Field(4, ge=1, le=64, description="GroupNorm groups in each conv block.")
    se_reduction: int = Field(16, ge=1, le=256, description="Squeeze-excitation reduction ratio.")
    mlp: list[Width] = Field([256, 128], max_length=6, description="Hidden widths of the MLP (each >= 1).")
    dropout: float = Field(0.2, ge=0.0, le=0.9, description="Dropout between MLP layers.")


# --- jobs --------------------------------------------------------------------------------------------


class DataConfig(_Section):
    """Where a job's data comes from."""

    dataset: Path = Field(..., description="Episode store (directory) to train on.")
    image_key: str = Field(TACTILE_KEY, description="Store key of the tactile images.")
    max_frames: int | None = Field(
        None, ge=1, description="Train on only the first N frames (debugging; evaluation keeps all)."
    )
    contact_only: bool | None = Field(
        None,
        description="Use only frames whose 'contact' key is True (frames without contact carry interpolated "
        "poses). None = the job's default: on for pose when the store has a 'contact' key, off for "
        "classification; pretraining always trains on every frame and picks its probe frames among "
        "contact frames. True on a store without 'contact' is an error.",
    )


class PretrainConfig(_Section):
    """`unit-collect train pretrain`: VQGAN representation learning on every frame of a dataset."""

    #: Top-level fields a resumed run must keep (its checkpoint holds weights of this architecture).
    architecture: ClassVar[tuple[str, ...]] = ("preset", "model", "disc")
    #: Files a resumed run must keep reading (see :func:`input_changes`).
    inputs: ClassVar[tuple[str, ...]] = ("data.dataset",)

    job: Literal["pretrain"] = "pretrain"
    preset: Preset = Field("paper", description="Architecture preset the config started from.")
    data: DataConfig
    other_dataset: Path | None = Field(
        None,
        description="Store of other objects for the generalisation grids (Fig. 3); None = other "
        "objects of the same store when it has several.",
    )
    model: VQGANModelConfig = Field(default_factory=VQGANModelConfig)
    disc: DiscriminatorConfig = Field(default_factory=DiscriminatorConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    optim: PretrainOptimConfig = Field(default_factory=PretrainOptimConfig)
    trainer: TrainerConfig = Field(default_factory=lambda: TrainerConfig(epochs=342, batch_size=32))
    image_every: int = Field(1000, ge=1, description="Steps between reconstruction / latent image grids.")
    n_grid: int = Field(4, ge=1, le=16, description="Frames per row of the reconstruction grids.")


class FallbackSplitConfig(_Section):
    """Episode-level split made (in memory, 'unit' mode) when the store has no saved split.

    (Named apart from :class:`unit_collect.core.splits.SplitConfig`, the store's split request.)"""

    val_ratio: float = Field(0.1, ge=0.0, lt=1.0, description="Held-out episode ratio when none is saved.")
    seed: int = Field(DEFAULT_SPLIT_SEED, ge=0, description="Seed of that split (the paper: 42).")


class _HeadJobConfig(_Section):
    architecture: ClassVar[tuple[str, ...]] = ("preset", "backbone", "finetune", "head", "scratch_image_size")
    inputs: ClassVar[tuple[str, ...]] = ("data.dataset", "representation")

    preset: Preset = Field("paper", description="Head/schedule preset the config started from.")
    data: DataConfig
    representation: Path | None = Field(
        None, description="Pretraining run directory or checkpoint (needed for backbone 'unit')."
    )
    backbone: Backbone = Field("unit", description="unit = frozen UniT encoder; others train from scratch.")
    finetune: bool = Field(False, description="Also train the UniT encoder (paper's 'Fine-Tune').")
    scratch_image_size: tuple[int, int] | None = Field(
        None,
        description="Input (height, width) of resnet34-scratch; None = the paper's 128x160. A smaller one "
        "(the UniT preset's input, e.g. 32x40) makes it affordable on a CPU.",
    )
    head: HeadConfig = Field(default_factory=HeadConfig)
    optim: HeadOptimConfig = Field(default_factory=HeadOptimConfig)
    split: FallbackSplitConfig = Field(default_factory=FallbackSplitConfig)
    trainer: TrainerConfig = Field(default_factory=lambda: TrainerConfig(epochs=400, batch_size=128))
    eval_every: int = Field(10, ge=1, description="Epochs between evaluations on the held-out episodes.")
    final_last_n: int = Field(10, ge=1, description="Final metric = mean of the last N evaluations.")

    @model_validator(mode="after")
    def _needs_representation(self) -> _HeadJobConfig:
        if self.backbone == "unit" and self.representation is None:
            raise ValueError("backbone 'unit' needs representation (a pretraining run dir or checkpoint)")
        return self


class PoseConfig(_HeadJobConfig):
    """`unit-collect train pose`: 3D (quaternion) or 6D (xyz + quaternion) pose from tactile images."""

    architecture: ClassVar[tuple[str, ...]] = (*_HeadJobConfig.architecture, "task", "position_unit")

    job: Literal["pose"] = "pose"
    task: PoseTask = Field("3d", description="3d = rotation only; 6d = position and rotation.")
    pose_key: str | None = Field(None, description="Store key of the target; None = 3Dpose / 6Dpose.")
    position_weight: float = Field(
        1000.0, ge=0.0, le=1e9, description="Weight of the position MSE (6d, in position_unit)."
    )
    position_unit: Literal["m", "mm"] = Field(
        "m",
        description="Unit the head predicts positions in (6d): m as the paper; mm keeps a millimetre-scale "
        "motion at a scale AdamW's steps resolve. Metrics are in mm either way.",
    )


class ClassifyConfig(_HeadJobConfig):
    """`unit-collect train classify`: object classification from tactile images."""

    job: Literal["classify"] = "classify"
    label_key: str = Field(LABEL_KEY, description="Store key of int labels; falls back to episode metadata.")
    label_meta: str = Field(
        "object", description="Episode metadata field used as class when the store has no label key."
    )


# --- presets -------------------------------------------------------------------------------------------

#: The small model of the tiny and cpu presets: 32x40 input, one downsampling, still a 3x16x20 latent.
_MODEL_32X40: dict[str, Any] = {
    "ch": 16,
    "norm_groups": 8,
    "ch_mult": [1, 1],
    "num_res_blocks": 1,
    "attn_resolutions": [],
    "image_size": [32, 40],
}

# Architecture and schedule per preset; 'paper' is the defaults of the models above.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {
        "model": {"ch": 64, "ch_mult": [1, 1, 2, 4], "num_res_blocks": 1, "n_embed": 512},
        "disc": {"ndf": 32, "disc_start": 2000},
        "trainer": {"batch_size": 16, "epochs": 50},
    },
    "tiny": {
        "model": {**_MODEL_32X40, "n_embed": 64},
        "disc": {"ndf": 8, "n_layers": 2, "disc_start": 50},
        # A 0.2 M-parameter model learns far faster than the paper's lr per sample allows.
        "optim": {"base_lr": 1e-4},
        "trainer": {"batch_size": 4, "steps": 200, "log_every": 10, "checkpoint_every": 50, "threads": 1},
        "image_every": 100,
    },
    # What learns on a laptop CPU in tens of minutes (measured in docs/science.md): the paper's 3x16x20
    # latent from a 32x40 input, 16 channels, one downsampling, one residual block (59 k parameters);
    # no GAN (started early it wrecks the reconstructions: contact L1 0.90x the mean frame at 600 steps
    # against 1.63x without it); lr 1e-4 x batch 8 = 8e-4 (2e-3 learns slower); 2000 steps.
    "cpu": {
        "model": {**_MODEL_32X40, "n_embed": 1024},
        "disc": {"enabled": False},
        "optim": {"base_lr": 1e-4},
        "trainer": {"batch_size": 8, "steps": 2000, "log_every": 20, "checkpoint_every": 500, "threads": 1},
        "image_every": 500,
    },
}

_TINY_HEAD: dict[str, Any] = {"channels": [16, 32], "groups": 4, "se_reduction": 4, "mlp": [32]}

HEAD_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {"trainer": {"batch_size": 64, "epochs": 100}},
    "tiny": {
        "head": _TINY_HEAD,
        "optim": {"warmup_steps": 10, "lr": 1e-3},
        "trainer": {"batch_size": 16, "epochs": 20, "log_every": 5, "checkpoint_every": 50, "threads": 1},
        "eval_every": 2,
        "final_last_n": 3,
    },
    # The equal head budget of docs/science.md: the tiny head (26.6 k parameters), batch 32, 10 epochs,
    # one evaluation per epoch, final = mean of the last 3.
    "cpu": {
        "head": _TINY_HEAD,
        "optim": {"warmup_steps": 50, "lr": 1e-3},
        "trainer": {"batch_size": 32, "epochs": 10, "log_every": 20, "checkpoint_every": 500, "threads": 1},
        "eval_every": 1,
        "final_last_n": 3,
    },
}

#: Pose presets: the head presets, and for ``cpu`` positions in mm with weight 1 (1 x MSE in mm). The
#: paper's 1000 x MSE in metres weighs a 1 mm error 1e-3 next to a rotation loss of 0.1-0.7 rad: on the
#: simulator's millimetre-scale in-hand motion the position stayed at the constant (0.73 vs 0.74 mm), and
#: so it did with the same weighting in mm; 1 x MSE(mm) learned it (0.43-0.53 mm). The same loss in
#: metres (weight 1e6) does not: AdamW's lr-sized steps are then 1 mm (docs/science.md).
POSE_PRESETS: dict[str, dict[str, Any]] = {
    **HEAD_PRESETS,
    "cpu": {**HEAD_PRESETS["cpu"], "position_unit": "mm", "position_weight": 1.0},
}


# --- resolution helpers ---------------------------------------------------------------------------------


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated recursively by ``update`` (mappings merge, everything else replaces)."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config_file(path: Path) -> dict[str, Any]:
    """A JSON (``.json``) or YAML (anything else) mapping from ``path``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        text = path.read_text()
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(
            f"config file {path} is not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {exc}"
        ) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping, not {type(data).__name__}")
    return data


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["model.ch=64", "trainer.steps=10"]`` -> nested dict; values parsed as YAML scalars/lists."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} must look like section.field=value")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: cannot parse value: {exc}") from None
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with another override of {part!r}")
        node[parts[-1]] = value
    return out


def build_config(
    model: type[M],
    *,
    preset: str | None = None,
    presets: dict[str, dict[str, Any]] | None = None,
    file: Path | None = None,
    flags: dict[str, Any] | None = None,
    overrides: list[str] | None = None,
    base: dict[str, Any] | None = None,
) -> M:
    """Resolve a job config: preset < file < CLI flags < ``--set`` overrides (see module docstring).

    The preset is applied from wherever it is named (``preset`` = the ``--preset`` flag, a ``preset``
    field in the file or in ``--set``), so a config never says one preset and holds another's
    architecture; naming two different presets is a :class:`ConfigError`. None anywhere = ``paper``.
    ``base`` (a saved ``config.json``, when resuming) replaces the preset as the starting point.
    """
    from_file = load_config_file(file) if file is not None else {}
    from_set = parse_overrides(overrides) if overrides else {}
    if base is not None:
        data: dict[str, Any] = deep_merge({}, base)
    else:
        table = PRESETS if presets is None else presets
        named = {
            where: value
            for where, value in (
                ("--preset", preset),
                ("--config", from_file.get("preset")),
                ("--set", from_set.get("preset")),
            )
            if value is not None
        }
        if len(set(named.values())) > 1:
            raise ConfigError(
                "conflicting presets: " + ", ".join(f"{where} {value}" for where, value in named.items())
            )
        chosen = next(iter(named.values()), "paper")
        if chosen not in table:
            raise ConfigError(f"unknown preset {chosen!r}; choose one of {sorted(table)}")
        data = deep_merge(_section_defaults(model), table[chosen])
        if "preset" in model.model_fields:
            data["preset"] = chosen
    data = deep_merge(data, from_file)
    if flags:
        data = deep_merge(data, flags)
    data = deep_merge(data, from_set)
    # A preset (or saved config) that fixes 'steps' must not shadow an explicit --epochs.
    trainer = data.get("trainer", {})
    if flags and "epochs" in flags.get("trainer", {}) and "steps" not in flags.get("trainer", {}):
        trainer["steps"] = None
    return validate_config(model, data)


def _section_defaults(model: type[BaseModel]) -> dict[str, Any]:
    """The job's default sections as mappings (e.g. the trainer's epochs), so a flag that sets one field
    of a section (``--device``) merges into its defaults instead of replacing the whole section."""
    out: dict[str, Any] = {}
    for name, info in model.model_fields.items():
        if info.default_factory is not None:
            value = info.default_factory()
            if isinstance(value, BaseModel):
                out[name] = value.model_dump(mode="json")
    return out


def validate_config(model: type[M], data: dict[str, Any]) -> M:
    """``model.model_validate(data)`` with a readable :class:`ConfigError` listing every bad field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            # A validator's ValueError reads "Value error, <text>": the text is the message.
            msg = err["msg"].removeprefix("Value error, ")
            where = ".".join(str(p) for p in err["loc"])
            lines.append(f"  {where}: {msg}" if where else f"  {msg}")
        raise ConfigError(f"invalid {model.__name__}:\n" + "\n".join(lines)) from None


def architecture_changes(model: type[BaseModel], saved: dict[str, Any], new: BaseModel) -> list[str]:
    """``"field: saved -> new"`` for each leaf of ``model.architecture`` where ``new`` differs from the
    ``saved`` config.json (fields the saved file lacks, from older versions, are not compared)."""
    fresh = new.model_dump(mode="json")
    changes: list[str] = []

    def walk(old: Any, cur: Any, where: str) -> None:
        if isinstance(old, dict) and isinstance(cur, dict):
            for key in old.keys() & cur.keys():
                walk(old[key], cur[key], f"{where}.{key}")
        elif old != cur:
            changes.append(f"{where}: {old} -> {cur}")

    for name in getattr(model, "architecture", ()):
        if name in saved:
            walk(saved[name], fresh.get(name), name)
    return changes


def input_changes(model: type[BaseModel], saved: dict[str, Any], new: BaseModel) -> list[str]:
    """``"field: saved -> new"`` for each of ``model.inputs`` (dotted paths: the dataset, the
    representation) where ``new`` names another file than the ``saved`` config.json. Paths are equal when
    spelled the same or when they resolve to the same place from here."""
    fresh = new.model_dump(mode="json")
    changes: list[str] = []
    for name in getattr(model, "inputs", ()):
        old, cur = saved, fresh
        for part in name.split("."):
            old = old.get(part) if isinstance(old, dict) else None
            cur = cur.get(part) if isinstance(cur, dict) else None
        if old is None or old == cur:
            continue
        if cur is not None and Path(old).resolve() == Path(cur).resolve():
            continue
        changes.append(f"{name}: {old} -> {cur}")
    return changes
