"""
Port of SB3's tests/test_spaces.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the
tests that run SAC, TD3, DDPG or DQN, parametrized over BCQ (both variants) and DiscreteBCQ. Only the models'
construction differs (tests/sb3/offline.py); SB3's assertions are kept as they are, except gSDE's, an exploration
scheme that has no meaning offline (the test asserts the error that says so). Time limits are 20 steps where SB3's
are 100 or 200, to keep evaluations quick.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.spaces.space import Space
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from tests.sb3.offline import (
    BCQ_MODELS,
    DISCRETE_MODELS,
    N_STEPS,
    OFFLINE_MODELS,
    OFFLINE_REFUSAL,
    is_discrete,
    make_model,
    random_dataset,
)

BOX_SPACE_FLOAT64 = spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float64)
BOX_SPACE_FLOAT32 = spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float32)
MAX_EPISODE_STEPS = 20


@dataclass
class DummyEnv(gym.Env):
    observation_space: Space
    action_space: Space

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            super().reset(seed=seed)
        return self.observation_space.sample(), {}


class DummyMultidimensionalAction(DummyEnv):
    def __init__(self):
        super().__init__(
            BOX_SPACE_FLOAT32,
            spaces.Box(low=-1, high=1, shape=(2, 2), dtype=np.float32),
        )


class DummyMultiBinary(DummyEnv):
    def __init__(self, n):
        super().__init__(
            spaces.MultiBinary(n),
            BOX_SPACE_FLOAT32,
        )


class DummyMultiDiscreteSpace(DummyEnv):
    def __init__(self, nvec):
        super().__init__(
            spaces.MultiDiscrete(nvec),
            BOX_SPACE_FLOAT32,
        )


@pytest.mark.parametrize(
    "env",
    [
        DummyMultiDiscreteSpace([4, 3]),
        DummyMultiBinary(8),
        DummyMultiBinary((3, 2)),
        DummyMultidimensionalAction(),
    ],
)
def test_env(env):
    """SB3's test_env: the envs used for testing are valid."""
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("env", [DummyMultiDiscreteSpace([4, 3]), DummyMultiBinary(8), DummyMultiBinary((3, 2))])
def test_identity_spaces(model_class, extra, env):
    """
    SB3's test_identity_spaces (SAC, TD3, DQN): MultiDiscrete and MultiBinary observation spaces are supported.
    """
    # DQN only support discrete actions
    if is_discrete(model_class):
        env.action_space = spaces.Discrete(4)

    env = gym.wrappers.TimeLimit(env, max_episode_steps=MAX_EPISODE_STEPS)

    model = make_model(model_class, extra, "MlpPolicy", env, gamma=0.5, seed=1, policy_kwargs={"net_arch": [64]})
    model.learn(total_timesteps=N_STEPS)

    evaluate_policy(model, env, n_eval_episodes=5, warn=False)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("env", ["Pendulum-v1", "CartPole-v1", DummyMultidimensionalAction()])
def test_action_spaces(model_class, extra, env):
    """
    SB3's test_action_spaces: each algorithm accepts the action spaces it supports, and refuses the others with an
    AssertionError (the dataset given to the refused model is of the same env).
    """
    if is_discrete(model_class):
        supported_action_space = env == "CartPole-v1"
    else:
        supported_action_space = env == "Pendulum-v1" or isinstance(env, DummyMultidimensionalAction)

    if supported_action_space:
        model = make_model(model_class, extra, "MlpPolicy", env)
        if isinstance(env, DummyMultidimensionalAction):
            model.learn(N_STEPS)
    else:
        dataset = random_dataset(env)
        with pytest.raises(AssertionError):
            model_class("MlpPolicy", env, replay_buffer=dataset, **extra)


@pytest.mark.parametrize(("model_class", "extra"), BCQ_MODELS)
def test_sde_multi_dim(model_class, extra):
    """
    SB3's test_sde_multi_dim (SAC): gSDE with a multi-dimensional action space. gSDE explores, which offline
    training never does: its arguments are refused with an error naming the reason.
    """
    with pytest.raises(ValueError, match=rf"sde_sample_freq, use_sde, use_sde_at_warmup {OFFLINE_REFUSAL}"):
        make_model(
            model_class,
            extra,
            "MlpPolicy",
            DummyMultidimensionalAction(),
            use_sde=True,
            sde_sample_freq=2,
            use_sde_at_warmup=True,
        ).learn(20)


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
@pytest.mark.parametrize("env", ["Taxi-v3"])
def test_discrete_obs_space(model_class, extra, env):
    """SB3's test_discrete_obs_space (DQN): a Discrete observation space (Taxi), with two envs."""
    env = _make_env_safe(env, n_envs=2, seed=0)
    make_model(model_class, extra, "MlpPolicy", env).learn(N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), BCQ_MODELS)
@pytest.mark.parametrize(
    "obs_space",
    [
        BOX_SPACE_FLOAT32,
        BOX_SPACE_FLOAT64,
        spaces.Dict({"a": BOX_SPACE_FLOAT32, "b": BOX_SPACE_FLOAT32}),
        spaces.Dict({"a": BOX_SPACE_FLOAT32, "b": BOX_SPACE_FLOAT64}),
    ],
)
@pytest.mark.parametrize(
    "action_space",
    [
        BOX_SPACE_FLOAT32,
        BOX_SPACE_FLOAT64,
    ],
)
def test_float64_action_space(model_class, extra, obs_space, action_space):
    """SB3's test_float64_action_space (SAC, TD3, DDPG): predict() returns actions of the action space's dtype."""
    env = DummyEnv(obs_space, action_space)
    env = gym.wrappers.TimeLimit(env, max_episode_steps=MAX_EPISODE_STEPS)
    policy = "MultiInputPolicy" if isinstance(env.observation_space, spaces.Dict) else "MlpPolicy"

    kwargs = {"policy_kwargs": {"net_arch": [12]}}

    model = make_model(model_class, extra, policy, env, **kwargs)
    model.learn(N_STEPS)
    initial_obs, _ = env.reset()
    action, _ = model.predict(initial_obs, deterministic=False)
    assert action.dtype == env.action_space.dtype


def _make_env_safe(env_id, **kwargs):
    try:
        return make_vec_env(env_id, **kwargs)
    except gym.error.DeprecatedEnv:
        # map deprecated to new (better extendability for this)
        fallback_map = {
            # as of gymnasium 1.3.0 Taxi-v3 is deprecated
            "Taxi-v3": "Taxi-v4",
        }
        if env_id in fallback_map:
            return make_vec_env(fallback_map[env_id], **kwargs)
        raise
