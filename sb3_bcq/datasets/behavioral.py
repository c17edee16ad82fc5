"""The behavioural DDPG of the paper (Section 3.2, Appendix D), as SB3's own ``DDPG`` with a policy class of ours.

Appendix D's DDPG deviates from the default architecture (Figure 7's late-action critic, critic L2 1e-2, actor
learning rate 1e-4): :class:`~sb3_bcq.baselines.paper_ddpg.PaperDDPGPolicy`, which the offline DDPG baseline uses
too. The rest of Appendix D is plain SB3 configuration, set by :func:`make_behavioral_ddpg`:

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

Experts may instead be SB3's ``TD3`` (:func:`make_expert_td3`, ``algo="td3"`` in :func:`make_behavioral_agent`): a
stated deviation for scales whose DDPG experts stay weak in their budget (the author advises either for the experts,
sfujim/BCQ issue #11). The behavioural agents of Batches 1 and 2 are always the paper's DDPG.

A run's choice among these is one :class:`BehavioralSettings`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, TD3
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

# LateActionCritic and PaperDDPGPolicy keep their old import path here (zoo configs name
# sb3_bcq.datasets.behavioral.PaperDDPGPolicy); they live with the DDPG baseline, which trains with them too.
from sb3_bcq.baselines.paper_ddpg import PAPER_NET_ARCH, LateActionCritic, PaperDDPGPolicy  # noqa: F401
from sb3_bcq.common.arguments import positive_int, standard_deviation
from sb3_bcq.datasets.simstate import SimStateRecorder

# Appendix D: "randomly selects actions for the first 10k time steps for HalfCheetah-v1, and 1k time steps for
# Hopper-v1 and Walker2d-v1", keyed by the env's name without its version.
PAPER_LEARNING_STARTS = {"HalfCheetah": 10_000, "Hopper": 1_000, "Walker2d": 1_000}
# Other envs: the paper does not say; 1k is the value of its two smaller tasks.
DEFAULT_LEARNING_STARTS = 1_000
# What a behavioural or expert run trains, by the name its settings record (``algo``; absent: the paper's DDPG).
BEHAVIORAL_ALGOS: dict[str, type[DDPG] | type[TD3]] = {"ddpg": DDPG, "td3": TD3}
PAPER_EXPLORATION_STD = 0.1  # Table 1's exploration policy; Batch 2's behavioural DDPG; the experts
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
    action_dim = get_action_dim(env.action_space)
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


def make_expert_td3(
    env: GymEnv | str,
    seed: int | None = None,
    exploration_std: float = 0.1,
    learning_starts: int | None = None,
    buffer_size: int = 1_000_000,
    net_arch: list[int] | None = None,
    device: th.device | str = "cpu",
    verbose: int = 0,
    **td3_kwargs: Any,
) -> TD3:
    """
    SB3's ``TD3`` with the settings of the TD3 paper (Fujimoto et al., 2018, its evaluation section), which shares
    the BCQ paper's authors, era and protocol: 400-300 actor and critics, Adam with learning rate 1e-3 for both,
    batch 100, τ = 0.005, γ = 0.99, target policy noise N(0, 0.2) clipped to ±0.5, policy delay 2, N(0, 0.1)
    exploration, uniform warm-up steps as the DDPG's (Appendix D's per env), and one training iteration per time
    step of an episode after it ends, as the DDPG of :func:`make_behavioral_ddpg` trains.

    :param env: the env or its id (an id is made with :func:`make_vec_env`); a single env: it trains after each episode
    :param seed: seed of the model, the env and the exploration noise
    :param exploration_std: σ of the Gaussian exploration noise, in the scaled action space (0.1)
    :param learning_starts: uniformly random warm-up steps (None: :func:`paper_learning_starts`)
    :param buffer_size: replay buffer rows
    :param net_arch: hidden sizes of actor and critics (None: 400-300)
    :param device: torch device
    :param verbose: SB3 verbosity
    :param td3_kwargs: further ``TD3`` arguments, applied last
    :return: an untrained ``stable_baselines3.TD3``
    """
    env_id = _env_id(env)
    if isinstance(env, str):
        env = make_vec_env(env)
    if isinstance(env, VecEnv) and env.num_envs != 1:
        raise ValueError("the expert TD3 trains after each episode, which SB3 allows with one env only")
    if learning_starts is not None and learning_starts < 0:
        raise ValueError(f"learning_starts must be non-negative, got {learning_starts}")
    warmup = paper_learning_starts(env_id or "") if learning_starts is None else learning_starts
    action_dim = get_action_dim(env.action_space)
    settings: dict[str, Any] = {
        "learning_rate": 1e-3,
        "buffer_size": buffer_size,
        "learning_starts": warmup,
        "batch_size": 100,
        "tau": 0.005,
        "gamma": 0.99,
        "train_freq": (1, "episode"),
        "gradient_steps": -1,
        "policy_delay": 2,
        "target_policy_noise": 0.2,
        "target_noise_clip": 0.5,
        "action_noise": GaussianNoise(exploration_std, action_dim, warmup_steps=warmup, seed=seed),
        "policy_kwargs": {"net_arch": PAPER_NET_ARCH if net_arch is None else list(net_arch)},
    }
    settings.update(td3_kwargs)
    return TD3("MlpPolicy", env, seed=seed, device=device, verbose=verbose, **settings)


def make_behavioral_agent(env: GymEnv | str, algo: str = "ddpg", **kwargs: Any) -> DDPG | TD3:
    """
    The agent a behavioural or expert run trains: :func:`make_behavioral_ddpg` (``"ddpg"``) or
    :func:`make_expert_td3` (``"td3"``).

    :param env: the env or its id
    :param algo: a name of :data:`BEHAVIORAL_ALGOS`
    :param kwargs: the chosen function's arguments
    """
    behavioral_class(algo)  # refuses an unknown name
    return make_expert_td3(env, **kwargs) if algo == "td3" else make_behavioral_ddpg(env, **kwargs)


def behavioral_class(algo: str) -> type[DDPG] | type[TD3]:
    """
    :param algo: a name of :data:`BEHAVIORAL_ALGOS`
    :return: the SB3 class that trains it and loads its files
    :raises ValueError: for another name
    """
    if algo not in BEHAVIORAL_ALGOS:
        raise ValueError(f"unknown behavioural algorithm {algo!r} (known: {', '.join(BEHAVIORAL_ALGOS)})")
    return BEHAVIORAL_ALGOS[algo]


@dataclass(frozen=True)
class BehavioralSettings:
    """
    The agent a behavioural run trains: :func:`make_behavioral_agent`'s arguments beside the env, seed and device,
    checked once. A run's checkpoint must match them to be resumed.

    :param buffer_size: replay buffer rows
    :param exploration_std: σ of the Gaussian exploration noise, in the scaled action space (0.1, Table 1)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings (False, the paper's DDPG only)
    :param learning_starts: uniformly random warm-up steps (None: :func:`paper_learning_starts` with ``paper``,
        SB3's default otherwise)
    :param net_arch: hidden sizes (None: 400-300)
    :param ddpg_kwargs: further ``DDPG`` (or ``TD3``) arguments, applied last
    :param algo: a name of :data:`BEHAVIORAL_ALGOS` (``"td3"``: experts only)
    """

    buffer_size: int
    exploration_std: float = PAPER_EXPLORATION_STD
    paper: bool = True
    learning_starts: int | None = None
    net_arch: Sequence[int] | None = None
    ddpg_kwargs: Mapping[str, Any] | None = None
    algo: str = "ddpg"

    def __post_init__(self) -> None:
        object.__setattr__(self, "exploration_std", standard_deviation("exploration_std", self.exploration_std))
        object.__setattr__(self, "buffer_size", positive_int("buffer_size", self.buffer_size))
        behavioral_class(self.algo)
        if self.algo != "ddpg" and not self.paper:
            raise ValueError(
                f"paper=False (--stock) is SB3's stock DDPG; the {self.algo} expert has settings of its own"
            )
        if self.net_arch is not None:
            object.__setattr__(self, "net_arch", tuple(self.net_arch))

    def to_kwargs(self) -> dict[str, Any]:
        """
        :return: the arguments of :func:`make_behavioral_agent`, as a run records them; ``algo`` only for another
            agent than the paper's DDPG, whose runs record the settings they always did
        """
        return {
            **({"paper": self.paper} if self.algo == "ddpg" else {"algo": self.algo}),
            "exploration_std": self.exploration_std,
            "learning_starts": self.learning_starts,
            "buffer_size": self.buffer_size,
            "net_arch": None if self.net_arch is None else list(self.net_arch),
            **(self.ddpg_kwargs or {}),
        }
