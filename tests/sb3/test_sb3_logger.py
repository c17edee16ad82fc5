"""
Port of SB3's tests/test_logger.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the
tests that run DQN, parametrized over BCQ (both variants) and DiscreteBCQ; sb3-contrib's
test_ep_buffers_stats_window_size (tests/test_run.py, QR-DQN) is the same test. Only the models' construction
differs (tests/sb3/offline.py); SB3's assertions are kept as they are, except test_fps_logger's, which measure env
steps that offline training never takes (the test says what it asserts instead).
"""

from __future__ import annotations

import time
from unittest import mock

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.logger import Logger

from tests.sb3.offline import DISCRETE_MODELS, N_STEPS, OFFLINE_MODELS, make_model, random_dataset, select_env_id


class TimeDelayEnv(gym.Env):
    """
    Gym env for testing FPS logging.
    """

    def __init__(self, delay: float = 0.01):
        super().__init__()
        self.delay = delay
        self.observation_space = spaces.Box(low=-20.0, high=20.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self.n_steps = 0

    def reset(self, seed=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        self.n_steps += 1
        time.sleep(self.delay)
        obs = self.observation_space.sample()
        return obs, 0.0, True, False, {}


@pytest.mark.parametrize("env_cls", [TimeDelayEnv])
def test_env(env_cls):
    """SB3's test_env: the env used for testing is valid."""
    check_env(env_cls(), skip_render_check=True)


class InMemoryLogger(Logger):
    """
    Logger that keeps key/value pairs in memory without any writers.
    """

    def __init__(self):
        super().__init__("", [])

    def dump(self, step: int = 0) -> None:
        pass


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
def test_fps_logger(tmp_path, model_class, extra):
    """
    SB3's test_fps_logger (DQN): with an env that takes 1 ms a step, time/fps is at most 1000, at each learn() and
    after num_timesteps is changed by hand. Offline, fps counts gradient steps, and learn() never steps the env,
    so its delay bounds nothing: the test asserts instead that the env is not stepped, that time/fps is logged, and
    that it is computed afresh at each learn() (the same order of magnitude after num_timesteps jumps to 20 000,
    not 20 000 steps over the call's duration).
    """
    logger = InMemoryLogger()
    max_fps = 1000
    env = TimeDelayEnv(1 / max_fps)
    dataset = random_dataset(TimeDelayEnv(0.0))
    model = make_model(model_class, extra, "MlpPolicy", env, dataset=dataset, verbose=1)
    model.set_logger(logger)

    model.learn(N_STEPS, log_interval=1)
    first_fps = logger.name_to_value["time/fps"]
    assert first_fps > 0 and env.n_steps == 0

    # second time, FPS should be the same
    model.learn(N_STEPS, log_interval=1)
    assert 0 < logger.name_to_value["time/fps"] <= 100 * first_fps

    # Artificially increase num_timesteps to check
    # that fps computation is reset at each call to learn()
    model.num_timesteps = 20_000

    # third time, FPS should be the same
    model.learn(N_STEPS, log_interval=1, reset_num_timesteps=False)
    assert 0 < logger.name_to_value["time/fps"] <= 100 * first_fps
    assert env.n_steps == 0


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_fps_no_div_zero(model_class, extra):
    """
    SB3's test_fps_no_div_zero: with a constant clock (low-precision timers on short runs), computing the fps does
    not divide by zero.
    """
    model = make_model(model_class, extra, "MlpPolicy", select_env_id(model_class))
    with mock.patch("time.time", lambda: 42.0), mock.patch("time.time_ns", lambda: 42.0):
        model.learn(total_timesteps=N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("stats_window_size", [1, 42])
def test_ep_buffers_stats_window_size(model_class, extra, stats_window_size):
    """SB3's test_ep_buffers_stats_window_size: the episode buffers have the length set by stats_window_size."""
    model = make_model(model_class, extra, "MlpPolicy", select_env_id(model_class), stats_window_size=stats_window_size)
    model.learn(total_timesteps=10)
    assert model.ep_info_buffer.maxlen == stats_window_size
    assert model.ep_success_buffer.maxlen == stats_window_size
