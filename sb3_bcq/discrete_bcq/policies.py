"""Discrete BCQ's network (Fujimoto, Conti, Ghavamzadeh & Pineau, 2019, Section 4) and the policy acting with it.

One network has two heads over the same observation: Q_θ(s, ·), one value per action, and the generative model
G_ω(· | s), the logits of a softmax over actions that imitates the dataset's behaviour. Non-image observations go
through two separate MLPs (256-256, as the authors' code for Box2D and toy tasks); images go through one shared
convolutional trunk (the Nature DQN's three layers) with a 512-unit hidden layer per head (the authors' Atari
network). ``MlpPolicy`` and ``CnnPolicy`` are these two.
"""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.common.errors import SpaceError
from sb3_bcq.common.policies import OfflinePolicy

MLP_NET_ARCH = [256, 256]  # the authors' FC network (Box2D / toy problems)
CNN_NET_ARCH = [512]  # the authors' Atari network: one 512-unit layer per head after the shared trunk


class NatureConvTrunk(BaseFeaturesExtractor):
    """
    The convolutional layers of the Nature DQN (Mnih et al., 2015): 32 8×8 filters of stride 4, 64 4×4 of stride
    2, 64 3×3 of stride 1, each followed by a ReLU, then flattened (3136 features for 84×84 frames). Unlike SB3's
    ``NatureCNN`` it stops before the fully connected layer by default: each head of Discrete BCQ has its own.
    Given ``features_dim`` (SB3's ``features_extractor_kwargs=dict(features_dim=...)``), it ends as ``NatureCNN``
    does, with a shared linear layer of that size and a ReLU.

    :param observation_space: a channel-first image space (SB3 transposes channel-last images before the policy)
    :param features_dim: the size of a shared linear layer after the convolutions (None: none, the authors' network)
    :param normalized_image: the images are floats already in [0, 1] (SB3's ``NatureCNN`` flag): their dtype is not
        checked
    """

    def __init__(
        self, observation_space: spaces.Box, features_dim: int | None = None, normalized_image: bool = False
    ) -> None:
        if not is_image_space(observation_space, check_channels=False, normalized_image=normalized_image):
            raise SpaceError(
                f"the Nature DQN's convolutions read images (a uint8 Box of 3 dimensions, channels first or last), "
                f"got {observation_space}; for other observations use MlpPolicy, for float images already in [0, 1] "
                "pass normalize_images=False and features_extractor_kwargs=dict(normalized_image=True)"
            )
        channels = observation_space.shape[0]
        cnn = nn.Sequential(
            nn.Conv2d(channels, 32, kernel_size=8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with th.no_grad():
            n_flatten = cnn(th.zeros(1, *observation_space.shape)).shape[1]
        if features_dim is not None and features_dim < 1:
            raise ValueError(f"features_dim must be positive, got {features_dim}")
        super().__init__(observation_space, n_flatten if features_dim is None else features_dim)
        self.cnn = cnn
        self.linear = (
            nn.Identity() if features_dim is None else nn.Sequential(nn.Linear(n_flatten, features_dim), nn.ReLU())
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))


class DiscreteBCQNetwork(BasePolicy):
    """
    Q_θ(s, ·) and the logits of G_ω(· | s) over a shared features extractor (a flattener for vectors, the Nature
    convolutional trunk for images), each head an MLP with ``net_arch`` hidden layers. A policy of its own, as
    SB3's DQN ``QNetwork`` is: ``predict`` acts with the batch-constrained argmax, ``save`` and ``load`` keep it.

    :param observation_space: observation space
    :param action_space: action space (Discrete)
    :param features_extractor: the shared trunk
    :param features_dim: its output size
    :param net_arch: hidden layers of each head
    :param activation_fn: hidden activation
    :param normalize_images: divide image observations by 255
    :param threshold: τ of the action set that ``predict`` chooses from (:func:`constrained_argmax`)
    """

    action_space: spaces.Discrete
    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        threshold: float = 0.3,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.features_dim = features_dim
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.threshold = threshold
        n_actions = int(action_space.n)
        self.q_head = nn.Sequential(*create_mlp(features_dim, n_actions, net_arch, activation_fn))
        self.imitation_head = nn.Sequential(*create_mlp(features_dim, n_actions, net_arch, activation_fn))

    def forward(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: observations as stored in the dataset ``(batch, *obs_shape)``, or a dict of them
        :return: Q(s, ·) and the imitation logits, each (batch, n_actions)
        """
        features = self.extract_features(obs, self.features_extractor)
        return self.q_head(features), self.imitation_head(features)

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        q_values, logits = self(observation)
        return constrained_argmax(q_values, logits, self.threshold).reshape(-1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            features_extractor=self.features_extractor,
            features_dim=self.features_dim,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            threshold=self.threshold,
        )
        return data


def allowed_actions(logits: th.Tensor, threshold: float) -> th.Tensor:
    """
    The batch-constrained action set: a with G(a | s) / max_â G(â | s) > τ. Computed from log-probabilities,
    log G(a | s) - max_â log G(â | s) > log τ, the same test without dividing small probabilities; the most likely
    action always passes (τ < 1).

    :param logits: imitation logits (batch, n_actions)
    :param threshold: τ in [0, 1)
    :return: (batch, n_actions) boolean mask
    """
    log_probs = logits.log_softmax(dim=1)
    log_ratio = log_probs - log_probs.max(dim=1, keepdim=True).values
    return log_ratio > (math.log(threshold) if threshold > 0 else -math.inf)


def constrained_argmax(q_values: th.Tensor, logits: th.Tensor, threshold: float) -> th.Tensor:
    """
    argmax of Q over the batch-constrained action set (:func:`allowed_actions`): actions below the threshold are
    never chosen, whatever their value.

    :param q_values: Q(s, ·), (batch, n_actions)
    :param logits: imitation logits at the same states
    :param threshold: τ
    :return: the chosen actions, (batch, 1) int64
    """
    masked = q_values.masked_fill(~allowed_actions(logits, threshold), -math.inf)
    return masked.argmax(dim=1, keepdim=True)


class DiscreteBCQPolicy(OfflinePolicy):
    """
    Discrete BCQ's network Q_θ / G_ω (``q_net``), its target copy (``q_net_target``, of which only the Q head is
    read) and one Adam optimizer for both heads, as in the authors' code.

    ``predict`` picks argmax_a Q_θ(s, a) over the actions with G_ω(a | s) / max_â G_ω(â | s) > τ, for a whole
    batch of observations in one pass; there is no randomness, so ``deterministic`` changes nothing (the authors
    evaluate with a random action w.p. 0.001 on Atari, 0 elsewhere; add exploration outside if you need it).

    :param observation_space: observation space (Box: vectors, or images for ``CnnPolicy``)
    :param action_space: action space (Discrete)
    :param lr_schedule: learning rate schedule of the optimizer
    :param threshold: τ, the imitation threshold of the action set (0.3); the algorithm sets it
    :param net_arch: hidden layers of each head (None: 256-256 for ``MlpPolicy``, 512 for ``CnnPolicy``)
    :param activation_fn: hidden activation (ReLU)
    :param features_extractor_class: the shared trunk (``FlattenExtractor``; ``NatureConvTrunk`` for ``CnnPolicy``)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255 (SB3's convention)
    :param optimizer_class: optimizer (Adam)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``; the Atari setting passes
        ``eps=1.5e-4``)
    """

    action_space: spaces.Discrete
    q_net: DiscreteBCQNetwork
    q_net_target: DiscreteBCQNetwork
    default_net_arch: list[int] = MLP_NET_ARCH

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        threshold: float = 0.3,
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
        if not normalize_images and issubclass(self.features_extractor_class, NatureConvTrunk):
            # As SB3 does for its NatureCNN: images the policy does not normalise are not checked as uint8 ones.
            self.features_extractor_kwargs = {**self.features_extractor_kwargs, "normalized_image": True}
        if not 0.0 <= threshold < 1.0:
            raise ValueError(f"threshold must lie in [0, 1) (the most likely action must pass), got {threshold}")
        self.threshold = threshold
        if net_arch is not None and (
            not isinstance(net_arch, list | tuple) or not all(isinstance(size, int) for size in net_arch)
        ):
            # As SB3's DQN: one list of hidden sizes, used by both heads (SB3's dict form names actor and critic).
            raise ValueError(f"DiscreteBCQ's net_arch is a list of hidden layer sizes for each head, got {net_arch!r}")
        self.net_arch = list(net_arch) if net_arch is not None else list(self.default_net_arch)
        self.activation_fn = activation_fn
        self._build(lr_schedule)

    def _make_network(self) -> DiscreteBCQNetwork:
        extractor = self.make_features_extractor()
        return DiscreteBCQNetwork(
            self.observation_space,
            self.action_space,
            extractor,
            extractor.features_dim,
            self.net_arch,
            self.activation_fn,
            self.normalize_images,
            self.threshold,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self._make_network()
        # The target owns its copy of the extractor, in evaluation mode (batch normalisation reads its statistics).
        self.q_net_target = self._frozen_copy(self.q_net, self._make_network())
        self.q_net_target.set_training_mode(False)
        self.optimizer = self._make_optimizer(self.q_net, lr_schedule)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(threshold=self.threshold, net_arch=self.net_arch, activation_fn=self.activation_fn)
        return data

    def heads(self, obs: th.Tensor, target: bool = False) -> tuple[th.Tensor, th.Tensor]:
        """
        Q(s, ·) and the imitation logits of the online network (or of the target network).

        :param obs: observations as stored in the dataset ``(batch, *obs_shape)``, or a dict of them
        :param target: read the target network instead
        :return: two (batch, n_actions) tensors
        """
        return (self.q_net_target if target else self.q_net)(obs)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.q_net._predict(observation, deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.set_training_mode(mode)
        self.training = mode


class DiscreteBCQCnnPolicy(DiscreteBCQPolicy):
    """
    :class:`DiscreteBCQPolicy` for image observations (Atari): the Nature DQN's convolutional trunk shared by the
    two heads, 512 hidden units each (the authors' Atari network).

    :param observation_space: a channel-first image space
    :param action_space: action space (Discrete)
    :param lr_schedule: learning rate schedule of the optimizer
    :param threshold: τ (0.3)
    :param net_arch: hidden layers of each head (512)
    :param activation_fn: hidden activation (ReLU)
    :param features_extractor_class: the shared trunk (``NatureConvTrunk``)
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
        threshold: float = 0.3,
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
            threshold=threshold,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )


class DiscreteBCQMultiInputPolicy(DiscreteBCQPolicy):
    """
    :class:`DiscreteBCQPolicy` for Dict observations: SB3's ``CombinedExtractor`` (a CNN per image, a flattener
    per vector) shared by the two heads.

    :param observation_space: a Dict space
    :param action_space: action space (Discrete)
    :param lr_schedule: learning rate schedule of the optimizer
    :param features_extractor_class: the shared trunk (``CombinedExtractor``)
    :param kwargs: the other arguments of :class:`DiscreteBCQPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


MlpPolicy = DiscreteBCQPolicy
CnnPolicy = DiscreteBCQCnnPolicy
MultiInputPolicy = DiscreteBCQMultiInputPolicy
