"""
How the ports of SB3's and sb3-contrib's tests build their models: only this differs from the originals.

SB3's tests write ``model_class("MlpPolicy", env, <online arguments>)`` and let ``learn()`` collect the data. Our
algorithms never step the env, so :func:`make_model` gives each model a small dataset of random transitions in
the same env (:func:`random_dataset`, filled the way SB3's collector fills its buffer) and drops the arguments
that only mean something online (the models refuse them by name). Sizes are kept tiny: networks of 16 units unless
the test chooses, a few hundred transitions, and ``learn()`` runs tens of gradient steps instead of SB3's hundreds
of env steps.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.envs import IdentityEnvBox
from stable_baselines3.common.vec_env import VecEnv

from sb3_bcq import BCQ, DiscreteBCQ

# The algorithms every port runs: both BCQ variants (continuous actions) and Discrete BCQ (discrete actions).
BCQ_MODELS = [
    pytest.param(BCQ, {"variant": "value"}, id="bcq"),
    pytest.param(BCQ, {"variant": "clipped_double_q"}, id="bcq_cdq"),
]
DISCRETE_MODELS = [pytest.param(DiscreteBCQ, {}, id="discrete_bcq")]
OFFLINE_MODELS = [*BCQ_MODELS, *DISCRETE_MODELS]

# Transitions in each dataset: more than either default batch (BCQ: 100, DiscreteBCQ: 64).
N_TRANSITIONS = 256
# The gradient steps of a `learn()` call where SB3 asks for 64 to 500 env steps.
N_STEPS = 8
# The gradient steps, and the mini-batch size, of a model that reads images (a CNN per network: costly on a CPU).
N_IMAGE_STEPS = 4
IMAGE_BATCH_SIZE = 8
# BCQ's networks when the test does not choose them (SB3's defaults are 400-300, and BCQ's later variant has a
# 750-750 VAE), and its candidates per state when acting (100 in the paper; predict() stays fast with 10).
TINY_NET = [16]
TINY_ACTION_SAMPLES = 10
# What an offline model says when it refuses an online-only argument (sb3_bcq.common.offline_arguments).
OFFLINE_REFUSAL = r"mean nothing offline"


def is_discrete(model_class: type) -> bool:
    """Whether the model acts in a Discrete action space (SB3's tests ask ``model_class == DQN``)."""
    return model_class is DiscreteBCQ


def select_env_id(model_class: type) -> str:
    """SB3's choice of env id: CartPole-v1 for the discrete algorithm, Pendulum-v1 otherwise."""
    return "CartPole-v1" if is_discrete(model_class) else "Pendulum-v1"


def select_env(model_class: type) -> gym.Env:
    """
    SB3's ``select_env`` of test_save_load.py: ``IdentityEnvBox(-10, 10)`` for continuous actions; DQN's
    ``IdentityEnv(10)`` has a Discrete observation space, which a dataset does not store, so CartPole-v1 instead.
    """
    return gym.make("CartPole-v1") if is_discrete(model_class) else IdentityEnvBox(-10, 10)


def store_actions(actions: np.ndarray, action_space: spaces.Space) -> np.ndarray:
    """Actions as SB3's buffer holds them: Box actions scaled to [-1, 1] (``policy.scale_action``), others as is."""
    if isinstance(action_space, spaces.Box):
        low, high = action_space.low, action_space.high
        return (2.0 * (actions - low) / (high - low) - 1.0).astype(np.float32)
    return actions


def random_dataset(env: gym.Env | VecEnv | str, n_transitions: int = N_TRANSITIONS, seed: int = 0) -> ReplayBuffer:
    """
    ``n_transitions`` transitions of uniformly random actions in ``env``, filled as SB3's collector fills its
    buffer: the env wrapped as the model wraps it (a VecEnv, channel-last images transposed), the real last
    observation of an episode as its next observation, and time-limit ends stored as timeouts.

    :param env: an env id, an env or a VecEnv (stepped here: the test resets it before using it again)
    :param n_transitions: the dataset's size (rounded down to a multiple of the number of envs)
    :param seed: seed of the env and of the random actions
    :return: a ``ReplayBuffer`` (a ``DictReplayBuffer`` for Dict observations) on the CPU
    """
    if isinstance(env, str):
        env = gym.make(env)
    venv = BaseAlgorithm._wrap_env(env, verbose=0, monitor_wrapper=False)
    n_envs = venv.num_envs
    buffer_class = DictReplayBuffer if isinstance(venv.observation_space, spaces.Dict) else ReplayBuffer
    buffer = buffer_class(n_transitions, venv.observation_space, venv.action_space, device="cpu", n_envs=n_envs)  # type: ignore[arg-type]
    venv.seed(seed)
    venv.action_space.seed(seed)
    obs = venv.reset()
    for _ in range(n_transitions // n_envs):
        actions = np.array([venv.action_space.sample() for _ in range(n_envs)])
        new_obs, rewards, dones, infos = venv.step(actions)
        next_obs = (
            {key: value.copy() for key, value in new_obs.items()} if isinstance(new_obs, dict) else new_obs.copy()
        )
        for i, done in enumerate(dones):
            terminal = infos[i].get("terminal_observation")
            if done and terminal is not None:
                if isinstance(next_obs, dict):
                    for key in next_obs:
                        next_obs[key][i] = terminal[key]
                else:
                    next_obs[i] = terminal
        buffer.add(obs, next_obs, store_actions(actions, venv.action_space), rewards, dones, infos)
        obs = new_obs
    return buffer


def tiny_policy_kwargs(model_class: type, policy_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """The test's policy arguments, with tiny networks where the test leaves them to the defaults."""
    policy_kwargs = dict(policy_kwargs or {})
    net_arch = policy_kwargs.setdefault("net_arch", TINY_NET)
    if model_class is BCQ:
        policy_kwargs.setdefault("n_action_samples", TINY_ACTION_SAMPLES)
        # The later variant's VAE is 750-750 whatever net_arch says (the first variant's follows a list net_arch):
        # the test's layers when it gives a list of them, tiny ones otherwise (SB3's empty or dict net_arch).
        plain = isinstance(net_arch, list) and net_arch and all(isinstance(size, int) for size in net_arch)
        policy_kwargs.setdefault("vae_net_arch", net_arch if plain else TINY_NET)
    return policy_kwargs


def make_model(
    model_class: type,
    extra: dict[str, Any],
    policy: str | type,
    env: gym.Env | VecEnv | str | None,
    dataset: ReplayBuffer | None = None,
    **kwargs: Any,
) -> Any:
    """
    SB3's ``model_class(policy, env, **kwargs)``, offline: with ``dataset`` (by default, random transitions in
    ``env``) as the fixed dataset, the variant's arguments ``extra`` and tiny networks (:func:`tiny_policy_kwargs`).

    :param model_class: BCQ or DiscreteBCQ
    :param extra: the parametrized model's own arguments (``{"variant": ...}`` for BCQ)
    :param policy: the policy, as SB3's test names it
    :param env: the env, as SB3's test passes it
    :param dataset: the dataset (None: :func:`random_dataset` of ``env``)
    :param kwargs: the test's other arguments (online-only ones already removed)
    """
    if dataset is None:
        dataset = random_dataset(env)  # type: ignore[arg-type]
    kwargs["policy_kwargs"] = tiny_policy_kwargs(model_class, kwargs.get("policy_kwargs"))
    if policy in ("CnnPolicy", "MultiInputPolicy"):
        kwargs.setdefault("batch_size", IMAGE_BATCH_SIZE)
    return model_class(policy, env, replay_buffer=dataset, **extra, **kwargs)


# What an offline model says when a callback needs env steps or episodes, which offline training has none of.
OFFLINE_NO_ENV_STEPS = r"(?s)offline.*(never steps the env|no env steps|no episodes)"


def short_eval_env(env_id: str, max_episode_steps: int = 20) -> gym.Env:
    """An evaluation env with short episodes: SB3's evaluations run Pendulum-v1's 200-step episodes, slow offline
    where every action is a BCQ forward pass over its candidates."""
    return gym.make(env_id, max_episode_steps=max_episode_steps)
