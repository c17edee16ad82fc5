"""
Port of SB3's tests/test_train_eval_mode.py (DLR-RM/stable-baselines3 at
e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the tests that run DQN, TD3 or SAC, parametrized over BCQ (both
variants) and DiscreteBCQ; sb3-contrib's tests/test_train_eval_mode.py (Stable-Baselines-Team/stable-baselines3-
contrib at 0ca7fdd8d1150bd3a48b86016a85db036efc3b6d) repeats them for QR-DQN and TQC with the same assertions, so
they are covered here. Only the models' construction differs (tests/sb3/offline.py); SB3's assertions are kept.

BCQ's networks are not TD3's: where SB3 reads the batch norm of TD3's actor, critic and their targets, the BCQ
helpers read every trained network (VAE, perturbation model, critic, and the first variant's value network) and
every target with the network it follows (the first variant: the value network's; the later one: the
perturbation model's and the critics').
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn as nn
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from tests.sb3.offline import (
    BCQ_MODELS,
    DISCRETE_MODELS,
    N_STEPS,
    OFFLINE_MODELS,
    OFFLINE_REFUSAL,
    is_discrete,
    make_model,
    select_env_id,
)


class FlattenBatchNormDropoutExtractor(BaseFeaturesExtractor):
    """
    Feature extract that flatten the input and applies batch normalization and dropout.
    Used as a placeholder when feature extraction is not needed.

    :param observation_space:
    """

    def __init__(self, observation_space: gym.Space):
        super().__init__(
            observation_space,
            get_flattened_obs_dim(observation_space),
        )
        self.flatten = nn.Flatten()
        self.batch_norm = nn.BatchNorm1d(self._features_dim)
        self.dropout = nn.Dropout(0.5)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        result = self.flatten(observations)
        result = self.batch_norm(result)
        result = self.dropout(result)
        return result


def clone_batch_norm_stats(batch_norm: nn.BatchNorm1d) -> tuple[th.Tensor, th.Tensor]:
    """
    Clone the bias and running mean from the given batch norm layer.

    :param batch_norm:
    :return: the bias and running mean
    """
    return batch_norm.bias.clone(), batch_norm.running_mean.clone()


def clone_dqn_batch_norm_stats(model) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    """
    Clone the bias and running mean from the Q-network and target network (SB3's helper for DQN).

    :return: the bias and running mean from the Q-network and target network
    """
    q_net_batch_norm = model.policy.q_net.features_extractor.batch_norm
    q_net_bias, q_net_running_mean = clone_batch_norm_stats(q_net_batch_norm)

    q_net_target_batch_norm = model.policy.q_net_target.features_extractor.batch_norm
    q_net_target_bias, q_net_target_running_mean = clone_batch_norm_stats(q_net_target_batch_norm)

    return q_net_bias, q_net_running_mean, q_net_target_bias, q_net_target_running_mean


def bcq_trained_networks(model) -> list[str]:
    """The networks a BCQ gradient step trains (TD3's actor and critic)."""
    return ["vae", "actor", "critic"] + (["value"] if model.variant == "value" else [])


def bcq_target_networks(model) -> list[tuple[str, str]]:
    """(network, its target copy) pairs (TD3's actor and actor_target, critic and critic_target)."""
    if model.variant == "value":
        return [("value", "value_target")]
    return [("actor", "actor_target"), ("critic", "critic_target")]


def clone_bcq_batch_norm_stats(model) -> dict[str, tuple[th.Tensor, th.Tensor]]:
    """
    Clone the bias and running mean of every BCQ network's features extractor (SB3's clone_td3_batch_norm_stats).

    :return: network name -> (bias, running mean)
    """
    names = bcq_trained_networks(model) + [target for _, target in bcq_target_networks(model)]
    return {name: clone_batch_norm_stats(getattr(model, name).features_extractor.batch_norm) for name in names}


def clone_helper(model) -> list[th.Tensor]:
    """SB3's CLONE_HELPERS[model_class], as one flat list of tensors."""
    if is_discrete(type(model)):
        return list(clone_dqn_batch_norm_stats(model))
    return [tensor for stats in clone_bcq_batch_norm_stats(model).values() for tensor in stats]


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
def test_dqn_train_with_batch_norm(model_class, extra):
    """
    SB3's test_dqn_train_with_batch_norm: training moves the Q-network's batch norm, the target copies its running
    statistics even with tau=0. DQN updates its target in ``_on_step()`` every ``target_update_interval`` env steps;
    DiscreteBCQ in ``update_target()`` every ``target_update_interval`` gradient steps, which is called instead.
    """
    model = make_model(
        model_class,
        extra,
        "MlpPolicy",
        "CartPole-v1",
        policy_kwargs={"net_arch": [16, 16], "features_extractor_class": FlattenBatchNormDropoutExtractor},
        seed=1,
        tau=0.0,  # do not clone the target
        target_update_interval=100,  # Copy the stats to the target
    )

    (
        q_net_bias_before,
        q_net_running_mean_before,
        q_net_target_bias_before,
        q_net_target_running_mean_before,
    ) = clone_dqn_batch_norm_stats(model)

    model.learn(total_timesteps=N_STEPS)
    # Force stats copy
    model.target_update_interval = 1
    model.update_target()

    (
        q_net_bias_after,
        q_net_running_mean_after,
        q_net_target_bias_after,
        q_net_target_running_mean_after,
    ) = clone_dqn_batch_norm_stats(model)

    assert ~th.isclose(q_net_bias_before, q_net_bias_after).all()
    assert ~th.isclose(q_net_running_mean_before, q_net_running_mean_after).all()

    # No weight update
    assert th.isclose(q_net_bias_before, q_net_target_bias_after).all()
    assert th.isclose(q_net_target_bias_before, q_net_target_bias_after).all()
    # Running stat should be copied even when tau=0
    assert th.isclose(q_net_running_mean_before, q_net_target_running_mean_before).all()
    assert th.isclose(q_net_running_mean_after, q_net_target_running_mean_after).all()


@pytest.mark.parametrize(("model_class", "extra"), BCQ_MODELS)
def test_td3_train_with_batch_norm(model_class, extra):
    """
    SB3's test_td3_train_with_batch_norm: training moves every trained network's batch norm; with tau=0 the targets'
    weights stay, but they copy the running statistics of the network they follow.
    """
    model = make_model(
        model_class,
        extra,
        "MlpPolicy",
        "Pendulum-v1",
        policy_kwargs={"net_arch": [16, 16], "features_extractor_class": FlattenBatchNormDropoutExtractor},
        tau=0,  # do not copy the target
        seed=1,
    )

    before = clone_bcq_batch_norm_stats(model)

    model.learn(total_timesteps=N_STEPS)

    after = clone_bcq_batch_norm_stats(model)

    for name in bcq_trained_networks(model):  # SB3: the actor and the critic
        bias_before, running_mean_before = before[name]
        bias_after, running_mean_after = after[name]
        assert ~th.isclose(bias_before, bias_after).all(), name
        assert ~th.isclose(running_mean_before, running_mean_after).all(), name

    for name, target in bcq_target_networks(model):  # SB3: actor_target and critic_target
        target_bias_before, _target_running_mean_before = before[target]
        target_bias_after, target_running_mean_after = after[target]
        _, running_mean_after = after[name]
        assert th.isclose(target_bias_before, target_bias_after).all(), target
        # Running stat should be copied even when tau=0
        assert th.isclose(running_mean_after, target_running_mean_after).all(), target


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_offpolicy_collect_rollout_batch_norm(model_class, extra):
    """
    SB3's test_offpolicy_collect_rollout_batch_norm: collecting rollouts (``gradient_steps=0``) leaves the batch
    norm as it is. Offline nothing is collected and every time step is one gradient step, so there is no rollout
    to check: ``gradient_steps`` (and ``learning_starts``, ``train_freq``) are refused with an error naming the
    reason, and the model, built, has its batch norm as it was made.
    """
    env_id = select_env_id(model_class)
    policy_kwargs = {"net_arch": [16, 16], "features_extractor_class": FlattenBatchNormDropoutExtractor}

    learning_starts = 10
    with pytest.raises(ValueError, match=rf"gradient_steps, learning_starts, train_freq {OFFLINE_REFUSAL}"):
        make_model(
            model_class,
            extra,
            "MlpPolicy",
            env_id,
            policy_kwargs=policy_kwargs,
            learning_starts=learning_starts,
            seed=1,
            gradient_steps=0,
            train_freq=1,
        )

    model = make_model(model_class, extra, "MlpPolicy", env_id, policy_kwargs=policy_kwargs, seed=1)
    batch_norm_stats_before = clone_helper(model)
    model.learn(total_timesteps=0)
    batch_norm_stats_after = clone_helper(model)

    # No change in batch norm params
    for param_before, param_after in zip(batch_norm_stats_before, batch_norm_stats_after, strict=True):
        assert th.isclose(param_before, param_after).all()


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_predict_with_dropout_batch_norm(model_class, extra):
    """
    SB3's test_predict_with_dropout_batch_norm: predict() runs the networks in eval mode (dropout off, batch norm
    statistics frozen). SB3 runs each algorithm on Pendulum-v1 and CartPole-v1, returning early where the action
    space does not fit; here each model gets the env that fits it.
    """
    env_id = select_env_id(model_class)
    model_kwargs = {"seed": 1}

    policy_kwargs = {
        "features_extractor_class": FlattenBatchNormDropoutExtractor,
        "net_arch": [16, 16],
    }
    model = make_model(model_class, extra, "MlpPolicy", env_id, policy_kwargs=policy_kwargs, verbose=1, **model_kwargs)

    batch_norm_stats_before = clone_helper(model)

    env = model.get_env()
    observation = env.reset()
    first_prediction, _ = model.predict(observation, deterministic=True)
    for _ in range(5):
        prediction, _ = model.predict(observation, deterministic=True)
        np.testing.assert_allclose(first_prediction, prediction)

    batch_norm_stats_after = clone_helper(model)

    # No change in batch norm params
    for param_before, param_after in zip(batch_norm_stats_before, batch_norm_stats_after, strict=True):
        assert th.isclose(param_before, param_after).all()
