"""Run a trained policy: load a `train policy` checkpoint and turn raw observations into actions.

runner = PolicyRunner.load("runs/legs_policy")             # best.pt (EMA weights), else latest.pt
actions = runner.predict({"tactile_left_image": frames,    # (n_obs, 240, 320, 3) uint8, as stored
                          "cam_high": cams,                # (n_obs, H, W, 3) uint8
                          "qpos": qpos})                   # (n_obs, 14) in the store's units
# actions: (horizon, action_dim) in the store's units; a rollout executes
# actions[n_obs_steps - 1 : n_obs_steps - 1 + n_action_steps] (runner.executed(actions)).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from training.policy.config import PolicyConfig
from training.policy.data import PolicyKeys
from training.policy.ddim import DDIMScheduler
from training.policy.model import PolicyNet, RangeNormalizer
from training.policy.obs_encoder import ObsEncoder, TactileLatents
from training.vqgan import (
    CheckpointError,
    load_encoder,
    load_state_strict,
    read_checkpoint,
    resolve_checkpoint,
)

logger = logging.getLogger(__name__)


class PolicyRunner:
    """A trained policy in eval mode with its frozen encoder, normalisers and DDIM scheduler."""

    def __init__(
        self,
        cfg: PolicyConfig,
        keys: PolicyKeys,
        net: PolicyNet,
        tactile_encoder: TactileLatents | None,
        device: torch.device,
    ) -> None:
        self.cfg = cfg
        self.keys = keys
        self.net = net.eval()
        self.tactile_encoder = tactile_encoder
        self.scheduler = DDIMScheduler(cfg.ddim)
        self.device = device

    @classmethod
    def load(
        cls, path: Path | str, *, device: str = "cpu", representation: Path | str | None = None
    ) -> PolicyRunner:
        """From a policy run directory (``best.pt``, else ``latest.pt``) or checkpoint file.

        The EMA weights are used when the run kept them. ``representation`` overrides the pretraining
        run/checkpoint path saved in the checkpoint (e.g. after moving the runs).
        """
        ckpt = resolve_checkpoint(Path(path), "best")
        state = read_checkpoint(ckpt)
        if state["config"].get("job") != "policy":
            raise CheckpointError(f"{ckpt} is a {state['config'].get('job')!r} checkpoint, not a policy one")
        cfg = PolicyConfig.model_validate(state["config"])
        keys = PolicyKeys(**state["policy_keys"])
        dev = torch.device(device)
        encoder = None
        if keys.tactile:
            encoder = TactileLatents(load_encoder(representation or state["representation"], device=dev))
        weights = state["ema"]["averaged"] if state.get("ema") else state["model"]
        normalizers = {
            name: RangeNormalizer(int(weights[f"normalizers.{name}.scale"].numel()))
            for name in ["action", *keys.lowdim]
        }
        obs_encoder = ObsEncoder(
            cfg.model,
            tactile_keys=keys.tactile,
            latent_shape=tuple(state["latent_shape"]) if state["latent_shape"] else None,
            camera_keys=keys.camera,
            lowdim_dims=state["lowdim_dims"],
        )
        net = PolicyNet(cfg.model, obs_encoder, normalizers)
        load_state_strict(net, weights, f"policy checkpoint {ckpt}")
        logger.info("loaded policy %s (step %s, keys %s)", ckpt, state.get("step"), keys)
        return cls(cfg, keys, net.to(dev), encoder, dev)

    @torch.no_grad()
    def predict(self, obs: dict[str, np.ndarray], *, seed: int = 0) -> np.ndarray:
        """Actions ``(horizon, action_dim)`` (store units) for one observation window.

        ``obs`` holds every key of :attr:`keys` (tactile, camera, low-dim) with ``n_obs_steps`` frames,
        raw as stored: uint8 ``(n_obs, H, W, 3)`` images, float ``(n_obs, D)`` vectors.
        """
        n_obs = self.cfg.model.n_obs_steps
        wanted = [*self.keys.tactile, *self.keys.camera, *self.keys.lowdim]
        missing = [k for k in wanted if k not in obs]
        if missing:
            raise KeyError(f"observation lacks {missing}; the policy needs {wanted}")
        batch: dict[str, torch.Tensor] = {}
        for key in wanted:
            value = torch.as_tensor(np.asarray(obs[key])).to(self.device)
            if value.shape[0] != n_obs:
                raise ValueError(f"{key}: expected {n_obs} observation frames, got {value.shape[0]}")
            if key in self.keys.tactile:
                value = self.tactile_encoder(value)
            elif key in self.keys.lowdim:
                width = int(self.net.normalizers[key].scale.numel())
                if value.dim() != 2 or value.shape[1] != width:
                    raise ValueError(
                        f"{key}: expected ({n_obs}, {width}) values (the width it was trained on), "
                        f"got {tuple(value.shape)}"
                    )
                value = self.net.normalizers[key](value.float())
            batch[key] = value[None]  # (1, n_obs, ...)
        generator = torch.Generator(device=self.device).manual_seed(seed)
        pred = self.net.predict(batch, self.scheduler, generator=generator)
        return self.net.normalizers["action"].inverse(pred)[0].cpu().numpy()

    def executed(self, actions: np.ndarray) -> np.ndarray:
        """The ``n_action_steps`` actions a rollout executes from a :meth:`predict` result."""
        m = self.cfg.model
        return actions[m.n_obs_steps - 1 : m.n_obs_steps - 1 + m.n_action_steps]
