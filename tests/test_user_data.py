"""No silent trap for a user with their own data (issue 29): the env a dataset was recorded in, its action bounds,
env-free runs with SB3's callbacks, and TensorBoard output of short runs."""

from __future__ import annotations

import json
import pathlib

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import Logger

from sb3_bcq import BC, BCQ, DiscreteBCQ
from sb3_bcq.common import DatasetError, read_dataset, save_npz
from tests.conftest import SMALL_NET, copy_rows, fill_random_buffer, synthetic_buffer


def dataset_folder(path: pathlib.Path, buffer: ReplayBuffer, env_id: str | None) -> str:
    path.mkdir()
    save_npz(buffer, path / "replay_buffer.npz")
    if env_id is not None:
        (path / "provenance.json").write_text(json.dumps({"env_id": env_id}))
    return str(path)


@pytest.fixture(scope="module")
def walker_buffer() -> ReplayBuffer:
    return fill_random_buffer("Walker2d-v5", 60)


def test_a_dataset_of_another_env_with_the_same_shapes_is_refused_naming_both(walker_buffer, tmp_path):
    folder = dataset_folder(tmp_path / "walker", walker_buffer, "Walker2d-v5")
    with pytest.raises(DatasetError, match=r"recorded in Walker2d-v5 but the env is HalfCheetah-v5.*without_env_id"):
        BCQ("MlpPolicy", "HalfCheetah-v5", replay_buffer=folder, batch_size=16, policy_kwargs=SMALL_NET)
    model = BCQ("MlpPolicy", "Walker2d-v5", replay_buffer=folder, batch_size=16, policy_kwargs=SMALL_NET)
    assert model.dataset_env_id == "Walker2d-v5"
    # The documented override: the same data without its record.
    moved = BCQ(
        "MlpPolicy",
        "HalfCheetah-v5",
        replay_buffer=read_dataset(folder).without_env_id(),
        batch_size=16,
        policy_kwargs=SMALL_NET,
    )
    assert moved.dataset_env_id is None
    moved.learn(2)


def test_without_an_env_the_dataset_env_is_reported_not_guessed(walker_buffer, tmp_path, capsys):
    folder = dataset_folder(tmp_path / "walker", walker_buffer, "Walker2d-v5")
    model = BC("MlpPolicy", None, replay_buffer=folder, batch_size=16, policy_kwargs=SMALL_NET, verbose=1)
    assert model.dataset_env_id == "Walker2d-v5" and model.get_env() is None
    assert "BC: the dataset was recorded in Walker2d-v5" in capsys.readouterr().out


def test_the_env_is_checked_when_a_loaded_model_gets_a_dataset(walker_buffer, tmp_path):
    folder = dataset_folder(tmp_path / "walker", walker_buffer, "Walker2d-v5")
    model = BC("MlpPolicy", "HalfCheetah-v5", policy_kwargs=SMALL_NET)
    model.save(tmp_path / "bc.zip")
    with pytest.raises(DatasetError, match="recorded in Walker2d-v5 but the env is HalfCheetah-v5"):
        BC.load(tmp_path / "bc.zip", env=gym.make("HalfCheetah-v5"), replay_buffer=folder)
    with pytest.raises(DatasetError, match="recorded in Walker2d-v5 but the env is HalfCheetah-v5"):
        model.set_dataset(folder)


def test_actions_scaled_from_other_bounds_than_the_envs_are_refused_naming_both(pendulum_buffer, pendulum_env):
    # SB3's buffer of Pendulum holds actions scaled from [-2, 2]; one declared over [0.3, 0.5] is not Pendulum's.
    narrow = gym.spaces.Box(0.3, 0.5, (1,), np.float32)
    other = ReplayBuffer(100, pendulum_env.observation_space, narrow, device="cpu")
    copy_rows(pendulum_buffer, other, range(100))
    with pytest.raises(DatasetError, match=r"low=\[0\.3\], high=\[0\.5\].*low=\[-2\.\], high=\[2\.\]"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=other, policy_kwargs=SMALL_NET)
    # Without an env the dataset's own bounds are the model's: predict() acts in them.
    model = BC("MlpPolicy", None, replay_buffer=other, batch_size=16, policy_kwargs=SMALL_NET)
    actions, _ = model.predict(pendulum_buffer.observations[:50, 0])
    assert actions.min() >= 0.3 and actions.max() <= 0.5


class _Counter(BaseCallback):
    def _on_step(self) -> bool:
        return True


@pytest.mark.parametrize("cls", [BCQ, BC])
def test_env_free_training_with_progress_bar_checkpoints_logger_and_save(cls, pendulum_buffer, tmp_path, capsys):
    model = cls("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    counter = _Counter()
    checkpoints = CheckpointCallback(save_freq=10, save_path=str(tmp_path), name_prefix="m")
    model.learn(20, callback=[counter, checkpoints], progress_bar=True, log_interval=10)
    assert counter.n_calls == 20 and model.num_timesteps == 20
    assert sorted(p.name for p in tmp_path.glob("m_*.zip")) == ["m_10_steps.zip", "m_20_steps.zip"]
    assert "20/20" in capsys.readouterr().out  # the bar counts gradient steps, and ends where training ends
    loaded = cls.load(tmp_path / "m_20_steps.zip")
    obs = pendulum_buffer.observations[:5, 0]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_env_free_evaluation_callback_says_it_needs_the_env(pendulum_buffer):
    model = BCQ("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    evaluation = EvalCallback(gym.make("Pendulum-v1"), eval_freq=5, n_eval_episodes=1)
    with pytest.raises(ValueError, match=r"a callback reads the model's env \(EvalCallback\).*has none \(env=None\)"):
        model.learn(10, callback=evaluation)


def test_discrete_env_free_progress_bar(tmp_path, capsys):
    env = gym.make("CartPole-v1")
    buffer = synthetic_buffer(env.observation_space, env.action_space)
    DiscreteBCQ("MlpPolicy", None, replay_buffer=buffer, batch_size=8, policy_kwargs=SMALL_NET).learn(
        7, progress_bar=True
    )
    assert "7/7" in capsys.readouterr().out


def _scalars(folder: pathlib.Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (events,) = folder.rglob("events.out.tfevents.*")
    accumulator = EventAccumulator(str(events))
    accumulator.Reload()
    return {tag: [event.value for event in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def test_tensorboard_gets_the_train_scalars_of_a_run_shorter_than_log_interval(pendulum_buffer, tmp_path):
    model = BCQ(
        "MlpPolicy",
        None,
        replay_buffer=pendulum_buffer,
        batch_size=16,
        tensorboard_log=str(tmp_path),
        policy_kwargs=SMALL_NET,
    )
    model.learn(15, log_interval=1000)
    scalars = _scalars(tmp_path)
    for key in ("train/critic_loss", "train/value_loss", "train/vae_loss", "train/actor_loss"):
        assert len(scalars[key]) == 1 and np.isfinite(scalars[key][0]), key


def test_a_run_of_whole_log_intervals_is_not_dumped_twice(pendulum_buffer):
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    dumps = []
    model.set_logger(Logger(folder=None, output_formats=[]))
    original = model.logger.dump
    model.logger.dump = lambda step=0: dumps.append(step) or original(step)
    model.learn(20, log_interval=10)
    model.learn(0, reset_num_timesteps=False)
    model.learn(3, log_interval=10, reset_num_timesteps=False)
    assert dumps == [10, 20, 23]


def test_a_resumed_runs_bar_counts_its_own_steps(pendulum_buffer, capsys):
    model = BC("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    model.learn(10)
    capsys.readouterr()
    model.learn(5, reset_num_timesteps=False, progress_bar=True)
    out = capsys.readouterr().out
    assert "5/5" in out and "15/" not in out


def test_the_env_error_names_every_callback_but_the_bar(pendulum_buffer):
    model = BCQ("MlpPolicy", None, replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    evaluation = EvalCallback(gym.make("Pendulum-v1"), eval_freq=5, n_eval_episodes=1)
    with pytest.raises(ValueError, match=r"reads the model's env \(_Counter, EvalCallback\)"):
        model.learn(10, callback=[_Counter(), evaluation], progress_bar=True)


def test_load_and_save_pass_their_arguments_to_sb3(pendulum_buffer, tmp_path, capsys):
    model = BC("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    model.dataset_path = "data/somewhere"  # as a model trained from a folder records it
    model.save(tmp_path / "bc.zip")
    assert BC.load(tmp_path / "bc.zip").dataset_path == "data/somewhere"
    model.save(tmp_path / "bc.zip", exclude=["dataset_path"])
    assert BC.load(tmp_path / "bc.zip").dataset_path is None
    model.save(tmp_path / "bc.zip", ["dataset_path"])  # SB3's exclude, given by position
    assert BC.load(tmp_path / "bc.zip").dataset_path is None
    model.save(tmp_path / "bc.zip")
    loaded = BC.load(tmp_path / "bc.zip", custom_objects={"batch_size": 7}, env=gym.make("Pendulum-v1"))
    assert loaded.batch_size == 7 and loaded.get_env() is not None
    assert BC.load(tmp_path / "bc.zip", batch_size=5).batch_size == 5  # SB3's attributes set on the loaded model
    assert "SYSTEM INFO" not in capsys.readouterr().out
    BC.load(tmp_path / "bc.zip", print_system_info=True)
    assert "SYSTEM INFO" in capsys.readouterr().out


def test_load_replay_buffer_attaches_through_the_one_path(pendulum_buffer, tmp_path):
    sb3 = BC("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, batch_size=16, policy_kwargs=SMALL_NET)
    sb3.save_replay_buffer(tmp_path / "data.pkl")
    model = BC("MlpPolicy", "Pendulum-v1", batch_size=16, policy_kwargs=SMALL_NET)
    model.load_replay_buffer(tmp_path / "data.pkl")
    assert model.dataset_path == str(tmp_path / "data.pkl")
    np.testing.assert_array_equal(model.replay_buffer.actions, pendulum_buffer.actions)
    model.learn(2)


def test_a_buffer_that_grows_is_checked_again_at_learn(pendulum_buffer, pendulum_env):
    buffer = ReplayBuffer(200, pendulum_env.observation_space, pendulum_env.action_space, device="cpu")
    copy_rows(pendulum_buffer, buffer, range(50))
    model = BC("MlpPolicy", "Pendulum-v1", replay_buffer=buffer, batch_size=16, policy_kwargs=SMALL_NET)
    model.learn(2)
    obs = pendulum_buffer.observations[0]
    buffer.add(obs, obs, np.zeros((1, 1)), np.array([np.nan]), np.zeros(1), [{}])  # another agent adds a bad row
    with pytest.raises(DatasetError, match="rewards hold 1 non-finite"):
        model.learn(2)


def test_bounds_that_differ_at_one_end_only_are_refused(pendulum_buffer, pendulum_env):
    for low, high in ((-1.0, 2.0), (-2.0, 1.0)):
        other = ReplayBuffer(50, pendulum_env.observation_space, gym.spaces.Box(low, high, (1,), np.float32))
        copy_rows(pendulum_buffer, other, range(50))
        with pytest.raises(DatasetError, match="scaled to \\[-1, 1\\] from the bounds"):
            BC("MlpPolicy", "Pendulum-v1", replay_buffer=other, policy_kwargs=SMALL_NET)


def test_online_arguments_are_refused_with_their_reason(pendulum_buffer):
    with pytest.raises(ValueError, match="learning_starts: only an online algorithm waits before learning"):
        BC("MlpPolicy", None, replay_buffer=pendulum_buffer, learning_starts=5)
    with pytest.raises(ValueError, match="replay_buffer_class: the dataset is the buffer"):
        BCQ("MlpPolicy", None, replay_buffer=pendulum_buffer, replay_buffer_class=ReplayBuffer)
