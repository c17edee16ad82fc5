"""
Port of SB3's tests/test_run.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the tests
that run TD3, DDPG, SAC or DQN, parametrized over BCQ (both variants) and DiscreteBCQ. Only the models'
construction differs (tests/sb3/offline.py); SB3's assertions are kept as they are, except where the test is about
exploration noise, train_freq or gradient_steps, which have no meaning offline (every time step is one gradient
step, and nothing explores): there the test asserts the error that says so.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from tests.sb3.offline import (
    BCQ_MODELS,
    DISCRETE_MODELS,
    N_STEPS,
    OFFLINE_MODELS,
    OFFLINE_REFUSAL,
    is_discrete,
    make_model,
    random_dataset,
    select_env_id,
)

normal_action_noise = NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))


@pytest.mark.parametrize(("model_class", "extra"), BCQ_MODELS)
@pytest.mark.parametrize(
    "action_noise",
    [normal_action_noise, OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.1 * np.ones(1))],
)
def test_deterministic_pg(model_class, extra, action_noise):
    """
    SB3's test_deterministic_pg (TD3, DDPG) runs with exploration noise. Offline nothing explores: action_noise is
    refused with an error naming the reason, and the model runs without it.
    """
    kwargs = {"policy_kwargs": {"net_arch": [64, 64]}, "verbose": 1}
    with pytest.raises(ValueError, match=rf"action_noise {OFFLINE_REFUSAL} \(action_noise: offline training never"):
        make_model(model_class, extra, "MlpPolicy", "Pendulum-v1", action_noise=action_noise, **kwargs)
    model = make_model(model_class, extra, "MlpPolicy", "Pendulum-v1", **kwargs)
    model.learn(total_timesteps=N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_dqn(model_class, extra):
    """SB3's test_dqn (and sb3-contrib's test_qrdqn): the algorithm runs with its own learning rate."""
    model = make_model(
        model_class,
        extra,
        "MlpPolicy",
        select_env_id(model_class),
        policy_kwargs={"net_arch": [64, 64]},
        learning_rate=3e-4,
        verbose=1,
    )
    model.learn(total_timesteps=N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("train_freq", [4, (4, "step"), (1, "episode")])
def test_train_freq(tmp_path, model_class, extra, train_freq):
    """
    SB3's test_train_freq (SAC): train_freq in steps or episodes, given to the constructor and to load(). Offline
    every time step is one gradient step and there are no episodes: train_freq is refused by the constructor with
    an error naming the reason; the model trains, saves and loads without it.
    """
    env_id = select_env_id(model_class)
    kwargs = {"policy_kwargs": {"net_arch": [64, 64]}, "verbose": 1}
    with pytest.raises(ValueError, match=rf"train_freq {OFFLINE_REFUSAL} \(train_freq: every time step is"):
        make_model(model_class, extra, "MlpPolicy", env_id, train_freq=train_freq, **kwargs)
    model = make_model(model_class, extra, "MlpPolicy", env_id, **kwargs)
    model.learn(total_timesteps=N_STEPS)
    model.save(tmp_path / "test_save.zip")
    env = model.get_env()
    model = model_class.load(tmp_path / "test_save.zip", env=env, replay_buffer=model.replay_buffer)
    model.learn(total_timesteps=N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("train_freq", ["4", ("1", "episode"), "non_sense", (1, "close")])
def test_train_freq_fail(model_class, extra, train_freq):
    """SB3's test_train_freq_fail (SAC): a malformed train_freq is a ValueError (offline: any train_freq is one)."""
    with pytest.raises(ValueError):
        model = make_model(
            model_class,
            extra,
            "MlpPolicy",
            select_env_id(model_class),
            policy_kwargs={"net_arch": [64, 64]},
            verbose=1,
            train_freq=train_freq,
        )
        model.learn(total_timesteps=N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_offpolicy_multi_env(model_class, extra):
    """
    SB3's test_offpolicy_multi_env (and sb3-contrib's, TQC and QR-DQN): training with two envs whose episodes end
    at a time limit. Its second half checks that ``gradient_steps=-1`` runs as many gradient steps as transitions
    collected; offline nothing is collected and every time step is one gradient step, so gradient_steps is refused
    with an error naming the reason (asserted instead).
    """
    if is_discrete(model_class):
        env_id = "CartPole-v1"
        policy_kwargs = {"net_arch": [64]}
    else:
        env_id = "Pendulum-v1"
        policy_kwargs = {"net_arch": [64]}

    def make_env():
        env = gym.make(env_id)
        # to check that the code handling timeouts runs
        env = gym.wrappers.TimeLimit(env, 50)
        return env

    env = make_vec_env(make_env, n_envs=2)
    model = make_model(model_class, extra, "MlpPolicy", env, policy_kwargs=policy_kwargs, verbose=0)
    model.learn(total_timesteps=N_STEPS)

    # Check that gradient_steps=-1 works as expected (see the docstring)
    with pytest.raises(ValueError, match=rf"gradient_steps {OFFLINE_REFUSAL}"):
        make_model(
            model_class,
            extra,
            "MlpPolicy",
            env,
            dataset=model.replay_buffer,
            policy_kwargs=policy_kwargs,
            verbose=0,
            gradient_steps=-1,
        )


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
def test_warn_dqn_multi_env(model_class, extra):
    """
    SB3's test_warn_dqn_multi_env: DQN warns that target_update_interval, counted in env steps, is reached sooner
    with several envs. Offline it counts gradient steps, however many envs there are: no such warning (asserted).
    """
    env = make_vec_env("CartPole-v1", n_envs=2)
    dataset = random_dataset(env)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        make_model(model_class, extra, "MlpPolicy", env, dataset=dataset, target_update_interval=1)
    assert not [w for w in record if "The number of environments used is greater" in str(w.message)]
