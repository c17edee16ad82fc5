"""
Port of SB3's tests/test_custom_policy.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb),
the tests that run SAC, TD3 or DQN, parametrized over BCQ (both variants) and DiscreteBCQ. Only the models'
construction differs (tests/sb3/offline.py); SB3's tests assert only that the models build and learn.
"""

from __future__ import annotations

import pytest
import torch as th
from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike

from tests.sb3.offline import BCQ_MODELS, DISCRETE_MODELS, N_STEPS, OFFLINE_MODELS, make_model, select_env_id


@pytest.mark.parametrize("net_arch", [[], [4], [4, 4], {"qf": [8], "pi": [8, 4]}])
@pytest.mark.parametrize(("model_class", "extra"), BCQ_MODELS)
def test_custom_offpolicy(model_class, extra, net_arch):
    """SB3's test_custom_offpolicy (SAC, TD3): net_arch as a list, empty, or SB3's dict form (qf, pi)."""
    _ = make_model(model_class, extra, "MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": net_arch}).learn(N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("optimizer_kwargs", [None, {"weight_decay": 0.0}])
def test_custom_optimizer(model_class, extra, optimizer_kwargs):
    """SB3's test_custom_optimizer: another optimizer class (AdamW), with or without its arguments."""
    env_id = select_env_id(model_class)
    policy_kwargs = {"optimizer_class": th.optim.AdamW, "optimizer_kwargs": optimizer_kwargs, "net_arch": [16]}
    _ = make_model(model_class, extra, "MlpPolicy", env_id, policy_kwargs=policy_kwargs).learn(N_STEPS)


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
def test_dqn_custom_policy(model_class, extra):
    """SB3's test_dqn_custom_policy: the discrete algorithm with SB2's TF-like RMSprop."""
    policy_kwargs = {"optimizer_class": RMSpropTFLike, "net_arch": [16]}
    _ = make_model(model_class, extra, "MlpPolicy", "CartPole-v1", policy_kwargs=policy_kwargs).learn(N_STEPS)
