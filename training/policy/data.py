"""Policy data: which store keys are observations and actions, and the training windows over episodes.

Key discovery (:func:`discover_keys`), unless the config names the keys:
- tactile keys: every key matching ``tactile*image`` (``tactile_image``, ``tactile_left_image``, ...);
- camera keys: every key starting with ``cam_``;
- actions: ``action`` when the store has it (the UniT policy layout: ``qpos`` (N, 14), ``action``
  (N, 14)); otherwise, for our recording stores, the action at frame t is the ``action_fallback`` key
  (default ``6Dpose``) at frame t + 1 (the last frame of an episode repeats), i.e. "where the object
  goes next", and that key at frame t is also a low-dim observation;
- low-dim keys: ``qpos`` when present, else the fallback key when actions are derived from it.

Windows come from :class:`unit_collect.core.loader.TactileDataset` (Diffusion Policy's sequence sampler:
``horizon`` consecutive frames of one episode, reaching ``n_obs_steps - 1`` frames before and
``n_action_steps - 1`` after it with edge frames repeated; trims, deleted/rejected episodes and invalid
poses honoured). Observations are the first ``n_obs_steps`` frames of a window, actions all of them.
"""

from __future__ import annotations

import fnmatch
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from training.data import DataError
from training.policy.config import PolicyDataConfig
from unit_collect.core.conventions import is_colour_image
from unit_collect.core.loader import PerProcessStore, TactileDataset
from unit_collect.core.store import EpisodeStore

logger = logging.getLogger(__name__)

TACTILE_PATTERN = "*tactile*image"
CAMERA_PREFIX = "cam_"
QPOS_KEY = "qpos"


class PolicyDataError(DataError):
    """The store cannot feed the policy as configured (the message lists the keys it has)."""


@dataclass(frozen=True)
class PolicyKeys:
    """The store keys the policy uses. ``action_from`` is set when actions are derived (next frame)."""

    tactile: list[str]
    camera: list[str]
    lowdim: list[str]
    action: str
    action_from: str | None = None


def _describe(store_keys: dict[str, tuple[tuple[int, ...], str]]) -> str:
    return ", ".join(f"{k} {shape} {dtype}" for k, (shape, dtype) in sorted(store_keys.items())) or "none"


def discover_keys(store_keys: dict[str, tuple[tuple[int, ...], str]], cfg: PolicyDataConfig) -> PolicyKeys:
    """Resolve the policy's keys from ``{key: (frame_shape, dtype)}`` of a store (see module docstring).

    Raises :class:`PolicyDataError` naming every key present when something needed is missing.
    """
    present = _describe(store_keys)

    def need(keys: Sequence[str], what: str) -> None:
        missing = [k for k in keys if k not in store_keys]
        if missing:
            raise PolicyDataError(f"{what} {missing} not in the store; keys present: {present}")

    images = [k for k, (shape, dtype) in store_keys.items() if is_colour_image(shape, dtype)]
    tactile = (
        cfg.tactile_keys
        if cfg.tactile_keys is not None
        else sorted(k for k in images if fnmatch.fnmatch(k, TACTILE_PATTERN))
    )
    camera = (
        cfg.camera_keys
        if cfg.camera_keys is not None
        else sorted(k for k in images if k.startswith(CAMERA_PREFIX))
    )
    need(tactile, "tactile keys")
    need(camera, "camera keys")
    not_images = [k for k in [*tactile, *camera] if k not in images]
    if not_images:
        raise PolicyDataError(
            f"tactile/camera keys {not_images} do not hold (H, W, 3) uint8 images per frame; "
            f"image keys of this store: {', '.join(images) or 'none'} (keys present: {present})"
        )

    action_from = None
    if cfg.action_key in store_keys:
        action = cfg.action_key
    elif cfg.action_fallback is not None and cfg.action_fallback in store_keys:
        action, action_from = cfg.action_fallback, cfg.action_fallback
        logger.info("no %r key: actions are %r at the next frame", cfg.action_key, action_from)
    else:
        fallback = f" nor the fallback {cfg.action_fallback!r}" if cfg.action_fallback else ""
        raise PolicyDataError(
            f"the store has no action key {cfg.action_key!r}{fallback}; keys present: {present}. "
            "Set data.action_key (or data.action_fallback) to the key holding the actions."
        )
    if cfg.lowdim_keys is not None:
        lowdim = list(cfg.lowdim_keys)
    elif QPOS_KEY in store_keys:
        lowdim = [QPOS_KEY]
    else:
        lowdim = [action_from] if action_from else []
    need(lowdim, "low-dim keys")
    for key in [*lowdim, action]:
        shape, dtype = store_keys[key]
        if len(shape) != 1 or dtype in ("uint8", "bool"):
            raise PolicyDataError(f"{key!r} must be a float vector per frame, got {shape} {dtype}")
    if action in lowdim and action_from is None:
        raise PolicyDataError(f"{action!r} cannot be both the action and a low-dim observation")
    if not (tactile or camera or lowdim):
        raise PolicyDataError(
            f"the policy has no observation key (tactile, cam_* or low-dim); keys: {present}"
        )
    return PolicyKeys(
        tactile=list(tactile), camera=list(camera), lowdim=lowdim, action=action, action_from=action_from
    )


def window_frames(windows: TactileDataset) -> np.ndarray:
    """Global frame indices ``(n_windows, horizon)`` of every window of a loader dataset (edge-padded)."""
    if len(windows) == 0:
        return np.zeros((0, windows.horizon or 1), dtype=np.int64)
    return np.stack([windows.frame_indices(i) for i in range(len(windows))]).astype(np.int64)


def episode_ranges(store: EpisodeStore, episodes: Sequence[int]) -> list[tuple[int, int]]:
    """Global ``[lo, hi)`` frames of each episode as readers see it (its trim range)."""
    return [(sl.start, sl.stop) for sl in (store.episode_slice(ep) for ep in episodes)]


def next_frame_index(ranges: Sequence[tuple[int, int]], n_frames: int) -> np.ndarray:
    """For every global frame, the next frame of its episode range (an episode's last frame: itself)."""
    nxt = np.arange(n_frames, dtype=np.int64)
    for lo, hi in ranges:
        nxt[lo : hi - 1] += 1
    return nxt


class PolicyWindows(PerProcessStore, Dataset):
    """Window ``i`` as ``{"obs": {key: (n_obs, ...)}, "action": (horizon, D)}``.

    ``frames`` ``(n_windows, horizon)`` are global frame indices. Low-dim and action arrays ``(N, D)``
    are held in memory, already normalised (float32). Tactile keys come from ``latents[key]`` (the
    cached frozen-encoder output of the frames in ``latent_row``, a global-frame -> row map) when given,
    else as uint8 frames read from the store; camera keys always as uint8 frames from the store.
    """

    def __init__(
        self,
        dataset_dir: Path,
        frames: np.ndarray,
        *,
        n_obs_steps: int,
        keys: PolicyKeys,
        lowdim: dict[str, torch.Tensor],
        action: torch.Tensor,
        latents: dict[str, torch.Tensor] | None = None,
        latent_row: np.ndarray | None = None,
    ) -> None:
        self.dataset_dir = Path(dataset_dir)
        self.frames = frames
        self.n_obs = n_obs_steps
        self.keys = keys
        self.lowdim = lowdim
        self.action = action
        self.latents = latents
        self.latent_row = latent_row
        self.image_keys = list(keys.camera) + ([] if latents is not None else list(keys.tactile))

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        return self.__getitems__([i])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        """A batch of windows with one store read per image key (the DataLoader calls this)."""
        frames = self.frames[np.asarray(indices, dtype=np.int64)]  # (B, horizon)
        obs_idx = frames[:, : self.n_obs]  # (B, n_obs)
        obs: dict[str, torch.Tensor] = {}
        if self.latents is not None:
            rows = torch.from_numpy(self.latent_row[obs_idx])
            for key in self.keys.tactile:
                obs[key] = self.latents[key][rows]
        for key in self.image_keys:
            flat = obs_idx.reshape(-1)
            order = np.argsort(flat, kind="stable")  # sorted reads: each chunk decoded once
            values = np.empty((len(flat), *self._handle().spec(key).shape), dtype=np.uint8)
            values[order] = self._handle().read_frames(key, flat[order])
            obs[key] = torch.from_numpy(values).unflatten(0, obs_idx.shape)
        for key, values in self.lowdim.items():
            obs[key] = values[torch.from_numpy(obs_idx)]
        actions = self.action[torch.from_numpy(frames)]
        return [{"obs": {k: v[b] for k, v in obs.items()}, "action": actions[b]} for b in range(len(frames))]
