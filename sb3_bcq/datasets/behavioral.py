"""The behavioural DDPG of the paper (Section 3.2, Appendix D), as SB3's own ``DDPG`` with a policy class of ours.

Appendix D's DDPG deviates from the default architecture "to mimic the original implementation more closely": the
critic receives the action only at its second layer (Figure 7), the critic has L2 regularisation of weight 1e-2,
and the actor learns at 1e-4 while the critic keeps Table 1's 1e-3. SB3's ``TD3Policy`` (which DDPG uses)
concatenates the action with the state at the input and gives both networks one learning rate and one optimizer
setting; :class:`PaperDDPGPolicy` changes exactly those three things and nothing else. The rest of Appendix D is
plain SB3 configuration, set by :func:`make_behavioral_ddpg`:

- batch 100, τ = 0.005, γ = 0.99, Adam (Table 1), actor 400-300 with a tanh output (Figure 6);
- "trained after each episode by applying one training iteration per each time step in the episode"
  (Appendix C): ``train_freq=(1, "episode"), gradient_steps=-1``;
- uniformly random actions for the first 10k steps on HalfCheetah and 1k on Hopper and Walker2d (Appendix D):
  ``learning_starts``. SB3 adds the exploration noise to those random actions too; :class:`GaussianNoise` stays
  silent during the warm-up so that they are uniform, as in the paper.

SB3 does not train during the warm-up; the author's code (Fujimoto et al., 2018) trains after every episode from
the start. The first gradient steps therefore come after the episode that crosses ``learning_starts``.
``make_behavioral_ddpg(..., paper=False)`` gives SB3's stock DDPG instead (SB3's policy, learning rates, batch 256,
``learning_starts=100``, one gradient step per env step), with the same exploration noise.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from sb3_bcq.datasets.simstate import SimStateRecorder

# Appendix D: "randomly selects actions for the first 10k time steps for HalfCheetah-v1, and 1k time steps for
# Hopper-v1 and Walker2d-v1", keyed by the env's name without its version.
PAPER_LEARNING_STARTS = {"HalfCheetah": 10_000, "Hopper": 1_000, "Walker2d": 1_000}
# Other envs: the paper does not say; 1k is the value of its two smaller tasks.
DEFAULT_LEARNING_STARTS = 1_000
PAPER_NET_ARCH = [400, 300]
# Second word of the seed of every noise generator, so that it never shares a stream with the env seeded alike.
NOISE_STREAM = 0x5B3


def env_name(env_id: str) -> str:
    """``"Hopper-v5"`` -> ``"Hopper"``; ids with a namespace keep it (``"ns/Name-v0"`` -> ``"ns/Name"``)."""
    return env_id.rsplit("-v", 1)[0]


def paper_learning_starts(env_id: str, default: int = DEFAULT_LEARNING_STARTS) -> int:
    """
    The number of uniformly random warm-up steps of Appendix D for an env.

    :param env_id: gymnasium id (any version)
    :param default: the value for envs the paper does not name
    :return: 10k for HalfCheetah, 1k for Hopper and Walker2d, ``default`` otherwise
    """
    return PAPER_LEARNING_STARTS.get(env_name(env_id), default)


def check_env(env_id: str) -> gym.Env:
    """
    Make an env for data collection, or raise a clear error: the id must be registered, the action space a bounded
    Box (data and policies live in SB3's scaled action space [-1, 1]) and the observation space a Box.

    :param env_id: gymnasium id
    :return: the env, made with ``gym.make``
    """
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"an env id must be a non-empty string, got {env_id!r}")
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        raise ValueError(f"unknown env id {env_id!r}: {error}") from None
    env = gym.make(env_id)
    problem = None
    space = env.action_space
    if not isinstance(space, spaces.Box):
        problem = f"{env_id} has a {type(space).__name__} action space; these datasets need a continuous (Box) one"
    elif not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        problem = f"{env_id}'s action space {space} is unbounded; actions are scaled to [-1, 1] from its bounds"
    elif not isinstance(env.observation_space, spaces.Box):
        problem = f"{env_id} has a {type(env.observation_space).__name__} observation space; a Box is needed"
    if problem is not None:
        env.close()
        raise ValueError(problem)
    return env


def make_env(env_id: str) -> gym.Env:
    """
    The env the behavioural agent acts in: ``SimStateRecorder(Monitor(gym.make(env_id)))``, so that SB3 sees the
    episode returns (Monitor) and every step's info carries the simulator state before it.

    :param env_id: gymnasium id (checked with :func:`check_env`)
    """
    return SimStateRecorder(Monitor(check_env(env_id)))


def make_vec_env(env_id: str) -> DummyVecEnv:
    """:return: :func:`make_env` in SB3's one-env ``DummyVecEnv`` (seeded by the model's ``set_random_seed``)"""
    check_env(env_id).close()  # fail here, with the clear error, rather than inside the VecEnv
    return DummyVecEnv([lambda: make_env(env_id)])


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
        optimizer = self.optimizer_class(parameters, lr=initial, **kwargs)  # type: ignore[call-arg]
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


class GaussianNoise(ActionNoise):
    """
    Exploration noise N(0, σ) in SB3's scaled action space, silent during the uniform warm-up.

    SB3 adds its action noise to the uniformly random warm-up actions as well (then clips); the paper's warm-up
    actions are uniform, so this noise returns zeros for its first ``warmup_steps`` draws (one draw per env step
    with one env). It draws from its own generator, so its stream is seeded and checkpointed with the model.

    :param std: σ, in units of the scaled action range (0.1 in Table 1, 0.5 for Batch 1)
    :param action_dim: size of the action
    :param warmup_steps: number of initial draws that return zeros (the DDPG's ``learning_starts``)
    :param seed: seed of the generator
    """

    def __init__(self, std: float, action_dim: int, warmup_steps: int = 0, seed: int | None = None) -> None:
        super().__init__()
        if not std >= 0:
            raise ValueError(f"the exploration noise std must be non-negative, got {std}")
        self.std = float(std)
        self.action_dim = int(action_dim)
        self.warmup_steps = int(warmup_steps)
        self.calls = 0
        # Not default_rng(seed): gymnasium seeds the env from the same integer, and equal bit streams would
        # correlate the noise with the env's reset states.
        self.rng = np.random.default_rng(None if seed is None else [seed, NOISE_STREAM])

    def __call__(self) -> np.ndarray:
        self.calls += 1
        if self.calls <= self.warmup_steps:
            return np.zeros(self.action_dim, dtype=np.float32)
        return self.rng.normal(0.0, self.std, self.action_dim).astype(np.float32)

    def __repr__(self) -> str:
        return f"GaussianNoise(std={self.std}, action_dim={self.action_dim}, warmup_steps={self.warmup_steps})"


def _env_id(env: GymEnv | str) -> str | None:
    if isinstance(env, str):
        return env
    spec = env.get_attr("spec", indices=[0])[0] if isinstance(env, VecEnv) else env.spec
    return None if spec is None else spec.id


def make_behavioral_ddpg(
    env: GymEnv | str,
    seed: int | None = None,
    paper: bool = True,
    exploration_std: float = 0.1,
    learning_starts: int | None = None,
    buffer_size: int = 1_000_000,
    net_arch: list[int] | None = None,
    learning_rate: float = 1e-3,
    actor_learning_rate: float = 1e-4,
    critic_weight_decay: float = 1e-2,
    batch_size: int = 100,
    tau: float = 0.005,
    gamma: float = 0.99,
    device: th.device | str = "cpu",
    verbose: int = 0,
    **ddpg_kwargs: Any,
) -> DDPG:
    """
    SB3's ``DDPG`` configured as the paper's behavioural agent (``paper=True``) or as SB3's stock DDPG.

    :param env: the env or its id (an id is made with :func:`make_vec_env`, which records simulator states;
        ``paper=True`` needs a single env: it trains after each episode)
    :param seed: seed of the model, the env and the exploration noise
    :param paper: Appendix D's DDPG (True) or SB3's stock ``DDPG("MlpPolicy", env)`` settings (False)
    :param exploration_std: σ of the Gaussian exploration noise, in the scaled action space (0.1, Table 1)
    :param learning_starts: uniformly random warm-up steps; None: :func:`paper_learning_starts` with
        ``paper=True``, SB3's default (100) otherwise
    :param buffer_size: replay buffer rows (the paper keeps every transition of a 1M-step run)
    :param net_arch: hidden sizes of actor and critic (None: 400-300, Figures 6-7)
    :param learning_rate: Adam learning rate of the critic (1e-3, Table 1); ``paper=True`` only
    :param actor_learning_rate: the actor's learning rate (1e-4, Appendix D); ``paper=True`` only
    :param critic_weight_decay: L2 weight on the critic (1e-2, Appendix D); ``paper=True`` only
    :param batch_size: mini-batch size (100, Table 1); ``paper=True`` only
    :param tau: target update rate τ (0.005, Table 1); ``paper=True`` only
    :param gamma: discount factor γ (0.99, Table 1); ``paper=True`` only
    :param device: torch device (SB3 runs MLPs fastest on the CPU)
    :param verbose: SB3 verbosity
    :param ddpg_kwargs: further ``DDPG`` arguments, applied last (they override the settings above)
    :return: an untrained ``stable_baselines3.DDPG``
    """
    env_id = _env_id(env)
    if isinstance(env, str):
        env = make_vec_env(env)
    if paper and isinstance(env, VecEnv) and env.num_envs != 1:
        raise ValueError("the paper's DDPG trains after each episode, which SB3 allows with one env only")
    if learning_starts is not None and learning_starts < 0:
        raise ValueError(f"learning_starts must be non-negative, got {learning_starts}")
    action_dim = int(np.prod(env.action_space.shape))
    if paper:
        warmup = paper_learning_starts(env_id or "") if learning_starts is None else learning_starts
        settings: dict[str, Any] = {
            "policy": PaperDDPGPolicy,
            "learning_rate": learning_rate,
            "buffer_size": buffer_size,
            "learning_starts": warmup,
            "batch_size": batch_size,
            "tau": tau,
            "gamma": gamma,
            "train_freq": (1, "episode"),
            "gradient_steps": -1,
            "action_noise": GaussianNoise(exploration_std, action_dim, warmup_steps=warmup, seed=seed),
            "policy_kwargs": {
                "net_arch": PAPER_NET_ARCH if net_arch is None else list(net_arch),
                "actor_learning_rate": actor_learning_rate,
                "critic_weight_decay": critic_weight_decay,
            },
        }
    else:
        settings = {
            "policy": "MlpPolicy",
            "buffer_size": buffer_size,
            "action_noise": NormalActionNoise(np.zeros(action_dim), exploration_std * np.ones(action_dim)),
        }
        if learning_starts is not None:
            settings["learning_starts"] = learning_starts
        if net_arch is not None:
            settings["policy_kwargs"] = {"net_arch": list(net_arch)}
    settings.update(ddpg_kwargs)
    policy = settings.pop("policy")
    return DDPG(policy, env, seed=seed, device=device, verbose=verbose, **settings)
