"""Simulated datasets written offline (not in real time): tests, demos and training smoke runs use them.

::

    from unit_collect.app.sim_dataset import write_sim_dataset
    summary = write_sim_dataset("datasets/sim", objects=["ball", "usb_plug"], episodes=4, frames=12, seed=0)

Each object gets ``episodes`` episodes of ``frames`` frames at ``rate_hz`` (an object named twice gets
twice as many), rendered through the same
renderer as the live simulated sensor, and written with
:meth:`unit_collect.core.store.EpisodeStore.add_episode` (one commit per episode). Keys: ``tactile_image``,
``6Dpose`` (the "measured" pose: the truth plus optional ``pose_noise_mm``/``pose_noise_deg``),
``3Dpose``, ``true_6Dpose``, ``timestamp``, ``pose_valid``, ``shear``, ``label`` (the object's
library class index, :func:`hardware.sim.objects.object_label`, stable across datasets), ``contact``
(bool: the object touches the gel inside the field of view, from the simulator's height map) and
``contact_area_mm2`` (float32, that touching area in mm^2 of gel). Frames without contact (lift-off and
travel between contacts) carry poses interpolated along the travel path: train pose on ``contact``
frames only. ``scenario`` passes :class:`~hardware.sim.scenario.ScenarioConfig` fields to every
episode's scenario (``motion="hold"`` for pose data, ``"explore"`` for pretraining: docs/science.md);
``render_size`` is taxim's resolution (``(120, 160)`` is 4x cheaper than ``(240, 320)`` and plenty for
model inputs up to 64x80; frames are stored at 240x320 either way). Every episode
starts at the first touch of its scenario, so even a 12-frame episode shows contact. The USB plug uses
the ``pose`` motion (held at varying angles and offsets) unless ``motion`` says otherwise; the other
objects use ``random`` (press, slide, twist, roll). Each episode's scenario is seeded from (``seed``,
the episode's index in the store, the object), so a dataset is reproducible for a seed and
``append=True`` with the same seed adds new episodes, never copies of the ones there.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from hardware.sim.objects import object_label
from hardware.sim.render import SimRenderer
from hardware.sim.scenario import Motion, Scenario
from hardware.sim.sensor import default_motion, sim_info
from unit_collect.core import conventions as cv
from unit_collect.core import geometry as geo
from unit_collect.core.store.codecs import ImageCodecName

log = logging.getLogger(__name__)

CONTACT_KEY = cv.CONTACT_KEY  # per-frame bool: the object touches the gel (simulator truth)
CONTACT_AREA_KEY = cv.CONTACT_AREA_KEY  # per-frame float32: the touching area, mm^2 of gel
START_EPOCH = 1_767_225_600.0  # 2026-01-01 UTC: simulated timestamps look like host epoch seconds


class SimDatasetConfig(BaseModel):
    """What :func:`write_sim_dataset` makes."""

    model_config = ConfigDict(extra="forbid")

    objects: list[str] = Field(default_factory=lambda: ["ball"], min_length=1, description="library objects")
    episodes: int = Field(4, ge=1, le=10_000, description="episodes PER OBJECT")
    frames: int = Field(12, ge=1, le=1_000_000, description="frames per episode")
    seed: int = Field(0, ge=0, description="seed of all scenarios")
    rate_hz: float = Field(cv.DEFAULT_RATE_HZ, gt=0.0, le=60.0, description="frame rate")
    motion: Motion | None = Field(None, description="motion for every object (default: pose for usb_plug)")
    pose_noise_mm: float = Field(0.0, ge=0.0, le=10.0, description="mocap noise on 6Dpose position")
    pose_noise_deg: float = Field(0.0, ge=0.0, le=10.0, description="mocap noise on 6Dpose rotation")
    markers: bool = Field(True, description="draw markers and store shear")
    image_codec: ImageCodecName = Field(
        "lossless", description="store image codec: lossless, zstd, lz4 or jpeg"
    )
    append: bool = Field(False, description="add to an existing dataset instead of refusing")
    scenario: dict[str, Any] = Field(
        default_factory=dict, description="ScenarioConfig fields for every episode (e.g. pose_yaw_deg)"
    )
    render_size: tuple[int, int] = Field((240, 320), description="taxim resolution (H, W)")

    @field_validator("objects")
    @classmethod
    def _known(cls, names: list[str]) -> list[str]:
        for name in names:
            object_label(name)  # UnknownObject lists the library
        return names


class SimDatasetSummary(BaseModel):
    """What was written."""

    path: str
    episodes: int
    frames: int
    objects: list[str]
    seconds: float
    taxim_frames: int
    cache_hits: int


def episode_scenario(config: SimDatasetConfig, object_name: str, index: int) -> Scenario:
    """The scenario of the episode that gets store index ``index``: its seed derives from the dataset
    seed, that index and the object, so episodes added by ``append`` (same seed) or an object named twice
    differ from the ones already there; its timeline starts 10 000 s after the previous index's."""
    seed = int(np.random.SeedSequence([config.seed, index, object_label(object_name)]).generate_state(1)[0])
    motion = config.motion or default_motion(object_name)
    return Scenario(
        object_name,
        seed=seed,
        motion=motion,
        start_time=START_EPOCH + 10_000.0 * index,
        **config.scenario,
    )


def _noisy(poses: np.ndarray, config: SimDatasetConfig, rng: np.random.Generator) -> np.ndarray:
    """Poses with simulated mocap noise (metres, radians)."""
    if config.pose_noise_mm == 0.0 and config.pose_noise_deg == 0.0:
        return poses
    n = len(poses)
    offset = np.zeros((n, 7))
    offset[:, :3] = rng.normal(0.0, config.pose_noise_mm * 1e-3, (n, 3))
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = np.deg2rad(rng.normal(0.0, config.pose_noise_deg, n))[:, None] / 2
    offset[:, 3:] = np.concatenate([axis * np.sin(half), np.cos(half)], axis=1)
    return geo.pose_compose(poses, offset)


def write_sim_dataset(
    dataset_dir: str | Path,
    *,
    objects: list[str] | tuple[str, ...] = ("ball",),
    episodes: int = 4,
    frames: int = 12,
    seed: int = 0,
    rate_hz: float = cv.DEFAULT_RATE_HZ,
    renderer: SimRenderer | None = None,
    **options: object,
) -> SimDatasetSummary:
    """Render and store a simulated dataset; ``options`` are further :class:`SimDatasetConfig` fields."""
    from unit_collect.core.store import EpisodeMeta, EpisodeStore

    config = SimDatasetConfig(
        objects=list(objects), episodes=episodes, frames=frames, seed=seed, rate_hz=rate_hz, **options
    )
    renderer = renderer or SimRenderer(markers=config.markers, batch_size=4, render_size=config.render_size)
    t_start = time.perf_counter()
    taxim0, hits0 = renderer.stats["taxim_frames"], renderer.stats["cache_hits"]
    # No fsync per commit: a simulated dataset is regenerated, not irreplaceable (sync costs seconds).
    store = EpisodeStore.create(
        dataset_dir, image_codec=config.image_codec, exist_ok=config.append, durable=False
    )
    written = 0
    with store:
        for name in config.objects:
            label = object_label(name)
            for ep in range(config.episodes):
                index = store.n_episodes  # the store-wide index: appends continue the sequence
                scenario = episode_scenario(config, name, index)
                first_touch, _ = scenario.contact_window(0)
                times = first_touch + np.arange(config.frames) / config.rate_hz
                contact = scenario.contact(times)
                truth = contact.T_sensor_object
                images, shear, area = renderer.render_with_contact(scenario.object, truth, contact.anchor)
                measured = _noisy(truth, config, np.random.default_rng([config.seed, index, label, 1]))
                arrays = {
                    cv.TACTILE_KEY: images,
                    cv.POSE6D_KEY: measured.astype(np.float32),
                    cv.POSE3D_KEY: measured[:, 3:].astype(np.float32),
                    cv.TRUE_POSE6D_KEY: truth.astype(np.float32),
                    cv.TIMESTAMP_KEY: times,
                    cv.POSE_VALID_KEY: np.ones(len(times), bool),
                    cv.LABEL_KEY: np.full(len(times), label, np.int64),
                    CONTACT_KEY: area > 0.0,
                    CONTACT_AREA_KEY: area,
                }
                if config.markers:
                    arrays[cv.SHEAR_KEY] = shear
                info = sim_info(f"sim:{name}", object_name=name)
                meta = EpisodeMeta(
                    object=name,
                    class_label=label,
                    sensor_serial="sim",
                    crop_profile="sim",
                    session=f"sim-dataset seed {config.seed}",
                    camera=info.settings,
                    tags=["sim"],
                    extra={
                        "scenario": scenario.config.model_dump(mode="json"),
                        "generator": "unit_collect.app.sim_dataset.write_sim_dataset",
                        "pose_frame": cv.POSE_FRAME,  # 6Dpose is T_sensor_object, as recorded episodes say
                        "pose_noise_mm": config.pose_noise_mm,
                        "pose_noise_deg": config.pose_noise_deg,
                    },
                )
                store.add_episode(arrays, meta)
                written += 1
                log.info(
                    "sim dataset: %s episode %d/%d (%d frames)", name, ep + 1, config.episodes, config.frames
                )
    seconds = time.perf_counter() - t_start
    return SimDatasetSummary(
        path=str(Path(dataset_dir)),
        episodes=written,
        frames=written * config.frames,
        objects=config.objects,
        seconds=seconds,
        taxim_frames=renderer.stats["taxim_frames"] - taxim0,
        cache_hits=renderer.stats["cache_hits"] - hits0,
    )
