"""
Port of SB3's tests/test_dict_env.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the
tests that run DQN, DDPG, SAC or TD3, parametrized over BCQ (both variants) and DiscreteBCQ; sb3-contrib's
tests/test_dict_env.py (Stable-Baselines-Team/stable-baselines3-contrib at 0ca7fdd8d1150bd3a48b86016a85db036efc3b6d)
repeats them for QR-DQN and TQC with the same assertions, so they are covered here. Only the models' construction
differs (tests/sb3/offline.py); SB3's assertions are kept as they are, except test_vec_normalize's: a dataset is
trained on as stored, so a VecNormalize env is refused with an error naming the reason (asserted there). Time
limits are 10 steps where SB3's are 100 (SimpleMultiObsEnv's own), to keep the image models' evaluations quick.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import SimpleMultiObsEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecFrameStack, VecNormalize

from tests.sb3.offline import (
    N_IMAGE_STEPS,
    N_STEPS,
    OFFLINE_MODELS,
    is_discrete,
    make_model,
    random_dataset,
)

MAX_EPISODE_STEPS = 10


class DummyDictEnv(gym.Env):
    """Custom Environment for testing purposes only"""

    metadata = {"render_modes": ["human"]}

    def __init__(
        self,
        use_discrete_actions=False,
        channel_last=False,
        nested_dict_obs=False,
        vec_only=False,
    ):
        super().__init__()
        if use_discrete_actions:
            self.action_space = spaces.Discrete(3)
        else:
            self.action_space = spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float32)
        N_CHANNELS = 1
        HEIGHT = 36
        WIDTH = 36

        obs_shape = (HEIGHT, WIDTH, N_CHANNELS) if channel_last else (N_CHANNELS, HEIGHT, WIDTH)

        self.observation_space = spaces.Dict(
            {
                # Image obs
                "img": spaces.Box(low=0, high=255, shape=obs_shape, dtype=np.uint8),
                # Vector obs
                "vec": spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float32),
                # Discrete obs
                "discrete": spaces.Discrete(4),
            }
        )

        # For checking consistency with normal MlpPolicy
        if vec_only:
            self.observation_space = spaces.Dict(
                {
                    # Vector obs
                    "vec": spaces.Box(low=-1, high=1, shape=(2,), dtype=np.float32),
                }
            )

        if nested_dict_obs:
            # Add dictionary observation inside observation space
            self.observation_space.spaces["nested-dict"] = spaces.Dict({"nested-dict-discrete": spaces.Discrete(4)})

    def seed(self, seed=None):
        if seed is not None:
            self.observation_space.seed(seed)

    def step(self, action):
        reward = 0.0
        terminated = truncated = False
        return self.observation_space.sample(), reward, terminated, truncated, {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.observation_space.seed(seed)
        return self.observation_space.sample(), {}

    def render(self):
        pass


def flat_copy(dict_buffer, observation_space: spaces.Box) -> ReplayBuffer:
    """The transitions of a Dict dataset of one "vec" key, as the flattened env's dataset."""
    n = dict_buffer.buffer_size if dict_buffer.full else dict_buffer.pos
    buffer = ReplayBuffer(n, observation_space, dict_buffer.action_space, device="cpu")
    for i in range(n):
        buffer.add(
            dict_buffer.observations["vec"][i],
            dict_buffer.next_observations["vec"][i],
            dict_buffer.actions[i],
            dict_buffer.rewards[i],
            dict_buffer.dones[i],
            [{"TimeLimit.truncated": bool(dict_buffer.timeouts[i, 0])}],
        )
    return buffer


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_consistency(model_class, extra):
    """
    SB3's test_consistency: a Dict observation of one vector and the same vector flattened give the same
    networks, hence the same actions before and after learning (on the same transitions here).
    """
    use_discrete_actions = is_discrete(model_class)
    dict_env = DummyDictEnv(use_discrete_actions=use_discrete_actions, vec_only=True)
    dict_env.seed(10)
    dict_env = gym.wrappers.TimeLimit(dict_env, 100)
    env = gym.wrappers.FlattenObservation(dict_env)
    obs, _ = dict_env.reset()

    n_steps = N_STEPS
    dict_dataset = random_dataset(dict_env)
    flat_dataset = flat_copy(dict_dataset, env.observation_space)

    kwargs = {"batch_size": 32}  # one mini-batch size for both (make_model's default differs for Dict policies)
    kwargs["policy_kwargs"] = {"net_arch": [8, 8]}
    dict_model = make_model(
        model_class, extra, "MultiInputPolicy", dict_env, dataset=dict_dataset, gamma=0.5, seed=1, **kwargs
    )
    action_before_learning_1, _ = dict_model.predict(obs, deterministic=True)
    dict_model.learn(total_timesteps=n_steps)

    # The cnn is not used in this test anyway
    normal_model = make_model(model_class, extra, "MlpPolicy", env, dataset=flat_dataset, gamma=0.5, seed=1, **kwargs)
    action_before_learning_2, _ = normal_model.predict(obs["vec"], deterministic=True)
    normal_model.learn(total_timesteps=n_steps)

    action_1, _ = dict_model.predict(obs, deterministic=True)
    action_2, _ = normal_model.predict(obs["vec"], deterministic=True)

    assert np.allclose(action_before_learning_1, action_before_learning_2)
    assert np.allclose(action_1, action_2)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("channel_last", [False, True])
def test_dict_spaces(model_class, extra, channel_last):
    """SB3's test_dict_spaces: mixed Dict observations (an image, a vector, a Discrete) with MultiInputPolicy."""
    use_discrete_actions = is_discrete(model_class)
    env = DummyDictEnv(use_discrete_actions=use_discrete_actions, channel_last=channel_last)
    env = gym.wrappers.TimeLimit(env, MAX_EPISODE_STEPS)

    kwargs = {
        "policy_kwargs": {
            "net_arch": [16],
            "features_extractor_kwargs": {"cnn_output_dim": 16},
        },
    }

    model = make_model(model_class, extra, "MultiInputPolicy", env, gamma=0.5, seed=1, **kwargs)

    model.learn(total_timesteps=N_IMAGE_STEPS)

    evaluate_policy(model, env, n_eval_episodes=5, warn=False)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_multiprocessing(model_class, extra):
    """
    SB3's test_multiprocessing (SAC, DQN): Dict observations from two envs in subprocesses (forked here, which
    starts them quickly).
    """
    use_discrete_actions = is_discrete(model_class)

    def make_env():
        env = DummyDictEnv(use_discrete_actions=use_discrete_actions, channel_last=False)
        env = gym.wrappers.TimeLimit(env, 50)
        return env

    env = make_vec_env(make_env, n_envs=2, vec_env_cls=SubprocVecEnv, vec_env_kwargs={"start_method": "fork"})

    kwargs = {
        "policy_kwargs": {
            "net_arch": [16],
            "features_extractor_kwargs": {"cnn_output_dim": 16},
        },
    }

    try:
        model = make_model(model_class, extra, "MultiInputPolicy", env, gamma=0.5, seed=1, **kwargs)

        model.learn(total_timesteps=N_IMAGE_STEPS)
    finally:
        env.close()


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("channel_last", [False, True])
def test_dict_vec_framestack(model_class, extra, channel_last):
    """SB3's test_dict_vec_framestack: Dict observations through VecFrameStack with MultiInputPolicy."""
    use_discrete_actions = is_discrete(model_class)
    channels_order = {"vec": None, "img": "last" if channel_last else "first"}
    env = DummyVecEnv(
        [
            lambda: gym.wrappers.TimeLimit(
                SimpleMultiObsEnv(random_start=True, discrete_actions=use_discrete_actions, channel_last=channel_last),
                MAX_EPISODE_STEPS,
            )
        ]
    )

    env = VecFrameStack(env, n_stack=3, channels_order=channels_order)

    kwargs = {
        "policy_kwargs": {
            "net_arch": [8],
            "features_extractor_kwargs": {"cnn_output_dim": 8},
        },
    }

    model = make_model(model_class, extra, "MultiInputPolicy", env, gamma=0.5, seed=1, **kwargs)

    model.learn(total_timesteps=N_IMAGE_STEPS)

    evaluate_policy(model, env, n_eval_episodes=5, warn=False)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_vec_normalize(model_class, extra):
    """
    SB3's test_vec_normalize: Dict observations through VecNormalize (the "vec" key normalized). Offline a dataset
    is trained on as stored, and learn() refuses a VecNormalize env with an error naming the reason (asserted).
    """
    env = DummyVecEnv(
        [lambda: gym.wrappers.TimeLimit(DummyDictEnv(use_discrete_actions=is_discrete(model_class)), 100)]
    )
    env = VecNormalize(env, norm_obs_keys=["vec"])

    kwargs = {
        "policy_kwargs": {
            "net_arch": [16],
            "features_extractor_kwargs": {"cnn_output_dim": 16},
        },
    }

    model = make_model(model_class, extra, "MultiInputPolicy", env, gamma=0.5, seed=1, **kwargs)

    with pytest.raises(ValueError, match=r"cannot apply VecNormalize statistics"):
        model.learn(total_timesteps=N_STEPS)
