"""
Port of SB3's tests/test_save_load.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the
tests that run TD3, SAC, DDPG or DQN, parametrized over BCQ (both variants) and DiscreteBCQ. Only the models'
construction differs (tests/sb3/offline.py); SB3's assertions are kept as they are, except where a test has no
meaning offline, which the test says.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
from collections import OrderedDict
from copy import deepcopy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import FakeImageEnv
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import DummyVecEnv

from tests.sb3.offline import (
    DISCRETE_MODELS,
    N_IMAGE_STEPS,
    N_STEPS,
    OFFLINE_MODELS,
    OFFLINE_REFUSAL,
    is_discrete,
    make_model,
    select_env,
    select_env_id,
    tiny_policy_kwargs,
)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_save_load(tmp_path, model_class, extra):
    """
    SB3's test_save_load: 'save' and 'load' save and load the model correctly, and 'get_parameters' and
    'set_parameters' work correctly.
    """
    env = DummyVecEnv([lambda: select_env(model_class)])

    kwargs = {"learning_rate": 1e-3}

    # create model
    model = make_model(model_class, extra, "MlpPolicy", env, policy_kwargs={"net_arch": [16]}, verbose=1, **kwargs)
    model.learn(total_timesteps=N_STEPS)

    env.reset()
    observations = np.concatenate([env.step([env.action_space.sample()])[0] for _ in range(10)], axis=0)

    # Get parameters of different objects
    # deepcopy to avoid referencing to tensors we are about to modify
    original_params = deepcopy(model.get_parameters())

    # Test different error cases of set_parameters.
    # Test that invalid object names throw errors
    invalid_object_params = deepcopy(original_params)
    invalid_object_params["I_should_not_be_a_valid_object"] = "and_I_am_an_invalid_tensor"
    with pytest.raises(ValueError):
        model.set_parameters(invalid_object_params, exact_match=True)
    with pytest.raises(ValueError):
        model.set_parameters(invalid_object_params, exact_match=False)

    # Test that exact_match catches when something was missed.
    missing_object_params = dict(list(original_params.items())[:-1])
    with pytest.raises(ValueError):
        model.set_parameters(missing_object_params, exact_match=True)

    # Test that exact_match catches when something inside state-dict
    # is missing but we have exact_match.
    missing_state_dict_tensor_params = {}
    for object_name in original_params:
        object_params = {}
        missing_state_dict_tensor_params[object_name] = object_params
        # Skip last item in state-dict
        for k, v in list(original_params[object_name].items())[:-1]:
            object_params[k] = v
    with pytest.raises(RuntimeError):
        # PyTorch load_state_dict throws RuntimeError if strict but
        # invalid state-dict.
        model.set_parameters(missing_state_dict_tensor_params, exact_match=True)

    # Test that parameters do indeed change.
    random_params = {}
    for object_name, params in original_params.items():
        # Do not randomize optimizer parameters (custom layout)
        if "optim" in object_name:
            random_params[object_name] = params
        else:
            # Again, skip the last item in state-dict
            random_params[object_name] = OrderedDict(
                (param_name, th.rand_like(param)) for param_name, param in list(params.items())[:-1]
            )

    # Update model parameters with the new random values
    model.set_parameters(random_params, exact_match=False)

    new_params = model.get_parameters()
    # Check that all params except the final item in each state-dict are different.
    for object_name in original_params:
        # Skip optimizers (no valid comparison with just th.allclose)
        if "optim" in object_name:
            continue
        # state-dicts use ordered dictionaries, so key order
        # is guaranteed.
        last_key = list(original_params[object_name].keys())[-1]
        for k in original_params[object_name]:
            if k == last_key:
                # Should be same as before
                assert th.allclose(original_params[object_name][k], new_params[object_name][k]), (
                    "Parameter changed despite not included in the loaded parameters."
                )
            else:
                # Should be different
                assert not th.allclose(original_params[object_name][k], new_params[object_name][k]), (
                    "Parameters did not change as expected."
                )

    params = new_params

    # get selected actions
    selected_actions, _ = model.predict(observations, deterministic=True)

    # Check
    model.save(tmp_path / "test_save.zip")
    dataset = model.replay_buffer
    del model

    # Check if the model loads as expected for every possible choice of device:
    for device in ["auto", "cpu", "cuda"]:
        # Offline: the dataset is not in the zip, and is attached again for learn() below.
        model = model_class.load(str(tmp_path / "test_save.zip"), env=env, device=device, replay_buffer=dataset)

        # check if the model was loaded to the correct device
        assert model.device.type == get_device(device).type
        assert model.policy.device.type == get_device(device).type

        # check if params are still the same after load
        new_params = model.get_parameters()

        # Check that all params are the same as before save load procedure now
        for object_name in new_params:
            # Skip optimizers (no valid comparison with just th.allclose)
            if "optim" in object_name:
                continue
            for key in params[object_name]:
                assert new_params[object_name][key].device.type == get_device(device).type
                assert th.allclose(params[object_name][key].to("cpu"), new_params[object_name][key].to("cpu")), (
                    "Model parameters not the same after save and load."
                )

        # check if model still selects the same actions
        new_selected_actions, _ = model.predict(observations, deterministic=True)
        assert np.allclose(selected_actions, new_selected_actions, 1e-4)

        # check if learn still works
        model.learn(total_timesteps=N_STEPS)

        del model

    # Check that loading after compiling works, see GH#2137
    model = model_class.load(tmp_path / "test_save.zip")
    model.policy = th.compile(model.policy)
    model.save(tmp_path / "test_save.zip")
    model_class.load(tmp_path / "test_save.zip")

    # clear file from os
    os.remove(tmp_path / "test_save.zip")


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_set_env(tmp_path, model_class, extra):
    """
    SB3's test_set_env. SB3 also checks that ``_last_obs`` (the collector's last observation) survives
    ``set_env(..., force_reset=False)`` and ``load(..., force_reset=False)``: offline there is no collector, learn()
    neither resets nor steps the env, so ``_last_obs`` stays None; that is asserted instead.
    """
    env = DummyVecEnv([lambda: select_env(model_class)])
    env2 = DummyVecEnv([lambda: select_env(model_class)])
    env3 = select_env(model_class)
    env4 = DummyVecEnv([lambda: select_env(model_class) for _ in range(2)])

    # create model
    model = make_model(model_class, extra, "MlpPolicy", env, policy_kwargs={"net_arch": [16]})
    dataset = model.replay_buffer
    # learn
    model.learn(total_timesteps=N_STEPS)

    # change env
    model.set_env(env2, force_reset=True)
    # Check that last obs was discarded
    assert model._last_obs is None
    # learn again
    model.learn(total_timesteps=N_STEPS, reset_num_timesteps=True)
    assert model.num_timesteps == N_STEPS

    # change env test wrapping
    model.set_env(env3)
    # learn again
    model.learn(total_timesteps=N_STEPS)

    # num_env must be the same
    with pytest.raises(AssertionError):
        model.set_env(env4)

    # Keep the same env, disable reset
    model.set_env(model.get_env(), force_reset=False)
    assert model._last_obs is None  # SB3: `is not None`; offline, learn() never reset the env (see the docstring)
    # learn again
    model.learn(total_timesteps=N_STEPS, reset_num_timesteps=False)
    assert model.num_timesteps == 2 * N_STEPS

    current_env = model.get_env()
    model.save(tmp_path / "test_save.zip")
    del model
    # Check that we can keep the number of timesteps after loading
    # Here the env kept its state so we don't have to reset
    model = model_class.load(tmp_path / "test_save.zip", env=current_env, force_reset=False, replay_buffer=dataset)
    assert model._last_obs is None  # SB3: `is not None` (see the docstring)
    model.learn(total_timesteps=N_STEPS, reset_num_timesteps=False)
    assert model.num_timesteps == 3 * N_STEPS

    del model
    # We are changing the env, the env must reset but we should keep the number of timesteps
    model = model_class.load(tmp_path / "test_save.zip", env=env3, force_reset=True, replay_buffer=dataset)
    assert model._last_obs is None
    model.learn(total_timesteps=N_STEPS, reset_num_timesteps=False)
    assert model.num_timesteps == 3 * N_STEPS

    del model
    # Load the model with a different number of environments
    model = model_class.load(tmp_path / "test_save.zip", env=env4, replay_buffer=dataset)
    model.learn(total_timesteps=N_STEPS)

    # Clear saved file
    os.remove(tmp_path / "test_save.zip")


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_exclude_include_saved_params(tmp_path, model_class, extra):
    """SB3's test_exclude_include_saved_params: the exclude and include arguments of save() work."""
    env = DummyVecEnv([lambda: select_env(model_class)])

    # create model, set verbose as 2, which is not standard
    model = make_model(model_class, extra, "MlpPolicy", env, policy_kwargs={"net_arch": [16]}, verbose=2)

    # Check if exclude works
    model.save(tmp_path / "test_save", exclude=["verbose"])
    del model
    model = model_class.load(str(tmp_path / "test_save.zip"))
    # check if verbose was not saved
    assert model.verbose != 2

    # set verbose as something different then standard settings
    model.verbose = 2
    # Check if include works
    model.save(tmp_path / "test_save", exclude=["verbose"], include=["verbose"])
    del model
    # Load with custom objects
    custom_objects = {"learning_rate": 2e-5, "dummy": 1.0}
    model = model_class.load(
        str(tmp_path / "test_save.zip"),
        custom_objects=custom_objects,
        print_system_info=True,
    )
    assert model.verbose == 2
    # Check that the custom object was taken into account
    assert model.learning_rate == custom_objects["learning_rate"]
    # Check that only parameters that are here already are replaced
    assert not hasattr(model, "dummy")

    # clear file from os
    os.remove(tmp_path / "test_save.zip")


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_save_load_env_cnn(tmp_path, model_class, extra):
    """
    SB3's test_save_load_env_cnn (its off-policy half, TD3): loading with an env that requires a ``CnnPolicy``
    (wrapping and observation space check), then training on.
    """
    env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=2, discrete=is_discrete(model_class))
    # The tiny networks given to the constructor are given to load() too: SB3 checks that the two agree.
    kwargs = {"policy_kwargs": tiny_policy_kwargs(model_class, {"net_arch": [32]})}

    model = make_model(model_class, extra, "CnnPolicy", env, **kwargs).learn(N_IMAGE_STEPS)
    dataset = model.replay_buffer
    model.save(tmp_path / "test_save")
    # Test loading with env and continuing training
    model = model_class.load(str(tmp_path / "test_save.zip"), env=env, replay_buffer=dataset, **kwargs).learn(
        N_IMAGE_STEPS
    )
    # clear file from os
    os.remove(tmp_path / "test_save.zip")


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_save_load_replay_buffer(tmp_path, model_class, extra):
    """SB3's test_save_load_replay_buffer: the dataset saved with save_replay_buffer and attached again."""
    path = pathlib.Path(tmp_path / "logs/replay_buffer.pkl")
    path.parent.mkdir(exist_ok=True, parents=True)  # to not raise a warning
    model = make_model(model_class, extra, "MlpPolicy", select_env(model_class), policy_kwargs={"net_arch": [64]})
    model.learn(N_STEPS)
    old_replay_buffer = deepcopy(model.replay_buffer)
    model.save_replay_buffer(path)
    model.replay_buffer = None
    for device in ["cpu", "cuda"]:
        # Manually force device to check that the replay buffer device
        # is correctly updated
        model.device = th.device(device)
        model.load_replay_buffer(path)
        assert model.replay_buffer.device.type == model.device.type

    assert np.allclose(old_replay_buffer.observations, model.replay_buffer.observations)
    assert np.allclose(old_replay_buffer.actions, model.replay_buffer.actions)
    assert np.allclose(old_replay_buffer.rewards, model.replay_buffer.rewards)
    assert np.allclose(old_replay_buffer.dones, model.replay_buffer.dones)
    assert np.allclose(old_replay_buffer.timeouts, model.replay_buffer.timeouts)
    infos = [[{"TimeLimit.truncated": truncated}] for truncated in old_replay_buffer.timeouts]

    # test extending replay buffer
    model.replay_buffer.extend(
        old_replay_buffer.observations,
        old_replay_buffer.observations,
        old_replay_buffer.actions,
        old_replay_buffer.rewards,
        old_replay_buffer.dones,
        infos,
    )


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_warn_buffer(recwarn, model_class, extra, optimize_memory_usage):
    """
    SB3's test_warn_buffer: with the memory-efficient replay buffer, a warning is emitted when ``learn()`` is
    called several times (SB3 GH#46). Offline the dataset is the buffer, stored as it was given, and is never
    truncated: ``optimize_memory_usage`` (and the ``replay_buffer_kwargs`` that go with it) are refused with an
    error naming the reason, and ``learn()`` called several times warns of nothing.
    """
    if optimize_memory_usage:
        with pytest.raises(ValueError, match=rf"optimize_memory_usage.*{OFFLINE_REFUSAL}"):
            make_model(
                model_class,
                extra,
                "MlpPolicy",
                select_env(model_class),
                optimize_memory_usage=optimize_memory_usage,
                replay_buffer_kwargs={"handle_timeout_termination": not optimize_memory_usage},
                policy_kwargs={"net_arch": [64]},
            )
        return

    model = make_model(model_class, extra, "MlpPolicy", select_env(model_class), policy_kwargs={"net_arch": [64]})
    recwarn.clear()  # what building the dataset and the model said is not this test's concern

    model.learn(N_STEPS)

    model.learn(N_STEPS, reset_num_timesteps=False)

    # Check that there is no warning
    assert len(recwarn) == 0

    model.learn(N_STEPS)

    assert len(recwarn) == 0


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("policy_str", ["MlpPolicy", "CnnPolicy"])
@pytest.mark.parametrize("use_sde", [False, True])
def test_save_load_policy(tmp_path, model_class, extra, policy_str, use_sde):
    """
    SB3's test_save_load_policy: saving and loading the policy alone. SB3 skips ``use_sde=True`` for TD3, DDPG and
    DQN; offline, gSDE (an exploration scheme) has no meaning and is refused by name, which is asserted instead.
    SB3 also saves and loads SAC's and TD3's actor alone: BCQ's actor is the perturbation model ξ_φ, which does not
    act by itself (Eq. 9 needs the VAE and the critic), so there is no actor policy to save.
    """
    kwargs = {"policy_kwargs": {"net_arch": [16]}, "learning_rate": 1e-3}

    if policy_str == "MlpPolicy":
        env = select_env(model_class)
        n_steps = N_STEPS
    else:
        # Avoid memory error when using replay buffer
        # Reduce the size of the features
        kwargs = {"policy_kwargs": {"features_extractor_kwargs": {"features_dim": 16}}}
        env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=2, discrete=is_discrete(model_class))
        n_steps = N_IMAGE_STEPS

    if use_sde:
        kwargs["use_sde"] = True
        with pytest.raises(ValueError, match=rf"use_sde.*{OFFLINE_REFUSAL}"):
            make_model(model_class, extra, policy_str, DummyVecEnv([lambda: env]), verbose=1, **kwargs)
        return

    env = DummyVecEnv([lambda: env])

    # create model
    model = make_model(model_class, extra, policy_str, env, verbose=1, **kwargs)
    model.learn(total_timesteps=n_steps)

    env.reset()
    observations = np.concatenate([env.step([env.action_space.sample()])[0] for _ in range(10)], axis=0)

    policy = model.policy
    policy_class = policy.__class__

    # Get dictionary of current parameters
    params = deepcopy(policy.state_dict())

    # Modify all parameters to be random values
    random_params = {param_name: th.rand_like(param) for param_name, param in params.items()}

    # Update model parameters with the new random values
    policy.load_state_dict(random_params)

    new_params = policy.state_dict()
    # Check that all params are different now
    for k in params:
        assert not th.allclose(params[k], new_params[k]), "Parameters did not change as expected."

    params = new_params

    # get selected actions
    selected_actions, _ = policy.predict(observations, deterministic=True)

    # Save and load policy
    policy.save(tmp_path / "policy.pkl")

    del policy

    policy = policy_class.load(tmp_path / "policy.pkl")

    # check if params are still the same after load
    new_params = policy.state_dict()

    # Check that all params are the same as before save load procedure now
    for key in params:
        assert th.allclose(params[key], new_params[key]), "Policy parameters not the same after save and load."

    # check if model still selects the same actions
    new_selected_actions, _ = policy.predict(observations, deterministic=True)
    assert np.allclose(selected_actions, new_selected_actions, 1e-4)

    # clear file from os
    os.remove(tmp_path / "policy.pkl")


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
@pytest.mark.parametrize("policy_str", ["MlpPolicy", "CnnPolicy"])
def test_save_load_q_net(tmp_path, model_class, extra, policy_str):
    """SB3's test_save_load_q_net (DQN): saving and loading the q-network alone."""
    kwargs = {"policy_kwargs": {"net_arch": [16]}}
    n_steps = N_STEPS
    if policy_str == "MlpPolicy":
        env = select_env(model_class)
    else:
        # Avoid memory error when using replay buffer
        # Reduce the size of the features
        kwargs = {"policy_kwargs": {"features_extractor_kwargs": {"features_dim": 32}}}
        env = FakeImageEnv(screen_height=40, screen_width=40, n_channels=2, discrete=True)
        n_steps = N_IMAGE_STEPS

    env = DummyVecEnv([lambda: env])

    # create model
    model = make_model(model_class, extra, policy_str, env, verbose=1, **kwargs)
    model.learn(total_timesteps=n_steps)

    env.reset()
    observations = np.concatenate([env.step([env.action_space.sample()])[0] for _ in range(10)], axis=0)

    q_net = model.q_net
    q_net_class = q_net.__class__

    # Get dictionary of current parameters
    params = deepcopy(q_net.state_dict())

    # Modify all parameters to be random values
    random_params = {param_name: th.rand_like(param) for param_name, param in params.items()}

    # Update model parameters with the new random values
    q_net.load_state_dict(random_params)

    new_params = q_net.state_dict()
    # Check that all params are different now
    for k in params:
        assert not th.allclose(params[k], new_params[k]), "Parameters did not change as expected."

    params = new_params

    # get selected actions
    selected_actions, _ = q_net.predict(observations, deterministic=True)

    # Save and load q_net
    q_net.save(tmp_path / "q_net.pkl")

    del q_net

    q_net = q_net_class.load(tmp_path / "q_net.pkl")

    # check if params are still the same after load
    new_params = q_net.state_dict()

    # Check that all params are the same as before save load procedure now
    for key in params:
        assert th.allclose(params[key], new_params[key]), "Policy parameters not the same after save and load."

    # check if model still selects the same actions
    new_selected_actions, _ = q_net.predict(observations, deterministic=True)
    assert np.allclose(selected_actions, new_selected_actions, 1e-4)

    # clear file from os
    os.remove(tmp_path / "q_net.pkl")


@pytest.mark.parametrize(("model_class", "extra"), DISCRETE_MODELS)
def test_dqn_target_update_interval(tmp_path, model_class, extra):
    """SB3's test_dqn_target_update_interval: target_update_interval does not change on reload (SB3 GH#1373)."""
    env = make_vec_env(env_id="CartPole-v1", n_envs=2)
    model = make_model(model_class, extra, "MlpPolicy", env, verbose=1, target_update_interval=100)
    model.save(tmp_path / "dqn_cartpole")
    del model
    model = model_class.load(tmp_path / "dqn_cartpole")
    os.remove(tmp_path / "dqn_cartpole.zip")
    assert model.target_update_interval == 100


# Turn warnings into errors
@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_no_resource_warning(tmp_path, model_class, extra):
    """
    SB3's test_no_resource_warning (SB3 GH#1751): files are closed by save/load, open files are left open; SB3
    checks the model with PPO and the replay buffer with SAC, both with our models here.
    """
    env_id = select_env_id(model_class)
    make_model(model_class, extra, "MlpPolicy", env_id, device="cpu").save(tmp_path / "dqn_cartpole")
    model_class.load(tmp_path / "dqn_cartpole", device="cpu")

    make_model(model_class, extra, "MlpPolicy", env_id, device="cpu").save(str(tmp_path / "dqn_cartpole"))
    model_class.load(str(tmp_path / "dqn_cartpole"), device="cpu")

    # Do the same but in memory, should not close the file
    with tempfile.TemporaryFile() as fp:
        make_model(model_class, extra, "MlpPolicy", env_id, device="cpu").save(fp)
        model_class.load(fp, device="cpu")
        assert not fp.closed

    # Same but with replay buffer
    model = make_model(model_class, extra, "MlpPolicy", env_id)
    model.save_replay_buffer(tmp_path / "replay")
    model.load_replay_buffer(tmp_path / "replay")

    model.save_replay_buffer(str(tmp_path / "replay"))
    model.load_replay_buffer(str(tmp_path / "replay"))

    with tempfile.TemporaryFile() as fp:
        model.save_replay_buffer(fp)
        fp.seek(0)
        model.load_replay_buffer(fp)
        assert not fp.closed
