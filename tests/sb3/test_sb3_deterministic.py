"""
Port of SB3's tests/test_deterministic.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb),
parametrized over BCQ (both variants) and DiscreteBCQ. Only the models' construction differs (tests/sb3/offline.py:
the exploration noise, learning_starts and train_freq of SB3's TD3/SAC/DQN runs are online-only and dropped);
SB3's assertions are kept as they are.
"""

from __future__ import annotations

import pytest

from tests.sb3.offline import N_STEPS, OFFLINE_MODELS, is_discrete, make_model, random_dataset, select_env_id

N_STEPS_TRAINING = 2 * N_STEPS
SEED = 0


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_deterministic_training_common(model_class, extra):
    """
    SB3's test_deterministic_training_common: two models of one seed, trained alike (on one dataset here), take the
    same stochastic actions and get the same rewards.
    """
    results = [[], []]
    rewards = [[], []]
    # Smaller network
    kwargs = {"policy_kwargs": {"net_arch": [64]}}
    env_id = select_env_id(model_class)
    if is_discrete(model_class):
        kwargs.update({"target_update_interval": 100})
    dataset = random_dataset(env_id)

    for i in range(2):
        model = make_model(model_class, extra, "MlpPolicy", env_id, dataset=dataset, seed=SEED, **kwargs)
        model.learn(N_STEPS_TRAINING)
        env = model.get_env()
        obs = env.reset()
        for _ in range(100):
            action, _ = model.predict(obs, deterministic=False)
            obs, reward, _, _ = env.step(action)
            results[i].append(action)
            rewards[i].append(reward)
    assert sum(results[0]) == sum(results[1]), results
    assert sum(rewards[0]) == sum(rewards[1]), rewards
