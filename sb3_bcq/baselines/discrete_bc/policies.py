"""Discrete behavioural cloning's classifier: Discrete BCQ's imitation head G_ω(a | s) alone, as an SB3 policy."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.common.policies import OfflinePolicy
from sb3_bcq.discrete_bcq.policies import CNN_NET_ARCH, MLP_NET_ARCH, NatureConvTrunk


class DiscreteBCPolicy(OfflinePolicy):
    """
    A classifier of the dataset's actions, built as Discrete BCQ's imitation head (256-256 on vectors; the Nature
    convolutional trunk and 512 units for ``CnnPolicy``), with its Adam optimizer. ``predict`` returns the most
    likely action; ``deterministic=False`` samples from the softmax instead (the cloned behaviour's randomness).

    :param observation_space: observation space (Box)
    :param action_space: action space (Discrete)
    :param lr_schedule: learning rate schedule of the optimizer
    :param net_arch: hidden layers after the features extractor (None: 256-256, ``CnnPolicy``: 512)
    :param activation_fn: hidden activation (ReLU)
    :param features_extractor_class: observation flattener (``NatureConvTrunk`` for ``CnnPolicy``)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: optimizer (Adam)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``)
    """

    action_space: spaces.Discrete
    classifier: nn.Sequential
    default_net_arch: list[int] = MLP_NET_ARCH

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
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
        self.net_arch = list(net_arch) if net_arch is not None else list(self.default_net_arch)
        self.activation_fn = activation_fn
        self.features_extractor = self.make_features_extractor()
        n_actions = int(action_space.n)
        head = create_mlp(self.features_extractor.features_dim, n_actions, self.net_arch, self.activation_fn)
        self.classifier = nn.Sequential(self.features_extractor, *head)
        self.optimizer = self._make_optimizer(self.classifier, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(net_arch=self.net_arch, activation_fn=self.activation_fn)
        return data

    def logits(self, obs: th.Tensor) -> th.Tensor:
        """
        :param obs: raw observations ``(batch, *obs_shape)``
        :return: the logits of G_ω(· | s), (batch, n_actions)
        """
        return self.classifier(preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images))

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        logits = self.logits(observation)
        if deterministic:
            return logits.argmax(dim=1)
        return th.distributions.Categorical(logits=logits).sample()

    def set_training_mode(self, mode: bool) -> None:
        self.classifier.train(mode)
        self.training = mode


class DiscreteBCCnnPolicy(DiscreteBCPolicy):
    """
    :class:`DiscreteBCPolicy` on images: the Nature convolutional trunk, then 512 units.

    :param observation_space: a channel-first image space
    :param action_space: action space (Discrete)
    :param lr_schedule: learning rate schedule of the optimizer
    :param net_arch: hidden layers after the trunk (512)
    :param activation_fn: hidden activation (ReLU)
    :param features_extractor_class: the trunk (``NatureConvTrunk``)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255
    :param optimizer_class: optimizer (Adam)
    :param optimizer_kwargs: its keyword arguments
    """

    default_net_arch = CNN_NET_ARCH

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureConvTrunk,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )


MlpPolicy = DiscreteBCPolicy
CnnPolicy = DiscreteBCCnnPolicy
