"""The paper's DDPG (Appendix D, Figure 7) as an SB3 policy: the behavioural DDPG that makes the datasets and the
DDPG baseline that trains on them (:class:`~sb3_bcq.baselines.offline_sb3.OfflineDDPG`) share it.

Appendix D's DDPG deviates from the default architecture "to mimic the original implementation more closely": the
critic receives the action only at its second layer (Figure 7), the critic has L2 regularisation of weight 1e-2,
and the actor learns at 1e-4 while the critic keeps Table 1's 1e-3. SB3's ``TD3Policy`` (which DDPG uses)
concatenates the action with the state at the input and gives both networks one learning rate and one optimizer
setting; :class:`PaperDDPGPolicy` changes exactly those three things and nothing else.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_bcq.common.optim import make_optimizer

PAPER_NET_ARCH = [400, 300]  # Figures 6 and 7


class LateActionQNetwork(nn.Module):
    """
    Figure 7's critic: (state, 400) ReLU, (400 + action, 300) ReLU, (300, 1): the action joins at the second layer.

    :param features_dim: size of the (flattened) state
    :param action_dim: size of the action
    :param net_arch: hidden sizes; the action is concatenated with the output of the first
    :param activation_fn: hidden activation
    """

    def __init__(
        self, features_dim: int, action_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU
    ) -> None:
        super().__init__()
        if len(net_arch) < 1:
            raise ValueError("the late-action critic needs at least one hidden layer before the action joins")
        self.state_layer = nn.Sequential(nn.Linear(features_dim, net_arch[0]), activation_fn())
        self.head = nn.Sequential(*create_mlp(net_arch[0] + action_dim, 1, net_arch[1:], activation_fn))

    def forward(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Q(s, a), shape (batch, 1)"""
        return self.head(th.cat([self.state_layer(features), actions], dim=1))


class LateActionCritic(ContinuousCritic):
    """
    SB3's ``ContinuousCritic`` with Figure 7's networks: same interface (``forward`` returns one Q per critic,
    ``q1_forward`` the first), so SB3's DDPG/TD3 ``train()`` uses it unchanged.

    :param observation_space: observation space
    :param action_space: action space
    :param net_arch: hidden sizes (400-300 in the paper)
    :param features_extractor: the features extractor
    :param features_dim: its output size
    :param activation_fn: hidden activation
    :param normalize_images: SB3's image normalisation flag
    :param n_critics: number of Q networks (DDPG: 1)
    :param share_features_extractor: whether the extractor is the actor's
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 1,
        share_features_extractor: bool = True,
    ) -> None:
        # n_critics=0: the parent sets up its extractor and bookkeeping but none of its input-concatenating networks.
        super().__init__(
            observation_space,
            action_space,
            net_arch,
            features_extractor,
            features_dim,
            activation_fn,
            normalize_images,
            n_critics=0,
            share_features_extractor=share_features_extractor,
        )
        self.n_critics = n_critics
        action_dim = int(np.prod(action_space.shape))
        for idx in range(n_critics):
            q_net = LateActionQNetwork(features_dim, action_dim, net_arch, activation_fn)
            self.add_module(f"qf{idx}", q_net)
            self.q_networks.append(q_net)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return tuple(q_net(features, actions) for q_net in self.q_networks)

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        return self.q_networks[0](features, actions)


class _FixedLearningRate:
    """
    Optimizer step pre-hook that sets every parameter group's learning rate before each step.

    SB3's ``train()`` writes the algorithm's one learning rate into every optimizer it knows; this keeps a network
    at its own rate regardless.
    """

    def __init__(self, learning_rate: float) -> None:
        self.learning_rate = learning_rate

    def __call__(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        for group in optimizer.param_groups:
            group["lr"] = self.learning_rate


class PaperDDPGPolicy(TD3Policy):
    """
    SB3's TD3/DDPG policy with Appendix D's DDPG differences: Figure 7's late-action critic
    (:class:`LateActionCritic`), L2 regularisation on the critic, and a separate actor learning rate.

    The L2 term is Adam's ``weight_decay`` on every critic parameter, as in the author's DDPG code.

    :param observation_space: observation space
    :param action_space: action space
    :param lr_schedule: the algorithm's learning-rate schedule (the rate of any network given None below)
    :param net_arch: hidden sizes of actor and critic (400-300, Figures 6-7); a dict ``{"pi": ..., "qf": ...}``
        sets them apart
    :param activation_fn: hidden activation
    :param features_extractor_class: features extractor
    :param features_extractor_kwargs: its arguments
    :param normalize_images: SB3's image normalisation flag
    :param optimizer_class: optimizer (Adam, Table 1)
    :param optimizer_kwargs: further optimizer arguments (both networks)
    :param n_critics: number of critics (DDPG: 1)
    :param share_features_extractor: share the extractor between actor and critic
    :param actor_learning_rate: the actor's learning rate (1e-4, Appendix D); None follows ``lr_schedule``
    :param critic_learning_rate: the critic's learning rate; None (the default) follows ``lr_schedule``, which
        :func:`make_behavioral_ddpg` sets to Table 1's 1e-3
    :param critic_weight_decay: L2 weight on the critic (1e-2, Appendix D)
    """

    critic: LateActionCritic
    critic_target: LateActionCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 1,
        share_features_extractor: bool = False,
        actor_learning_rate: float | None = 1e-4,
        critic_learning_rate: float | None = None,
        critic_weight_decay: float = 1e-2,
    ) -> None:
        for name, value in {
            "actor_learning_rate": actor_learning_rate,
            "critic_learning_rate": critic_learning_rate,
        }.items():
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive or None, got {value}")
        if not critic_weight_decay >= 0:
            raise ValueError(f"critic_weight_decay must be non-negative, got {critic_weight_decay}")
        # Read by _build(), which the parent constructor calls.
        self.actor_learning_rate = actor_learning_rate
        self.critic_learning_rate = critic_learning_rate
        self.critic_weight_decay = critic_weight_decay
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=PAPER_NET_ARCH if net_arch is None else net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> LateActionCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return LateActionCritic(**critic_kwargs).to(self.device)

    def _optimizer(
        self, parameters: Any, lr_schedule: Schedule, learning_rate: float | None, weight_decay: float
    ) -> th.optim.Optimizer:
        kwargs = dict(self.optimizer_kwargs)
        if weight_decay:
            kwargs["weight_decay"] = weight_decay
        initial = lr_schedule(1) if learning_rate is None else learning_rate
        optimizer = make_optimizer(self.optimizer_class, parameters, initial, **kwargs)
        if learning_rate is not None:
            optimizer.register_step_pre_hook(_FixedLearningRate(learning_rate))
        return optimizer

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # Replace the parent's optimizers (one shared setting) with each network's own.
        self.actor.optimizer = self._optimizer(self.actor.parameters(), lr_schedule, self.actor_learning_rate, 0.0)
        self.critic.optimizer = self._optimizer(
            self.critic.parameters(), lr_schedule, self.critic_learning_rate, self.critic_weight_decay
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            actor_learning_rate=self.actor_learning_rate,
            critic_learning_rate=self.critic_learning_rate,
            critic_weight_decay=self.critic_weight_decay,
        )
        return data
