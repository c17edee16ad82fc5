"""
Port of SB3's tests/test_callbacks.py (DLR-RM/stable-baselines3 at e05d2dbe6eda0acd0ef2e316e3e4065677add3eb), the
tests that run SAC, TD3, DDPG or DQN, parametrized over BCQ (both variants) and DiscreteBCQ. Only the models'
construction differs (tests/sb3/offline.py); SB3's assertions are kept as they are, except where a callback reads
what only env steps give (``new_obs``, ``dones``, episodes), which offline training has none of: there the test
asserts the error that says so. One time step is one gradient step, so callback frequencies count gradient steps;
evaluation envs have short episodes (20 steps) to keep the suite quick.
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    EveryNTimesteps,
    LogEveryNTimesteps,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from tests.sb3.offline import (
    N_STEPS,
    OFFLINE_MODELS,
    OFFLINE_NO_ENV_STEPS,
    make_model,
    random_dataset,
    select_env_id,
    short_eval_env,
)


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_callbacks(tmp_path, model_class, extra):
    """
    SB3's test_callbacks. Offline there are no env steps: a callback's ``locals`` hold no ``new_obs`` (reading it
    raises an error that says why, asserted where SB3 checks the observation), and StopTrainingOnMaxEpisodes, which
    counts the episodes of env steps, is refused by ``learn()`` with an error naming the reason, asserted where SB3
    adds it to the list. SB3's second half (several envs, A2C and PPO only) is on-policy and not ported.
    """
    log_folder = tmp_path / "logs/callbacks/"

    env_id = select_env_id(model_class)
    # Create RL model
    # Small network for fast test
    model = make_model(model_class, extra, "MlpPolicy", env_id, policy_kwargs={"net_arch": [8]})

    checkpoint_callback = CheckpointCallback(save_freq=4 * N_STEPS, save_path=log_folder)

    eval_env = short_eval_env(env_id)
    # Stop training if the performance is good enough
    callback_on_best = StopTrainingOnRewardThreshold(reward_threshold=-1200, verbose=1)

    # Stop training if there is no model improvement after 2 evaluations
    callback_no_model_improvement = StopTrainingOnNoModelImprovement(max_no_improvement_evals=2, min_evals=1, verbose=1)

    eval_callback = EvalCallback(
        eval_env,
        callback_on_new_best=callback_on_best,
        callback_after_eval=callback_no_model_improvement,
        best_model_save_path=log_folder,
        log_path=log_folder,
        eval_freq=N_STEPS // 2,
        warn=False,
    )
    # Equivalent to the `checkpoint_callback`
    # but here in an event-driven manner
    checkpoint_on_event = CheckpointCallback(save_freq=1, save_path=log_folder, name_prefix="event")

    event_callback = EveryNTimesteps(n_steps=N_STEPS, callback=checkpoint_on_event)
    log_callback = LogEveryNTimesteps(n_steps=N_STEPS // 2)

    # Stop training if max number of episodes is reached: offline there are no episodes (see the docstring)
    callback_max_episodes = StopTrainingOnMaxEpisodes(max_episodes=100, verbose=1)
    with pytest.raises(ValueError, match=OFFLINE_NO_ENV_STEPS):
        model.learn(N_STEPS, callback=CallbackList([checkpoint_callback, callback_max_episodes]))

    callback = CallbackList([checkpoint_callback, eval_callback, event_callback, log_callback])
    model.learn(N_STEPS, callback=callback)

    # Check access to local variables: offline there is no new observation (see the docstring)
    with pytest.raises(KeyError, match=OFFLINE_NO_ENV_STEPS):
        callback.locals["new_obs"]
    # Check that the child callback was called
    assert checkpoint_callback.locals["self"] is callback.locals["self"]
    assert event_callback.locals["self"] is callback.locals["self"]
    assert checkpoint_on_event.locals["self"] is callback.locals["self"]
    # Check that internal callback counters match models' counters
    assert event_callback.num_timesteps == model.num_timesteps
    assert event_callback.n_calls == model.num_timesteps

    model.learn(N_STEPS, callback=None)
    # Transform callback into a callback list automatically and use progress bar
    model.learn(N_STEPS, callback=[checkpoint_callback, eval_callback], progress_bar=True)
    # Automatic wrapping, old way of doing callbacks
    model.learn(N_STEPS, callback=lambda _locals, _globals: True)

    if os.path.exists(log_folder):
        shutil.rmtree(log_folder)


class AlwaysFailCallback(BaseCallback):
    def __init__(self, *args, callback_false_value, **kwargs):
        super().__init__(*args, **kwargs)
        self.callback_false_value = callback_false_value

    def _on_step(self) -> bool:
        return self.callback_false_value


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
@pytest.mark.parametrize("callback_false_value", [False, np.bool_(0), th.tensor(0, dtype=th.bool)])
def test_callbacks_can_cancel_runs(model_class, extra, callback_false_value):
    """SB3's test_callbacks_can_cancel_runs (its SAC case): a callback returning a false value stops learn()."""
    assert not callback_false_value  # Sanity check to ensure parametrized values are valid
    env_id = select_env_id(model_class)
    model = make_model(model_class, extra, "MlpPolicy", env_id, batch_size=1, policy_kwargs={"net_arch": [2]})
    alwaysfailcallback = AlwaysFailCallback(callback_false_value=callback_false_value)
    model.learn(10, callback=alwaysfailcallback)

    assert alwaysfailcallback.n_calls == 1


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_eval_callback_logs_are_written_with_the_correct_timestep(tmp_path, model_class, extra):
    """SB3's test_eval_callback_logs_are_written_with_the_correct_timestep (DQN)."""
    # Skip if no tensorboard installed
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env_id = select_env_id(model_class)
    model = make_model(
        model_class,
        extra,
        "MlpPolicy",
        env_id,
        policy_kwargs={"net_arch": [32]},
        tensorboard_log=tmp_path,
        verbose=1,
        seed=1,
    )

    eval_env = short_eval_env(env_id)
    eval_freq = 7  # SB3: 101 of 500 steps
    eval_callback = EvalCallback(eval_env, eval_freq=eval_freq, warn=False)
    model.learn(3 * eval_freq + 1, callback=eval_callback)

    acc = EventAccumulator(str(tmp_path / f"{model_class.__name__}_1"))
    acc.Reload()
    for event in acc.scalars.Items("eval/mean_reward"):
        assert event.step % eval_freq == 0


@pytest.mark.parametrize(("model_class", "extra"), OFFLINE_MODELS)
def test_checkpoint_additional_info(tmp_path, model_class, extra):
    """
    SB3's test_checkpoint_additional_info (DQN): the replay buffer and the VecNormalize statistics are saved with
    every checkpoint. Offline a dataset is trained on as stored, so a VecNormalize env is refused by learn() with
    an error naming the reason (asserted first), and there are no statistics to save; the replay buffer (the
    dataset) is saved with every checkpoint and loads back.
    """
    env_id = select_env_id(model_class)
    dummy_vec_env = DummyVecEnv([lambda: short_eval_env(env_id)])
    env = VecNormalize(dummy_vec_env)

    checkpoint_dir = tmp_path / "checkpoints"
    checkpoint_callback = CheckpointCallback(
        save_freq=N_STEPS,
        save_path=checkpoint_dir,
        save_replay_buffer=True,
        save_vecnormalize=True,
        verbose=2,
    )

    dataset = random_dataset(env_id)
    model = make_model(model_class, extra, "MlpPolicy", env, dataset=dataset, seed=0)
    with pytest.raises(ValueError, match=r"cannot apply VecNormalize statistics"):
        model.learn(N_STEPS, callback=checkpoint_callback)

    model = make_model(model_class, extra, "MlpPolicy", dummy_vec_env, dataset=dataset, seed=0)
    model.learn(N_STEPS, callback=checkpoint_callback)

    assert os.path.exists(checkpoint_dir / f"rl_model_{N_STEPS}_steps.zip")
    assert os.path.exists(checkpoint_dir / f"rl_model_replay_buffer_{N_STEPS}_steps.pkl")
    assert not os.path.exists(checkpoint_dir / f"rl_model_vecnormalize_{N_STEPS}_steps.pkl")
    # Check that checkpoints can be properly loaded
    model = model_class.load(checkpoint_dir / f"rl_model_{N_STEPS}_steps.zip")
    model.load_replay_buffer(checkpoint_dir / f"rl_model_replay_buffer_{N_STEPS}_steps.pkl")
