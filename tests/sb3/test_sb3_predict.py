"""
Port of SB3's tests/test_predict.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the
tests that run TD3, SAC or DQN (and the PPO-only Gym/VecEnv API check, which is about predict() alone),
parametrized over BCQ (both variants) and DiscreteBCQ. Only the models' construction differs
(tests/sb3/offline.py); SB3's assertions are kept as they are.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.envs import IdentityEnv
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import DummyVecEnv

from tests.sb3.offline import (
    BCQ_MODELS,
    DISCRETE_MODELS,
    N_STEPS,
    OFFLINE_MODELS,
    is_discrete,
    make_model,
    select_env_id,
)


class SubClassedBox(spaces.Box):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)


class CustomSubClassedSpaceEnv(gym.Env):
    def __init__(self):
        super().__init__()
        self.observation_space = SubClassedBox(-1, 1, shape=(2,), dtype=np.float32)
        self.action_space = SubClassedBox(-1, 1, shape=(2,), dtype=np.float32)

    def reset(self, seed=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, np.random.rand() > 0.5, False, {}


@pytest.mark.parametrize("env_cls", [CustomSubClassedSpaceEnv])
def test_env(env_cls):
    """SB3's test_env: the env used for testing is valid."""
    check_env(env_cls(), skip_render_check=True)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_auto_wrap(model_class, extra):
    """SB3's test_auto_wrap: an env is wrapped into a VecEnv automatically."""
    env = gym.make(select_env_id(model_class))
    model = make_model(model_class, extra, "MlpPolicy", env)
    model.learn(N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("device", ["cpu", "cuda", "auto"])
def test_predict(model_class, extra, device):
    """
    SB3's test_predict: predict() detects single and vectorized observations. SB3 runs every algorithm on both
    Pendulum-v1 and CartPole-v1 and returns early where the action space does not fit; here each model gets the
    env that fits it. SB3's special case for DQN sets ``exploration_rate = 1.0`` to check ε-greedy actions:
    DiscreteBCQ never explores (offline there is no ε), and its stochastic predictions are checked the same way.
    """
    if device == "cuda" and not th.cuda.is_available():
        pytest.skip("CUDA not available")
    env_id = select_env_id(model_class)

    # Test detection of different shapes by the predict method
    model = make_model(model_class, extra, "MlpPolicy", env_id, device=device)
    # Check that the policy is on the right device
    assert get_device(device).type == model.policy.device.type

    env = gym.make(env_id)
    vec_env = DummyVecEnv([lambda: gym.make(env_id), lambda: gym.make(env_id)])

    obs, _ = env.reset()
    action, _ = model.predict(obs)
    assert isinstance(action, np.ndarray)
    assert action.shape == env.action_space.shape
    assert env.action_space.contains(action)

    vec_env_obs = vec_env.reset()
    action, _ = model.predict(vec_env_obs)
    assert isinstance(action, np.ndarray)
    assert action.shape[0] == vec_env_obs.shape[0]

    # Special case for DQN to check the epsilon greedy exploration (see the docstring)
    if is_discrete(model_class):
        action, _ = model.predict(obs, deterministic=False)
        assert action.shape == env.action_space.shape
        assert env.action_space.contains(action)

        action, _ = model.predict(vec_env_obs, deterministic=False)
        assert action.shape[0] == vec_env_obs.shape[0]


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
def test_dqn_epsilon_greedy(model_class, extra):
    """
    SB3's test_dqn_epsilon_greedy: predict() with a Discrete observation space does not crash. SB3 sets
    ``exploration_rate = 1.0`` first; DiscreteBCQ has no ε (offline it never explores), and the attribute is left
    unset.
    """
    env = IdentityEnv(2)
    model = make_model(model_class, extra, "MlpPolicy", env)
    obs, _ = env.reset()
    # is vectorized should not crash with discrete obs
    action, _ = model.predict(obs, deterministic=False)
    assert env.action_space.contains(action)


@pytest.mark.parametrize(("model_class", "extra"), BCQ_MODELS)
def test_subclassed_space_env(model_class, extra):
    """SB3's test_subclassed_space_env (SAC, TD3): subclasses of Box are accepted as observation and action spaces."""
    env = CustomSubClassedSpaceEnv()
    model = make_model(model_class, extra, "MlpPolicy", env, policy_kwargs={"net_arch": [32]})
    model.learn(N_STEPS)
    obs, _ = env.reset()
    env.step(model.predict(obs))


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_mixing_gym_vecenv_api(model_class, extra):
    """SB3's test_mixing_gym_vecenv_api (run with PPO there): predict() refuses the (obs, info) tuple of reset()."""
    env = gym.make(select_env_id(model_class))
    model = make_model(model_class, extra, "MlpPolicy", env)
    # Reset return a tuple (obs, info)
    wrong_obs = env.reset()
    with pytest.raises(ValueError, match=r"mixing Gym API"):
        model.predict(wrong_obs)
