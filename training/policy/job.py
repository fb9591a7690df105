"""The `train policy` job: diffusion policy on an episode store with a frozen UniT representation.

:func:`train_policy` resolves the store's keys (:mod:`training.policy.data`), loads the frozen encoder
(:func:`training.vqgan.load_encoder`), optionally caches every tactile latent once, fits the
normalisers on the training episodes, and hands a step function to the shared
:class:`training.trainer.Loop` (seeding, device, checkpoints, SIGTERM, resume, metrics, progress).

Evaluation (every ``eval_every`` epochs and at the end) samples actions with DDIM from the EMA weights
on windows of the HELD-OUT episodes of the saved split (its ``test`` side when it has one, else
``val``) and reports, in the store's units:
- ``action_mse``: mean squared error over the whole predicted sequence (``horizon`` steps), the metric
  that picks ``best.pt``;
- ``action_mse_exec``: the same over the ``n_action_steps`` a rollout would execute;
- ``baseline_mean_mse`` / ``baseline_zero_mse``: predicting the training mean action / zeros.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from training.data import ResolvedSplit, resolve_split, store_keys
from training.policy.config import PolicyConfig
from training.policy.data import (
    PolicyDataError,
    PolicyKeys,
    PolicyWindows,
    discover_keys,
    episode_ranges,
    next_frame_index,
    window_frames,
)
from training.policy.ddim import DDIMScheduler
from training.policy.ema import EMA
from training.policy.model import PolicyNet, RangeNormalizer
from training.policy.obs_encoder import ObsEncoder, TactileLatents
from training.rundir import RunDir
from training.trainer import Loop, Runtime, cosine_with_warmup, open_run, run_job, setup_runtime
from training.vqgan import FrozenEncoder, load_encoder, load_state_strict
from unit_collect.core.loader import LoaderError, TactileDataset
from unit_collect.core.splits import split_indices
from unit_collect.core.store import EpisodeStore

logger = logging.getLogger(__name__)

LATENT_BATCH = 64  # frames per frozen-encoder batch when caching latents


def _store_keys(store: EpisodeStore) -> dict[str, tuple[tuple[int, ...], str]]:
    specs = {k: store.spec(k) for k in store.keys}
    return {k: (tuple(spec.shape), str(np.dtype(spec.dtype))) for k, spec in specs.items()}


class PolicyJob:
    """Everything the policy job builds before training (data, models, optimiser); see the module doc."""

    def __init__(
        self, cfg: PolicyConfig, run: RunDir, rt: Runtime, inputs: PolicyInputs | None = None
    ) -> None:
        self.cfg = cfg
        self.run = run
        self.rt = rt
        m = cfg.model
        dataset_dir = Path(cfg.data.dataset)
        inputs = inputs or check_inputs(cfg)
        self.keys = inputs.keys
        split, self.heldout_side = inputs.split.split, inputs.split.eval_side
        self.train_frames, self.held_frames = inputs.train_frames, inputs.held_frames
        store = EpisodeStore.open(dataset_dir, mode="r")
        try:
            side_eps = split_indices(store, split)
            n_frames = int(store.episode_ends[-1]) if store.n_episodes else 0
            lowdim_raw = {
                k: store.read_frames(k, np.arange(n_frames)).astype(np.float32) for k in self.keys.lowdim
            }
            action_raw = store.read_frames(self.keys.action, np.arange(n_frames)).astype(np.float32)
            if self.keys.action_from is not None:
                ranges = episode_ranges(store, store.active_episodes())
                action_raw = action_raw[next_frame_index(ranges, n_frames)]
        finally:
            store.close()

        if len(self.held_frames) > cfg.eval_max_samples:
            pick = np.linspace(0, len(self.held_frames) - 1, cfg.eval_max_samples).round().astype(int)
            self.held_frames = self.held_frames[pick]
        self.n_train_episodes = len(side_eps["train"])
        self.n_heldout_episodes = len(side_eps[self.heldout_side])

        # Normalisers from the frames the training windows touch (edge padding included).
        train_rows = np.unique(self.train_frames)
        normalizers = {"action": RangeNormalizer.fit(torch.from_numpy(action_raw[train_rows]))}
        for key in self.keys.lowdim:
            normalizers[key] = RangeNormalizer.fit(torch.from_numpy(lowdim_raw[key][train_rows]))
        self.action_raw = torch.from_numpy(action_raw)
        self.train_mean_action = self.action_raw[train_rows].mean(dim=0)
        action_n = normalizers["action"](self.action_raw)
        lowdim_n = {k: normalizers[k](torch.from_numpy(v)) for k, v in lowdim_raw.items()}

        # Frozen encoder (never in the optimiser, the EMA or the checkpoints' trainable state).
        self.tactile_encoder: TactileLatents | None = None
        latent_shape = None
        if inputs.encoder is not None:
            self.tactile_encoder = TactileLatents(inputs.encoder.to(rt.device))
            latent_shape = self.tactile_encoder.latent_shape
        latents, latent_row, self.latent_cache_s = self._cache_latents(dataset_dir, n_frames)

        common = {"n_obs_steps": m.n_obs_steps, "keys": self.keys, "lowdim": lowdim_n, "action": action_n}
        common |= {"latents": latents, "latent_row": latent_row}
        self.train_set = PolicyWindows(dataset_dir, self.train_frames, **common)
        self.held_set = PolicyWindows(dataset_dir, self.held_frames, **common)

        obs_encoder = ObsEncoder(
            m,
            tactile_keys=self.keys.tactile,
            latent_shape=latent_shape,
            camera_keys=self.keys.camera,
            lowdim_dims={k: v.shape[1] for k, v in lowdim_raw.items()},
        )
        self.net = rt.prepare(PolicyNet(m, obs_encoder, normalizers))
        self.train_net = rt.wrap_ddp(self.net)
        self.ema = EMA(self.net, cfg.ema) if cfg.ema.enabled else None
        self.scheduler = DDIMScheduler(cfg.ddim)
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(
            self.net.parameters(), lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay
        )
        self.lr_schedule: Any = None  # made once the loop knows its total steps
        logger.info(
            "policy: keys %s; %d train / %d held-out (%s) episodes; %d / %d windows; %.2f M trainable",
            asdict(self.keys),
            self.n_train_episodes,
            self.n_heldout_episodes,
            self.heldout_side,
            len(self.train_frames),
            len(self.held_frames),
            self.n_trainable / 1e6,
        )

    @property
    def n_trainable(self) -> int:
        return sum(p.numel() for p in self.net.parameters() if p.requires_grad)

    # --- data -------------------------------------------------------------------------------------

    def _cache_latents(
        self, dataset_dir: Path, n_frames: int
    ) -> tuple[dict[str, torch.Tensor] | None, np.ndarray | None, float]:
        """Encode every observation frame of every window once (tactile keys), when ``cache_latents``."""
        if self.tactile_encoder is None or not self.cfg.cache_latents:
            return None, None, 0.0
        t0 = time.perf_counter()
        n_obs = self.cfg.model.n_obs_steps
        used = np.unique(
            np.concatenate([self.train_frames[:, :n_obs].ravel(), self.held_frames[:, :n_obs].ravel()])
        )
        row = np.full(n_frames, -1, dtype=np.int64)
        row[used] = np.arange(len(used))
        store = EpisodeStore.open(dataset_dir, mode="r")
        latents = {}
        try:
            for key in self.keys.tactile:
                out = torch.empty((len(used), *self.tactile_encoder.latent_shape), dtype=torch.float32)
                for start in range(0, len(used), LATENT_BATCH):
                    idx = used[start : start + LATENT_BATCH]
                    frames = torch.from_numpy(np.ascontiguousarray(store.read_frames(key, idx))).to(
                        self.rt.device
                    )
                    with self.rt.autocast():
                        out[start : start + len(idx)] = self.tactile_encoder(frames).float().cpu()
                latents[key] = out
        finally:
            store.close()
        seconds = time.perf_counter() - t0
        logger.info("cached %d latents per tactile key in %.1f s", len(used), seconds)
        return latents, row, seconds

    def _to_device(self, batch: dict) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Move a batch to the device; encode raw tactile frames when latents are not cached."""
        obs = {k: v.to(self.rt.device, non_blocking=True) for k, v in batch["obs"].items()}
        if self.tactile_encoder is not None and self.train_set.latents is None:
            for key in self.keys.tactile:
                frames = obs[key]  # (B, T, H, W, 3) uint8
                with self.rt.autocast():
                    z = self.tactile_encoder(frames.flatten(0, 1)).float()
                obs[key] = z.unflatten(0, frames.shape[:2])
        return obs, batch["action"].to(self.rt.device)

    # --- training ---------------------------------------------------------------------------------

    def step(self, batch: dict, step: int) -> dict[str, float]:
        """One optimiser step on a batch of windows."""
        self.train_net.train()
        obs, action = self._to_device(batch)
        with self.rt.autocast():
            loss = self.train_net(obs, action, self.scheduler)  # DDP-wrapped under torchrun
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.optim.grad_clip)
        self.optimizer.step()
        self.lr_schedule.step()
        if self.ema is not None:
            self.ema.update(self.net)
        return {"loss": float(loss.detach()), "grad_norm": float(grad_norm)}

    def lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    @torch.no_grad()
    def evaluate(self, step: int, epoch: int) -> dict[str, float]:
        """Held-out action errors of the EMA (or live) weights, in the store's units (see module doc)."""
        if len(self.held_set) == 0:
            return {}
        model = self.ema.averaged if self.ema is not None else self.net
        model.eval()
        generator = torch.Generator(device=self.rt.device).manual_seed(self.cfg.eval_seed)
        m = self.cfg.model
        exec_slice = slice(m.n_obs_steps - 1, m.n_obs_steps - 1 + m.n_action_steps)
        sq_err, sq_exec, sq_mean, sq_zero, count = 0.0, 0.0, 0.0, 0.0, 0
        bs = self.cfg.trainer.batch_size
        for start in range(0, len(self.held_set), bs):
            items = [self.held_set[i] for i in range(start, min(start + bs, len(self.held_set)))]
            batch = torch.utils.data.default_collate(items)
            obs, _ = self._to_device(batch)
            with self.rt.autocast():
                pred_n = model.predict(obs, self.scheduler, generator=generator)
            pred = model.normalizers["action"].inverse(pred_n.float()).cpu()
            true = self.action_raw[torch.from_numpy(self.held_frames[start : start + len(items)])]
            sq_err += float(((pred - true) ** 2).mean(dim=(1, 2)).sum())
            sq_exec += float(((pred[:, exec_slice] - true[:, exec_slice]) ** 2).mean(dim=(1, 2)).sum())
            sq_mean += float(((self.train_mean_action - true) ** 2).mean(dim=(1, 2)).sum())
            sq_zero += float((true**2).mean(dim=(1, 2)).sum())
            count += len(items)
        self.net.train()
        return {
            "action_mse": sq_err / count,
            "action_mse_exec": sq_exec / count,
            "baseline_mean_mse": sq_mean / count,
            "baseline_zero_mse": sq_zero / count,
            "eval_windows": float(count),
        }

    # --- checkpoint state -------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """What a checkpoint holds beyond the loop's own entries (enough to resume and to run the policy)."""
        return {
            "model": self.net.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "optimizer": self.optimizer.state_dict(),
            "lr_schedule": self.lr_schedule.state_dict(),
            "policy_keys": asdict(self.keys),
            "lowdim_dims": {
                k: int(n.scale.numel()) for k, n in self.net.normalizers.items() if k != "action"
            },
            "latent_shape": list(self.tactile_encoder.latent_shape) if self.tactile_encoder else None,
            "representation": str(self.cfg.representation),
        }

    def load(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state` (strict: another architecture or key set is a clear error)."""
        saved_keys = state.get("policy_keys")
        if saved_keys != asdict(self.keys):
            raise PolicyDataError(
                f"checkpoint was trained on keys {saved_keys}, this store gives {asdict(self.keys)}"
            )
        load_state_strict(self.net, state["model"], "policy checkpoint")
        if self.ema is not None and state.get("ema") is not None:
            self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.lr_schedule.load_state_dict(state["lr_schedule"])


def _parameter_count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


@dataclass
class PolicyInputs:
    """What the policy job checks before its run directory exists (and then trains with)."""

    keys: PolicyKeys
    split: ResolvedSplit
    train_frames: np.ndarray  # (n_windows, horizon) global frame indices
    held_frames: np.ndarray
    encoder: FrozenEncoder | None  # on the CPU; None without tactile keys


def check_inputs(cfg: PolicyConfig) -> PolicyInputs:
    """The store's policy keys, the split (with a held-out side), the windows (episodes long enough for
    the horizon) and the frozen encoder: :class:`PolicyDataError` / :class:`CheckpointError` for what is
    wrong, so a bad input fails before the run directory exists."""
    dataset_dir = Path(cfg.data.dataset)
    store_keys(dataset_dir)  # a DataError naming the path when it is not a store
    store = EpisodeStore.open(dataset_dir, mode="r")
    try:
        keys = discover_keys(_store_keys(store), cfg.data)
    finally:
        store.close()
    split = resolve_split(dataset_dir, val_ratio=cfg.split.val_ratio, seed=cfg.split.seed)
    m = cfg.model
    window_keys = list(dict.fromkeys([keys.action, *keys.lowdim]))
    pads = {"horizon": m.horizon, "pad_before": m.n_obs_steps - 1, "pad_after": m.n_action_steps - 1}
    try:
        train_frames, held_frames = (
            window_frames(TactileDataset(dataset_dir, side=side, keys=window_keys, split=split.split, **pads))
            for side in ("train", split.eval_side)
        )
    except LoaderError as exc:  # e.g. episodes shorter than a window
        raise PolicyDataError(f"{exc} (model.horizon {m.horizon})") from None  # exc names the store
    encoder = load_encoder(cfg.representation) if keys.tactile else None
    return PolicyInputs(keys, split, train_frames, held_frames, encoder)


def train_policy(cfg: PolicyConfig, out: Path | str, *, resume: bool = False) -> dict[str, Any]:
    """Run the policy job into run directory ``out`` and return its summary (also ``summary.json``).

    With ``resume`` the run continues from ``checkpoints/latest.pt`` (``cfg`` should be the saved config,
    possibly with a longer schedule: the CLI reloads it). Raises :class:`training.trainer.JobCancelled`
    after SIGTERM (a resumable checkpoint is written first), :class:`PolicyDataError` for a store that
    cannot feed the policy.
    """
    inputs = check_inputs(cfg)
    run, finished = open_run(out, cfg, resume=resume)
    if finished is not None:
        return finished

    def body() -> dict[str, Any]:
        t0 = time.perf_counter()
        rt = setup_runtime(cfg.trainer)
        job = PolicyJob(cfg, run, rt, inputs)
        loop = Loop(
            run,
            rt,
            cfg.trainer,
            job.train_set,
            range(len(job.train_set)),
            job_config=cfg.model_dump(mode="json"),
            state_fn=job.state,
            load_fn=job.load,
            eval_fn=job.evaluate,
            eval_every_epochs=cfg.eval_every,
            best_key="action_mse",
        )
        job.lr_schedule = cosine_with_warmup(job.optimizer, cfg.optim.warmup_steps, loop.total_steps)
        if resume:
            loop.resume()
        first_step = loop.step
        t_train = time.perf_counter()
        final = loop.run(job.step, lr_fn=job.lr)
        summary = {
            "job": "policy",
            "steps": loop.step,
            "epochs": loop.step / loop.steps_per_epoch,
            "metric": "action_mse",
            "final": final,
            "best_action_mse": loop.best,
            "heldout_side": job.heldout_side,
            "keys": asdict(job.keys),
            "episodes": {"train": job.n_train_episodes, "heldout": job.n_heldout_episodes},
            "windows": {"train": len(job.train_frames), "heldout_evaluated": len(job.held_frames)},
            "parameters": {
                "trainable": job.n_trainable,
                "frozen_encoder": _parameter_count(job.tactile_encoder),
            },
            "seconds": {
                "setup": t_train - t0,
                "latent_cache": job.latent_cache_s,
                "train": time.perf_counter() - t_train,
            },
            "steps_per_s": (loop.step - first_step) / max(time.perf_counter() - t_train, 1e-9),
        }
        loop.finish(summary)
        return summary

    return run_job(run, body)
