"""Fitted Q Evaluation's networks, and the policy it evaluates seen as a function of observation tensors.

FQE works in the dataset's action convention: actions scaled to [-1, 1] for a Box action space (SB3's
``policy.scale_action``), indices in [0, n) stored as floats of shape (batch, 1) for a Discrete one.
:class:`EvaluatedPolicy` turns whatever is evaluated (a model or policy of ours, any SB3 model or policy, any object
with SB3's ``predict``) into that convention; :class:`FQEPolicy` holds Q_θ and its target Q_θ'.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.common.policies import OfflinePolicy

DEFAULT_NET_ARCH = [256, 256]  # not from Le et al. (2019), who fit any regressor; a common size for FQE critics


def _same_action_space(a: spaces.Space, b: spaces.Space) -> bool:
    """Whether two action spaces give actions the same meaning (kind, size, bounds)."""
    if isinstance(a, spaces.Discrete) and isinstance(b, spaces.Discrete):
        return int(a.n) == int(b.n)
    if isinstance(a, spaces.Box) and isinstance(b, spaces.Box):
        return a.shape == b.shape and np.allclose(a.low, b.low) and np.allclose(a.high, b.high)
    return False


class EvaluatedPolicy:
    """
    The policy π that FQE evaluates, as a batched function of observation tensors returning actions in the
    dataset's convention (scaled to [-1, 1], or discrete indices as (batch, 1) floats).

    Where π is a torch policy of SB3's kind (every model of ours, SB3's DDPG/TD3/SAC/DQN/PPO...) whose
    observations are the dataset's as stored, its ``_predict`` runs on whole batches of tensors, the same call
    SB3's ``predict`` makes, so nothing is copied through numpy: a policy that squashes its output (``squash_output``)
    already acts in [-1, 1]; any other acts in env units, which ``predict`` would clip to the bounds, and is clipped
    and scaled here likewise. Anything else with ``predict(obs, deterministic=...)`` is called on numpy batches and
    its env-unit actions are clipped and scaled the same way.

    :param source: an SB3 model (``BaseAlgorithm``), an SB3 policy (``BasePolicy``), or any object with SB3's
        ``predict(observation, deterministic=...)`` returning ``(actions, state)`` in env units
    :param observation_space: the dataset's observation space
    :param action_space: the dataset's action space (a Box or a Discrete)
    :param deterministic: passed to π's ``predict``: True asks for its deterministic action (BCQ's fixed latents,
        VAE-BC's z = 0, SAC's mean, a classifier's most likely class), False for a fresh sample at every call
    """

    def __init__(
        self,
        source: Any,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        deterministic: bool = True,
    ) -> None:
        policy = source.policy if isinstance(source, BaseAlgorithm) else source
        if not isinstance(policy, BasePolicy) and not callable(getattr(source, "predict", None)):
            raise TypeError(
                "FQE evaluates a policy with SB3's predict(observation, deterministic=...); got "
                f"{type(source).__name__}"
            )
        if not isinstance(action_space, spaces.Box | spaces.Discrete):
            raise ValueError(f"FQE evaluates policies of Box or Discrete action spaces, got {action_space}")
        own_action_space = getattr(source, "action_space", None)
        if own_action_space is not None and not _same_action_space(own_action_space, action_space):
            raise ValueError(
                f"the evaluated policy acts in {own_action_space} but the dataset's action space is {action_space}"
            )
        own_observation_space = getattr(source, "observation_space", None)
        if own_observation_space is not None and own_observation_space.shape != observation_space.shape:
            raise ValueError(
                f"the evaluated policy reads observations of shape {own_observation_space.shape} but the dataset's "
                f"have shape {observation_space.shape}"
            )
        self.source = source
        self.observation_space = observation_space
        self.action_space = action_space
        self.deterministic = deterministic
        # Tensors straight into _predict only where SB3's predict would do nothing more than convert them (no
        # image transposition, no dict observations).
        self._torch_policy = (
            policy
            if isinstance(policy, BasePolicy)
            and isinstance(policy.observation_space, spaces.Box)
            and policy.observation_space.shape == observation_space.shape
            else None
        )
        if isinstance(action_space, spaces.Box):
            self._low = th.as_tensor(action_space.low, dtype=th.float32)
            self._high = th.as_tensor(action_space.high, dtype=th.float32)

    @property
    def name(self) -> str:
        """What is evaluated, for logs and reports."""
        return type(self.source).__name__

    def _scaled(self, actions: th.Tensor) -> th.Tensor:
        """Env-unit actions clipped to the bounds (as SB3's ``predict`` clips them), then scaled to [-1, 1]."""
        low, high = self._low.to(actions.device), self._high.to(actions.device)
        actions = th.maximum(th.minimum(actions, high), low)
        return 2.0 * (actions - low) / (high - low) - 1.0

    def __call__(self, obs: th.Tensor) -> th.Tensor:
        """
        π's actions at a batch of observations.

        :param obs: raw observations (batch, *obs_shape), as the dataset stores them
        :return: (batch, action_dim) scaled actions, or (batch, 1) float indices for a Discrete action space,
            on the device of ``obs``, without gradient
        """
        batch = obs.shape[0]
        if self._torch_policy is not None:
            policy = self._torch_policy
            policy.set_training_mode(False)
            with th.no_grad():
                actions = policy._predict(obs.to(policy.device), deterministic=self.deterministic).to(obs.device)
            if isinstance(self.action_space, spaces.Discrete):
                return actions.reshape(batch, 1).float()
            actions = actions.reshape(batch, -1).float()
            return actions if policy.squash_output else self._scaled(actions)
        predicted, _ = self.source.predict(obs.cpu().numpy(), deterministic=self.deterministic)
        actions = th.as_tensor(np.asarray(predicted), device=obs.device)
        if isinstance(self.action_space, spaces.Discrete):
            return actions.reshape(batch, 1).float()
        return self._scaled(actions.reshape(batch, -1).float())

    def predict(self, observation: Any, deterministic: bool | None = None) -> tuple[np.ndarray, Any]:
        """
        π's ``predict`` (env units), with this object's ``deterministic`` unless told otherwise.

        :param observation: observations as π's ``predict`` takes them
        :param deterministic: None: :attr:`deterministic`
        :return: actions and π's recurrent state
        """
        deterministic = self.deterministic if deterministic is None else deterministic
        return self.source.predict(observation, deterministic=deterministic)


class DiscreteQNetwork(nn.Module):
    """
    Q_θ(s, ·) for a Discrete action space: an MLP with one output per action.

    :param features_dim: size of the (flattened) observation
    :param n_actions: number of actions
    :param net_arch: hidden layer sizes
    :param activation_fn: hidden activation
    """

    optimizer: th.optim.Optimizer  # set by FQEPolicy, as SB3 sets its networks' optimizers

    def __init__(
        self, features_dim: int, n_actions: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU
    ) -> None:
        super().__init__()
        self.net = nn.Sequential(*create_mlp(features_dim, n_actions, net_arch, activation_fn))

    def forward(self, features: th.Tensor) -> th.Tensor:
        """:return: (batch, n_actions)"""
        return self.net(features)


class FQEPolicy(OfflinePolicy):
    """
    FQE's networks: Q_θ (``critic``) with its Adam optimizer and the target Q_θ' (``critic_target``) that the
    regression targets are computed with. A Box action space gets SB3's ``ContinuousCritic`` (the action joins the
    observation at the input); a Discrete one a network with one output per action.

    These networks do not act: :meth:`sb3_bcq.evaluation.FQE.predict` follows the evaluated policy.

    :param observation_space: observation space (Box)
    :param action_space: action space (Box or Discrete)
    :param lr_schedule: learning rate schedule of the optimizer
    :param net_arch: hidden layers of Q_θ (256-256)
    :param activation_fn: hidden activation (ReLU)
    :param features_extractor_class: observation flattener
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: SB3's image normalisation flag
    :param optimizer_class: optimizer (Adam)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``)
    """

    action_space: spaces.Box | spaces.Discrete
    critic: ContinuousCritic | DiscreteQNetwork
    critic_target: nn.Module

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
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
        self.discrete = isinstance(action_space, spaces.Discrete)
        self._build(lr_schedule)

    def _make_critic(self) -> ContinuousCritic | DiscreteQNetwork:
        if isinstance(self.action_space, spaces.Discrete):
            n_actions = int(self.action_space.n)
            return DiscreteQNetwork(self.features_extractor.features_dim, n_actions, self.net_arch, self.activation_fn)
        # Each critic owns its extractor: the target's is a copy, frozen with it, never the online critic's.
        extractor = self.make_features_extractor()
        return ContinuousCritic(
            self.observation_space,
            self.action_space,
            net_arch=self.net_arch,
            features_extractor=extractor,
            features_dim=extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            n_critics=1,
            share_features_extractor=False,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        # The discrete critics read the policy's extractor (`features`); the continuous ones own theirs.
        self.features_extractor = self.make_features_extractor()
        self.critic = self._make_critic()
        self.critic_target = self._frozen_copy(self.critic, self._make_critic())
        self.critic_target.train(False)
        self.critic.optimizer = self._make_optimizer(self.critic, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(net_arch=self.net_arch, activation_fn=self.activation_fn)
        return data

    def q_value(self, obs: th.Tensor, actions: th.Tensor, target: bool = False) -> th.Tensor:
        """
        Q_θ(s, a), or Q_θ'(s, a) with ``target``.

        :param obs: raw observations (batch, *obs_shape)
        :param actions: scaled actions (batch, action_dim), or discrete indices (batch, 1)
        :param target: read the target network
        :return: (batch, 1)
        """
        network = self.critic_target if target else self.critic
        if self.discrete:
            values = network(self.features(obs))
            return values.gather(1, actions.long().reshape(-1, 1))
        return network(obs, actions)[0]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        raise NotImplementedError("FQE's networks do not act: FQE.predict follows the evaluated policy")

    def set_training_mode(self, mode: bool) -> None:
        self.critic.train(mode)
        self.training = mode


MlpPolicy = FQEPolicy
