"""The discretized DQN's Q-network (Figure 8) and the greedy policy over independently discretized actions.

Each of the J action dimensions is discretized on its own into ``n_bins`` values of SB3's scaled range [-1, 1]
(Section 5, Appendix D): the network has ``n_bins · J`` outputs, read as J heads of ``n_bins`` sub-action values.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.common.policies import OfflinePolicy

DEFAULT_NET_ARCH = [400, 300]  # Figure 8


class QNetwork(nn.Module):
    """
    Q_θ(s, ·) of Figure 8: a 400-300 network with ``n_bins · J`` outputs, one value per sub-action (s, a_j = b_k).

    :param features_dim: size of the (flattened) observation
    :param action_dim: J, the number of action dimensions
    :param n_bins: sub-actions per dimension
    :param net_arch: hidden layer sizes
    :param activation_fn: hidden activation
    """

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        n_bins: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.n_bins = n_bins
        self.net = nn.Sequential(*create_mlp(features_dim, action_dim * n_bins, net_arch, activation_fn))

    def forward(self, features: th.Tensor) -> th.Tensor:
        """:return: sub-action values, (batch, features_dim) -> (batch, J, n_bins)"""
        return self.net(features).view(-1, self.action_dim, self.n_bins)


class DiscretizedDQNPolicy(OfflinePolicy):
    """
    The discretized DQN's networks and its greedy policy: Q_θ (``q_net``) with its Adam optimizer and the target
    Q_θ' (``q_net_target``).

    The bins of every dimension are ``linspace(-1, 1, n_bins)`` in SB3's scaled action range: the paper does not
    say where the 10 values lie; these include both bounds, where the clipped behavioural noise of the datasets
    puts much of its mass (10 centres of equal cells would stop 0.1 short of them). A continuous action maps to
    its nearest bin per dimension (ties to the lower bin).

    ``predict`` acts greedily, argmax per dimension, whatever ``deterministic`` says: offline, nothing explores.
    Actions come out in [-1, 1] and ``predict`` unscales them to env units.

    :param observation_space: observation space (Box)
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule of the optimizer
    :param net_arch: hidden layers of the Q-network (Figure 8: 400-300)
    :param activation_fn: hidden activation (ReLU)
    :param n_bins: sub-actions per action dimension (10, Section 5)
    :param features_extractor_class: observation flattener
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: SB3's image normalisation flag (Box observations only here)
    :param optimizer_class: optimizer (Adam, Table 1)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``, as BCQ)
    """

    q_net: QNetwork
    q_net_target: QNetwork
    bins: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_bins: int = 10,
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
        if n_bins < 2:
            raise ValueError(f"n_bins must be at least 2 (the two bounds of the action range), got {n_bins}")
        self.net_arch = list(net_arch) if net_arch is not None else list(DEFAULT_NET_ARCH)
        self.activation_fn = activation_fn
        self.n_bins = n_bins
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        action_dim = get_action_dim(self.action_space)
        self.features_extractor = self.make_features_extractor()
        features_dim = self.features_extractor.features_dim
        self.q_net = QNetwork(features_dim, action_dim, self.n_bins, self.net_arch, self.activation_fn)
        self.q_net_target = self._frozen_copy(
            self.q_net, QNetwork(features_dim, action_dim, self.n_bins, self.net_arch, self.activation_fn)
        )
        self.q_net_target.train(False)
        self.optimizer = self._make_optimizer(self.q_net, lr_schedule)
        self.register_buffer("bins", th.linspace(-1.0, 1.0, self.n_bins))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            n_bins=self.n_bins,
        )
        return data

    def bin_index(self, actions: th.Tensor) -> th.Tensor:
        """
        The nearest bin of each action dimension.

        :param actions: scaled actions (batch, J)
        :return: bin indices (batch, J), int64
        """
        # (batch, J, 1) - (n_bins,) -> (batch, J, n_bins) distances; argmin returns the first (lower) bin on ties
        return (actions.unsqueeze(-1) - self.bins).abs().argmin(dim=-1)

    def q_value(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        The value estimate of a continuous action: the mean over dimensions of the sub-action values of its nearest
        bins, (1/J) Σ_j Q_θ(s, a_j) — the quantity Eq. 17 bootstraps from, here at the given action instead of the
        greedy one.

        :param obs: observations ``(batch, *obs_shape)``
        :param actions: scaled actions (batch, J)
        :return: (batch, 1)
        """
        sub_values = self.q_net(self.features(obs)).gather(-1, self.bin_index(actions).unsqueeze(-1))
        return sub_values.squeeze(-1).mean(dim=1, keepdim=True)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        # Greedy per dimension, then the bin's value: (batch, J, n_bins) -> (batch, J)
        return self.bins[self.q_net(self.features(observation)).argmax(dim=-1)]

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.train(mode)
        self.training = mode


MlpPolicy = DiscretizedDQNPolicy
