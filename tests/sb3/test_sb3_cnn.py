"""
Port of SB3's tests/test_cnn.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the tests
that run SAC, TD3 or DQN, parametrized over BCQ (both variants) and DiscreteBCQ; sb3-contrib's tests/test_cnn.py
(Stable-Baselines-Team/stable-baselines3-contrib at 0ca7fdd8d1150bd3a48b86016a85db036efc3b6d) repeats test_cnn and
test_features_extractor_target_net for TQC and QR-DQN with the same assertions, so they are covered here. Only the
models' construction differs (tests/sb3/offline.py: image models train a few gradient steps on batches of 8);
SB3's assertions are kept as they are, except where VecNormalize is used: a dataset is trained on as stored, so a
VecNormalize env is refused with an error naming the reason (asserted there).

BCQ's networks are not TD3's: where SB3 compares TD3's critic with its target (and actor with its target), these
tests compare each BCQ network with its target copy (the first variant: the value network; the later one: the
critics and the perturbation model), and DiscreteBCQ's Q-network with its target (SB3's DQN case).
"""

from __future__ import annotations

import os
from copy import deepcopy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize, VecTransposeImage, is_vecenv_wrapped

from tests.sb3.offline import (
    BCQ_MODELS,
    DISCRETE_MODELS,
    N_IMAGE_STEPS,
    OFFLINE_MODELS,
    is_discrete,
    make_model,
    random_dataset,
)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_cnn(tmp_path, model_class, extra):
    """
    SB3's test_cnn (its off-policy case, share_features_extractor=False): CnnPolicy on channel-last images, which
    are transposed, then save and load. SB3 sets DQN's exploration_rate before the stochastic predictions:
    DiscreteBCQ never explores, and has none.
    """
    SAVE_NAME = "cnn_model.zip"
    # Fake grayscale with frameskip
    # Atari after preprocessing: 84x84x1, here we are using lower resolution
    # to check that the network handle it automatically
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=1, discrete=is_discrete(model_class))
    # Avoid memory error when using replay buffer
    # Reduce the size of the features
    kwargs = {"policy_kwargs": {"features_extractor_kwargs": {"features_dim": 32}}, "seed": 1}
    model = make_model(model_class, extra, "CnnPolicy", env, **kwargs).learn(N_IMAGE_STEPS)

    # FakeImageEnv is channel last by default and should be wrapped
    assert is_vecenv_wrapped(model.get_env(), VecTransposeImage)

    obs, _ = env.reset()

    for _ in range(10):
        model.predict(obs, deterministic=False)

    action, _ = model.predict(obs, deterministic=True)

    model.save(tmp_path / SAVE_NAME)
    del model

    model = model_class.load(tmp_path / SAVE_NAME)

    # Check that the prediction is the same
    assert np.allclose(action, model.predict(obs, deterministic=True)[0])

    os.remove(str(tmp_path / SAVE_NAME))


def params_should_match(params, other_params):
    for param, other_param in zip(params, other_params, strict=True):
        assert th.allclose(param, other_param)


def params_should_differ(params, other_params):
    for param, other_param in zip(params, other_params, strict=True):
        assert not th.allclose(param, other_param)


def extractor_params(module) -> dict[str, th.Tensor]:
    """A network's features-extractor parameters by name (SB3 zips them by position, which TD3's layout allows)."""
    return {
        key.split("features_extractor.", 1)[1]: param
        for key, param in module.named_parameters()
        if "features_extractor" in key
    }


def check_td3_feature_extractor_match(actor_target, critic_target):
    critic_params = extractor_params(critic_target)
    for key, actor_param in extractor_params(actor_target).items():
        assert th.allclose(actor_param, critic_params[key]), key


def check_td3_feature_extractor_differ(actor_target, critic_target):
    critic_params = extractor_params(critic_target)
    for key, actor_param in extractor_params(actor_target).items():
        assert not th.allclose(actor_param, critic_params[key]), key


def critic_and_target(model):
    """SB3's ``model.critic, model.critic_target`` (``patch_dqn_names_`` for DQN): a network and its target copy."""
    if is_discrete(type(model)):
        return model.q_net, model.q_net_target
    if model.variant == "value":
        return model.value, model.value_target
    return model.critic, model.critic_target


def has_actor_target(model) -> bool:
    """SB3's ``model_class == TD3``: the model has a target perturbation model (BCQ's later variant)."""
    return getattr(model, "actor_target", None) is not None


@pytest.mark.parametrize(
    ("model_class", "extra", "share_features_extractor"),
    [(*p.values, share) for p in BCQ_MODELS for share in (True, False)] + [(*p.values, False) for p in DISCRETE_MODELS],
    ids=[f"{p.id}-{share}" for p in BCQ_MODELS for share in (True, False)] + [f"{p.id}-False" for p in DISCRETE_MODELS],
)
def test_features_extractor_target_net(model_class, extra, share_features_extractor):
    """
    SB3's test_features_extractor_target_net: target networks start equal to their networks, differ after
    training, stay with tau=0, move with tau>0 when the learning rate is 0; extractors are shared or not as asked.
    SB3 skips DQN with a shared extractor (it has no such option): that case is not generated. SB3 trains after
    collecting 10 steps below learning_starts; offline there is nothing to collect, so the model is built and
    train() called on its dataset.
    """
    env = FakeImageEnv(screen_height=36, screen_width=36, n_channels=1, discrete=is_discrete(model_class))
    # Avoid memory error when using replay buffer
    # Reduce the size of the features
    kwargs = {
        "policy_kwargs": {"features_extractor_kwargs": {"features_dim": 8}},
        "learning_rate": 1e-3,
    }
    if not is_discrete(model_class):
        kwargs["policy_kwargs"]["share_features_extractor"] = share_features_extractor
    else:
        kwargs["target_update_interval"] = 2
    dataset = random_dataset(env)

    model = make_model(model_class, extra, "CnnPolicy", env, dataset=dataset, seed=0, **kwargs)
    critic, critic_target = critic_and_target(model)

    if not is_discrete(model_class):
        if share_features_extractor:
            # Check that the objects are the same and not just copied
            assert id(model.policy.actor.features_extractor) == id(model.policy.critic.features_extractor)
            if has_actor_target(model):
                assert id(model.policy.actor_target.features_extractor) == id(
                    model.policy.critic_target.features_extractor
                )
            # Actor and critic features extractor should be the same
            td3_features_extractor_check = check_td3_feature_extractor_match
        else:
            # Actor and critic features extractor should differ same
            td3_features_extractor_check = check_td3_feature_extractor_differ
            # Check that the object differ
            assert id(model.policy.actor.features_extractor) != id(model.policy.critic.features_extractor)

            if has_actor_target(model):
                assert id(model.policy.actor_target.features_extractor) != id(
                    model.policy.critic_target.features_extractor
                )

    # Critic and target should be equal at the beginning of training
    params_should_match(critic.parameters(), critic_target.parameters())

    # TD3 has also a target actor net
    if has_actor_target(model):
        params_should_match(model.actor.parameters(), model.actor_target.parameters())

    model.learn(N_IMAGE_STEPS)

    # Critic and target should differ
    params_should_differ(critic.parameters(), critic_target.parameters())

    if has_actor_target(model):
        params_should_differ(model.actor.parameters(), model.actor_target.parameters())
        td3_features_extractor_check(model.actor_target, model.critic_target)

    # Re-initialize, without doing gradient steps (see the docstring)
    model = make_model(model_class, extra, "CnnPolicy", env, dataset=dataset, seed=0, **kwargs)
    critic, critic_target = critic_and_target(model)

    original_param = deepcopy(list(critic.parameters()))
    original_target_param = deepcopy(list(critic_target.parameters()))
    if has_actor_target(model):
        original_actor_target_param = deepcopy(list(model.actor_target.parameters()))

    # Deactivate copy to target
    model.tau = 0.0
    model.train(gradient_steps=1, batch_size=model.batch_size)

    # Target should be the same
    params_should_match(original_target_param, critic_target.parameters())

    if has_actor_target(model):
        params_should_match(original_actor_target_param, model.actor_target.parameters())
        td3_features_extractor_check(model.actor_target, model.critic_target)

    # not the same for critic net (updated by gradient descent)
    params_should_differ(original_param, critic.parameters())

    # Update the reference as it should not change in the next step
    original_param = deepcopy(list(critic.parameters()))

    if has_actor_target(model):
        original_actor_param = deepcopy(list(model.actor.parameters()))

    # Deactivate learning rate
    model.lr_schedule = lambda _: 0.0
    # Re-activate polyak update
    model.tau = 0.01
    # Special case for DQN: its target net is updated in `_on_step()`; DiscreteBCQ's in train(), every
    # target_update_interval gradient steps
    if is_discrete(model_class):
        model.target_update_interval = 1

    model.train(gradient_steps=1, batch_size=model.batch_size)

    # Target should have changed now (due to polyak update)
    params_should_differ(original_target_param, critic_target.parameters())

    # Critic should be the same
    params_should_match(original_param, critic.parameters())

    if has_actor_target(model):
        params_should_differ(original_actor_target_param, model.actor_target.parameters())

        params_should_match(original_actor_param, model.actor.parameters())

        td3_features_extractor_check(model.actor_target, model.critic_target)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("normalize_images", [True, False])
def test_image_like_input(model_class, extra, normalize_images):
    """
    SB3's test_image_like_input: image-like (3-d) float observations from VecNormalize are refused by a CnnPolicy
    that normalizes images, and accepted with normalize_images=False. Offline a dataset is trained on as stored:
    learn() refuses a VecNormalize env with an error naming the reason, asserted in the second case.
    """
    # Fake grayscale with frameskip
    # Atari after preprocessing: 84x84x1, here we are using lower resolution
    # to check that the network handle it automatically
    env = FakeImageEnv(
        screen_height=36,
        screen_width=36,
        n_channels=1,
        channel_first=True,
        discrete=is_discrete(model_class),
    )
    vec_env = VecNormalize(DummyVecEnv([lambda: env]))
    # Reduce the size of the features
    # deactivate normalization
    kwargs = {
        "policy_kwargs": {
            "normalize_images": normalize_images,
            "features_extractor_kwargs": {"features_dim": 32},
        },
        "seed": 1,
    }
    dataset = random_dataset(vec_env)

    if normalize_images:
        with pytest.raises(AssertionError):
            make_model(model_class, extra, "CnnPolicy", vec_env, dataset=dataset, **kwargs).learn(N_IMAGE_STEPS)
    else:
        model = make_model(model_class, extra, "CnnPolicy", vec_env, dataset=dataset, **kwargs)
        with pytest.raises(ValueError, match=r"cannot apply VecNormalize statistics"):
            model.learn(N_IMAGE_STEPS)
