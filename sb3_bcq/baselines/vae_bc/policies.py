"""VAE-BC's policy: BCQ's generative model G_ω alone (Appendix D), acting with its decoder."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.bcq.policies import VAE
from sb3_bcq.common.policies import OfflinePolicy

DEFAULT_NET_ARCH = [400, 300]  # Figure 6


class VAEBCPolicy(OfflinePolicy):
    """
    BCQ's VAE G_ω = {E_ω1, D_ω2} (:class:`~sb3_bcq.bcq.policies.VAE`, same defaults as in BCQ) with its Adam
    optimizer, acting through the decoder D_ω2(s, z).

    The paper does not say how VAE-BC picks an action. It acts as BCQ samples G_ω(s) without the encoder, from
    the prior clipped to [-0.5, 0.5] (Appendix D): ``deterministic=False`` decodes at z ~ N(0, 1) clipped to
    [-latent_clip, latent_clip]; ``deterministic=True`` (what ``evaluate_policy`` asks by default) decodes at
    z = 0, the mode of that prior. Actions come out in [-1, 1] and ``predict`` unscales them to env units.

    :param observation_space: observation space (Box)
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule of the optimizer
    :param net_arch: hidden layers of the encoder and the decoder (Figure 6: 400-300)
    :param activation_fn: hidden activation (ReLU)
    :param latent_dim: J, size of the latent (default: twice the action dimension, Section 5)
    :param latent_clip: clip of the prior latent when acting (0.5, Appendix D)
    :param log_std_bounds: clamp of the encoder's log σ (the author's code: [-4, 15], as in BCQ)
    :param vae_weight_decay: L2 weight of the optimizer (0; Appendix B uses 1e-3 on small batches)
    :param features_extractor_class: observation flattener
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: SB3's image normalisation flag (Box observations only here)
    :param optimizer_class: optimizer (Adam, Table 1)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``, as BCQ)
    """

    vae: VAE

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        latent_dim: int | None = None,
        latent_clip: float = 0.5,
        log_std_bounds: tuple[float, float] = (-4.0, 15.0),
        vae_weight_decay: float = 0.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )
        self.net_arch = list(net_arch) if net_arch is not None else list(DEFAULT_NET_ARCH)
        self.activation_fn = activation_fn
        self.latent_dim = latent_dim if latent_dim is not None else 2 * get_action_dim(action_space)
        self.latent_clip = latent_clip
        low, high = log_std_bounds
        self.log_std_bounds = (low, high)
        self.vae_weight_decay = vae_weight_decay
        for name, value in (("latent_clip", latent_clip), ("vae_weight_decay", vae_weight_decay)):
            if value < 0:
                raise ValueError(f"{name} must be non-negative, got {value}")
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be positive, got {self.latent_dim}")
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        self.features_extractor = self.make_features_extractor()
        self.vae = VAE(
            self.features_extractor.features_dim,
            get_action_dim(self.action_space),
            self.latent_dim,
            self.net_arch,
            self.activation_fn,
            self.latent_clip,
            self.log_std_bounds,
        )
        self.vae.optimizer = self._make_optimizer(self.vae, lr_schedule, weight_decay=self.vae_weight_decay)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            latent_dim=self.latent_dim,
            latent_clip=self.latent_clip,
            log_std_bounds=self.log_std_bounds,
            vae_weight_decay=self.vae_weight_decay,
        )
        return data

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        features = self.features(observation)
        # z = 0 is the mode of the clipped prior; None lets the VAE draw a clipped prior latent per state.
        latent = th.zeros(features.shape[0], self.latent_dim, device=features.device) if deterministic else None
        return self.vae.decode(features, latent)

    def set_training_mode(self, mode: bool) -> None:
        self.vae.train(mode)
        self.training = mode


MlpPolicy = VAEBCPolicy
