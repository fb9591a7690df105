"""What `unit-collect bench science` runs at each scale: the data, the schedules, the backbones.

Three scales (pydantic models, so a scale can also be given as a JSON file):

- ``smoke``: the test suite's pipeline check (one object, 3D only, one seed, a few hundred steps):
  too small for any claim beyond "the pipeline learns at all" (UniT-frozen rotation MAE below the
  constant); about 2-3 minutes on one core.
- ``quick``: the paper's protocol at a small size (one pose object, 3D and 6D, UniT, no-VQ and
  cnn-scratch, one seed), about 10 minutes on 2 idle cores.
- ``full``: two pose objects, every backbone, 3 seeds (the issue's targets are judged on this one).

Data settings are the measured ones of docs/science.md: the ``explore`` scenario for pretraining
(presses at varied spots, depths and tilts; 8 % blank frames) and ``hold`` for pose (the object stays on
the gel while its pose wanders over +-90 deg of yaw: every frame another pose), rendered at 120x160.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

ScaleName = Literal["smoke", "quick", "full"]
BenchBackbone = Literal["unit", "no-vq", "cnn-scratch", "resnet34-scratch"]

#: Pretraining data: presses rich in contact (docs/science.md, section 2).
EXPLORE = {
    "contact_fraction": 0.9,
    "press_tilt_deg": 10.0,
    "offset_mm": 6.0,
    "min_depth_mm": 0.3,
    "max_depth_mm": 1.5,
}
#: Pose data: held in contact, pose wandering within each episode.
HOLD = {
    "pose_yaw_deg": 90.0,
    "pose_tilt_deg": 5.0,
    "offset_mm": 2.0,
    "min_depth_mm": 0.4,
    "max_depth_mm": 1.2,
}
RENDER_SIZE = (120, 160)


class DataSpec(BaseModel):
    """One simulated store of the benchmark."""

    model_config = ConfigDict(extra="forbid")

    name: str
    objects: list[str]
    episodes: int = Field(ge=1, description="episodes per object")
    frames: int = Field(ge=1, description="frames per episode")
    motion: Literal["explore", "hold"]
    seed: int = 0

    @property
    def scenario(self) -> dict[str, float]:
        """The ScenarioConfig fields of its motion."""
        return dict(EXPLORE if self.motion == "explore" else HOLD)


class ScienceScale(BaseModel):
    """Sizes and schedules of one benchmark scale."""

    model_config = ConfigDict(extra="forbid")

    name: str
    pretrain: DataSpec = Field(description="the pretraining object (the ball)")
    held_out: DataSpec = Field(description="held-out episodes of the pretraining object (reconstruction)")
    pose: list[DataSpec] = Field(min_length=1, description="one store per downstream pose object")
    unseen: DataSpec | None = Field(None, description="objects outside every other store (reconstruction)")
    pretrain_steps: int = Field(ge=1)
    no_vq: bool = Field(True, description="also pretrain the w/o-VQ ablation")
    backbones: list[BenchBackbone]
    tasks: list[Literal["3d", "6d"]]
    seeds: list[int] = Field(min_length=1)
    head_epochs: int = Field(ge=1, description="epochs of every head (equal head budget)")
    scratch_epochs: int = Field(ge=1, description="epochs of cnn-scratch (the encoder trains too)")
    resnet_epochs: int = Field(ge=1, description="epochs of resnet34-scratch (reduced: its cost per step)")
    recon_frames: int = Field(200, ge=8, description="contact frames scored per reconstruction set")


def _ball(name: str, episodes: int, frames: int, seed: int) -> DataSpec:
    return DataSpec(
        name=name, objects=["ball"], episodes=episodes, frames=frames, motion="explore", seed=seed
    )


SCALES: dict[str, ScienceScale] = {
    "smoke": ScienceScale(
        name="smoke",
        pretrain=_ball("ball", 6, 20, 0),
        held_out=_ball("ball_held_out", 1, 20, 1),
        pose=[DataSpec(name="allen_key", objects=["allen_key"], episodes=10, frames=20, motion="hold")],
        pretrain_steps=200,
        no_vq=False,
        backbones=["unit"],
        tasks=["3d"],
        seeds=[0],
        head_epochs=60,  # 160 training frames: 300 head steps on cached latents (seconds)
        scratch_epochs=1,
        resnet_epochs=1,
        recon_frames=30,
    ),
    "quick": ScienceScale(
        name="quick",
        pretrain=_ball("ball", 20, 60, 0),
        held_out=_ball("ball_held_out", 3, 40, 1),
        pose=[DataSpec(name="allen_key", objects=["allen_key"], episodes=40, frames=40, motion="hold")],
        unseen=DataSpec(
            name="unseen", objects=["nut", "screw", "strawberry"], episodes=2, frames=30, motion="explore"
        ),
        pretrain_steps=1000,
        backbones=["unit", "no-vq", "cnn-scratch"],
        tasks=["3d", "6d"],
        seeds=[0],
        head_epochs=20,  # 1280 training frames: 800 head steps, the full scale's budget
        scratch_epochs=5,  # reduced (the encoder trains too: ~10x the cost per step), said in the table
        resnet_epochs=1,
        recon_frames=120,
    ),
    "full": ScienceScale(
        name="full",
        pretrain=_ball("ball", 80, 60, 0),
        held_out=_ball("ball_held_out", 6, 30, 1),
        pose=[
            DataSpec(name="allen_key", objects=["allen_key"], episodes=80, frames=40, motion="hold"),
            DataSpec(name="usb_plug", objects=["usb_plug"], episodes=80, frames=40, motion="hold"),
        ],
        unseen=DataSpec(
            name="unseen", objects=["nut", "screw", "strawberry"], episodes=10, frames=30, motion="explore"
        ),
        # 8000, not the cpu preset's 2000: measured, unseen objects' reconstruction 1.67x -> 2.20x the mean
        # frame, the frozen heads unchanged (docs/science.md); about 12 of the scale's ~41 minutes.
        pretrain_steps=8000,
        backbones=["unit", "no-vq", "cnn-scratch", "resnet34-scratch"],
        tasks=["3d", "6d"],
        seeds=[0, 1, 2],
        head_epochs=10,
        scratch_epochs=10,
        resnet_epochs=2,
        recon_frames=200,
    ),
}
