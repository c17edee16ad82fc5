"""Behavioral cloning's deterministic actor (Figure 6: 400-300, tanh output) as an SB3 policy."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.td3.policies import Actor
from torch import nn

from sb3_bcq.common.policies import OfflinePolicy

DEFAULT_NET_ARCH = [400, 300]  # Figure 6


class BCPolicy(OfflinePolicy):
    """
    The BC policy: one deterministic actor π(s) in SB3's scaled action range [-1, 1] (SB3's TD3 actor: an MLP
    followed by tanh, Figure 6), with its Adam optimizer. ``predict`` unscales to env units; the policy has no
    randomness, so ``deterministic`` changes nothing.

    :param observation_space: observation space (Box)
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule of the optimizer
    :param net_arch: hidden layers of the actor (Figure 6: 400-300)
    :param activation_fn: hidden activation (ReLU)
    :param features_extractor_class: observation flattener
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: SB3's image normalisation flag (Box observations only here)
    :param optimizer_class: optimizer (Adam, Table 1)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``, as BCQ)
    """

    action_space: spaces.Box
    actor: Actor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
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
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        self.features_extractor = self.make_features_extractor()  # the actor's, also behind features()
        self.actor = Actor(
            self.observation_space,
            self.action_space,
            net_arch=self.net_arch,
            features_extractor=self.features_extractor,
            features_dim=self.features_extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
        )
        self.actor.optimizer = self._make_optimizer(self.actor, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
        )
        return data

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actor(observation)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.training = mode


MlpPolicy = BCPolicy
