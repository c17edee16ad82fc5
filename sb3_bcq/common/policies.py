"""The base of every policy the package's offline algorithms build (BCQ, BC, VAE-BC, the discretized DQN)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.common.optim import make_optimizer


class OfflinePolicy(BasePolicy):
    """
    What the offline policies share: actions in SB3's scaled range [-1, 1] (``squash_output=True``, so that
    ``predict`` unscales them to env units), fused Adam unless told otherwise, ``features`` (the observations as
    the networks read them), ``forward`` as ``_predict``, and the features-extractor and optimizer arguments among
    the saved constructor parameters. A subclass sets ``self.features_extractor`` when it builds its networks,
    implements ``_predict`` and ``set_training_mode``, and adds its own arguments to
    ``_get_constructor_parameters``.

    :param observation_space: observation space (Box)
    :param action_space: action space (Box; Discrete for the discrete baselines)
    :param features_extractor_class: observation flattener
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: SB3's image normalisation flag (Box observations only here)
    :param optimizer_class: optimizer of every network (Adam, Table 1)
    :param optimizer_kwargs: its keyword arguments (None: ``fused=True`` for Adam and AdamW, the same update in
        fewer kernels; otherwise none)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if optimizer_kwargs is None and optimizer_class in (th.optim.Adam, th.optim.AdamW):
            optimizer_kwargs = {"fused": True}
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            # A policy saved on its own is rebuilt for acting: its optimizers need a learning rate, not the schedule.
            lr_schedule=self._dummy_schedule,
            features_extractor_class=self.features_extractor_class,
            features_extractor_kwargs=self.features_extractor_kwargs,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return data

    def _make_optimizer(
        self, module: nn.Module | Iterable[nn.Parameter], lr_schedule: Schedule, **overrides: Any
    ) -> th.optim.Optimizer:
        """The policy's optimizer class for ``module`` (or for these parameters), at the schedule's initial rate;
        ``overrides`` extend its keyword arguments (a network's own weight decay)."""
        params = module.parameters() if isinstance(module, nn.Module) else module
        return make_optimizer(self.optimizer_class, params, lr_schedule(1), **{**self.optimizer_kwargs, **overrides})

    @staticmethod
    def _frozen_copy(online: nn.Module, target: nn.Module) -> Any:
        """A target network: the online network's weights, never trained by gradients, in evaluation mode (its
        batch normalisation reads the statistics copied from the online network; dropout is off)."""
        target.load_state_dict(online.state_dict())
        target.requires_grad_(False)
        target.train(False)
        return target

    def features(self, obs: th.Tensor) -> th.Tensor:
        """Flatten (preprocessed) observations for the networks: (batch, *obs_shape) -> (batch, features_dim)."""
        return self.extract_features(obs, self.features_extractor)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)
