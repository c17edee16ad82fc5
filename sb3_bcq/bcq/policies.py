"""BCQ's networks (Section 4.2, Appendix D) and the policy that acts with them (Eq. 9).

Everything works in SB3's scaled action space [-1, 1]: the buffer holds actions scaled that way, the decoder and
the perturbation model output them, and :meth:`BCQPolicy.predict` unscales to env units at the edge.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
    create_mlp,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_bcq.common.policies import OfflinePolicy

DEFAULT_NET_ARCH = [400, 300]
# The author's public code (the later variant) uses a 750-750 VAE; Appendix D's version uses 400-300 everywhere.
VARIANT_VAE_NET_ARCH = {"value": DEFAULT_NET_ARCH, "clipped_double_q": [750, 750]}
VARIANTS = tuple(VARIANT_VAE_NET_ARCH)


class VAE(nn.Module):
    """
    The state-conditioned generative model G_ω = {E_ω1, D_ω2} (Section 4.2, Appendix D).

    The encoder E_ω1(s, a) gives the mean μ and standard deviation σ of a Gaussian over the latent z; the decoder
    D_ω2(s, z) maps a latent back to an action in [-1, 1] (tanh, Figure 6's actor output).

    :param features_dim: size of the (flattened) observation
    :param action_dim: size of the action
    :param latent_dim: J, size of the latent z
    :param net_arch: hidden layer sizes of encoder and decoder
    :param activation_fn: hidden activation
    :param latent_clip: when decoding without the encoder, z ~ N(0, 1) is clipped to [-latent_clip, latent_clip]
        "to limit generalization beyond previously seen actions" (Appendix D)
    :param log_std_bounds: the encoder's log σ is clamped to this range; the paper does not say, the author's
        public code clamps to [-4, 15] and so do we, so that σ neither vanishes nor overflows
    """

    # Set by the policy that builds it, as SB3's policies set their networks' optimizers and extractors.
    optimizer: th.optim.Optimizer
    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        latent_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        latent_clip: float = 0.5,
        log_std_bounds: tuple[float, float] = (-4.0, 15.0),
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.latent_dim = latent_dim
        self.latent_clip = latent_clip
        low, high = log_std_bounds
        self.log_std_bounds = (low, high)
        # Where the latent noise comes from: None is torch's global generator; a test or a caller that needs the
        # draws reproduced apart from everything else torch samples sets its own (on the VAE's device).
        self.generator: th.Generator | None = None
        self.encoder = nn.Sequential(*create_mlp(features_dim + action_dim, -1, net_arch, activation_fn))
        # With no hidden layer (net_arch=[]), μ and log σ are linear in (s, a).
        hidden = net_arch[-1] if net_arch else features_dim + action_dim
        self.mean = nn.Linear(hidden, latent_dim)
        self.log_std = nn.Linear(hidden, latent_dim)
        self.decoder = nn.Sequential(
            *create_mlp(features_dim + latent_dim, action_dim, net_arch, activation_fn, squash_output=True)
        )

    def encode(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        r"""
        :param obs: the observations' features, (batch, features_dim)
        :param actions: actions scaled to [-1, 1], (batch, action_dim)
        :return: μ and log σ of :math:`E_{\omega_1}(s, a)`
        """
        hidden = self.encoder(th.cat([obs, actions], dim=1))
        return self.mean(hidden), self.log_std(hidden).clamp(*self.log_std_bounds)

    def decode(self, obs: th.Tensor, latent: th.Tensor | None = None) -> th.Tensor:
        """
        D_ω2(s, z). Without a latent, one is drawn from the prior N(0, 1) and clipped (Appendix D).

        :param obs: (batch, features_dim)
        :param latent: (batch, latent_dim) or None
        :return: actions (batch, action_dim) in [-1, 1]
        """
        if latent is None:
            latent = self.noise(obs.shape[0], obs.device).clamp(-self.latent_clip, self.latent_clip)
        return self.decoder(th.cat([obs, latent], dim=1))

    def noise(self, batch: int, device: th.device) -> th.Tensor:
        """:return: (batch, latent_dim) standard normal draws from :attr:`generator`"""
        return th.randn(batch, self.latent_dim, device=device, generator=self.generator)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Reconstruct actions through the encoder with the reparametrisation z = μ + σ·ε (Eq. 13, Eq. 20).

        :return: reconstruction, μ, log σ
        """
        mean, log_std = self.encode(obs, actions)
        latent = mean + log_std.exp() * self.noise(mean.shape[0], mean.device)
        return self.decode(obs, latent), mean, log_std


class Perturbation(nn.Module):
    """
    The perturbation model ξ_φ(s, a, Φ): an adjustment in [-Φ, Φ] per action dimension, bounded by a tanh scaled
    by Φ after the last layer (Appendix D). The perturbed action a + ξ is clipped to [-1, 1] so that it stays a
    valid (scaled) action.

    :param features_dim: size of the (flattened) observation
    :param action_dim: size of the action
    :param net_arch: hidden layer sizes
    :param activation_fn: hidden activation
    :param phi: Φ, the largest adjustment, in scaled action units
    """

    # Set by the policy that builds it (see VAE).
    optimizer: th.optim.Optimizer
    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        features_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        phi: float = 0.05,
    ) -> None:
        super().__init__()
        self.phi = phi
        self.net = nn.Sequential(
            *create_mlp(features_dim + action_dim, action_dim, net_arch, activation_fn, squash_output=True)
        )

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: a + ξ_φ(s, a, Φ), clipped to [-1, 1]"""
        return (actions + self.phi * self.net(th.cat([obs, actions], dim=1))).clamp(-1.0, 1.0)


class ValueNetwork(nn.Module):
    """
    The value network V_ψ(s) that lowers the variance of the critic's target (Section 4.2).

    :param features_dim: size of the (flattened) observation
    :param net_arch: hidden layer sizes
    :param activation_fn: hidden activation
    """

    # Set by the policy that builds it (see VAE).
    optimizer: th.optim.Optimizer
    features_extractor: BaseFeaturesExtractor

    def __init__(self, features_dim: int, net_arch: list[int], activation_fn: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.net = nn.Sequential(*create_mlp(features_dim, 1, net_arch, activation_fn))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """:return: V(s), shape (batch, 1)"""
        return self.net(obs)


# The keys of SB3's dict form of ``net_arch`` that BCQ's networks read: the perturbation model (SB3's actor), the
# critic, the VAE and the value network.
NET_ARCH_KEYS = ("pi", "qf", "vae", "vf")


def resolve_net_arch(
    net_arch: list[int] | dict[str, list[int]] | None, vae_net_arch: list[int] | None, variant: str
) -> dict[str, list[int]]:
    """
    The hidden layers of each of BCQ's networks, from SB3's two forms of ``net_arch``: one list for every network,
    or a dict naming each (``pi``: the perturbation model, ``qf``: the critic, ``vae``, ``vf``: the value network;
    a network it leaves out keeps its default).

    :param net_arch: a list, a dict, or None (Figure 6's 400-300)
    :param vae_net_arch: the VAE's layers (None: ``net_arch``'s when it is a list given for the Algorithm 1 variant,
        the variant's default otherwise)
    :param variant: ``"value"`` or ``"clipped_double_q"``
    :return: the layers of each network, by the keys of :data:`NET_ARCH_KEYS`
    """
    if isinstance(net_arch, dict):
        unknown = sorted(set(net_arch) - set(NET_ARCH_KEYS))
        if unknown:
            raise ValueError(
                f"unknown net_arch key(s) {unknown}: BCQ's networks are {', '.join(NET_ARCH_KEYS)} (pi: the "
                "perturbation model, qf: the critic, vae: the VAE, vf: the value network)"
            )
        if vae_net_arch is not None and "vae" in net_arch and list(net_arch["vae"]) != list(vae_net_arch):
            raise ValueError(f"net_arch['vae']={net_arch['vae']} contradicts vae_net_arch={vae_net_arch}")
        layers = {key: list(net_arch.get(key, DEFAULT_NET_ARCH)) for key in NET_ARCH_KEYS}
        layers["vae"] = list(net_arch.get("vae", vae_net_arch or VARIANT_VAE_NET_ARCH[variant]))
        return layers
    shared = list(net_arch) if net_arch is not None else list(DEFAULT_NET_ARCH)
    if vae_net_arch is None:
        vae_net_arch = shared if net_arch is not None and variant == "value" else VARIANT_VAE_NET_ARCH[variant]
    return {"pi": shared, "qf": shared, "vae": list(vae_net_arch), "vf": shared}


class BCQPolicy(OfflinePolicy):
    r"""
    BCQ's networks and its policy, Eq. 9 of Fujimoto, Meger & Precup (ICML 2019): :math:`G_\omega` (``vae``),
    :math:`\xi_\phi` (``actor``), :math:`Q_\theta` (``critic``), :math:`V_\psi` (``value``) and its target
    (``value_target``), each with its own Adam optimizer; with ``variant="clipped_double_q"``, two critics with
    target copies (``critic_target``), a target perturbation model (``actor_target``) and no value network.

    ``predict(obs, deterministic)`` evaluates Eq. 9 for a batch of observations in one pass: each state's
    ``n_action_samples`` candidates are decoded, perturbed and scored by :math:`Q_\theta`, and the best is returned.
    ``deterministic=True`` decodes a fixed set of latent draws made when the policy was built (saved with the model),
    so that the action is a function of the state; ``deterministic=False`` fresh ones at each call, as the paper acts.

    :param observation_space: observation space (Box, Discrete, MultiDiscrete, MultiBinary; images with
        ``CnnPolicy``, Dict with ``MultiInputPolicy``)
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule of every optimizer
    :param variant: ``"value"`` (Algorithm 1, the default) or ``"clipped_double_q"`` (the later variant)
    :param net_arch: hidden layers of every network (Figure 6: 400-300), or SB3's dict form naming each network:
        ``pi`` (the perturbation model), ``qf`` (the critic), ``vae`` and ``vf`` (the value network)
    :param vae_net_arch: hidden layers of the VAE's encoder and decoder (default: 400-300, or 750-750 for the
        later variant)
    :param activation_fn: hidden activation (ReLU)
    :param latent_dim: J, size of the VAE latent (default: twice the action dimension, Section 5)
    :param latent_clip: clip of the prior latent when decoding without the encoder (0.5, Appendix D)
    :param log_std_bounds: clamp of the encoder's log σ (the author's code: [-4, 15])
    :param phi: :math:`\Phi`, the perturbation bound in scaled action units (0.05, Section 5)
    :param n_action_samples: candidates per state when acting (100, Appendix D)
    :param vae_weight_decay: L2 weight of the VAE's optimizer (0; Appendix B uses 1e-3 on random batches)
    :param features_extractor_class: the features extractor of every network (a flattener; ``CnnPolicy``: SB3's
        ``NatureCNN``, ``MultiInputPolicy``: its ``CombinedExtractor``)
    :param features_extractor_kwargs: its keyword arguments
    :param normalize_images: divide image observations by 255 (SB3's convention)
    :param optimizer_class: optimizer of every network (Adam, Table 1)
    :param optimizer_kwargs: its keyword arguments (default for Adam: ``fused=True``, same update, fewer kernels)
    :param share_features_extractor: False (TD3's default): each network reads the observations through an
        extractor of its own, trained by its optimizer, and each target network owns a copy of its network's. True:
        the online networks read one extractor, trained by the critic's loss alone (the others read its features
        without gradient), and the target networks one copy of it
    """

    action_space: spaces.Box
    vae: VAE
    actor: Perturbation
    critic: ContinuousCritic
    value: ValueNetwork | None
    value_target: ValueNetwork | None
    actor_target: Perturbation | None
    critic_target: ContinuousCritic | None
    fixed_latents: th.Tensor  # a registered buffer (see _build)

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        variant: str = "value",
        net_arch: list[int] | dict[str, list[int]] | None = None,
        vae_net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        latent_dim: int | None = None,
        latent_clip: float = 0.5,
        log_std_bounds: tuple[float, float] = (-4.0, 15.0),
        phi: float = 0.05,
        n_action_samples: int = 100,
        vae_weight_decay: float = 0.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = False,
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )
        action_dim = get_action_dim(action_space)
        self.variant = variant
        layers = resolve_net_arch(net_arch, vae_net_arch, variant)
        # As given (a list or SB3's dict), so that a saved policy is rebuilt from what its user wrote.
        self.net_arch = (
            {key: list(value) for key, value in net_arch.items()} if isinstance(net_arch, dict) else layers["pi"]
        )
        self.actor_net_arch, self.critic_net_arch, self.value_net_arch = layers["pi"], layers["qf"], layers["vf"]
        self.vae_net_arch = layers["vae"]
        self.activation_fn = activation_fn
        self.latent_dim = latent_dim if latent_dim is not None else 2 * action_dim
        self.latent_clip = latent_clip
        low, high = log_std_bounds
        self.log_std_bounds = (low, high)
        self.phi = phi
        self.n_action_samples = n_action_samples
        self.vae_weight_decay = vae_weight_decay
        self.share_features_extractor = share_features_extractor
        for name, value in (("phi", phi), ("latent_clip", latent_clip), ("vae_weight_decay", vae_weight_decay)):
            if value < 0:
                raise ValueError(f"{name} must be non-negative, got {value}")
        if self.latent_dim < 1 or n_action_samples < 1:
            raise ValueError(
                f"latent_dim and n_action_samples must be positive, got {self.latent_dim}, {n_action_samples}"
            )
        self._build(lr_schedule)

    def _build(self, lr_schedule: Schedule) -> None:
        # The online networks' extractor when they share one (None: each makes its own); the targets' copy of it.
        shared = self.make_features_extractor() if self.share_features_extractor else None
        shared_target = self.make_features_extractor() if shared is not None else None
        self.vae = self._make_vae(shared)
        self.actor = self._make_actor(shared)
        self.critic = self._make_critic(n_critics=2 if self.variant == "clipped_double_q" else 1, extractor=shared)
        # SB3's policies name their observation reader features_extractor: here the critic's (read by `features`).
        self.features_extractor = self.critic.features_extractor
        self.vae.optimizer = self._make_optimizer(
            self._trained(self.vae), lr_schedule, weight_decay=self.vae_weight_decay
        )
        self.actor.optimizer = self._make_optimizer(self._trained(self.actor), lr_schedule)
        self.critic.optimizer = self._make_optimizer(self.critic, lr_schedule)
        self.value = self.value_target = self.actor_target = self.critic_target = None
        # A shared target extractor follows both the critic and the perturbation model in the later variant: it is
        # updated twice per step, at an effective rate near 2τ (as SB3's TD3 with a shared extractor).
        if self.variant == "clipped_double_q":
            self.actor_target = self._frozen_copy(self.actor, self._make_actor(shared_target))
            self.critic_target = self._frozen_copy(self.critic, self._make_critic(2, extractor=shared_target))
        else:
            self.value = self._make_value(shared)
            self.value_target = self._frozen_copy(self.value, self._make_value(shared_target))
            self.value.optimizer = self._make_optimizer(self._trained(self.value), lr_schedule)

        # The latents that make predict(deterministic=True) a function of the state (see the class docstring).
        fixed = th.randn(self.n_action_samples, self.latent_dim).clamp(-self.latent_clip, self.latent_clip)
        self.register_buffer("fixed_latents", fixed)
        # Every ReLU of the networks' own layers follows a Linear layer, whose backward needs its input and weight
        # but not its output: the activation may overwrite that output instead of writing a new tensor (one pass
        # less over the N·n rows of Eq. 11's candidates; autograd's version counter would catch any use that needed
        # the old values). A features extractor is the user's to choose, so its layers are left as they are.
        for name, layer in self.named_modules():
            if isinstance(layer, nn.ReLU) and "features_extractor" not in name:
                layer.inplace = True

    def _trained(self, network: nn.Module) -> list[nn.Parameter]:
        """What ``network``'s optimizer steps: its parameters, less a shared extractor's (the critic's to train)."""
        if not self.share_features_extractor:
            return list(network.parameters())
        shared = {id(param) for param in self.critic.features_extractor.parameters()}
        return [param for param in network.parameters() if id(param) not in shared]

    def _extractor(self, shared: BaseFeaturesExtractor | None) -> BaseFeaturesExtractor:
        """A network's features extractor: the shared one, or one of its own."""
        return shared if shared is not None else self.make_features_extractor()

    def _make_vae(self, shared: BaseFeaturesExtractor | None = None) -> VAE:
        extractor = self._extractor(shared)
        action_dim = get_action_dim(self.action_space)
        vae = VAE(
            extractor.features_dim,
            action_dim,
            self.latent_dim,
            self.vae_net_arch,
            self.activation_fn,
            self.latent_clip,
            self.log_std_bounds,
        )
        vae.features_extractor = extractor
        return vae

    def _make_actor(self, shared: BaseFeaturesExtractor | None = None) -> Perturbation:
        extractor = self._extractor(shared)
        action_dim = get_action_dim(self.action_space)
        actor = Perturbation(extractor.features_dim, action_dim, self.actor_net_arch, self.activation_fn, self.phi)
        actor.features_extractor = extractor
        return actor

    def _make_value(self, shared: BaseFeaturesExtractor | None = None) -> ValueNetwork:
        extractor = self._extractor(shared)
        value = ValueNetwork(extractor.features_dim, self.value_net_arch, self.activation_fn)
        value.features_extractor = extractor
        return value

    def _make_critic(self, n_critics: int, extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        extractor = self._extractor(extractor)
        return ContinuousCritic(
            self.observation_space,
            self.action_space,
            net_arch=self.critic_net_arch,
            features_extractor=extractor,
            features_dim=extractor.features_dim,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
            n_critics=n_critics,
            share_features_extractor=False,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            variant=self.variant,
            net_arch=self.net_arch,
            vae_net_arch=self.vae_net_arch,
            activation_fn=self.activation_fn,
            latent_dim=self.latent_dim,
            latent_clip=self.latent_clip,
            log_std_bounds=self.log_std_bounds,
            phi=self.phi,
            n_action_samples=self.n_action_samples,
            vae_weight_decay=self.vae_weight_decay,
            share_features_extractor=self.share_features_extractor,
        )
        return data

    def network_features(self, obs: PyTorchObs, network: VAE | Perturbation | ValueNetwork) -> th.Tensor:
        """
        The observations as ``network`` (the VAE, the perturbation model, the value network or a target copy)
        reads them: SB3's preprocessing, then the network's features extractor. A shared extractor is trained by
        the critic alone, so the other networks read it without gradient.

        :param obs: observations ``(batch, *obs_shape)``, or a dict of them
        :param network: the network whose extractor to use
        :return: (batch, features_dim)
        """
        with th.set_grad_enabled(th.is_grad_enabled() and not self.share_features_extractor):
            return self.extract_features(obs, network.features_extractor)

    def q_value(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        r"""
        :math:`Q_\theta(s, a)` of the (first) critic.

        :param obs: observations ``(batch, *obs_shape)``, or a dict of them
        :param actions: actions scaled to [-1, 1], (batch, action_dim)
        :return: shape (batch, 1)
        """
        # SB3 types q1_forward's obs as a tensor; its extract_features reads a dict too (MultiInputPolicy).
        return self.critic.q1_forward(obs, actions)  # type: ignore[arg-type]

    def select_action(self, obs: PyTorchObs, latents: th.Tensor | None = None) -> th.Tensor:
        """
        Eq. 9 for a batch of states: π(s) = argmax_{a_i} Q_θ(s, a_i + ξ_φ(s, a_i, Φ)), a_i ~ G_ω(s).

        :param obs: observations ``(batch, *obs_shape)``, or a dict of them
        :param latents: (n_action_samples, latent_dim) latents shared by every state, or None for fresh draws
        :return: actions (batch, action_dim) in [-1, 1]
        """
        n, batch = self.n_action_samples, observation_batch(obs)
        # every state repeated n times, candidates of a state adjacent
        states = repeat_states(obs, n)
        if latents is not None:
            latents = latents.repeat(batch, 1)
        sampled = self.vae.decode(self.network_features(states, self.vae), latents)
        candidates = self.actor(self.network_features(states, self.actor), sampled)
        scores = self.q_value(states, candidates).view(batch, n)
        best = scores.argmax(dim=1)
        return candidates.view(batch, n, -1)[th.arange(batch, device=candidates.device), best]

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.select_action(observation, self.fixed_latents if deterministic else None)

    def set_training_mode(self, mode: bool) -> None:
        self.vae.train(mode)
        self.actor.train(mode)
        self.critic.set_training_mode(mode)
        if self.value is not None:
            self.value.train(mode)
        self.training = mode


def observation_batch(obs: PyTorchObs) -> int:
    """:return: the number of observations in a batch (a tensor, or a dict of tensors)"""
    return next(iter(obs.values())).shape[0] if isinstance(obs, dict) else obs.shape[0]


def repeat_states(obs: PyTorchObs, n: int) -> PyTorchObs:
    """(batch, *obs_shape) -> (batch * n, *obs_shape), each state's n copies adjacent; a dict key by key."""
    if isinstance(obs, dict):
        return {key: value.repeat_interleave(n, dim=0) for key, value in obs.items()}
    return obs.repeat_interleave(n, dim=0)


class BCQCnnPolicy(BCQPolicy):
    """
    :class:`BCQPolicy` for image observations: SB3's ``NatureCNN`` as every network's features extractor.

    :param observation_space: an image space (SB3 transposes channel-last images before the policy)
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule of every optimizer
    :param features_extractor_class: every network's features extractor (``NatureCNN``)
    :param kwargs: the other arguments of :class:`BCQPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class BCQMultiInputPolicy(BCQPolicy):
    """
    :class:`BCQPolicy` for Dict observations: SB3's ``CombinedExtractor`` (a CNN per image, a flattener per vector)
    as every network's features extractor.

    :param observation_space: a Dict space
    :param action_space: action space (Box)
    :param lr_schedule: learning rate schedule of every optimizer
    :param features_extractor_class: every network's features extractor (``CombinedExtractor``)
    :param kwargs: the other arguments of :class:`BCQPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


MlpPolicy = BCQPolicy
CnnPolicy = BCQCnnPolicy
MultiInputPolicy = BCQMultiInputPolicy
