"""Diffusion policy on the frozen UniT representation (docs/policy.md).

Modules (import them directly; this package imports nothing so that :mod:`training.policy.config` stays
torch-free for the dashboard):

- :mod:`~training.policy.config`: ``PolicyConfig`` and its sections, ``POLICY_PRESETS`` (torch-free);
- :mod:`~training.policy.unet`: ``ConditionalUnet1D`` (FiLM-conditioned 1-D U-Net);
- :mod:`~training.policy.ddim`: ``DDIMScheduler`` (our own DDIM: cosine betas, 75 / 16 steps);
- :mod:`~training.policy.obs_encoder`: frozen tactile encoder, tactile heads, camera ResNets (GroupNorm);
- :mod:`~training.policy.model`: ``PolicyNet`` (encoders + U-Net + normalisers), ``RangeNormalizer``;
- :mod:`~training.policy.ema`: ``EMA`` of the trainable weights;
- :mod:`~training.policy.data`: key discovery, derived actions, the window dataset;
- :mod:`~training.policy.job`: ``train_policy`` (the `unit-collect train policy` job);
- :mod:`~unit_collect.app.cli.policy`: ``register(train_app)``.
"""
